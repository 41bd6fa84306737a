"""`stereonet_train`: the paper's training recipe (section 3.4), resumable, on one or many processes.

Defaults follow the paper: RMSProp, learning rate 1e-3 with exponential decay, inputs in [-1, 1],
the hierarchical robust loss over every level, batch size 1 at full resolution (no crops), and
each pair used with both its left and right disparity (the swapped, mirrored pair is a second
sample in the same step). --crop trains on random crops instead (the cost volume needs the crop
wider than the largest disparity).

One process:    stereonet_train --out runs/k3_multi --steps 150000
Many (torchrun, DistributedDataParallel; NCCL on GPUs, gloo on CPU; rank 0 logs and checkpoints):
                torchrun --nproc_per_node 4 -m stereonet_ros.training.train --out runs/k3_multi ...
Resume exactly (model, optimiser, schedule, step, RNG, data position):  --resume runs/k3_multi/train_state.pt
Fine-tune a trained model on a real set (fresh optimiser, the paper's KITTI step):
                stereonet_train --finetune runs/k3_multi/model.pt --data kitti2015 --data-root ... --steps 50000
Start another variant from a trained one (shared layers copied, the rest fresh):
                stereonet_train --out runs/k4_single --k 4 --refinement-levels 1 --init-from runs/k3_multi/model.pt

Outputs in --out: train_state.pt (everything needed to resume), model.pt (a stereonet_ros
checkpoint for the node, replay and evaluator: the latest weights), best.pt (the weights of the
best validation so far, its step and figures in the metadata's best_validation; kept across
--resume), log.csv (step, loss, lr, validation EPE), and
TensorBoard events when tensorboard is installed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import math
import os
import pathlib
import pickle
import re
import sys
import time

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from stereonet_ros import __version__
from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint
from stereonet_ros.core.fast import to_channels_last
from stereonet_ros.core.loss import (
    PAPER_LOSS_SCALE,
    hierarchical_loss,
    level_weights,
    masked_photometric_loss,
    self_supervised_loss,
    valid_ground_truth,
    visible_in_right_view,
)
from stereonet_ros.core.model import StereoNet, StereoNetConfig, pad_to_multiple, pad_to_size, upsample_disparity
from stereonet_ros.core.predictor import resolve_precision
from stereonet_ros.data.datasets import MixedStereo, SyntheticStereo, crop_sample, swap_and_flip
from stereonet_ros.data.synthetic import TEXTURE_KINDS, SceneConfig
from stereonet_ros.data.teacher import TeacherCache, TeacherSettings, with_teacher_labels, without_labelled_images
from stereonet_ros.training.validation import (
    SPLITS,
    HeldOut,
    ValidationSplitError,
    describe,
    resolve_split,
    score,
    validate_groups,
)

STATE_FORMAT = "stereonet_ros.train_state"
VALIDATION_SEED = 10_000_000  # scenes no training seed reaches (training uses seed + index)


class TrainingError(ValueError):
    """Arguments, data or checkpoints the trainer cannot use; main() turns it into exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, required=True, help="run folder")
    _model_and_schedule_arguments(parser.add_argument_group("model and optimisation"))
    _data_arguments(parser.add_argument_group("data"))
    _teacher_and_validation_arguments(parser.add_argument_group("the teacher's pairs, validation and loss terms"))
    _run_arguments(parser.add_argument_group("run, checkpoints and validation"))
    return parser


def _model_and_schedule_arguments(parser) -> None:
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--refinement-levels", type=int, default=None, help="default k (multi)")
    parser.add_argument("--max-disparity", type=int, default=192, help="training search range D")
    parser.add_argument("--channels", type=int, default=32)
    parser.add_argument("--steps", type=int, default=150_000, help="total optimisation steps (paper: ~150k)")
    parser.add_argument("--time-limit", type=float, default=0.0, metavar="MINUTES",
                        help="stop (and checkpoint) after this long; resume later")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--optimizer", choices=("rmsprop", "adamw"), default="rmsprop", help="paper: RMSProp")
    parser.add_argument("--schedule", choices=("exponential", "onecycle"), default="exponential",
                        help="exponential decay (paper; --lr-half-life) or one-cycle over --steps")
    parser.add_argument("--refinement-lr-scale", type=float, default=1.0, metavar="FACTOR",
                        help="the refinement networks' learning rate is --lr times this (default 1: one rate)")
    parser.add_argument("--weight-decay", type=float, default=0.0, help="AdamW weight decay")
    parser.add_argument("--lr-half-life", type=int, default=50_000, help="steps for the exponential decay to halve "
                                                                          "the learning rate")
    parser.add_argument("--batch-size", type=int, default=1,
                        help="pairs per step per process (paper: 1); each is cropped on its own and the batch padded "
                             "to its largest pair, so real pairs of different sizes batch")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                        help="autocast with fp32 master weights; auto = fp16 on CUDA, bf16 on CPUs "
                             "with native bf16, else fp32")
    parser.add_argument("--freeze-bn-after", type=int, default=None, metavar="STEP",
                        help="from this step on, batch norm uses and no longer updates its running statistics, "
                             "exactly as at inference (default 2000; with --finetune or --init-from: from the start; "
                             "-1 = never). "
                             "With one scene per step the batch statistics carry scene-level facts (the mean "
                             "disparity entering refinement) that inference does not have")
    parser.add_argument("--ema-decay", type=float, default=0.0, metavar="DECAY",
                        help="keep an exponential moving average of the weights (e.g. 0.999; 0 = off) and "
                             "validate and write model.pt from it: with one scene per step the weights wander "
                             "around a minimum that their average sits closer to")
    parser.add_argument("--reinit-refinement", action="store_true",
                        help="with --finetune: start the refinement networks afresh (their batch norm frozen, "
                             "i.e. a learnt affine map with no scene statistics)")
    parser.add_argument("--finetune", type=pathlib.Path, help="model checkpoint to start from (fresh optimiser)")
    parser.add_argument("--init-from", type=pathlib.Path, metavar="CHECKPOINT",
                        help="start from another variant's checkpoint: every layer both variants share is copied "
                             "(see initialise_from_other_variant); the rest starts fresh")


