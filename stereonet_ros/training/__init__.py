"""Training and evaluation: the trainer (``train``), the benchmark evaluator (``evaluate``), its
metrics (``metrics``) and the classical baselines (``baselines``). May import ``core`` and
``data``; never ROS, rosbags or ``tools``."""
