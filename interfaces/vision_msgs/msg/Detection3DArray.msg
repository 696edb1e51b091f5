# All 3-D detections of one frame; the header copies the source image's header.
std_msgs/Header header
vision_msgs/Detection3D[] detections