def _data_arguments(parser) -> None:
    parser.add_argument("--no-both-views", action="store_true", help="do not add the swapped, mirrored pair")
    parser.add_argument("--crop", default="", metavar="HxW", help="random crops of this size (default: none)")
    parser.add_argument("--data", default="synthetic", help="synthetic, sceneflow, kitti2012, kitti2015, "
                                                            "middlebury2014, middlebury2003 or folder")
    parser.add_argument("--data-root", type=pathlib.Path, help="dataset folder (real data)")
    parser.add_argument("--synthetic-fraction", type=float, default=0.0,
                        help="with real --data: share of steps on generated scenes (at the crop size), the rest "
                             "on the real pairs, each scaled (--scale-range) and photometrically changed per view")
    parser.add_argument("--unlabelled-root", type=pathlib.Path, default=None,
                        help="with real --data: rectified pairs without ground truth (folders with im0.png, "
                             "im1.png, e.g. ../shared/data/train/unlabelled) for a self-supervised term")
    parser.add_argument("--unlabelled-fraction", type=float, default=0.0,
                        help="share of samples drawn from --unlabelled-root (the photometric loss of "
                             "core.loss.self_supervised_loss instead of ground truth)")
    parser.add_argument("--self-supervised-weight", type=float, default=1.0,
                        help="weight of the self-supervised loss against the supervised one")
    parser.add_argument("--scale-range", default="1-1", metavar="MIN-MAX",
                        help="with --synthetic-fraction: real pairs resized by a log-uniform factor in this range")
    parser.add_argument("--synthetic-size", default="160x320", metavar="HxW", help="generated image size")
    parser.add_argument("--synthetic-max-disparity", type=float, default=None,
                        help="largest generated disparity (default: 0.9 x --max-disparity)")
    parser.add_argument("--synthetic-surfaces", default="", metavar="MIN-MAX",
                        help="foreground surfaces per generated scene (default: the generator's 5-30)")
    parser.add_argument("--synthetic-textures", default="", metavar="KIND,KIND,...",
                        help="texture kinds drawn uniformly, repeats weight them (default: the generator's "
                             "noise,noise,stripes,checkers,flat,natural,natural)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="data loader processes (generation runs there)")


def _teacher_and_validation_arguments(parser) -> None:
    parser.add_argument("--teacher-data", action="append", default=[], metavar="READER:FOLDER",
                        help="real pairs without ground truth labelled by the teacher (SGBM's confident pixels), "
                             "e.g. unlabelled:../shared/data/train/unlabelled or sequences:...; repeatable. Pairs "
                             "whose left image is also a labelled pair's are left out (ground truth wins)")
    parser.add_argument("--teacher-fraction", type=float, default=0.0,
                        help="share of samples drawn from the teacher's pairs (before the real/synthetic mix)")
    parser.add_argument("--teacher-weight", action="append", default=[], metavar="REGEX=WEIGHT",
                        help="draw the teacher's pairs whose names match REGEX WEIGHT times as often as the others "
                             "(default 1; the first matching entry counts; repeatable), e.g. "
                             "'kitti|libelas=3' to weight driving scenes up")
    parser.add_argument("--teacher-uniqueness", type=int, default=TeacherSettings.uniqueness,
                        help="SGBM uniqueness ratio (percent) of the teacher's labels")
    parser.add_argument("--teacher-cache", type=pathlib.Path, default=None,
                        help="folder of cached teacher labels (default: $STEREONET_TEACHER_CACHE or "
                             "~/.cache/stereonet_ros/teacher)")
    parser.add_argument("--validation-pairs", default="", metavar="NAME,NAME,...",
                        help="hold the real pairs whose names contain one of these out of training and validate on "
                             "them (whole scenes: a name matches every size of a scene) instead of --validate-on")
    parser.add_argument("--validation-split", choices=tuple(SPLITS), default=None,
                        help="hold out of --data-root (../shared/data/train) pairs of each kind of scene "
                             "(training/validation.py: Middlebury-like, driving, outdoor, indoor grey; labelled ones "
                             "against ground truth, whole sequences against the teacher), kept out of every training "
                             "source, each kind reported, best.pt chosen by the mean over the kinds")
    parser.add_argument("--loss-scale", type=float, default=PAPER_LOSS_SCALE, metavar="PIXELS",
                        help="the robust loss's c (paper: 2); smaller keeps more gradient on errors under c")
    parser.add_argument("--level-weights", default="", metavar="W,W,...",
                        help="weight of each level's loss, coarse first (one per level: refinement levels + 1; "
                             "default all 1, the paper's plain sum)")
    parser.add_argument("--photometric-weight", type=float, default=0.0,
                        help="weight of a photometric term (SSIM + L1 of the right view warped into the left) on the "
                             "teacher's pairs, over the pixels the teacher left unlabelled and the predicted "
                             "disparity shows visible in the right view (0 = off)")


def _run_arguments(parser) -> None:
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile (inductor) the network's forward and backward passes; compiles again "
                             "for each new input size (fixed with --crop) and when batch norm freezes")
    parser.add_argument("--channels-last", choices=("auto", "on", "off"), default="auto",
                        help="convolution weights and inputs as NHWC/NDHWC (auto: on CUDA only)")
    parser.add_argument("--checkpoint-every", type=int, default=500)
    parser.add_argument("--validate-every", type=int, default=500)
    parser.add_argument("--log-every", type=int, default=50, help="steps per CSV row (mean loss)")
    parser.add_argument("--validation-size", type=int, default=8, help="fixed synthetic validation scenes")
    parser.add_argument("--validate-on", default="synthetic", metavar="synthetic|FOLDER",
                        help="validation scenes: the generator's fixed split, or a folder of benchmark scenes "
                             "laid out as ../shared/data/stereo (for choosing among runs; never trained on)")
    parser.add_argument("--resume", type=pathlib.Path,
                        help="train_state.pt to continue from exactly; the run's recipe comes from the state file "
                             "(options given again override it, e.g. --steps, --threads, --time-limit)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--report-rank-checksums", action="store_true",
                        help="at the end, write every rank's weight checksum to rank_checksums.txt (DDP check)")


