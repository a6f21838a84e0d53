"""Files in and out: robot logs (MCAP, ROS 1 bags, ROS 2 bag folders), PointCloud2 decoding, PLY, trajectories."""
