"""The trainer's validation by kind of scene: driving, outdoor, indoor grey and Middlebury-like
pairs held out of the training folder, so that `best.pt` follows what decides shipping.

Round four chose `best.pt` on six Middlebury-like scenes, the kind most labelled training pairs
are; its best checkpoint was worse on the development set and on a driving camera no run had
seen. This split holds out pairs of each kind the training folder (``../shared/data/train``) has:
labelled ones where the kind has them (scored against ground truth), and whole sequences without
ground truth (scored against the teacher's confident pixels, as the online worker scores its
held-back frames). Each group's EPE is reported on its own; the score that picks `best.pt` is the
mean over the groups, so no kind can dominate by its number of pairs.

The development set (``../shared/data/stereo``) and the adaptation frames (``../shared/data/adapt``)
are never read here.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import torch
from torch.utils.data import Dataset

from stereonet_ros.core.fusion import fuse, prepare
from stereonet_ros.core.loss import valid_ground_truth
from stereonet_ros.core.model import StereoNet, pad_to_multiple, upsample_disparity


@dataclasses.dataclass(frozen=True)
class ValidationGroup:
    """One kind of scene held out of training.

    kind: what the scenes show (driving, outdoor, ...); reader: a data.readers.READERS name;
    folder: where that reader looks, relative to the training root; select: a regular expression
    that the held-out pairs' names match (``re.search``); teacher: scored against the teacher's
    confident pixels instead of ground truth; every: one held-out pair in this many is validated
    (consecutive frames of a sequence are alike), though every matched pair stays out of
    training; holds_out: a pattern of training pairs to keep out with them (the same place stored
    elsewhere or seen through another camera), default ``select``.
    """

    kind: str
    reader: str
    folder: str
    select: str
    teacher: bool = False
    every: int = 1
    holds_out: str = ""

    @property
    def label(self) -> str:
        return f"{self.kind} ({'teacher' if self.teacher else 'ground truth'})"

    @property
    def exclusion(self) -> str:
        return self.holds_out or self.select


# The split of ../shared/data/train (names as data.readers lists them: pairs.csv rows are
# "train/<left path>", sequences "sequences/<folder>/<frame>", unlabelled pairs "unlabelled/<folder>").
KINDS_SPLIT = (
    # Round three's Middlebury-like scenes (both sizes of Cloth3), less its ETH3D pair, now a kind of its own.
    ValidationGroup("middlebury", "pairs_csv", ".", r"/(Adirondack|Recycle|Books|Cloth3|sawtooth)(/|$)"),
    # One of the two labelled KITTI pairs (the 2012 one keeps training) and a whole KITTI odometry sequence.
    ValidationGroup("driving", "pairs_csv", ".", r"/kitti2015/"),
    ValidationGroup("driving", "sequences", "sequences", r"/KITTI_sequence_2/", teacher=True, every=6),
    # ETH3D outdoor: the labelled terrace (its other capture, terrace_1s, stays out too) and two
    # places of the grey copies, held out in both copies (sequences/eth3d_ccj and unlabelled/eth3d).
    ValidationGroup("outdoor", "pairs_csv", ".", r"/terrace_2s/", holds_out=r"/terrace_"),
    ValidationGroup("outdoor", "sequences", "sequences", r"/eth3d_ccj/(facade|forest)_", teacher=True,
                    holds_out=r"/(eth3d_ccj|eth3d)/(facade|forest)_"),
    # Grey indoor rooms: the EuRoC frames apart from the training sequence, and the rtabmap rig.
    ValidationGroup("indoor grey", "sequences", "sequences", r"/(euroc_kimera/lcd_test_frames|rtabmap/stereo_rect)/",
                    teacher=True, every=2),
)

SPLITS = {"kinds": KINDS_SPLIT}


class ValidationSplitError(ValueError):
    """A split that does not fit the training folder (a group matches no pair)."""


@dataclasses.dataclass
class HeldOut:
    """A split resolved against one training folder: ``groups`` (label, dataset of the validated
    pairs) and ``pattern``, which every training pair's name is checked against."""

    groups: list[tuple[str, Dataset]]
    pattern: re.Pattern

    def keeps(self, name: str) -> bool:
        """Whether a training pair of this name may be trained on."""
        return self.pattern.search(name) is None


