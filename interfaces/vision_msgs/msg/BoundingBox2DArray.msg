# Several 2-D boxes in one image.
std_msgs/Header header
vision_msgs/BoundingBox2D[] boxes
