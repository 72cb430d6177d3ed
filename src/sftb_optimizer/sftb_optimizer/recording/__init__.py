"""Recording: MCAP files as rosbag2 writes them, the recorder, export and play."""
