"""Stream replay of recorded sessions over Zenoh (``lunaa play``), like rosbag play."""
