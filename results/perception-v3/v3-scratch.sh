#!/usr/bin/env bash
# Issue 15, the test the fine-tunes left owed: GraphPoint trained on v3 points *from the start*
# against the same recipe on v2 points, CoMani-Act, paired. Both arms: `small`, STEPS (default
# 8,000) from scratch (about 70 min each on one core; the shipped model's lineage has 17,000,
# so both arms are under-trained and labelled so: the comparison is between them), one core
# each, side by side; data differ only in the perception the points were generated with
# (datasets/act.hdf5: v2, datasets/act-v3.hdf5: `refresh:share=0.5 decimate:mm=1`, the same 300
# demos). Each arm is results/perception-v3/v3-scratch-arm.sh (train, export, evaluate, follow);
# with one core free, run the arms one after the other with that script instead.
#   STEPS=6000 bash results/perception-v3/v3-scratch.sh
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
mkdir -p runs/train
export STEPS=${STEPS:-8000}
for arm in v2 v3; do
  bash results/perception-v3/v3-scratch-arm.sh $arm > runs/train/v3-scratch$STEPS-$arm.out 2>&1 &
done
wait
.venv/bin/comani table results/runs/perception-v3-act-scratch$STEPS-v2 \
    results/runs/perception-v3-act-scratch$STEPS-v3 --metric acsr --compare
