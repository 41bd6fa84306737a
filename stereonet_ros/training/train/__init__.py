"""`stereonet_train` in its parts: ``main`` (the entry point), ``options`` (the command line and
its resume defaults), ``settings`` (the frozen settings), ``data`` (the training and validation
sets), ``surgery`` (--init-from, --reinit-refinement), ``runtime`` (DDP), ``trainer`` and ``log``
(the loop, checkpoints and log.csv), and ``steps`` (what the trainer shares with the adaptation
and the benchmarks). ``python -m stereonet_ros.training.train`` runs ``main``."""
