# MOTPose, the paper's SynPick setting (Implementation Details of the paper; method notes in
# ../shared/reference/method.md): ResNet-50, 6 + 6 transformer layers, d = 256, N = 30 queries,
# T = 8 frames, 640x480 input, batches of 4 windows x 8 frames = 32 images, AdamW lr 1e-4,
# 150 epochs with early stopping, loss weights 1 / 5 / 2 / 10 / 1 / 0.05 / 0.1.
# Train: motpose train --config config/synpick_paper.yaml
# Multi-GPU: torchrun --nproc_per_node G -m motpose_ros.cli train --config config/synpick_paper.yaml
#   (batch_size is per process: with G GPUs use batch_size 4 / G to keep the paper's 32 images).
model:
  backbone: resnet50
  pretrained: null          # path to a torchvision ImageNet resnet50 state-dict file (YOLOPose starts from one)
  d_model: 256
  nheads: 8
  enc_layers: 6
  dec_layers: 6
  dim_feedforward: 2048
  dropout: 0.1
  num_queries: 30           # SynPick: 30 (YCB-V: 20)
  num_classes: 21
  image_size: [640, 480]
  window: 8                 # T
  temporal_fusion: true
  tefm: true
  tofm_keypoints: true
  tofm_pose: true
  f_train: 1814.8           # (fx + fy) / 2 at 640x480 of the generator's SynPick camera (20 deg FOV)
  depth_prior: 1.9          # metres: the camera is about 2 m above the tote floor
  dense_stride: 0           # no dense head (a convergence aid of the lite configs, not in the paper)

data:
  root: data/synpick        # SynPick(-Ext) in BOP layout, or `motpose generate` output
  train_splits: [train_pick3, train_move3, train_pick_bad]
  val_splits: []
  val_holdout: 0.05         # last 5 % of the training sequences validate (the paper names no split)
  catalog: null             # config/objects/ycbv.yaml
  models_dir: null          # a BOP models/ folder for real meshes (model points, sizes)
  stride: 1
  val_stride: 8
  min_visib: 0.3
  random_window_length: false  # every training window has T frames (the paper's)

optim:
  lr: 1.0e-4
  lr_backbone: 1.0e-5       # DETR's backbone lr
  weight_decay: 1.0e-4
  epochs: 150
  batch_size: 4             # windows per step (x 8 frames = 32 images)
  clip: 0.1                 # DETR's gradient clipping
  schedule: step
  lr_drop: 100
  gamma: 0.1
  warmup_steps: 0
  patience: 20
  monitor: loss
  monitor_mode: min
  precision: auto           # bf16 where the CPU / GPU computes it natively (fp16 on older GPUs), else fp32

loss:
  weights: {cls: 1.0, bbox: 5.0, giou: 2.0, keypoints: 10.0, cross_ratio: 1.0, pose: 0.05, temporal: 0.1}
  eos_coef: 0.1
  match_class: 1.0
  match_bbox: 5.0
  match_giou: 2.0
  model_points: 500
  cr_min_edge: 0.1

device: cuda
workers: 8
seed: 42
out_dir: runs/synpick_paper
log_every: 100
keep_checkpoints: false   # true: also keep every epoch's weights as step<N>.pt