def resolve_split(groups: tuple[ValidationGroup, ...], root: pathlib.Path, *, teacher_cache=None) -> HeldOut:
    """The held-out pairs of ``groups`` under the training folder ``root``, read lazily.

    teacher_cache: a data.teacher.TeacherCache for the groups scored against the teacher (its
    labels are computed on first use). Raises ValidationSplitError naming a group that matches nothing.
    """
    from stereonet_ros.data.readers import READERS, BenchmarkDataset
    from stereonet_ros.data.teacher import TeacherCache, with_teacher_labels
    resolved, listed = [], {}
    for group in groups:
        key = (group.reader, group.folder)
        if key not in listed:
            listed[key] = list(READERS[group.reader](pathlib.Path(root) / group.folder))
        matched = [found for found in listed[key] if re.search(group.select, found.name)]
        if not matched:
            raise ValidationSplitError(f"validation group {group.label}: no {group.reader} pair under "
                                       f"{pathlib.Path(root) / group.folder} matches {group.select!r}")
        files = matched[::group.every]
        if group.teacher:
            files = with_teacher_labels(files, teacher_cache or TeacherCache())
        resolved.append((group.label, BenchmarkDataset(files, cache=True)))
    labels = [label for label, _ in resolved]
    merged: dict[str, list[Dataset]] = {label: [] for label in dict.fromkeys(labels)}
    for label, dataset in resolved:
        merged[label].append(dataset)
    datasets = [(label, parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts))
                for label, parts in merged.items()]
    return HeldOut(groups=datasets, pattern=re.compile("|".join(f"(?:{g.exclusion})" for g in groups)))


@torch.no_grad()
def validate_groups(model: StereoNet, groups: list[tuple[str, Dataset]], *, device: torch.device,
                    autocast, max_disparity: float, served: bool = False) -> dict[str, list[float]]:
    """Per group, per-level EPE (px, coarse first, each level upsampled to full size) averaged over
    the group's pairs (pixels whose target, ground truth or the teacher's label, is in (0, D]).
    ``autocast``: a callable giving the context to run the network in. The model's mode is restored.
    ``served`` (--hints served): each pair gets the hints the node serves it with (core/guide.py:
    served_hints; a hint-aware network takes them), each level is fused with them as the node
    fuses (core/fusion.py: fuse, the snap included: where the network decides the node serves the
    nearer side's hint, not the network's value), and only the pixels the fusion leaves to the
    network count: the served output's error where the network decides (issue 48)."""
    was_training = model.training
    model.eval()
    factor = model.config.downsample_factor
    figures = {}
    for label, dataset in groups:
        errors = []
        for index in range(len(dataset)):
            sample = dataset[index]
            left, right = (pad_to_multiple(sample[key][None], factor).to(device) for key in ("left", "right"))
            target = pad_to_multiple(sample["disparity"][None], factor, value=float("nan")).to(device)
            hints = _served_hints(sample, max_disparity) if served else sample.get("hints")
            hints = None if hints is None else pad_to_multiple(hints[None], factor, value=float("nan")).to(device)
            with autocast():
                levels = model(left, right, hints if model.config.hints else None)["disparities"]
            mask = valid_ground_truth(target, max_disparity)
            if served:  # the hints' part of the fusion once, for every level
                ready = prepare(hints.reshape(-1, *hints.shape[-2:]))
                mask &= ready.decided().reshape(mask.shape)
            if not bool(mask.any()):
                continue
            outputs = [upsample_disparity(level.float(), tuple(target.shape[-2:])) for level in levels]
            if served:  # the confidence plays no part in the served disparity
                outputs = [fuse(output, torch.zeros_like(output), prepared=ready)[0] for output in outputs]
            errors.append([(output - target).abs()[mask].mean().item() for output in outputs])
        figures[label] = ([float(sum(column) / len(column)) for column in zip(*errors)] if errors
                          else [float("nan")] * (model.config.refinement_levels + 1))
    model.train(was_training)
    return figures


def _served_hints(sample: dict, max_disparity: float) -> torch.Tensor:
    """(1, H, W) px: the node's hints for a validation pair (NaN where none)."""
    from stereonet_ros.training.train.hints import ServedHints  # the trainer's own, so both agree
    return ServedHints(max_disparity=int(max_disparity)).hints(sample["left"], sample["right"])


def score(figures: dict[str, list[float]]) -> list[float]:
    """The per-level mean over groups (each group counts once, whatever its number of pairs);
    the last entry, the network's output, is what chooses best.pt."""
    return [float(sum(column) / len(column)) for column in zip(*figures.values())]


def describe(figures: dict[str, list[float]]) -> str:
    """'label=finest;...' for a log row (each group's finest-level EPE, px)."""
    return ";".join(f"{label}={levels[-1]:.3f}" for label, levels in figures.items())
