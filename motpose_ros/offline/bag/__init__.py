"""rosbag2 (MCAP) tools: typestore with vision_msgs, sequence -> bag conversion, bag reading and
validation, atomic result-bag writing, and the `motpose bag` command."""
