"""The samples a training run's settings name: the training set (generated scenes, real pairs,
the teacher's pairs, unlabelled pairs, mixed as asked) and the validation groups, with the pairs
a validation split holds out kept out of every training source.

Every function takes the run's TrainSettings (settings.py; anything with those attributes
does) and raises TrainingError for settings that name no usable data.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re

import torch
from torch.utils.data import Dataset

from stereonet_ros.core.matcher import MatcherSettings, guide_matcher
from stereonet_ros.core.model import StereoNetConfig
from stereonet_ros.data.datasets import MixedStereo, SyntheticStereo
from stereonet_ros.data.synthetic import TEXTURE_KINDS, SceneConfig
from stereonet_ros.data.teacher import TeacherCache, with_hints, with_teacher_labels, without_labelled_images
from stereonet_ros.training.train.settings import TrainSettings
from stereonet_ros.training.train.steps import TrainingError
from stereonet_ros.training.validation import SPLITS, HeldOut, ValidationSplitError, resolve_split

VALIDATION_SEED = 10_000_000  # scenes no training seed reaches (training uses seed + index)


def make_dataset(args: TrainSettings, config: StereoNetConfig, held_out: HeldOut | None = None) -> Dataset:
    """The training samples of --data; with ``held_out`` (--validation-split), none of its pairs."""
    if args.data == "synthetic":
        return _synthetic_dataset(args, config)
    from stereonet_ros.data.readers import BenchmarkDataset, open_dataset
    if args.data_root is None:
        raise TrainingError(f"--data {args.data} needs --data-root")
    training_files, _ = split_validation_pairs(args, held_out)
    real = BenchmarkDataset(hinted(args, training_files), cache=True)
    if bool(args.unlabelled_fraction) != bool(args.unlabelled_root):
        raise TrainingError("--unlabelled-fraction and --unlabelled-root go together")
    unlabelled = None
    if args.unlabelled_root:
        unlabelled = open_dataset("unlabelled", args.unlabelled_root, cache=True)
        if held_out is not None or args.hints == "sgbm":
            unlabelled = BenchmarkDataset(hinted(args, [f for f in unlabelled.files
                                                        if held_out is None or held_out.keeps(f.name)]), cache=True)
    if bool(args.teacher_fraction) != bool(args.teacher_data):
        raise TrainingError("--teacher-fraction and --teacher-data go together")
    teacher = make_teacher_dataset(args, training_files, held_out) if args.teacher_data else None
    if args.teacher_weight and teacher is None:
        raise TrainingError("--teacher-weight needs --teacher-data")
    if (not args.synthetic_fraction and args.scale_range == "1-1" and unlabelled is None and teacher is None
            and args.hints != "sgbm"):
        return real
    crop = tuple(int(v) for v in args.crop.split("x")) if args.crop else (0, 0)
    synthetic = None
    if args.synthetic_fraction:
        height, width = crop if args.crop else (int(v) for v in args.synthetic_size.split("x"))
        synthetic = _synthetic_dataset(dataclasses.replace(args, synthetic_size=f"{height}x{width}"), config)
    low, high = (float(v) for v in args.scale_range.split("-"))
    return MixedStereo(real=real, synthetic=synthetic, real_fraction=1.0 - args.synthetic_fraction, seed=args.seed,
                       scale_range=(low, high), min_size=crop, unlabelled=unlabelled,
                       unlabelled_fraction=args.unlabelled_fraction, teacher=teacher,
                       teacher_fraction=args.teacher_fraction,
                       teacher_weights=teacher_sampling_weights(args.teacher_weight, teacher),
                       # The photometric term compares the two views: one photometric change for both.
                       teacher_same_change=bool(args.photometric_weight),
                       # the loader cuts the crops (random_crop then keeps them whole)
                       crop=bool(args.crop), hints=args.hints == "sgbm", hint_free_fraction=args.hint_free_fraction)


def _synthetic_dataset(args: TrainSettings, config: StereoNetConfig) -> SyntheticStereo:
    height, width = (int(v) for v in args.synthetic_size.split("x"))
    scene = SceneConfig(height=height, width=width,
                        max_disparity=args.synthetic_max_disparity or 0.9 * config.max_disparity)
    if args.synthetic_surfaces:
        low, high = (int(v) for v in args.synthetic_surfaces.split("-"))
        if not 0 <= low <= high:
            raise TrainingError(f"--synthetic-surfaces {args.synthetic_surfaces}: expected MIN-MAX with "
                                "0 <= MIN <= MAX")
        scene = dataclasses.replace(scene, min_surfaces=low, max_surfaces=high)
    if args.synthetic_textures:
        kinds = tuple(args.synthetic_textures.split(","))
        unknown = set(kinds) - set(TEXTURE_KINDS)
        if unknown:
            raise TrainingError(f"--synthetic-textures: unknown kinds {sorted(unknown)}; known: "
                                f"{', '.join(TEXTURE_KINDS)}")
        scene = dataclasses.replace(scene, texture_kinds=kinds)
    return SyntheticStereo(length=10_000_000, seed=args.seed, config=scene)


def split_validation_pairs(args: TrainSettings, held_out: HeldOut | None = None) -> tuple[list, list]:
    """The real pairs of --data as (training, held out by --validation-pairs): held out are those
    whose name contains one of --validation-pairs (none without it); ``held_out``'s pairs
    (--validation-split) are in neither list."""
    from stereonet_ros.data.readers import READERS
    if args.data not in READERS:
        raise TrainingError(f"unknown --data {args.data!r}; known: synthetic, {', '.join(READERS)}")
    files = list(READERS[args.data](pathlib.Path(args.data_root)))
    if not files:
        raise TrainingError(f"no {args.data} samples under {args.data_root}")
    if held_out is not None:
        files = [found for found in files if held_out.keeps(found.name)]
    wanted = [name for name in args.validation_pairs.split(",") if name]
    unmatched = [name for name in wanted if not any(name in found.name for found in files)]
    if unmatched:
        raise TrainingError(f"--validation-pairs: no {args.data} pair is named like {', '.join(unmatched)}")
    held = [found for found in files if any(name in found.name for name in wanted)]
    training = [found for found in files if found not in held]
    if not training:
        raise TrainingError("--validation-pairs holds out every training pair")
    return training, held


def make_teacher_dataset(args: TrainSettings, labelled_files: list, held_out: HeldOut | None = None) -> Dataset:
    """The --teacher-data pairs with the teacher's labels (computed now, once, into the cache),
    less the pairs ``held_out`` keeps for validation."""
    from stereonet_ros.data.readers import READERS, BenchmarkDataset
    files = []
    for entry in args.teacher_data:
        reader, _, folder = entry.partition(":")
        if reader not in READERS or not folder:
            raise TrainingError(f"--teacher-data {entry!r}: expected READER:FOLDER with READER one of "
                                f"{', '.join(READERS)}")
        found = list(READERS[reader](pathlib.Path(folder)))
        if not found:
            raise TrainingError(f"--teacher-data {entry!r}: no pairs found")
        files.extend(found)
    withheld = [found.name for found in files if held_out is not None and not held_out.keeps(found.name)]
    files = [found for found in files if held_out is None or held_out.keeps(found.name)]
    _, held = split_validation_pairs(args, held_out)
    files, dropped = without_labelled_images(files, labelled_files + held)
    cache = TeacherCache(args.teacher_cache, MatcherSettings(uniqueness=args.teacher_uniqueness,
                                                             max_disparity=args.max_disparity))
    dataset = BenchmarkDataset(with_teacher_labels(files, cache), cache=False)
    density = [float(torch.isfinite(dataset[index]["disparity"]).float().mean()) for index in range(len(dataset))]
    print(f"stereonet_train: teacher labels for {len(files)} pairs ({cache.computed} computed, the rest cached in "
          f"{cache.folder}; mean density {100 * sum(density) / len(density):.0f} %); {len(dropped)} left out as "
          f"labelled, {len(withheld)} held out for validation", flush=True)
    return BenchmarkDataset(hinted(args, dataset.files), cache=True)


def hint_cache(args: TrainSettings) -> TeacherCache:
    """The guide's matcher as the node runs it (core/matcher.py: guide_matcher, the run's D),
    cached beside the teacher's labels."""
    return TeacherCache(args.teacher_cache, guide_matcher(args.max_disparity))


