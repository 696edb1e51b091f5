"""What the robot runs: the lifecycle node (`motpose_node`), its per-frame pipeline, its parameters,
the message and image conversions and the debug-image drawing. Imports nothing from `offline/`."""
