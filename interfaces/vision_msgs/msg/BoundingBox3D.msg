# A 3-D box: centre pose and size along each of the box's axes, in metres.
geometry_msgs/Pose center
geometry_msgs/Vector3 size
