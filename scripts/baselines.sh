#!/usr/bin/env bash
# The paper's baselines trained and evaluated as its tables ran them (issue #20, item 6).
#
#   bash scripts/baselines.sh data [KIND]        # what the image / point-cloud (rgb-points) and track (tracks) baselines read
#   bash scripts/baselines.sh train NAME...      # `small`, its full step count, one torch thread each, two at a time
#   bash scripts/baselines.sh check NAME...      # before evaluating: chunks against the training data (open loop; fails
#                                                # when no closer than holding the TCP still; and with
#                                                # another demo's scene inputs: are they used?; images and scene
#                                                # points also re-rendered with the objects moved; diffusion fit)
#   bash scripts/baselines.sh export NAME...     # the small inference copy that ships (policies/baselines/NAME/checkpoints/)
#   bash scripts/baselines.sh evaluate NAME...   # SUITE's ID + OOD tasks, TRIALS per task, ES, WORKERS, from the shipped copy
#   bash scripts/baselines.sh table NAME...      # the rows beside the paper's
#
# EVERY=2 renders the images and clouds at every second step only (add-obs --every: half the
# drawing, windows cut at those steps; the committed models' data render every step) and OBS
# picks what `data rgb-points` renders (default front_rgb,wrist_rgb,scene_points; DP3 reads
# scene_points only). TIME_LIMIT=1.5h stops each training before that much wall clock with a checkpoint (rerun to
# continue; the logs append). SUITE=mod (default) or act picks the training data (that suite's ID demonstrations) and the
# evaluated suite; SUITE=seq evaluates the Mod models on CoMani-Seq (the paper runs Seq with the
# Mod model; `train` and `data` refuse it). Every baseline trains with --exclude-ood-anywhere
# (the rule the GraphPoint models follow: Mod ID 7 is Act OOD 7, Act ID 1 is Mod OOD 13) and is
# evaluated from the exported copy, so a committed run re-runs from a clone. Each stage resumes:
# rerun the same command after an interruption. The file each baseline reads:
#   point_bridge, cbf           datasets/SUITE.hdf5 (entity points, as generated)
#   dp3, act, diffusion_policy  datasets/SUITE-rgb-points.hdf5 (front + wrist rgb 128², scene points, `data`)
#   point_policy                datasets/SUITE-tracks.hdf5 (entity points as tracks, `data`)
set -euo pipefail
cd "$(dirname "$0")/.."
SUITE=${SUITE:-mod}
TRIALS=${TRIALS:-10}
WORKERS=${WORKERS:-2}
COMANI=${COMANI:-.venv/bin/comani}
PYTHON=${PYTHON:-.venv/bin/python}  # the benchmarks/ scripts behind `check`
export MUJOCO_GL=${MUJOCO_GL:-egl} OMP_NUM_THREADS=1
TRAINED_ON=$([ "$SUITE" = seq ] && echo mod || echo "$SUITE")  # the suite whose model runs
DATA=${DATA:-datasets/$TRAINED_ON.hdf5}

data_of() {
    case "$1" in
    dp3 | act | diffusion_policy) echo "${DATA%.hdf5}-rgb-points.hdf5" ;;
    point_policy) echo "${DATA%.hdf5}-tracks.hdf5" ;;
    *) echo "$DATA" ;;
    esac
}
train_dir() { echo "runs/train/$1-small-$TRAINED_ON"; }
shipped() { echo "policies/baselines/$1/checkpoints/$1-small-$TRAINED_ON.pt"; }
need() { [ -f "$1" ] || { echo "no $1: $2" >&2; exit 2; }; }
no_seq() { [ "$SUITE" != seq ] || { echo "SUITE=seq runs the Mod models: $1 with SUITE=mod" >&2; exit 2; }; }

