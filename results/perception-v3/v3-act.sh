#!/usr/bin/env bash
# Issue 15: perception v3 candidate against v2 on CoMani-Act, paired. Both arms fine-tune the
# shipped Act model (runs/train/graphpoint-small-act-clean-2, step 8000) for 2,000 steps with one
# recipe; data differ only in the perception the points were generated with. Evaluated on Act
# ID+OOD, 10 trials per task, each with its own trained perception (no --perception: the
# checkpoint's). Run from /work/snap19 (a snapshot of main).
set -euo pipefail
C=.venv/bin/comani
export MUJOCO_GL=egl OMP_NUM_THREADS=1
V3="refresh:share=0.5 decimate:mm=1"
INIT=runs/train/graphpoint-small-act-clean-2/checkpoints/step_008000.pt
stage=${1:-all}
if [ "$stage" = gen ] || [ "$stage" = all ]; then
  /usr/bin/time -v $C generate --suite act --tasks 0,2-6 --perception "$V3" --workers ${GEN_WORKERS:-2} \
      --out datasets/act-v3.hdf5
fi
if [ "$stage" = train ] || [ "$stage" = all ]; then
  for arm in ${ARMS:-v2 v3}; do  # ARMS=v2 or v3: one at a time (one core)
    data=datasets/act.hdf5; [ $arm = v3 ] && data=datasets/act-v3.hdf5
    $C train --policy graphpoint --config small --data $data --init-from $INIT --steps 2000 \
        --exclude-ood-anywhere --out runs/train/gp-act-ft2k-$arm >> runs/train/gp-act-ft2k-$arm.log 2>&1
  done
fi
if [ "$stage" = eval ] || [ "$stage" = all ]; then
  for arm in v2 v3; do
    $C evaluate --policy graphpoint --suite act --checkpoint runs/train/gp-act-ft2k-$arm --trials 10 \
        --workers 1 --out results/runs/perception-v3-act-ft2k-$arm >> runs/train/eval-gp-act-ft2k-$arm.log 2>&1
  done
  $C table results/runs/perception-v3-act-ft2k-v2 results/runs/perception-v3-act-ft2k-v3 --compare
fi
