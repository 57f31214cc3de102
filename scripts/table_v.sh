#!/usr/bin/env bash
# The paper's Table V ablations on CoMani-Mod at one CPU budget (issue #19, item 4).
#
#   bash scripts/table_v.sh train     # 4 models, two at a time, one torch thread each
#   bash scripts/table_v.sh evaluate  # each on CoMani-Mod, TRIALS per task, ES, 2 workers
#   bash scripts/table_v.sh table     # the four rows side by side, paired against the full model
#
# Every model gets the same recipe and budget: `small`, STEPS steps from scratch (default 6000,
# about an hour on one core of the 2-core CPU machine), on the Mod ID data with
# --exclude-ood-anywhere (the shipped models' rule). The full model is retrained at this budget
# rather than compared with the shipped model (another budget), so the rows differ only in the variant.
# Each step resumes: rerun the same command after an interruption.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-datasets/mod.hdf5}
CONFIG=${CONFIG:-small}
STEPS=${STEPS:-6000}
TRIALS=${TRIALS:-10}
VARIANTS=${VARIANTS:-"full no_language raw_language absolute_coords"}
COMANI=${COMANI:-.venv/bin/comani}
export MUJOCO_GL=${MUJOCO_GL:-egl} OMP_NUM_THREADS=1

train_dir() { echo "${TRAIN_ROOT:-runs/train}/table-v-$1-${STEPS}"; }
variant_arg() { [ "$1" = full ] || echo "--variant $1"; }

case "${1:-}" in
train)
    [ -f "$DATA" ] || { echo "no $DATA: run 'comani generate --suite mod --out $DATA' first" >&2; exit 2; }
    set -- $VARIANTS
    while [ $# -gt 0 ]; do  # two at a time: the machine has two cores
        for v in "$1" "${2:-}"; do
            [ -n "$v" ] || continue
            # shellcheck disable=SC2046
            $COMANI train --policy graphpoint --config "$CONFIG" --data "$DATA" --exclude-ood-anywhere \
                --steps "$STEPS" $(variant_arg "$v") --out "$(train_dir "$v")" \
                > "$(train_dir "$v").log" 2>&1 &
        done
        wait
        shift; [ $# -gt 0 ] && shift
    done
    ;;
evaluate)
    for v in $VARIANTS; do
        # shellcheck disable=SC2046
        $COMANI evaluate --policy graphpoint --suite mod --checkpoint "$(train_dir "$v")" \
            $(variant_arg "$v") --trials "$TRIALS" --workers 2 \
            --out "results/runs/table-v-$v-${STEPS}-mod"
    done
    ;;
table)
    runs=()
    for v in $VARIANTS; do runs+=("results/runs/table-v-$v-${STEPS}-mod"); done
    $COMANI table "${runs[@]}" --reference paper-ablation --compare
    ;;
*)
    echo "usage: bash scripts/table_v.sh train | evaluate | table" >&2
    exit 2
    ;;
esac
