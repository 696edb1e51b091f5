#!/usr/bin/env bash
# Record copy: reproduced the d4 pair (shipped until the d8 pair replaced it) and its results, with
# this folder's configs (the ones of the time; the repository's now train on data/synpick_lite_marked_d8):
# generate the benchmark split set (fixed seeds), train the lite model with and without temporal
# fusion under the same budget, evaluate both on the test splits, draw the training curves.
# The data has face marks on every proxy (the generator's default). About 2.5 h on 2 CPU cores:
# the two trainings run one after the other with 2 threads each (about 1.6x the throughput of
# running them side by side on one core each, results/ab_fused_windows/threads.json).
set -euo pipefail
cd "$(dirname "$0")/../.."
M=.venv/bin/motpose
TRAIN=data/synpick_lite_marked_d4
DATA=data/synpick_lite_marked
TEST="$DATA/test_pick3 $DATA/test_move3 $DATA/test_pick_bad"

$M generate --out $TRAIN --split train_pick3 train_move3 train_pick_bad --sequences 768 --frames 6 \
    --resolution 320x240 --objects 6 --seed 3 --workers 2
$M generate --out $DATA --split test_pick3 test_move3 test_pick_bad --sequences 5 --frames 45 \
    --resolution 320x240 --objects 6 --seed 2 --workers 2

# One schedule from scratch each, 22 x 150 = 3,300 steps, 8 scenes and 8 supervised images per step.
# (The shipped fused run was interrupted once and went on with --resume runs/synpick_lite/last.pt.)
OMP_NUM_THREADS=2 $M train --config results/v7_d4/synpick_lite.yaml --no-progress
OMP_NUM_THREADS=2 $M train --config results/v7_d4/synpick_lite_single.yaml --no-progress

# Checkpoint (best.pt or last.pt) and score threshold are chosen on the held-out validation
# sequences by ADD(-S) AUC, never on the test split.
mkdir -p runs/v7_d4
for c in best last; do
  .venv/bin/python tools/select_threshold.py runs/synpick_lite/$c.pt --out results/v7_d4/threshold_fused_$c.json
  .venv/bin/python tools/select_threshold.py runs/synpick_lite_single/$c.pt --out results/v7_d4/threshold_single_$c.json
done
$M export runs/synpick_lite/best.pt runs/v7_d4/motpose_lite.pt         # epoch 17 (2,700 steps): won on validation (threshold_fused_*.json)
$M export runs/synpick_lite_single/best.pt runs/v7_d4/motpose_lite_single.pt  # epoch 21: best.pt is the last epoch

THR=0.05  # the best validation threshold of both models, tied with 0.02 (COCO's detections start at 0.05)
$M evaluate --checkpoint runs/v7_d4/motpose_lite.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/v7_d4/fused.json --no-progress | tee results/v7_d4/fused.txt
$M evaluate --checkpoint runs/v7_d4/motpose_lite_single.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/v7_d4/single.json --no-progress | tee results/v7_d4/single.txt
$M evaluate --checkpoint runs/synpick_lite/last.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/v7_d4/fused_last.json --no-progress | tee results/v7_d4/fused_last.txt  # last vs last
cp runs/synpick_lite/metrics.jsonl results/v7_d4/train_fused.jsonl
cp runs/synpick_lite_single/metrics.jsonl results/v7_d4/train_single.jsonl
$M plot-training fused=results/v7_d4/train_fused.jsonl single-frame=results/v7_d4/train_single.jsonl \
    --out results/v7_d4/training_curves.png
for split in $TRAIN/train_pick3 $DATA/test_pick3; do  # matched-query errors on seen (30 sequences) and unseen (5) frames
  name=$(basename "$split")
  .venv/bin/python tools/query_errors.py runs/v7_d4/motpose_lite.pt runs/v7_d4/motpose_lite_single.pt \
      --data "$split" --sequences 30 --out results/v7_d4/query_errors_${name%%_*}.json
done
