"""Training and evaluation: the trainer in its parts (``train/``), the benchmark evaluator
(``evaluate``), its metrics (``metrics``), the classical baselines (``baselines``), the confidence
calibration (``calibration``) and the held-out validation groups (``validation``). May import
``core`` and ``data``; never ROS, rosbags or ``tools``."""