class ResumableDistributedSampler(Sampler):
    """Endless indices from torch's DistributedSampler, epoch after epoch, starting at any sample
    position, so a resumed run continues with exactly the samples it would have seen."""

    def __init__(self, dataset: Dataset, *, rank: int, world: int, seed: int, shuffle: bool, start: int) -> None:
        self.inner = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=shuffle, seed=seed,
                                        drop_last=True)
        self.start = start

    def __iter__(self):
        per_epoch = len(self.inner)
        epoch, offset = divmod(self.start, per_epoch)
        while True:
            self.inner.set_epoch(epoch)
            indices = list(self.inner)
            yield from indices[offset:]
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:
        return sys.maxsize


@dataclasses.dataclass
class Runtime:
    rank: int
    world: int
    device: torch.device
    distributed: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_runtime() -> Runtime:
    """The process's rank and device; under torchrun (WORLD_SIZE set, even to 1) a process group.

    On CUDA the group has two backends: NCCL for the gradients (CUDA tensors) and gloo for the
    small CPU tensors the trainer exchanges (the stop flag, crop generator states, checksums),
    which NCCL refuses."""
    launched = "WORLD_SIZE" in os.environ
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{local_rank}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(device)
    if launched:
        dist.init_process_group(backend="cpu:gloo,cuda:nccl" if cuda else "gloo")
    return Runtime(rank=rank, world=world, device=device, distributed=launched)


def agreed_stop(wants_to_stop: bool, runtime: Runtime) -> bool:
    """True on every rank when any rank wants to stop (its time limit): reduced before any
    collective that depends on it, so no rank meets its peers in a different collective."""
    if not runtime.distributed:
        return wants_to_stop
    flag = torch.tensor([1 if wants_to_stop else 0], dtype=torch.int32)  # CPU: gloo carries it
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())


def make_dataset(args, config: StereoNetConfig, held_out: HeldOut | None = None) -> Dataset:
    """The training samples of --data; with ``held_out`` (--validation-split), none of its pairs."""
    if args.data == "synthetic":
        return _synthetic_dataset(args, config)
    from stereonet_ros.data.readers import BenchmarkDataset, open_dataset
    if args.data_root is None:
        raise TrainingError(f"--data {args.data} needs --data-root")
    training_files, _ = split_validation_pairs(args, held_out)
    real = BenchmarkDataset(training_files, cache=True)
    if bool(args.unlabelled_fraction) != bool(args.unlabelled_root):
        raise TrainingError("--unlabelled-fraction and --unlabelled-root go together")
    unlabelled = None
    if args.unlabelled_root:
        unlabelled = open_dataset("unlabelled", args.unlabelled_root, cache=True)
        if held_out is not None:
            unlabelled = BenchmarkDataset([f for f in unlabelled.files if held_out.keeps(f.name)], cache=True)
    if bool(args.teacher_fraction) != bool(args.teacher_data):
        raise TrainingError("--teacher-fraction and --teacher-data go together")
    teacher = make_teacher_dataset(args, training_files, held_out) if args.teacher_data else None
    if args.teacher_weight and teacher is None:
        raise TrainingError("--teacher-weight needs --teacher-data")
    if not args.synthetic_fraction and args.scale_range == "1-1" and unlabelled is None and teacher is None:
        return real
    crop = tuple(int(v) for v in args.crop.split("x")) if args.crop else (0, 0)
    synthetic = None
    if args.synthetic_fraction:
        height, width = crop if args.crop else (int(v) for v in args.synthetic_size.split("x"))
        synthetic = _synthetic_dataset(argparse.Namespace(**{**vars(args), "synthetic_size": f"{height}x{width}"}),
                                       config)
    low, high = (float(v) for v in args.scale_range.split("-"))
    return MixedStereo(real=real, synthetic=synthetic, real_fraction=1.0 - args.synthetic_fraction, seed=args.seed,
                       scale_range=(low, high), min_size=crop, unlabelled=unlabelled,
                       unlabelled_fraction=args.unlabelled_fraction, teacher=teacher,
                       teacher_fraction=args.teacher_fraction,
                       teacher_weights=teacher_sampling_weights(args.teacher_weight, teacher),
                       # The photometric term compares the two views: one photometric change for both.
                       teacher_same_change=bool(args.photometric_weight),
                       crop=bool(args.crop))  # the loader cuts the crops (random_crop then keeps them whole)


