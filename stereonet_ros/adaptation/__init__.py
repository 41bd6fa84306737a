"""Adaptation to a camera: ``loop`` (stereonet_adapt's loop: the trainer's steps on the teacher's
labels, the held-back frames), ``conv_backward`` (the band weight gradients its CPU steps use), and
the node's online adaptation, ``reservoir`` (the frames kept) and ``worker`` (the spawned worker
process and its supervisor). ROS-free: the node wires them in. May import ``training``, ``data``
and ``core``; never ROS, rosbags or ``tools``."""
