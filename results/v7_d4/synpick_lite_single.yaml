# MOTPose "lite", single-frame baseline: synpick_lite.yaml with temporal fusion off (the paper's
# "without temporal fusion" row), trained on the same data with the same budget: the same steps,
# and the same 8 scenes and 8 supervised images per step (8 single frames instead of the last frames
# of 8 windows of 2). Every other setting, and each DEVIATION from the paper, comes from the base file.
# Train (the shipped single-frame model):
#   OMP_NUM_THREADS=2 motpose train --config config/synpick_lite_single.yaml
base: synpick_lite.yaml

model:
  window: 1                 # single frame
  temporal_fusion: false

data:
  stride: 1                 # every frame, as the fused model's windows cover

optim:
  batch_size: 8             # 8 single frames = the last frames of the fused model's 8 windows

out_dir: runs/synpick_lite_single