def hinted(args: TrainSettings, files: list) -> list:
    """``files`` with the guide's hints when --hints asks for them (data/teacher.py: with_hints)."""
    return with_hints(files, hint_cache(args)) if args.hints == "sgbm" else files  # served: made per view


def with_validation_hints(args: TrainSettings, groups: list[tuple[str, Dataset]]) -> list[tuple[str, Dataset]]:
    """The validation groups of a hint-aware run, each pair with its hints (a generated group has
    none: it then measures the network standing alone)."""
    from stereonet_ros.data.readers import BenchmarkDataset
    return [(label, BenchmarkDataset(hinted(args, dataset.files)) if isinstance(dataset, BenchmarkDataset) else dataset)
            for label, dataset in groups]


def teacher_sampling_weights(entries: list[str] | tuple[str, ...], teacher: Dataset | None) -> list[float] | None:
    """Each teacher pair's sampling weight from --teacher-weight REGEX=WEIGHT entries (None: uniform)."""
    if not entries:
        return None
    rules = []
    for entry in entries:
        pattern, _, weight = entry.rpartition("=")
        try:
            rules.append((re.compile(pattern), float(weight)))
        except (re.error, ValueError) as error:
            raise TrainingError(f"--teacher-weight {entry!r}: expected REGEX=WEIGHT ({error})") from error
        if not pattern or rules[-1][1] < 0:
            raise TrainingError(f"--teacher-weight {entry!r}: expected REGEX=WEIGHT with a weight of 0 or more")
    names = [found.name for found in teacher.files]
    # the rule each pair follows: its first match, else none (weight 1)
    ruling = [next((index for index, (rule, _) in enumerate(rules) if rule.search(name)), None) for name in names]
    weights = [1.0 if index is None else rules[index][1] for index in ruling]
    if not sum(weights) > 0:
        raise TrainingError("--teacher-weight: every teacher pair has weight 0")
    for index, (rule, weight) in enumerate(rules):
        matched = [name for name in names if rule.search(name)]
        if not matched:
            raise TrainingError(f"--teacher-weight {rule.pattern}={weight:g}: no teacher pair's name matches it")
        share = sum(w for w, ruled in zip(weights, ruling) if ruled == index) / sum(weights)
        print(f"stereonet_train: --teacher-weight {rule.pattern}={weight:g}: {len(matched)} of {len(names)} teacher "
              f"pairs, {100 * share:.0f} % of the teacher's draws", flush=True)
    return weights


