"""The ROS-free pipeline shared by the node and the replay: message fields <-> numpy
(``messages``; rclpy's and rosbags' classes share field names), left/right pairing by stamp
(``sync``), one frame's checks, inference and outputs (``frame``), the parameter table
(``parameters``) and the installed configuration files (``resources``). It may import ``core``;
never rclpy or rosbags."""
