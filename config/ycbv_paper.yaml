# MOTPose on YCB-Video in BOP format, the paper's setting: synpick_paper.yaml (the base file) with
# N = 20 queries and the YCB-V camera, data and splits.
# Set the two placeholder paths below (data.root, data.models_dir) to your BOP YCB-V copy, e.g. the
# folder holding train_real/, train_synt/, test/, models/ from https://bop.felk.cvut.cz/datasets/.
# Train: motpose train --config config/ycbv_paper.yaml --data-root /data/bop/ycbv
base: synpick_paper.yaml

model:
  num_queries: 20           # YCB-V: 20
  f_train: 1067.13          # (fx + fy) / 2 of the YCB-V camera (1066.778, 1067.487) at 640x480
  depth_prior: 1.0          # metres, typical YCB-V object depth

data:
  root: /path/to/bop/ycbv   # PLACEHOLDER: the BOP YCB-V dataset folder
  train_splits: [train_real]  # add train_synt for the synthetic images
  val_holdout: 0.05         # last 5 % of the training videos validate; `test` stays for evaluation
  catalog: null             # config/objects/ycbv.yaml (PoseCNN symmetries)
  models_dir: /path/to/bop/ycbv/models  # PLACEHOLDER: BOP models/ (models_info.json + meshes)

out_dir: runs/ycbv_paper
