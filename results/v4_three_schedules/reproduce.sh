#!/usr/bin/env bash
# Reproduces the pair shipped until session 8 (plain proxies, three schedules, its configs beside this
# script) and its results on our SynPick-style benchmark:
# generate the benchmark split set (fixed seeds), train the lite model with and without temporal
# fusion under the same budget, evaluate both on the test splits, draw the training curves.
# This pair's data has plain proxies (`--plain-proxies`: the same class texture on every face).
# About 4.5 h on 2 CPU cores (three schedules; the two trainings run side by side, one core each).
# It writes runs/synpick_lite* (the out_dir of the current configs too) and exports to runs/v4_motpose_lite*.pt.
set -euo pipefail
cd "$(dirname "$0")/../.."
M=.venv/bin/motpose
DATA=data/synpick_lite
TEST="$DATA/test_pick3 $DATA/test_move3 $DATA/test_pick_bad"

$M generate --out $DATA --split train_pick3 train_move3 train_pick_bad --sequences 48 --frames 24 \
    --resolution 320x240 --objects 6 --seed 1 --workers 2 --plain-proxies
$M generate --out $DATA --split test_pick3 test_move3 test_pick_bad --sequences 5 --frames 45 \
    --resolution 320x240 --objects 6 --seed 2 --workers 2 --plain-proxies

OMP_NUM_THREADS=1 $M train --config results/v4_three_schedules/synpick_lite.yaml --no-progress &
OMP_NUM_THREADS=1 $M train --config results/v4_three_schedules/synpick_lite_single.yaml --no-progress &
wait
# A second schedule with the same budget for both: a new run (fresh optimiser, warm-up and cosine
# decay) from the last checkpoint of each first run, all 14 epochs (no early stopping: on the noisy
# 24-window validation loss it stopped the single-frame run after 6 epochs while its validation
# ADD-S was rising; the fused run was stopped after 13 and resumed with --patience 0, which gives
# the same weights as this command).
OMP_NUM_THREADS=1 $M train --config results/v4_three_schedules/synpick_lite.yaml --init-from runs/synpick_lite/last.pt \
    --out-dir runs/synpick_lite_stage2 --patience 0 --no-progress &
OMP_NUM_THREADS=1 $M train --config results/v4_three_schedules/synpick_lite_single.yaml --init-from runs/synpick_lite_single/last.pt \
    --out-dir runs/synpick_lite_single_stage2 --patience 0 --no-progress &
wait

# A third schedule on four times the training scenes: the same generator command with 192 instead of
# 48 sequences per split (its first 48 are the sequences above: a sequence's seed depends only on
# (seed, split, index)); 6 sequences per split validate (sequences 186-191, unseen by the first
# two schedules). best.pt now follows the validation ADD(-S) AUC at the deployed score threshold
# instead of the validation loss, which hardly moved in the second schedule.
X4=data/synpick_lite_x4
$M generate --out $X4 --split train_pick3 train_move3 train_pick_bad --sequences 192 --frames 24 \
    --resolution 320x240 --objects 6 --seed 1 --workers 2 --plain-proxies
S3="--data-root $X4 --set data.val_holdout=0.03125 --set data.val_score_threshold=0.05
    --set optim.monitor=val_add_s_auc --set optim.monitor_mode=max --patience 0 --no-progress"
OMP_NUM_THREADS=1 $M train --config results/v4_three_schedules/synpick_lite.yaml --init-from runs/synpick_lite_stage2/last.pt \
    --out-dir runs/synpick_lite_stage3 $S3 &
OMP_NUM_THREADS=1 $M train --config results/v4_three_schedules/synpick_lite_single.yaml --init-from runs/synpick_lite_single_stage2/last.pt \
    --out-dir runs/synpick_lite_single_stage3 $S3 &
wait

# Checkpoint (best.pt or last.pt) and score threshold are chosen on the held-out validation
# sequences by ADD(-S) AUC, never on the test split.
mkdir -p results
for c in best last; do
  .venv/bin/python tools/select_threshold.py runs/synpick_lite_stage3/$c.pt --out results/v4_three_schedules/threshold_fused_$c.json
  .venv/bin/python tools/select_threshold.py runs/synpick_lite_single_stage3/$c.pt --out results/v4_three_schedules/threshold_single_$c.json
done
$M export runs/synpick_lite_stage3/best.pt runs/v4_motpose_lite.pt               # epoch 10: won on validation
$M export runs/synpick_lite_single_stage3/best.pt runs/v4_motpose_lite_single.pt # epoch 9: won on validation

THR=0.05  # tied best validation threshold of both models (with 0.02; COCO's detections start at 0.05)
$M evaluate --checkpoint runs/v4_motpose_lite.pt --data $TEST --informed --score-threshold $THR \
    --out results/v4_three_schedules/fused.json --no-progress | tee results/v4_three_schedules/fused.txt
$M evaluate --checkpoint runs/v4_motpose_lite_single.pt --data $TEST --informed --score-threshold $THR \
    --skip-first 3 --out results/v4_three_schedules/single.json --no-progress | tee results/v4_three_schedules/single.txt  # the fused T-1
cp runs/synpick_lite/metrics.jsonl results/v4_three_schedules/train_fused.jsonl
cp runs/synpick_lite_single/metrics.jsonl results/v4_three_schedules/train_single.jsonl
cp runs/synpick_lite_stage2/metrics.jsonl results/v4_three_schedules/train_fused_stage2.jsonl
cp runs/synpick_lite_single_stage2/metrics.jsonl results/v4_three_schedules/train_single_stage2.jsonl
cp runs/synpick_lite_stage3/metrics.jsonl results/v4_three_schedules/train_fused_stage3.jsonl
cp runs/synpick_lite_single_stage3/metrics.jsonl results/v4_three_schedules/train_single_stage3.jsonl
$M plot-training fused=results/v4_three_schedules/train_fused.jsonl,results/v4_three_schedules/train_fused_stage2.jsonl,results/v4_three_schedules/train_fused_stage3.jsonl \
    single-frame=results/v4_three_schedules/train_single.jsonl,results/v4_three_schedules/train_single_stage2.jsonl,results/v4_three_schedules/train_single_stage3.jsonl \
    --out results/v4_three_schedules/training_curves.png
for split in train_pick3 test_pick3; do  # matched-query errors on seen (6 sequences) and unseen (5) frames
  .venv/bin/python tools/query_errors.py runs/v4_motpose_lite.pt runs/v4_motpose_lite_single.pt \
      --data $DATA/$split --sequences 6 --out results/v4_three_schedules/query_errors_${split%%_*}.json
done
