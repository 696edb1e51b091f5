# `motpose pretrain`: the trunk config/synpick_lite.yaml loads with
#   --set model.pretrained=runs/pretrain_lite/trunk.pt
# (the model section below must match the detector's: resnet18, GroupNorm, 3 stages, 320x240).
# Data: any generated (or BOP) folder with depth and mask_visib, e.g. tools/generate_benchmark.sh's
# data/synpick_lite_faces, and its test splits for the diagnostics.
data:
  root: data/synpick_lite_faces
  train_splits: [train_pick3, train_move3, train_pick_bad]
  test_root: data/synpick_lite_faces_test
  test_splits: [test_pick3, test_move3]
  test_stride: 5
  max_test_frames: 120
  catalog: null
  min_visib: 0.3
  augment: true

model:
  backbone: resnet18
  backbone_norm: group
  backbone_stages: 3
  image_size: [320, 240]
  init_trunk: null          # a trunk file to start from (e.g. models/trunk_lite.pt); null = from scratch

optim:
  steps: 3000
  batch_size: 8
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 100
  clip: 1.0
  precision: auto           # bf16 on CPUs with bf16 units (AMX / AVX512-BF16), fp32 elsewhere
  train_trunk: true         # false (with init_trunk): only the dense head learns

loss:
  dense_cls: 1.0
  dense_coords: 1.0

out_dir: runs/pretrain_lite
device: cpu
seed: 0
workers: 1
eval_every: 500
checkpoint_every: 100
keep_trunks: false         # true: also keep every evaluation's trunk as trunk_step<N>.pt + .json
