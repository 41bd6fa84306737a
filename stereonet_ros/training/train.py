"""`stereonet_train`'s entry point (the console script and ``python -m``, torchrun's too): the
command line (train_options.py) resolved to frozen settings, the runtime (train_runtime.py: a
process group under torchrun), one Trainer run (trainer.py), exit status 2 for a TrainingError.

The run's parts, each in a module of its own: train_options (the command line and its resume
defaults), train_settings (the frozen settings), train_data (the training and validation sets),
train_surgery (--init-from, --reinit-refinement), train_runtime (DDP), trainer and train_log (the
loop, checkpoints and log.csv); steps.py holds what the trainer shares with the adaptation and
the benchmarks. `stereonet_train --help` lists the options.
"""

from __future__ import annotations

import sys

import torch
import torch.distributed as dist

from stereonet_ros.training.steps import TrainingError
from stereonet_ros.training.train_options import parse_settings
from stereonet_ros.training.train_runtime import setup_runtime
from stereonet_ros.training.trainer import Trainer


def main(argv: list[str] | None = None) -> int:
    """Runs `stereonet_train` with ``argv`` (None: sys.argv); 0 when done, 2 for unusable arguments,
    data or checkpoints."""
    settings = parse_settings(argv)
    if settings.threads:
        torch.set_num_threads(settings.threads)
    runtime = setup_runtime()
    try:
        Trainer(settings, runtime).run()
        if runtime.distributed:
            # Every rank reaches teardown together: a rank that destroyed its gloo group while its peer
            # still used the connection was seen to abort ("terminate called without an active exception").
            dist.barrier()
    except TrainingError as error:
        print(f"stereonet_train: error: {error}", file=sys.stderr)
        return 2
    finally:
        if runtime.distributed:
            dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
