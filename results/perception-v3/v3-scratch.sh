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
# STEPS=N trains N steps instead (the names carry N: gp-act-scratch<N>-v2/-v3), and SEQUENTIAL=1
# plays the two arms one after the other on one core (the other core busy with another job).
set -euo pipefail
C=${COMANI:-.venv/bin/comani}
export MUJOCO_GL=egl OMP_NUM_THREADS=1
STEPS=${STEPS:-8000}
name=gp-act-scratch$([ "$STEPS" = 8000 ] || echo "$STEPS")
stage=${1:-all}
# Runs "$@" in the background, or in the foreground with SEQUENTIAL=1.
arm_job() { if [ "${SEQUENTIAL:-0}" = 1 ]; then "$@"; else "$@" & fi; }
if [ "$stage" = train ] || [ "$stage" = all ]; then
  for arm in v2 v3; do  # two processes, one core each (SEQUENTIAL=1: one after the other)
    data=datasets/act.hdf5; [ $arm = v3 ] && data=datasets/act-v3.hdf5
    arm_job $C train --policy graphpoint --config small --data $data --steps "$STEPS" --exclude-ood-anywhere \
        --out runs/train/$name-$arm ${TIME_LIMIT:+--time-limit "$TIME_LIMIT"} \
        >> runs/train/$name-$arm.log 2>&1
  done
  wait
  for arm in v2 v3; do tail -n 2 runs/train/$name-$arm.log; done
fi
if [ "$stage" = eval ] || [ "$stage" = all ]; then
  for arm in v2 v3; do
    $C export-checkpoint runs/train/$name-$arm results/perception-v3/$name-$arm.pt
  done
  for arm in v2 v3; do  # side by side, one worker each (or one after the other)
    arm_job $C evaluate --policy graphpoint --suite act --checkpoint results/perception-v3/$name-$arm.pt \
        --trials 10 --workers 1 --out results/runs/perception-v3-act-${name#gp-act-}-$arm \
        >> runs/train/eval-$name-$arm.log 2>&1
  done
  wait
  $C table results/runs/perception-v3-act-${name#gp-act-}-v2 results/runs/perception-v3-act-${name#gp-act-}-v3 \
      --metric acsr --compare
fi
if [ "$stage" = follow ] || [ "$stage" = all ]; then
  for arm in v2 v3; do
    data=datasets/act.hdf5; [ $arm = v3 ] && data=datasets/act-v3.hdf5
    for lead in 5 20; do
      ${PYTHON:-.venv/bin/python} benchmarks/object_following.py --data $data --windows 24 \
          --lead-steps $lead --checkpoint runs/train/$name-$arm
    done
  done
fi