def _synthetic_dataset(args, config: StereoNetConfig) -> SyntheticStereo:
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


def split_validation_pairs(args, held_out: HeldOut | None = None) -> tuple[list, list]:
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


def make_teacher_dataset(args, labelled_files: list, held_out: HeldOut | None = None) -> Dataset:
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
    cache = TeacherCache(args.teacher_cache, TeacherSettings(uniqueness=args.teacher_uniqueness,
                                                             max_disparity=args.max_disparity))
    dataset = BenchmarkDataset(with_teacher_labels(files, cache), cache=False)
    density = [float(torch.isfinite(dataset[index]["disparity"]).float().mean()) for index in range(len(dataset))]
    print(f"stereonet_train: teacher labels for {len(files)} pairs ({cache.computed} computed, the rest cached in "
          f"{cache.folder}; mean density {100 * sum(density) / len(density):.0f} %); {len(dropped)} left out as "
          f"labelled, {len(withheld)} held out for validation", flush=True)
    return BenchmarkDataset(dataset.files, cache=True)


def teacher_sampling_weights(entries: list[str], teacher: Dataset | None) -> list[float] | None:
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


def make_held_out(args) -> HeldOut | None:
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
                                                        TeacherSettings(max_disparity=args.max_disparity)))
    except ValidationSplitError as error:
        raise TrainingError(str(error)) from error


def parse_level_weights(text: str, levels: int) -> list[float] | None:
    """--level-weights "W,W,..." (coarse first) checked against the variant's levels; None when not given."""
    if not text:
        return None
    try:
        return level_weights([float(w) for w in text.split(",")], levels)
    except ValueError as error:
        raise TrainingError(f"--level-weights {text}: {error}") from error


def make_optimizer(args, model: torch.nn.Module):
    """The paper's RMSProp with exponential decay, or AdamW with a one-cycle schedule; with
    --refinement-lr-scale the refinement networks are a second group at that share of the rate."""
    scale = getattr(args, "refinement_lr_scale", 1.0)
    if not scale > 0:
        raise TrainingError(f"--refinement-lr-scale {scale}: must be above 0")
    parameters = model.parameters()
    if scale != 1.0:
        refinement = {id(p) for p in model.refinements.parameters()}
        parameters = [{"params": [p for p in model.parameters() if id(p) not in refinement], "lr": args.lr},
                      {"params": list(model.refinements.parameters()), "lr": args.lr * scale}]
    if args.optimizer == "adamw":
        optimizer = torch.optim.AdamW(parameters, lr=args.lr, weight_decay=args.weight_decay)
    else:
        optimizer = torch.optim.RMSprop(parameters, lr=args.lr)
    if args.schedule == "onecycle":
        scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=[g["lr"] for g in optimizer.param_groups],
                                                        total_steps=args.steps + 1,
                                                        pct_start=0.05)
    else:
        scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.5 ** (1.0 / args.lr_half_life))
    return optimizer, scheduler


def reinitialise_refinement(model: StereoNet) -> None:
    """Fresh refinement networks: new weights, and batch norm at its initial running statistics
    (mean 0, variance 1), which the trainer then keeps frozen, so each acts as a learnt affine map."""
    torch.manual_seed(12345)
    for refinement in model.refinements:
        for module in refinement.modules():
            if hasattr(module, "reset_parameters"):
                module.reset_parameters()
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.reset_running_stats()


def random_crop(batch: dict, crop: str, generator: torch.Generator) -> dict:
    height, width = (int(v) for v in crop.split("x"))
    full_h, full_w = batch["left"].shape[-2:]
    if height > full_h or width > full_w:
        raise TrainingError(f"--crop {crop} is larger than the images ({full_w}x{full_h})")
    y = int(torch.randint(0, full_h - height + 1, (1,), generator=generator))
    x = int(torch.randint(0, full_w - width + 1, (1,), generator=generator))
    return crop_sample(batch, y, x, height, width)