stage=${1:-}
shift || true
case "$stage" in
data)
    no_seq data
    need "$DATA" "run 'comani generate --suite $SUITE --out $DATA' first"
    mkdir -p runs/train
    kinds=${1:-"rgb-points tracks"}
    case " $kinds " in *" rgb-points "*)
        [ -f "$(data_of dp3)" ] || /usr/bin/time -v $COMANI dataset add-obs "$DATA" \
            --obs "${OBS:-front_rgb,wrist_rgb,scene_points}" --every "${EVERY:-1}" --workers "$WORKERS" \
            --out "$(data_of dp3)" 2>&1 | tee "runs/train/add-obs-$SUITE-rgb-points.log" ;;
    esac
    case " $kinds " in *" tracks "*)
        [ -f "$(data_of point_policy)" ] || /usr/bin/time -v $COMANI dataset add-obs "$DATA" \
            --point-mode track --workers "$WORKERS" --out "$(data_of point_policy)" 2>&1 | tee "runs/train/add-obs-$SUITE-tracks.log" ;;
    esac
    ;;
train)
    no_seq train
    [ $# -gt 0 ] || { echo "name the baselines to train" >&2; exit 2; }
    mkdir -p runs/train
    while [ $# -gt 0 ]; do  # two at a time: the machine has two cores
        for name in "$1" "${2:-}"; do
            [ -n "$name" ] || continue
            need "$(data_of "$name")" "run 'SUITE=$SUITE bash scripts/baselines.sh data' first"
            $COMANI train --policy "$name" --config small --data "$(data_of "$name")" \
                --exclude-ood-anywhere --out "$(train_dir "$name")" ${TIME_LIMIT:+--time-limit "$TIME_LIMIT"} \
                >> "$(train_dir "$name").log" 2>&1 &
        done
        wait
        shift $(($# < 2 ? $# : 2))  # the two just trained (or the last one)
    done
    ;;
check)  # refuses a model that does not fit its own data (CbF's first run); prints how much its
        # error grows with another scene and, for Mod models, whether in closed loop it closes
        # where the patient is (DP3's slope 0.01: it ignores where the objects are)
    no_seq check
    for name in "$@"; do
        "$PYTHON" benchmarks/open_loop.py --policy "$name" --checkpoint "$(train_dir "$name")" \
            --data "$(data_of "$name")" --windows 32 --swap scene --require-fit
        case "$name" in dp3 | act | diffusion_policy)  # another window's pixels show another robot too
            "$PYTHON" benchmarks/open_loop.py --policy "$name" --checkpoint "$(train_dir "$name")" \
                --data "$(data_of "$name")" --windows 32 --swap objects ;;
        esac
        case "$name" in dp3 | cbf | diffusion_policy)
            "$PYTHON" benchmarks/diffusion_fit.py --policy "$name" --checkpoint "$(train_dir "$name")" \
                --data "$(data_of "$name")" ;;
        esac
        if [ "$SUITE" = mod ]; then  # closed loop: does it close where the patient is? (slope ~1)
            "$PYTHON" benchmarks/closed_loop_following.py --policy "$name" \
                --checkpoint "$(train_dir "$name")" --tasks 0,4,8 --inits 6
        fi
    done
    ;;
export)
    no_seq export
    for name in "$@"; do $COMANI export-checkpoint "$(train_dir "$name")" "$(shipped "$name")"; done
    ;;
evaluate)
    for name in "$@"; do
        need "$(shipped "$name")" "run 'SUITE=$TRAINED_ON bash scripts/baselines.sh export $name' first"
        $COMANI evaluate --policy "$name" --suite "$SUITE" --checkpoint "$(shipped "$name")" \
            --trials "$TRIALS" --workers "$WORKERS" --out "results/runs/$name-small-$TRAINED_ON-$SUITE"
    done
    ;;
table)
    runs=()
    for name in "$@"; do runs+=("results/runs/$name-small-$TRAINED_ON-$SUITE"); done
    $COMANI table "${runs[@]}" --reference paper
    ;;
*)
    echo "usage: [SUITE=mod|act|seq] bash scripts/baselines.sh data | train NAME... | check NAME... | export NAME... | evaluate NAME... | table NAME..." >&2
    exit 2
    ;;
esac
