# MOTPose "lite": a CPU-sized version of synpick_paper.yaml that trains on 2 CPU cores in about an
# hour on generated SynPick-style data. Same method, losses and loss weights as the paper; every
# deviation from the paper's setting is marked "DEVIATION" below.
# Data (320x240, as here):
#   motpose generate --out data/synpick_lite --split train_pick3 train_move3 train_pick_bad \
#     --sequences 48 --frames 24 --resolution 320x240 --objects 6 --seed 1 --workers 2 --plain-proxies
#   (--plain-proxies: the shipped models' data; without it the proxies carry face marks)
# Train (the shipped model: this, a second schedule from its last checkpoint, then a third on 4x the
# scenes: the same generate command with --out data/synpick_lite_x4 --sequences 192):
#   motpose train --config config/synpick_lite.yaml
#   motpose train --config config/synpick_lite.yaml --init-from runs/synpick_lite/last.pt \
#     --out-dir runs/synpick_lite_stage2 --patience 0
#   motpose train --config config/synpick_lite.yaml --init-from runs/synpick_lite_stage2/last.pt \
#     --out-dir runs/synpick_lite_stage3 --patience 0 --data-root data/synpick_lite_x4 \
#     --set data.val_holdout=0.03125 --set data.val_score_threshold=0.05 \
#     --set optim.monitor=val_add_s_auc --set optim.monitor_mode=max
model:
  backbone: resnet18        # DEVIATION: ResNet-50 in the paper
  pretrained: null          # a torchvision ImageNet resnet18 state-dict file helps a lot if you have one
  backbone_norm: group      # DEVIATION: frozen BatchNorm (DETR) is the identity without ImageNet
                            # statistics; trainable GroupNorm normalises a backbone trained from scratch
  freeze_stem: true         # as DETR (stem + layer1 fixed: random filters here, ~40 % cheaper steps)
  backbone_stages: 3        # DEVIATION: 4 (up to layer3: stride 16 for small objects at 320x240, as
                            # DETR-DC5; 2.8 M instead of 11.2 M backbone parameters, a 9 MB checkpoint)
  d_model: 128              # DEVIATION: 256
  nheads: 8
  enc_layers: 3             # DEVIATION: 6
  dec_layers: 3             # DEVIATION: 6
  dim_feedforward: 512      # DEVIATION: 2048
  dropout: 0.0              # DEVIATION: 0.1 (short schedule, DETR convergence aid)
  num_queries: 15           # DEVIATION: 30 (DETR convergence aid: fewer queries; scenes hold <= 6 objects)
  num_classes: 21
  image_size: [320, 240]    # DEVIATION: 640x480
  window: 4                 # DEVIATION: T = 8 (the paper's ablation also runs T = 4)
  temporal_fusion: true
  tefm: true
  tofm_keypoints: true
  tofm_pose: true
  f_train: 907.4            # (fx + fy) / 2 at 320x240 of the generator's camera (20 deg FOV)
  depth_prior: 1.9          # metres: the camera is about 2 m above the tote floor
  encoder_class_head: true  # DEVIATION (convergence aid): a class per encoder cell, trained by loss enc_cls

data:
  root: data/synpick_lite
  train_splits: [train_pick3, train_move3, train_pick_bad]
  val_splits: []
  val_holdout: 0.0625       # the last 3 of the 48 sequences of each split validate
  catalog: null
  models_dir: null
  stride: 2                 # DEVIATION: 1 (neighbouring windows are nearly identical)
  val_stride: 8
  min_visib: 0.3
  augment: true             # DEVIATION: photometric jitter (small data set)
  max_val_windows: 24       # DEVIATION: validate on a subset to keep epochs short

optim:
  lr: 2.0e-4                # DEVIATION: 1e-4 (DETR convergence aid: higher lr)
  lr_backbone: 2.0e-4       # DEVIATION: 1e-5 (no ImageNet weights: the backbone learns from scratch)
  weight_decay: 1.0e-4
  epochs: 14                # DEVIATION: 150 (14 x 150 steps ~ 1 h at ~1.6 s per step on one core)
  batch_size: 2             # DEVIATION: 4 windows (2 windows x 4 frames = 8 images per step)
  clip: 0.1
  schedule: cosine          # DEVIATION: step (a short schedule decays smoothly)
  warmup_steps: 50          # DEVIATION: none
  patience: 3               # DEVIATION: 20 (fewer epochs)
  steps_per_epoch: 150      # DEVIATION: a full pass (an "epoch" is 150 steps here)
  monitor: loss
  monitor_mode: min
  amp: auto

loss:
  weights: {cls: 1.0, bbox: 5.0, giou: 2.0, keypoints: 10.0, cross_ratio: 1.0, pose: 0.05, temporal: 0.1,
            enc_cls: 1.0}         # DEVIATION (convergence aid): dense encoder class loss, 0 in the paper
  eos_coef: 0.1
  model_points: 300         # a few hundred points for PLoss / SLoss
  cr_min_edge: 0.1
  all_frames: true          # DEVIATION: supervise every frame of the window (each fused with its
                            # earlier frames), not only the last: 4x the supervision per image encoded

device: cpu
workers: 1
seed: 42
out_dir: runs/synpick_lite
log_every: 50
