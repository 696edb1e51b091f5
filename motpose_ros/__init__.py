"""MOTPose ROS 2 layer: the rclpy node, message conversion, bags and the command-line interface."""
