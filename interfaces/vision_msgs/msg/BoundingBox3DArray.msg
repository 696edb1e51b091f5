# Several 3-D boxes in one frame.
std_msgs/Header header
vision_msgs/BoundingBox3D[] boxes
