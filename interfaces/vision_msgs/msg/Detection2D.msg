# One detected object in an image.
# header: a copy of the source image's header.
# results: class hypotheses, each optionally with a pose.
# bbox: the 2-D box in pixels.
# id: a tracking identifier, stable across messages for the same object instance.
std_msgs/Header header
vision_msgs/ObjectHypothesisWithPose[] results
vision_msgs/BoundingBox2D bbox
string id
