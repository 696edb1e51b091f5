# MOTPose on YCB-Video in BOP format, the paper's setting: as synpick_paper.yaml with N = 20 queries.
# Set the two placeholder paths below (data.root, data.models_dir) to your BOP YCB-V copy, e.g. the
# folder holding train_real/, train_synt/, test/, models/ from https://bop.felk.cvut.cz/datasets/.
# Train: motpose train --config config/ycbv_paper.yaml --data-root /data/bop/ycbv
model:
  backbone: resnet50
  pretrained: null          # path to a torchvision ImageNet resnet50 state-dict file
  d_model: 256
  nheads: 8
  enc_layers: 6
  dec_layers: 6
  dim_feedforward: 2048
  dropout: 0.1
  num_queries: 20           # YCB-V: 20
  num_classes: 21
  image_size: [640, 480]
  window: 8
  temporal_fusion: true
  f_train: 1067.13          # (fx + fy) / 2 of the YCB-V camera (1066.778, 1067.487) at 640x480
  depth_prior: 1.0          # metres, typical YCB-V object depth

data:
  root: /path/to/bop/ycbv   # PLACEHOLDER: the BOP YCB-V dataset folder
  train_splits: [train_real]  # add train_synt for the synthetic images
  val_splits: []
  val_holdout: 0.05         # last 5 % of the training videos validate; `test` stays for evaluation
  catalog: null             # config/objects/ycbv.yaml (PoseCNN symmetries)
  models_dir: /path/to/bop/ycbv/models  # PLACEHOLDER: BOP models/ (models_info.json + meshes)
  stride: 1
  val_stride: 8
  min_visib: 0.3

optim:
  lr: 1.0e-4
  lr_backbone: 1.0e-5
  weight_decay: 1.0e-4
  epochs: 150
  batch_size: 4
  clip: 0.1
  schedule: step
  lr_drop: 100
  gamma: 0.1
  patience: 20
  amp: auto

loss:
  weights: {cls: 1.0, bbox: 5.0, giou: 2.0, keypoints: 10.0, cross_ratio: 1.0, pose: 0.05, temporal: 0.1}
  eos_coef: 0.1
  model_points: 500

device: cuda
workers: 8
seed: 42
out_dir: runs/ycbv_paper
log_every: 100
