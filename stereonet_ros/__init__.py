"""stereonet_ros: StereoNet (Khamis et al., ECCV 2018) depth for ROS 2, with a ROS-free core.

Layers, each a subpackage; imports point down only (``test/lint/test_layers.py`` enforces it):

* ``core``: the network, loss, checkpoints, predictor and rectified geometry (torch, numpy, OpenCV).
* ``pipeline``: message fields <-> numpy, stereo pairing, one frame's work, the parameter table.
* ``bag``: rosbag2 files through ``rosbags``: reading, writing, the offline replay, the sample bag.
* ``ros``: the rclpy adapters: the node, the bag player, the client the tools drive the node with.
* ``data`` and ``training``: generator, readers and datasets; trainer, evaluator, metrics, baselines.
* ``tools``: benchmarks, export and the demo; nothing imports them.
"""

__version__ = "0.1.0"
