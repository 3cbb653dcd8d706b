"""ROS 2 participant: inputs from the bus into a live map, answers back onto the bus (Cyclone
DDS, no ROS installation)."""
