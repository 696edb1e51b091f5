# A 2-D box in the image: its centre pose and its size in pixels.
vision_msgs/Pose2D center
float64 size_x
float64 size_y
