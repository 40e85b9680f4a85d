"""ROS 2 nodes of the ehs_ros loop (thin wiring of topics and parameters to the core)."""
