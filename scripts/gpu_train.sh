#!/usr/bin/env bash
# GraphPoint at paper size on a remote GPU, in one call of the device tool (issue #17, item 6).
#
# Two halves (docs/graphpoint.md, "Training on a GPU"):
#
#   here, once:  bash scripts/gpu_train.sh prepare datasets/mod.hdf5
#       packs the CoMani-Mod ID training demos (train mask, float16, MiniLM embeddings inside)
#       with --exclude-ood-anywhere, so the paper-size model obeys the project's rule: Mod ID 7
#       (its composition is Act OOD 7) is left out, 550 of the 600 demos (~33 MiB). Writes
#       datasets/mod-id.pack.hdf5 and checks that pack <= 48 MiB and that the tree that
#       travels (tracked + untracked files + the pack) stays under the 64 MiB carry limit.
#
#   here, just before and after the device call:  bash scripts/gpu_train.sh slim / unslim
#       The 64 MiB that travel are every tracked and unignored file plus the carry; the
#       committed results and shipped weights (about 40 MiB and growing, which the GPU does
#       not read) leave git's index for the call and are ignored (the files stay where they
#       are); `unslim` puts them back exactly. Commit nothing in between.
#
#   on the GPU:  device run, command "bash scripts/gpu_train.sh gpu",
#                carry ["datasets/mod-id.pack.hdf5"], timeout_s 540
#       (a) steps/s at paper size, batch 64, bf16 autocast (float32 beside it), synthetic windows;
#       (b) paper-size training on the pack for TRAIN_LIMIT (default 5m) of wall clock, stopped
#           with a checkpoint before the limit;
#       (c) the weights exported to $OUT as float16 parts of <= 16 MiB (paper: 4 files, 57 MiB),
#           with metrics.jsonl and the log. At most 8 files come back: 4 weights + bench JSON +
#           metrics + log = 7.
#   A dry run on a CPU, after prepare (python3 must be the venv's here): PATH=$PWD/.venv/bin:$PATH
#       OUT=/tmp/out DEVICE=cpu CONFIG=tiny BENCH_STEPS=1 TRAIN_LIMIT=60s bash scripts/gpu_train.sh gpu
#
# Continue later (CPU or another GPU call): comani train ... --config paper --init-from
# <returned graphpoint-paper-mod.pt> (weights only: the optimiser restarts with its warm-up).
# The machine has torch (CUDA), numpy 2, h5py, typer, rich, pandas and no simulator or text
# encoder: training reads only the pack (tests/test_gpu_path.py checks the imports).
set -euo pipefail
cd "$(dirname "$0")/.."
PACK=${PACK:-datasets/mod-id.pack.hdf5}
#: What the GPU does not read and `slim` keeps from travelling (folders, from the root).
SLIM=(results policies/graphpoint/checkpoints "policies/baselines/*/checkpoints")
SLIM_FILES=("${SLIM[@]/%//*}")  # as git pathspecs: every file below them
SLIM_BEGIN="# scripts/gpu_train.sh slim: begin"
SLIM_END="# scripts/gpu_train.sh slim: end"

# MiB of what would travel: tracked and untracked unignored files
carried_mib() {
    git ls-files -z --cached --others --exclude-standard \
        | python3 -c "import os, sys; print(f'{sum(os.path.getsize(f) for f in sys.stdin.read().split(chr(0)) if f and os.path.isfile(f)) / 2 ** 20:.1f}')"
}

case "${1:-}" in
prepare)
    : "${2:?usage: bash scripts/gpu_train.sh prepare DATASET.hdf5 [more.hdf5 ...]}"
    shift
    .venv/bin/comani dataset pack "$@" --out "$PACK" --split train --precision float16 \
        --text-encoder minilm --exclude-ood-anywhere
    if grep -qxF "$SLIM_BEGIN" "$(git rev-parse --git-path info/exclude)" 2>/dev/null; then
        slimmed=$(carried_mib)  # already slim: measure, and leave it so
    else
        bash "$0" slim >/dev/null
        slimmed=$(carried_mib)
        bash "$0" unslim >/dev/null
    fi
    .venv/bin/python - "$PACK" "$slimmed" <<'EOF'
import sys
from pathlib import Path
pack, tree = Path(sys.argv[1]).stat().st_size / 2 ** 20, float(sys.argv[2])
print(f"pack {pack:.1f} MiB (budget 48), tree after `slim` {tree:.1f} MiB, together "
      f"{tree + pack:.1f} MiB (carry limit 64)")
if pack > 48 or tree + pack > 64:
    sys.exit("too large to carry: pack fewer demos (--split) or move large untracked files")
EOF
    ;;
slim)
    exclude=$(git rev-parse --git-path info/exclude)
    if grep -qxF "$SLIM_BEGIN" "$exclude" 2>/dev/null; then echo "already slim"; exit 0; fi
    before=$(carried_mib)
    git rm -r -q --cached --ignore-unmatch -- "${SLIM_FILES[@]}"
    { echo "$SLIM_BEGIN"; printf '/%s/\n' "${SLIM[@]}"; echo "$SLIM_END"; } >> "$exclude"
    echo "slim: $before MiB -> $(carried_mib) MiB travel; after the device call: bash scripts/gpu_train.sh unslim"
    ;;
unslim)
    exclude=$(git rev-parse --git-path info/exclude)
    git reset -q -- "${SLIM_FILES[@]}"
    sed -i "\|^$SLIM_BEGIN\$|,\|^$SLIM_END\$|d" "$exclude"
    echo "unslim: $(carried_mib) MiB tracked and unignored again"
    ;;
gpu)
    : "${OUT:?run this on the device machine (it sets OUT)}"
    [ -f "$PACK" ] || { echo "no $PACK: run 'prepare' here and carry it" >&2; exit 2; }
    export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 OMP_WAIT_POLICY=PASSIVE
    LOG=$OUT/gpu_train.log
    {
        nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
        python3 -c "import torch, numpy, h5py; print('torch', torch.__version__, 'cuda',
            torch.version.cuda, 'numpy', numpy.__version__, 'h5py', h5py.__version__,
            'gpu', torch.cuda.is_available() and torch.cuda.get_device_name(0))"
        # (a) throughput; a failure here must not cost the training run
        python3 benchmarks/bench_policy.py --configs "${CONFIG:-paper}" --calls 20 \
            --train-steps "${BENCH_STEPS:-40}" --train-precision bfloat16,float32 --batch-size 64 \
            --device "${DEVICE:-cuda}" --out "$OUT" \
            || echo "bench_policy failed (training goes on)"
        # (b) time-boxed paper training, (c) exported weights
        # --exclude-ood-anywhere again: a no-op on the prepared pack, the rule if PACK is another
        python3 -m cli.main train --policy graphpoint --config "${CONFIG:-paper}" --data "$PACK" \
            --device "${DEVICE:-cuda}" --precision bfloat16 --workers 6 --exclude-ood-anywhere \
            --time-limit "${TRAIN_LIMIT:-5m}" \
            --out /tmp/graphpoint-paper --export "$OUT/graphpoint-paper-mod.pt"
        cp /tmp/graphpoint-paper/metrics.jsonl "$OUT/metrics.jsonl"
        ls -la "$OUT"
    } 2>&1 | tee "$LOG"
    ;;
*)
    echo "usage: bash scripts/gpu_train.sh prepare DATASET.hdf5 | slim | gpu | unslim" >&2
    exit 2
    ;;
esac
