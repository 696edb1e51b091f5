# All 2-D detections of one image; the header copies the image's header.
std_msgs/Header header
vision_msgs/Detection2D[] detections
