"""rosbag2 files through ``rosbags`` (the only importer of rosbags): reading and writing
(``io``), the offline replay (``replay``) and the sample-bag writer (``sample_bag``). It may import
``pipeline``, ``core`` and ``data``; never rclpy, so the replay runs where ROS is not installed."""
