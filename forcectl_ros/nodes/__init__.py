"""ROS 2 nodes of forcectl_ros: thin shells over the core."""
