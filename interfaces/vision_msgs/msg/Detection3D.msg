# One detected object in 3-D.
# header: a copy of the source image's header.
# results: class hypotheses with 6-D poses in the header's frame.
# bbox: the object's 3-D box at its pose, in metres.
# id: a tracking identifier, stable across messages for the same object instance.
std_msgs/Header header
vision_msgs/ObjectHypothesisWithPose[] results
vision_msgs/BoundingBox3D bbox
string id