def training_views(samples: list[dict], *, crop: str, both_views: bool, factor: int,
                   generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """One step's network inputs from a loader's list of samples (each left, right (3, H, W),
    disparity (1, H, W) px, optional disparity_right and labelled).

    Each sample is cropped on its own (``crop`` "HxW" or "" for none; the same draws as one
    sample alone), then followed by its swapped, mirrored view when ``both_views`` and it has a
    right disparity; the views are padded to the largest among them, rounded up to ``factor``
    (images by edge replication, ground truth with NaN, which the loss ignores). Returns left,
    right (B', 3, H', W'), target (B', 1, H', W'), labelled (B',) bool and teacher (B',) bool
    (the view's labels are the teacher's).
    """
    views = []
    for sample in samples:
        if crop:
            sample = random_crop(sample, crop, generator)
        sample = {"labelled": torch.tensor(True), "teacher": torch.tensor(False), **sample}
        views.append(sample)
        if both_views and "disparity_right" in sample:
            views.append(swap_and_flip(sample))
    size = (max(view["left"].shape[-2] for view in views), max(view["left"].shape[-1] for view in views))
    left, right, target = (torch.stack([pad_to_size(view[key], size, value=fill) for view in views])
                           for key, fill in (("left", None), ("right", None), ("disparity", float("nan"))))
    labelled, teacher = (torch.tensor([bool(view[key]) for view in views]) for key in ("labelled", "teacher"))
    return (*pad_batch(left, right, target, factor), labelled, teacher)


def pad_batch(left: torch.Tensor, right: torch.Tensor, target: torch.Tensor, factor: int):
    """Images padded by edge replication, ground truth with NaN (unknown: the loss ignores it)."""
    return (pad_to_multiple(left, factor), pad_to_multiple(right, factor),
            pad_to_multiple(target, factor, value=float("nan")))


def initialise_from_other_variant(model: StereoNet, source_config: StereoNetConfig,
                                  source_state: dict[str, torch.Tensor]) -> list[str]:
    """Copy into ``model`` the layers it shares with a trained network of another variant.

    The feature network's first min(K, K') downsampling convolutions, its residual blocks and
    output, and the whole cost filter have the same shapes in every variant. Refinement networks
    are matched from the finest scale up (the full-resolution one to the full-resolution one);
    a target with more levels than the source reuses the source's coarsest for its extra ones.
    Returns the names of the target tensors left at their fresh initialisation.
    """
    if source_config.channels != model.config.channels or source_config.in_channels != model.config.in_channels:
        raise TrainingError(f"--init-from: channels {source_config.channels}/{source_config.in_channels} differ from "
                         f"{model.config.channels}/{model.config.in_channels}; no layer can be shared")
    source_levels, target_levels = source_config.refinement_levels, model.config.refinement_levels

    def source_name(name: str) -> str | None:
        parts = name.split(".")
        if parts[0] == "features" and parts[1] == "downsample":
            return name if int(parts[2]) < source_config.k else None
        if parts[0] == "refinements":
            if source_levels == 0:
                return None
            from_finest = target_levels - 1 - int(parts[1])
            parts[1] = str(max(source_levels - 1 - from_finest, 0))
            return ".".join(parts)
        return name

    state = model.state_dict()
    fresh = []
    for name, tensor in state.items():
        origin = source_name(name)
        if origin is not None and origin in source_state and source_state[origin].shape == tensor.shape:
            state[name] = source_state[origin].clone()
        else:
            fresh.append(name)
    model.load_state_dict(state)
    return fresh


def set_training_mode(model: torch.nn.Module, *, frozen_batchnorm: bool) -> None:
    """Training mode, with every batch norm in inference mode when ``frozen_batchnorm``: it then
    normalises with its running statistics and stops updating them, while its scale and shift still
    learn. A network trained on batch statistics of one scene learns to rely on them (in the
    refinement, they remove the scene's mean disparity); at inference they are replaced by running
    averages, and the refined disparity drifts by several pixels. Training the last steps under the
    inference normalisation removes that mismatch."""
    model.train()
    if frozen_batchnorm:
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.eval()


def batchnorm_frozen_at(args, step: int) -> bool:
    """Whether step ``step`` (0-based, the one about to run) trains with frozen batch norm."""
    start = args.freeze_bn_after
    if start is None:  # a fine-tuned model's running statistics are already right
        start = 0 if args.finetune or args.init_from else 2000
    return start >= 0 and step >= start


def autocast_dtype(args, device: torch.device):
    # auto: the inference rule (bf16 only where the CPU has it natively: emulated bf16 is many
    # times slower than fp32, measured on an AVX2-only EPYC).
    precision = resolve_precision(args.precision, device)
    if precision == "fp16" and device.type != "cuda":
        raise TrainingError("--precision fp16 needs CUDA; use bf16 on the CPU")
    return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]


def make_validation(args, dataset: Dataset, held_out: HeldOut | None = None) -> list[tuple[str, Dataset]]:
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


