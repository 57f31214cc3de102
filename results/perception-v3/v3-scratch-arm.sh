#!/usr/bin/env bash
# One arm of issue 15's from-scratch test (results/perception-v3/v3-scratch.sh runs both): train
# GraphPoint `small` STEPS steps (default 8,000) from scratch on the arm's data (v2:
# datasets/act.hdf5, v3: datasets/act-v3.hdf5), export it, evaluate it on CoMani-Act (10 trials
# per task, ES, perceiving as its data was perceived) and measure its object following 5 and
# 20 steps before the close. Names carry STEPS: gp-act-scratch<STEPS>-<arm>.
#   STEPS=6000 bash results/perception-v3/v3-scratch-arm.sh v2|v3
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
mkdir -p runs/train
export PYTHONPATH="$PWD" MUJOCO_GL=egl OMP_NUM_THREADS=1  # this checkout's code, not the venv's
arm=$1; C=.venv/bin/comani; STEPS=${STEPS:-8000}; name=gp-act-scratch$STEPS-$arm
data=datasets/act.hdf5; [ "$arm" = v3 ] && data=datasets/act-v3.hdf5
date; $C train --policy graphpoint --config small --data $data --steps "$STEPS" --exclude-ood-anywhere \
    --out runs/train/$name >> runs/train/$name.log 2>&1
tail -n 2 runs/train/$name.log
date; $C export-checkpoint runs/train/$name results/perception-v3/$name.pt
date; $C evaluate --policy graphpoint --suite act --checkpoint results/perception-v3/$name.pt \
    --trials 10 --workers 1 --out results/runs/perception-v3-act-scratch$STEPS-$arm \
    >> runs/train/eval-$name.log 2>&1
for lead in 5 20; do
  date; .venv/bin/python benchmarks/object_following.py --data $data --windows 24 \
      --lead-steps $lead --checkpoint runs/train/$name
done
date; echo DONE
