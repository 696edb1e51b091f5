# Class hypotheses for a whole image.
std_msgs/Header header
vision_msgs/ObjectHypothesis[] results
