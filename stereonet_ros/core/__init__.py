"""The pure-torch core: the paper's network (``model``), its loss, checkpoints, the predictor
(numpy in, disparity and confidence out; device, precision, padding, the fast path) and the
rectified geometry (disparity <-> depth). It imports torch, numpy and OpenCV only: never rclpy,
rosbags, or any other layer of this package."""
