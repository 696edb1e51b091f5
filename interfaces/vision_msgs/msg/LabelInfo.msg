# The class map of a detector, published latched (transient local).
# threshold: the score below which the detector does not report detections.
std_msgs/Header header
vision_msgs/VisionClass[] class_map
float32 threshold
