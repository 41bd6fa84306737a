"""stereonet_ros: StereoNet (Khamis et al., ECCV 2018) depth for ROS 2, with a ROS-free core."""

__version__ = "0.1.0"
