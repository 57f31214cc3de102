#!/usr/bin/env bash
# One arm of results/perception-v3/v3-scratch.sh (STEPS steps), its commands run per
# arm so the arms can start at different times: bash results/perception-v3/v3-scratch-arm.sh v2|v3 [WAIT_FOR_FILE WORD]
cd "$(dirname "$0")/../.."  # the repository root
export PYTHONPATH="$PWD" MUJOCO_GL=egl OMP_NUM_THREADS=1
arm=$1; C=.venv/bin/comani; STEPS=${STEPS:-6000}
if [ -n "${2:-}" ]; then until grep -q "$3" "$2" 2>/dev/null; do sleep 30; done; fi
data=datasets/act.hdf5; [ $arm = v3 ] && data=datasets/act-v3.hdf5
date; $C train --policy graphpoint --config small --data $data --steps "$STEPS" --exclude-ood-anywhere \
    --out runs/train/gp-act-scratch$STEPS-$arm >> runs/train/gp-act-scratch$STEPS-$arm.log 2>&1 || exit 1
tail -n 2 runs/train/gp-act-scratch$STEPS-$arm.log
date; $C export-checkpoint runs/train/gp-act-scratch$STEPS-$arm results/perception-v3/gp-act-scratch$STEPS-$arm.pt || exit 1
date; $C evaluate --policy graphpoint --suite act --checkpoint results/perception-v3/gp-act-scratch$STEPS-$arm.pt \
    --trials 10 --workers 1 --out results/runs/perception-v3-act-scratch$STEPS-$arm \
    >> runs/train/eval-gp-act-scratch$STEPS-$arm.log 2>&1 || exit 1
for lead in 5 20; do
  date; .venv/bin/python benchmarks/object_following.py --data $data --windows 24 \
      --lead-steps $lead --checkpoint runs/train/gp-act-scratch$STEPS-$arm || exit 1
done
date; echo DONE
