#!/usr/bin/env bash
# Issue 15, the test the fine-tunes left owed: GraphPoint trained on v3 points *from the start*
# against the same recipe on v2 points, CoMani-Act, paired. Both arms: `small`, 8,000 steps from
# scratch (about 70 min each on one core; the shipped model's lineage has 17,000, so both arms
# are under-trained and labelled so: the comparison is between them), one core each, side by
# side; data differ only in the perception the points were generated with (datasets/act.hdf5:
# v2, datasets/act-v3.hdf5: `refresh:share=0.5 decimate:mm=1`, the same 300 demos). Evaluated
# from each export on Act ID + OOD, 10 trials per task, ES, each perceiving as its data was
# perceived. Run from a snapshot of main with PYTHONPATH set to it (the venv's editable install
# points at /work/main):  bash results/perception-v3/v3-scratch.sh train|eval|follow
set -euo pipefail
C=${COMANI:-.venv/bin/comani}
export MUJOCO_GL=egl OMP_NUM_THREADS=1
STEPS=${STEPS:-8000}
stage=${1:-all}
if [ "$stage" = train ] || [ "$stage" = all ]; then
  for arm in v2 v3; do  # two processes, one core each
    data=datasets/act.hdf5; [ $arm = v3 ] && data=datasets/act-v3.hdf5
    $C train --policy graphpoint --config small --data $data --steps "$STEPS" --exclude-ood-anywhere \
        --out runs/train/gp-act-scratch-$arm ${TIME_LIMIT:+--time-limit "$TIME_LIMIT"} \
        >> runs/train/gp-act-scratch-$arm.log 2>&1 &
  done
  wait
  for arm in v2 v3; do tail -n 2 runs/train/gp-act-scratch-$arm.log; done
fi
if [ "$stage" = eval ] || [ "$stage" = all ]; then
  for arm in v2 v3; do
    $C export-checkpoint runs/train/gp-act-scratch-$arm results/perception-v3/gp-act-scratch-$arm.pt
  done
  for arm in v2 v3; do  # side by side, one worker each
    $C evaluate --policy graphpoint --suite act --checkpoint results/perception-v3/gp-act-scratch-$arm.pt \
        --trials 10 --workers 1 --out results/runs/perception-v3-act-scratch-$arm \
        >> runs/train/eval-gp-act-scratch-$arm.log 2>&1 &
  done
  wait
  $C table results/runs/perception-v3-act-scratch-v2 results/runs/perception-v3-act-scratch-v3 --metric acsr --compare
fi
if [ "$stage" = follow ] || [ "$stage" = all ]; then
  for arm in v2 v3; do
    data=datasets/act.hdf5; [ $arm = v3 ] && data=datasets/act-v3.hdf5
    for lead in 5 20; do
      ${PYTHON:-.venv/bin/python} benchmarks/object_following.py --data $data --windows 24 \
          --lead-steps $lead --checkpoint runs/train/gp-act-scratch-$arm
    done
  done
fi
