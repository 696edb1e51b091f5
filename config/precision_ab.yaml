# The bf16 / fp32 training-parity A/B of issue 24 (docs/EXPERIMENTS.md): a tiny version of
# synpick_lite.yaml (same losses, loss weights and convergence aids; a smaller trunk, transformer and
# images) so that 600 steps run in minutes on one CPU core. It compares loss curves, not accuracy.
# Data (data/ is not in git):
#   motpose generate --out data/precision_ab --split train_pick3 train_move3 --sequences 64 --frames 5 \
#     --resolution 160x120 --objects 4 --look faces --seed 41 --workers 1
# Runs (one at a time, OMP_NUM_THREADS=1): fp32 and bf16 at seeds 42 and 43 (the pairs), fp32 at
# seeds 44 and 45 (with the other pair's fp32: the seed-to-seed noise), e.g.
#   OMP_NUM_THREADS=1 motpose train --config config/precision_ab.yaml --out-dir runs/precision_ab_fp32_s42
#   OMP_NUM_THREADS=1 motpose train --config config/precision_ab.yaml --out-dir runs/precision_ab_bf16_s42 \
#     --set optim.precision=bf16
#   OMP_NUM_THREADS=1 motpose train --config config/precision_ab.yaml --out-dir runs/precision_ab_fp32_s43 \
#     --set seed=43
#   python tools/research/precision_train_ab.py runs/precision_ab_* --out benchmarks/precision_train_ab.json
model:
  backbone: resnet18
  pretrained: null
  backbone_norm: group
  freeze_stem: true
  backbone_stages: 3        # stride 16: a 10x8 map at 160x120
  d_model: 64
  nheads: 4
  enc_layers: 1
  dec_layers: 1
  dim_feedforward: 128
  dropout: 0.0
  num_queries: 10
  num_classes: 21
  image_size: [160, 120]
  window: 2
  temporal_fusion: true
  tefm: true
  tofm_keypoints: true
  tofm_pose: true
  f_train: 453.7            # (fx + fy) / 2 at 160x120 of the generator's camera (20 deg FOV)
  depth_prior: 1.9
  encoder_class_head: true
  keypoints_in_box: true
  rotation_from_embedding: true
  dense_stride: 0

data:
  root: data/precision_ab
  train_splits: [train_pick3, train_move3]
  val_splits: []
  val_holdout: 0.0          # no validation: the A/B compares the training loss terms
  catalog: null
  models_dir: null
  stride: 1
  val_stride: 8
  min_visib: 0.3
  augment: true
  random_window_length: true
  max_val_windows: null
  val_score_threshold: 0.05

optim:
  lr: 2.0e-4
  lr_backbone: 2.0e-4
  weight_decay: 1.0e-4
  epochs: 6                 # 6 x 100 = 600 steps
  batch_size: 4
  clip: 0.1
  eps: 1.0e-12
  schedule: cosine
  warmup_steps: 50
  patience: 0
  steps_per_epoch: 100
  monitor: loss             # the training loss (no validation)
  monitor_mode: min
  precision: fp32           # the A arm; the B arm sets bf16

loss:
  weights: {cls: 1.0, bbox: 5.0, giou: 2.0, keypoints: 10.0, cross_ratio: 1.0, pose: 0.05, temporal: 0.1,
            enc_cls: 1.0}
  eos_coef: 0.1
  model_points: 300
  cr_min_edge: 0.1
  all_frames: false

device: cpu
workers: 0                  # data loading in the training process: one core per run
seed: 42
out_dir: runs/precision_ab
log_every: 1                # every step's loss terms in metrics.jsonl
