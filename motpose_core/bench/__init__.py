"""Speed measurements of the ROS-free parts: inference (single-frame vs fused streaming, precisions),
training steps, FLOP rate and data generation. `motpose bench` (motpose_ros.offline.bench) runs them
beside the node and replay measurements; each module also has a `python -m` command of its own.
"""
