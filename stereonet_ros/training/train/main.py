"""`stereonet_train`'s entry point (the console script and ``python -m stereonet_ros.training.train``,
torchrun's too): the command line (options.py) resolved to frozen settings, the runtime
(runtime.py: a process group under torchrun), one Trainer run (trainer.py), exit status 2 for a
TrainingError. The run's other parts are listed in this folder's __init__.py; `stereonet_train
--help` lists the options.
"""

from __future__ import annotations

import sys

import torch
import torch.distributed as dist

from stereonet_ros.training.train.options import parse_settings
from stereonet_ros.training.train.runtime import setup_runtime
from stereonet_ros.training.train.steps import TrainingError
from stereonet_ros.training.train.trainer import Trainer


def main(argv: list[str] | None = None) -> int:
    """Runs `stereonet_train` with ``argv`` (None: sys.argv); 0 when done, 2 for unusable arguments,
    data or checkpoints."""
    settings = parse_settings(argv)
    if settings.threads:
        torch.set_num_threads(settings.threads)
    runtime = None
    try:
        runtime = setup_runtime()
        Trainer(settings, runtime).run()
        if runtime.distributed:
            # Every rank reaches teardown together: a rank that destroyed its gloo group while its peer
            # still used the connection was seen to abort ("terminate called without an active exception").
            dist.barrier()
    except TrainingError as error:
        print(f"stereonet_train: error: {error}", file=sys.stderr)
        return 2
    finally:
        if runtime is not None and runtime.distributed:
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
