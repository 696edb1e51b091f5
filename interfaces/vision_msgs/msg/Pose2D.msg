# A 2-D pose in the image plane: position in pixels, rotation theta in radians.
vision_msgs/Point2D position
float64 theta
