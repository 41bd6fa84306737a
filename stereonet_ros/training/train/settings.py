"""A training run's settings, frozen: what `stereonet_train`'s command line (options.py)
resolves to, and what the trainer, the data assembly and the state file read. One field per
option (the same names as the parser's destinations, so a new option without a field fails at
once); units: px for disparities and crops ("HxW"), minutes for the time limit, steps for
schedules and periods.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

from stereonet_ros.training.train.steps import TrainingError

__all__ = ["TrainSettings", "TrainingError"]


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """Every option of `stereonet_train` (see its --help for each one's meaning)."""

    out: pathlib.Path
    # model and optimisation
    k: int
    refinement_levels: int | None
    max_disparity: int
    channels: int
    steps: int
    time_limit: float
    lr: float
    optimizer: str
    schedule: str
    refinement_lr_scale: float
    weight_decay: float
    lr_half_life: int
    batch_size: int
    precision: str
    freeze_bn_after: int | None
    ema_decay: float
    reinit_refinement: bool
    finetune: pathlib.Path | None
    hints: str
    served_weight: float
    served_scale_fraction: float
    hint_free_fraction: float
    hint_lr_scale: float
    freeze_matching: bool
    init_from: pathlib.Path | None
    # data
    no_both_views: bool
    crop: str
    data: str
    data_root: pathlib.Path | None
    synthetic_fraction: float
    unlabelled_root: pathlib.Path | None
    unlabelled_fraction: float
    self_supervised_weight: float
    scale_range: str
    synthetic_size: str
    synthetic_max_disparity: float | None
    synthetic_surfaces: str
    synthetic_textures: str
    seed: int
    workers: int
    # the teacher's pairs, validation and loss terms
    teacher_data: tuple[str, ...]
    teacher_fraction: float
    teacher_weight: tuple[str, ...]
    teacher_uniqueness: int
    teacher_cache: pathlib.Path | None
    validation_pairs: str
    validation_split: str | None
    loss_scale: float
    level_weights: str
    photometric_weight: float
    # run, checkpoints and validation
    threads: int
    compile: bool
    channels_last: str
    checkpoint_every: int
    validate_every: int
    log_every: int
    validation_size: int
    validate_on: str
    resume: pathlib.Path | None
    no_progress: bool
    report_rank_checksums: bool

    @classmethod
    def from_namespace(cls, args: argparse.Namespace) -> TrainSettings:
        """The parsed command line as settings (repeatable options become tuples)."""
        values = dict(vars(args))
        for key in ("teacher_data", "teacher_weight"):
            values[key] = tuple(values[key])
        return cls(**values)

    def saved(self) -> dict:
        """The settings as the state file keeps them ("args": paths as text, lists), which a
        --resume reads back as the command line's defaults."""
        return {field.name: _plain(getattr(self, field.name)) for field in dataclasses.fields(self)}

    @property
    def levels(self) -> int:
        """Refinement levels: --refinement-levels, else k (the multi-level variant)."""
        return self.k if self.refinement_levels is None else self.refinement_levels

    def batchnorm_frozen_at(self, step: int) -> bool:
        """Whether step ``step`` (0-based, the one about to run) trains with frozen batch norm."""
        start = self.freeze_bn_after
        if start is None:  # a fine-tuned model's running statistics are already right
            start = 0 if self.finetune or self.init_from else 2000
        return start >= 0 and step >= start


def _plain(value):
    if isinstance(value, pathlib.Path):
        return str(value)
    return list(value) if isinstance(value, tuple) else value
