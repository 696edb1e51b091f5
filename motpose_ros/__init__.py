"""MOTPose ROS 2 layer: what the robot runs (`runtime/`: the node and its per-frame pipeline) and the
offline tools around it (`offline/`: bags, replay, demo, benchmarks); `cli.py` is the `motpose` command."""