def make_held_out(args: TrainSettings) -> HeldOut | None:
    """--validation-split resolved against --data-root (None without it)."""
    if not args.validation_split:
        return None
    if args.data != "pairs_csv" or args.data_root is None or args.validation_pairs:
        raise TrainingError("--validation-split takes --data pairs_csv --data-root <the training folder>, and no "
                            "--validation-pairs")
    try:
        # Validation labels use the teacher's default strictness, so trials of other strictness compare.
        return resolve_split(SPLITS[args.validation_split], args.data_root,
                             teacher_cache=TeacherCache(args.teacher_cache,
                                                        MatcherSettings(max_disparity=args.max_disparity)))
    except ValidationSplitError as error:
        raise TrainingError(str(error)) from error


def make_validation(args: TrainSettings, dataset: Dataset | None,
                    held_out: HeldOut | None = None) -> list[tuple[str, Dataset]]:
    """The validation groups, (label, dataset) each: --validation-split's kinds, the pairs of
    --validation-pairs, the generator's fixed split, or the scenes of a --validate-on folder."""
    if held_out is not None:
        return held_out.groups
    from stereonet_ros.data.readers import BenchmarkDataset, read_shared_benchmarks
    if args.validation_pairs:
        return [("validation", BenchmarkDataset(split_validation_pairs(args)[1]))]
    if args.validate_on == "synthetic":
        config = getattr(dataset, "config", None) or SceneConfig()
        return [("synthetic", SyntheticStereo(length=args.validation_size, seed=VALIDATION_SEED, config=config,
                                              augment=False))]
    return [("validation", BenchmarkDataset(list(read_shared_benchmarks(pathlib.Path(args.validate_on)))))]
