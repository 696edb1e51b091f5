"""MOTPose core: model, training, data and evaluation in pure Python + PyTorch (no ROS imports)."""

__version__ = "0.1.0"