def autocast_context(device: torch.device, dtype):
    """torch.autocast to ``dtype`` on the device's type, or no-op for fp32 (dtype None)."""
    return torch.autocast(device_type=device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()


# Options that name one invocation, not the run's recipe (kept out of a resume and of a shipped history).
INVOCATION_OPTIONS = frozenset({"out", "resume"})


def parse_arguments(argv: list[str] | None) -> argparse.Namespace:
    """The command line; with --resume, the saved run's options are the defaults, so a resumed run
    keeps its optimiser, data and schedule even when the command does not repeat them."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume is None:
        return args
    try:
        saved = torch.load(args.resume, map_location="cpu", weights_only=True).get("args", {})
    except (OSError, RuntimeError, pickle.UnpicklingError) as error:
        parser.error(f"--resume {args.resume}: cannot read it ({error})")
    known = vars(args).keys()
    defaults = {key: parser.get_default(key) for key in known}
    parser.set_defaults(**{key: value for key, value in saved.items()
                           if key in known and key not in INVOCATION_OPTIONS})
    resumed = parser.parse_args(argv)
    # An append option given again (--teacher-data) would be added to the saved entries, each pair
    # then twice (validation too): the command line's entries replace them.
    for key, value in vars(args).items():
        if isinstance(value, list) and value != defaults[key] and key in saved:
            setattr(resumed, key, value)
    return resumed


def main(argv: list[str] | None = None) -> int:
    args = parse_arguments(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    runtime = setup_runtime()
    try:
        Trainer(args, runtime).run()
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


class Trainer:
    """One training run: model, optimiser, schedule and data, resumable exactly at any checkpoint."""

    def __init__(self, args, runtime: Runtime) -> None:
        self.args, self.runtime = args, runtime
        levels = args.k if args.refinement_levels is None else args.refinement_levels
        self.config = StereoNetConfig(k=args.k, refinement_levels=levels, max_disparity=args.max_disparity,
                                      channels=args.channels)
        torch.manual_seed(args.seed)  # identical initial weights on every rank
        self.model = StereoNet(self.config).to(runtime.device)
        if not args.resume:  # a resumed run's weights come from its state file
            self._initial_weights()
        self.channels_last = args.channels_last == "on" or (args.channels_last == "auto"
                                                            and runtime.device.type == "cuda")
        if self.channels_last:
            to_channels_last(self.model)
        self.optimizer, self.scheduler = make_optimizer(args, self.model)
        self.level_weights = parse_level_weights(args.level_weights, self.config.refinement_levels + 1)
        self.average = None
        self.dtype = autocast_dtype(args, runtime.device)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.dtype == torch.float16)
        self.step = 0
        self.best: dict | None = None  # {"epe_px", "step", "level_epe_px"} of best.pt, the best validation so far
        self.crop_generator = torch.Generator().manual_seed(args.seed * 1000 + runtime.rank)
        if args.resume:
            self._resume(args.resume)
        if args.ema_decay and self.average is None:  # a new run, or a resumed one that starts averaging now
            self.average = _moving_average(self.model, args.ema_decay)
        self.network = torch.nn.parallel.DistributedDataParallel(self.model) if runtime.distributed else self.model
        if args.compile:
            # Not core.predictor.compile_network: its inductor freezing is process-wide and for inference.
            self.network = torch.compile(self.network)
        held_out = make_held_out(args)
        self.dataset = make_dataset(args, self.config, held_out)
        self.validation = make_validation(args, self.dataset, held_out)
        args.out.mkdir(parents=True, exist_ok=True)
        self.log = _Log(args.out, enabled=runtime.is_main, resumed_at=self.step if args.resume else None)

    def _initial_weights(self) -> None:
        args = self.args
        if args.finetune and args.init_from:
            raise TrainingError("give --finetune (same variant) or --init-from (another variant), not both")
        if args.finetune:
            checkpoint = load_checkpoint(args.finetune, expected={"k": self.config.k, "channels": self.config.channels,
                                                                  "refinement_levels": self.config.refinement_levels})
            self.model.load_state_dict(checkpoint.state_dict)
        if args.init_from:
            source = load_checkpoint(args.init_from)
            fresh = initialise_from_other_variant(self.model, source.config, source.state_dict)
            if self.runtime.is_main:
                print(f"stereonet_train: initialised from {args.init_from} ({source.config.variant_name}); "
                      f"fresh: {', '.join(sorted({n.rsplit('.', 1)[0] for n in fresh})) or 'nothing'}", flush=True)
        if args.reinit_refinement:
            reinitialise_refinement(self.model)

    def _resume(self, path: pathlib.Path) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if state.get("format") != STATE_FORMAT:
            raise TrainingError(f"{path} is not a stereonet_train state file")
        if StereoNetConfig.from_dict(state["config"]) != self.config:
            raise TrainingError(f"--resume state has config {state['config']}, the command asks for "
                                f"{self.config.to_dict()}")
        self.model.load_state_dict(state["model"])
        if self.args.ema_decay and "average" in state:
            self.average = _moving_average(self.model, self.args.ema_decay)
            self.average.load_state_dict(state["average"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self._change_schedule(state.get("args", {}))
        self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self.best = state.get("best")  # a resumed run's best.pt is replaced only by a better validation
        torch.set_rng_state(state["torch_rng"])
        crops = state["crop_rng"]
        self.crop_generator.set_state(crops[self.runtime.rank] if self.runtime.rank < len(crops) else crops[0])

    @property
    def output_model(self) -> StereoNet:
        """What validation and model.pt see: the weights' moving average when --ema-decay is on."""
        return self.average.module if self.average is not None else self.model

    def _change_schedule(self, saved: dict) -> None:
        """A resume that gives --lr or --lr-half-life anew (a recipe trial: a lower learning rate
        from here on) scales the learning rate it has reached and decays at the new rate."""
        args = self.args
        exponential = isinstance(self.scheduler, torch.optim.lr_scheduler.ExponentialLR)
        if "lr" in saved and args.lr != saved["lr"]:
            if not exponential:
                raise TrainingError("--lr can change on --resume only with the exponential schedule")
            factor = args.lr / saved["lr"]
            for group in self.optimizer.param_groups:
                group["lr"] *= factor
                group["initial_lr"] *= factor
            self.scheduler.base_lrs = [lr * factor for lr in self.scheduler.base_lrs]
        if exponential:  # ExponentialLR is chainable: lr <- lr * gamma from wherever lr is now
            self.scheduler.gamma = 0.5 ** (1.0 / args.lr_half_life)

    def run(self) -> None:
        args, runtime = self.args, self.runtime
        sampler = ResumableDistributedSampler(self.dataset, rank=runtime.rank, world=runtime.world, seed=args.seed,
                                              shuffle=not isinstance(self.dataset, (SyntheticStereo, MixedStereo)),
                                              start=self.step * args.batch_size)
        # Samples stay a list (collate_fn=list): training_views crops and pads them, so sizes may differ.
        loader = DataLoader(self.dataset, batch_size=args.batch_size, sampler=sampler, num_workers=args.workers,
                            collate_fn=list,
                            persistent_workers=args.workers > 0, prefetch_factor=4 if args.workers > 0 else None)
        if runtime.is_main:
            group = f" (process group {dist.get_backend()})" if runtime.distributed else ""
            print(f"stereonet_train: {self.config.variant_name} ({sum(p.numel() for p in self.model.parameters())} "
                  f"params), {runtime.world} process(es) on {runtime.device}{group}, autocast {self.dtype}, "
                  f"data {args.data}, start step {self.step}, target {args.steps}", flush=True)
        started, self.last_report, losses = time.monotonic(), 0.0, []
        batches = iter(loader)
        while self.step < args.steps:
            loss = self.train_step(next(batches))
            losses.append(loss)
            elapsed = time.monotonic() - started
            # Each rank's clock is its own: the ranks agree first, then all checkpoint at this step.
            out_of_time = agreed_stop(bool(args.time_limit and elapsed > args.time_limit * 60), runtime)
            self._report(loss, losses, elapsed, out_of_time)
            if self.step % args.checkpoint_every == 0 or self.step == args.steps or out_of_time:
                self.checkpoint()
            if out_of_time:
                break
        if args.report_rank_checksums:
            _report_checksums(args.out, self.model, runtime)
        self.log.close()

    def _network_inputs(self, samples: list[dict]) -> tuple[torch.Tensor, ...]:
        """training_views of the loader's samples, on the device (images NHWC with channels-last)."""
        args, device = self.args, self.runtime.device
        views = training_views(samples, crop=args.crop, both_views=not args.no_both_views,
                               factor=self.config.downsample_factor, generator=self.crop_generator)
        left, right, target, labelled, teacher = (t.to(device, non_blocking=True) for t in views)
        if self.channels_last:
            left, right = (t.contiguous(memory_format=torch.channels_last) for t in (left, right))
        return left, right, target, labelled, teacher

    def train_step(self, samples: list[dict]) -> float:
        """One optimisation step on a loader's list of samples (both views where a sample has both);
        returns the loss."""
        args, device = self.args, self.runtime.device
        set_training_mode(self.model, frozen_batchnorm=batchnorm_frozen_at(args, self.step))
        left, right, target, labelled, teacher = self._network_inputs(samples)
        with autocast_context(device, self.dtype):
            output = self.network(left, right)
        disparities = output["disparities"]
        loss = hierarchical_loss(disparities, target, max_disparity=self.config.max_disparity,
                                 scale=args.loss_scale, weights=self.level_weights)
        if not bool(labelled.all()):  # unlabelled pairs have no ground truth: photometric reconstruction
            loss = loss + args.self_supervised_weight * self_supervised_loss(
                disparities, left, right, samples=~labelled)
        if args.photometric_weight and bool(teacher.any()):
            loss = loss + args.photometric_weight * self._photometric_where_unlabelled(disparities, left, right,
                                                                                        target, teacher)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        if self.average is not None:
            self.average.update_parameters(self.model)
        self.step += 1
        return loss.item()

    def _photometric_where_unlabelled(self, disparities, left, right, target, teacher) -> torch.Tensor:
        """The photometric term on the teacher's views, over the pixels it left unlabelled and
        that the network's finest disparity shows visible in the right view (occlusions have no
        photometric answer). The robust loss keeps the labelled pixels; this term only reaches
        where the teacher is silent, so it cannot outvote it."""
        finest = upsample_disparity(disparities[-1].detach().float(), tuple(target.shape[-2:]))
        where = (~valid_ground_truth(target, self.config.max_disparity) & visible_in_right_view(finest)
                 & teacher.view(-1, 1, 1, 1))
        return masked_photometric_loss(disparities, left.float(), right.float(), where, weights=self.level_weights)

    def _report(self, loss: float, losses: list[float], elapsed: float, out_of_time: bool) -> None:
        """Validation, the CSV row and the progress line, on rank 0, when they are due."""
        args, step = self.args, self.step
        if not self.runtime.is_main:
            return
        level_epes, groups = None, None
        if step % args.validate_every == 0 or step == args.steps or out_of_time:
            groups = validate_groups(self.output_model, self.validation, device=self.runtime.device,
                                     autocast=lambda: autocast_context(self.runtime.device, self.dtype),
                                     max_disparity=self.config.max_disparity)
            level_epes = score(groups)
            self._keep_if_best(level_epes, groups)
        lr = self.scheduler.get_last_lr()[0]
        if step % args.log_every == 0 or level_epes is not None:
            self.log.write(step, sum(losses) / len(losses), lr, level_epes[-1] if level_epes else None, elapsed,
                           level_epes, groups if groups and len(groups) > 1 else None)
            losses.clear()
        if not args.no_progress and (elapsed - self.last_report > 10 or level_epes is not None):
            self.last_report = elapsed
            rate = f" {step / elapsed:.2f} steps/s" if not args.resume else ""
            validation = (f" val EPE {level_epes[-1]:.3f} px (levels {' '.join(f'{e:.2f}' for e in level_epes)})"
                          if level_epes else "")
            if groups and len(groups) > 1:
                validation += " [" + ", ".join(f"{label} {levels[-1]:.2f}" for label, levels in groups.items()) + "]"
            print(f"step {step}/{args.steps} loss {loss:.3f} lr {lr:.2e}{validation}{rate} {elapsed / 60:.1f} min",
                  flush=True)

    def _keep_if_best(self, level_epes: list[float], groups: dict[str, list[float]]) -> None:
        """best.pt: the weights of the best validation so far (the finest level's EPE, with
        --validation-split the mean over kinds; a non-finite one never counts), written atomically
        at once, so a run that later gets worse loses nothing."""
        epe = level_epes[-1]
        if not math.isfinite(epe) or (self.best is not None and epe >= self.best["epe_px"]):
            return
        self.best = {"epe_px": float(epe), "step": self.step, "level_epe_px": [float(e) for e in level_epes]}
        if len(groups) > 1:
            self.best["groups_level_epe_px"] = {label: [float(e) for e in levels] for label, levels in groups.items()}
        save_checkpoint(self.args.out / "best.pt", self.output_model, metadata={
            **self._checkpoint_metadata(), "best_validation": dict(self.best)})

    def _checkpoint_metadata(self) -> dict:
        args = self.args
        data = args.data if args.data != "synthetic" else f"stereonet_ros synthetic generator {args.synthetic_size}"
        return {"data": data, "iterations": self.step, "training_command": "stereonet_train " + " ".join(sys.argv[1:]),
                "last_validation_epe_px": self.log.last_epe, "trainer_version": __version__}

    def checkpoint(self) -> None:
        """train_state.pt (everything to resume exactly) and model.pt (a checkpoint for the node),
        each written atomically."""
        runtime, args = self.runtime, self.args
        crop_states = [self.crop_generator.get_state()]
        if runtime.distributed:
            gathered = [torch.empty_like(crop_states[0]) for _ in range(runtime.world)]
            dist.all_gather(gathered, crop_states[0])
            crop_states = gathered
        if not runtime.is_main:
            return
        state = {"format": STATE_FORMAT, "config": self.config.to_dict(), "model": self.model.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "scaler": self.scaler.state_dict(), "step": self.step, "torch_rng": torch.get_rng_state(),
                 "crop_rng": crop_states, "args": _plain_args(args)}
        if self.average is not None:
            state["average"] = self.average.state_dict()
        if self.best is not None:
            state["best"] = self.best
        temporary = args.out / "train_state.pt.tmp"
        torch.save(state, temporary)
        os.replace(temporary, args.out / "train_state.pt")
        save_checkpoint(args.out / "model.pt", self.output_model, metadata=self._checkpoint_metadata())


def _moving_average(model: StereoNet, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """Torch's EMA of parameters and buffers (batch norm's running statistics follow the model's)."""
    return torch.optim.swa_utils.AveragedModel(model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(decay),
                                               use_buffers=True)


def _plain_args(args) -> dict:
    return {key: str(value) if isinstance(value, pathlib.Path) else value for key, value in vars(args).items()}


def _report_checksums(out: pathlib.Path, model: StereoNet, runtime: Runtime) -> None:
    checksum = torch.tensor([sum(float(p.detach().double().sum()) for p in model.parameters()),
                             sum(float((p.detach().double() ** 2).sum()) for p in model.parameters())],
                            dtype=torch.float64)
    gathered = [torch.empty_like(checksum) for _ in range(runtime.world)]
    if runtime.distributed:
        dist.all_gather(gathered, checksum)
    else:
        gathered = [checksum]
    if runtime.is_main:
        (out / "rank_checksums.txt").write_text("\n".join(f"{g[0].item():.17g} {g[1].item():.17g}" for g in gathered))


def _drop_rows_after(path: pathlib.Path, step: int) -> None:
    """Keep the log's rows up to ``step``: rows past it came from a run stopped between two
    checkpoints, whose steps the resumed run makes again (each step once in the log)."""
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    kept = rows[:1] + [row for row in rows[1:] if row and row[0].isdigit() and int(row[0]) <= step]
    if len(kept) < len(rows):
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "w", newline="") as handle:
            csv.writer(handle).writerows(kept)
        os.replace(temporary, path)  # never a half-written log


class _Log:
    """CSV log (and TensorBoard when installed), rank 0 only."""

    def __init__(self, out: pathlib.Path, *, enabled: bool, resumed_at: int | None) -> None:
        """resumed_at: the step a resumed run starts from (None: a new run, a new log)."""
        self.enabled, self.last_epe, self.writer, self.file = enabled, None, None, None
        if not enabled:
            return
        path = out / "log.csv"
        new = resumed_at is None or not path.exists()
        if not new:
            _drop_rows_after(path, resumed_at)
        self.file = open(path, "w" if new else "a", newline="")
        self.csv = csv.writer(self.file)
        if new:
            self.csv.writerow(["step", "loss", "lr", "val_epe_px", "minutes", "val_level_epe_px", "val_kinds"])
        try:
            from torch.utils.tensorboard import SummaryWriter
            self.writer = SummaryWriter(str(out / "tensorboard"))
        except Exception:  # tensorboard not installed: CSV only
            self.writer = None

    def write(self, step: int, loss: float, lr: float, epe: float | None, elapsed: float,
              level_epes: list[float] | None = None, groups: dict[str, list[float]] | None = None) -> None:
        if not self.enabled:
            return
        if epe is not None:
            self.last_epe = epe
        levels = "/".join(f"{e:.3f}" for e in level_epes) if level_epes else ""
        self.csv.writerow([step, f"{loss:.5f}", f"{lr:.3e}", "" if epe is None else f"{epe:.4f}", f"{elapsed / 60:.2f}",
                           levels, describe(groups) if groups else ""])
        self.file.flush()
        if self.writer:
            self.writer.add_scalar("loss", loss, step)
            if epe is not None:
                self.writer.add_scalar("val_epe", epe, step)

    def close(self) -> None:
        if self.file:
            self.file.close()
        if self.writer:
            self.writer.close()


if __name__ == "__main__":
    sys.exit(main())
