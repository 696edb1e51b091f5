# MOTPose "lite": a CPU-sized version of synpick_paper.yaml that trains on 2 CPU cores in about
# 3.5 hours (two schedules; half that on faster cores) on generated SynPick-style data. Same
# method, losses and loss weights as the paper; every deviation from the paper's setting is marked
# "DEVIATION" below.
# Data of the shipped pair (320x240, as here; one corner mark per proxy face, the generator's
# default then; the faces look is the default now, tools/generate_benchmark.sh):
#   motpose generate --out data/synpick_lite_marked_d8 --split train_pick3 train_move3 train_pick_bad \
#     --sequences 1536 --frames 6 --resolution 320x240 --objects 6 --seed 4 --workers 2 --look marked
#   (many short sequences: distinct scenes are what the rotation needs, docs/EXPERIMENTS.md: rotation_probe)
# Train (the shipped model: a schedule from scratch, then a second, shorter one from its last.pt):
#   OMP_NUM_THREADS=2 motpose train --config config/synpick_lite.yaml
#   OMP_NUM_THREADS=2 motpose train --config config/synpick_lite.yaml --init-from runs/synpick_lite/last.pt \
#     --epochs 8 --out-dir runs/synpick_lite_s2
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
  window: 2                 # DEVIATION: T = 8 (short windows: more distinct scenes per step,
                            # docs/EXPERIMENTS.md: ab_fused_windows)
  temporal_fusion: true
  tefm: true
  tofm_keypoints: true
  tofm_pose: true
  f_train: 907.4            # (fx + fy) / 2 at 320x240 of the generator's camera (20 deg FOV)
  depth_prior: 1.9          # metres: the camera is about 2 m above the tote floor
  encoder_class_head: true  # DEVIATION (convergence aid): a class per encoder cell, trained by loss enc_cls
  keypoints_in_box: true    # DEVIATION (convergence aid): keypoints as offsets from the predicted box's
                            # centre in units of its size (docs/EXPERIMENTS.md: ab_keypoints_in_box)
  rotation_from_embedding: true  # DEVIATION: the rotation MLP also reads the object embedding (a variant
                            # of the authors' prototype; the paper's reads the 64 keypoint values only)
  dense_stride: 0           # convergence aid, off until its A/B: 8 or 16 = a dense head on layer2's
                            # stride-8 map or the stride-16 map the transformer reads, trained (in
                            # training only) per pixel to the class and the normalised object
                            # coordinates from depth + mask_visib + pose; needs loss dense_cls and/or
                            # dense_coords > 0, e.g. --set model.dense_stride=16
                            # --set loss.weights.dense_cls=1.0 --set loss.weights.dense_coords=1.0

data:
  root: data/synpick_lite_marked_d8
  train_splits: [train_pick3, train_move3, train_pick_bad]
  val_splits: []
  val_holdout: 0.03125      # the last 48 of the 1,536 sequences of each split validate
  catalog: null
  models_dir: null
  stride: 1
  val_stride: 8
  min_visib: 0.3
  augment: true             # DEVIATION: photometric jitter (small data set)
  random_window_length: true  # DEVIATION: each batch's windows cut to a random length 1..T, so the
                            # first frame of a sequence / after a buffer reset is trained too
  max_val_windows: 24       # DEVIATION: validate on a subset to keep epochs short
  val_score_threshold: 0.05 # the validation AUCs count detections scoring at least this (as deployed)

optim:
  lr: 2.0e-4                # DEVIATION: 1e-4 (DETR convergence aid: higher lr)
  lr_backbone: 2.0e-4       # DEVIATION: 1e-5 (no ImageNet weights: the backbone learns from scratch)
  weight_decay: 1.0e-4
  epochs: 22                # DEVIATION: 150 (22 x 150 = 3,300 steps; the second schedule adds 8 x 150)
  batch_size: 8             # DEVIATION: 4 windows (8 windows of 2 frames, the last of each supervised:
                            # 8 scenes and 8 supervised images per step, as the single-frame baseline)
  clip: 0.1
  eps: 1.0e-12              # DEVIATION: 1e-8 (after clipping the rotation head's gradients fall below
                            # 1e-8, tools/research/grad_scales.py)
  schedule: cosine          # DEVIATION: step (a short schedule decays smoothly)
  warmup_steps: 50          # DEVIATION: none
  patience: 0               # DEVIATION: 20 (no early stopping: the whole short schedule runs)
  steps_per_epoch: 150      # DEVIATION: a full pass (an "epoch" is 150 steps here)
  monitor: val_add_or_adds_auc  # best.pt follows the validation ADD(-S) AUC (the validation loss
                            # hardly moves)
  monitor_mode: max
  precision: auto           # bf16 on a CPU with bf16 units (AMX / AVX512-BF16), else fp32

loss:
  weights: {cls: 1.0, bbox: 5.0, giou: 2.0, keypoints: 10.0, cross_ratio: 1.0, pose: 0.05, temporal: 0.1,
            enc_cls: 1.0}         # DEVIATION (convergence aid): dense encoder class loss, 0 in the paper
  eos_coef: 0.1
  model_points: 300         # a few hundred points for PLoss / SLoss
  cr_min_edge: 0.1
  all_frames: false         # the paper's: only the last frame of each window is supervised

device: cpu
workers: 1
seed: 42
out_dir: runs/synpick_lite
log_every: 50
keep_checkpoints: false   # true: also keep every epoch's weights as step<N>.pt
