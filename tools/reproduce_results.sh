#!/usr/bin/env bash
# Reproduces the shipped models and the README's results on our SynPick-style benchmark:
# generate the benchmark split set (fixed seeds), train the lite model with and without temporal
# fusion under the same budget, evaluate both on the test splits, draw the training curves.
# The data has a corner mark on every proxy face (--look marked, the generator's default until the
# faces look; its benchmark: tools/generate_benchmark.sh). About 6 h on the 2 CPU cores
# of the last machines (half that on faster ones): the trainings run one after the other with 2
# threads each (about 1.6x the throughput of running them side by side on one core each,
# docs/EXPERIMENTS.md: ab_fused_windows).
set -euo pipefail
cd "$(dirname "$0")/.."
M=.venv/bin/motpose
TRAIN=data/synpick_lite_marked_d8
DATA=data/synpick_lite_marked
TEST="$DATA/test_pick3 $DATA/test_move3 $DATA/test_pick_bad"

$M generate --out $TRAIN --split train_pick3 train_move3 train_pick_bad --sequences 1536 --frames 6 \
    --resolution 320x240 --objects 6 --seed 4 --look marked --workers 2
$M generate --out $DATA --split test_pick3 test_move3 test_pick_bad --sequences 5 --frames 45 \
    --resolution 320x240 --objects 6 --seed 2 --look marked --workers 2

# Two schedules each, the same for both models: 22 x 150 = 3,300 steps from scratch, then 8 x 150 =
# 1,200 steps from the first one's last.pt (fresh optimiser, warm-up and cosine decay again);
# 8 scenes and 8 supervised images per step.
# (The shipped fused run's first schedule was interrupted once and went on with
# --resume runs/synpick_lite/last.pt.)
OMP_NUM_THREADS=2 $M train --config config/synpick_lite.yaml --no-progress
OMP_NUM_THREADS=2 $M train --config config/synpick_lite_single.yaml --no-progress
OMP_NUM_THREADS=2 $M train --config config/synpick_lite.yaml --init-from runs/synpick_lite/last.pt \
    --epochs 8 --out-dir runs/synpick_lite_s2 --no-progress
OMP_NUM_THREADS=2 $M train --config config/synpick_lite_single.yaml --init-from runs/synpick_lite_single/last.pt \
    --epochs 8 --out-dir runs/synpick_lite_single_s2 --no-progress

# Checkpoint (best.pt or last.pt) and score threshold are chosen on the held-out validation
# sequences by ADD(-S) AUC, never on the test split.
mkdir -p results
.venv/bin/python tools/research/select_threshold.py runs/synpick_lite_s2/best.pt --out results/threshold_fused_best.json
for c in best last; do
  .venv/bin/python tools/research/select_threshold.py runs/synpick_lite_single_s2/$c.pt --out results/threshold_single_$c.json
done
$M export runs/synpick_lite_s2/best.pt models/motpose_lite.pt                # epoch 7: the last epoch won (= last.pt)
$M export runs/synpick_lite_single_s2/best.pt models/motpose_lite_single.pt  # epoch 6: won on validation

THR=0.05  # the best validation threshold of both models, tied with 0.02 (COCO's detections start at 0.05)
$M evaluate --checkpoint models/motpose_lite.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/fused.json --no-progress | tee results/fused.txt
$M evaluate --checkpoint models/motpose_lite_single.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/single.json --no-progress | tee results/single.txt
$M evaluate --checkpoint runs/synpick_lite_single_s2/last.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/single_last.json --no-progress | tee results/single_last.txt  # last vs last
cp runs/synpick_lite/metrics.jsonl results/train_fused.jsonl
cp runs/synpick_lite_single/metrics.jsonl results/train_single.jsonl
cp runs/synpick_lite_s2/metrics.jsonl results/train_fused_s2.jsonl
cp runs/synpick_lite_single_s2/metrics.jsonl results/train_single_s2.jsonl
$M plot-training fused=results/train_fused.jsonl,results/train_fused_s2.jsonl \
    single-frame=results/train_single.jsonl,results/train_single_s2.jsonl --out results/training_curves.png
for split in $TRAIN/train_pick3 $DATA/test_pick3; do  # matched-query errors on seen (30 sequences) and unseen (5) frames
  name=$(basename "$split")
  .venv/bin/python tools/research/query_errors.py models/motpose_lite.pt models/motpose_lite_single.pt \
      --data "$split" --sequences 30 --out results/query_errors_${name%%_*}.json
done
