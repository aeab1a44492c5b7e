"""Recording sim demos like a rig: MCAP / ROS bags, LIBERO HDF5."""
