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
import pathlib
import pickle

import torch

from stereonet_ros.core.loss import PAPER_LOSS_SCALE
from stereonet_ros.core.matcher import MatcherSettings
from stereonet_ros.data.datasets import HINT_FREE_FRACTION
from stereonet_ros.training.train.settings import TrainSettings
from stereonet_ros.training.validation import SPLITS


def build_parser() -> argparse.ArgumentParser:
    """`stereonet_train`'s options; their destinations are TrainSettings' fields."""
    parser = argparse.ArgumentParser(prog="stereonet_train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, required=True, help="run folder")
    _model_and_schedule_arguments(parser.add_argument_group("model and optimisation"))
    _hint_arguments(parser.add_argument_group("the guide's hints (a hint-aware network)"))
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


def _hint_arguments(parser) -> None:
    parser.add_argument("--hints", choices=("none", "sgbm", "served"), default="none",
                        help="a hint-aware network (an unguided --finetune file widened by zero weights): sgbm, "
                             "each real pair with the matcher's confident pixels (a teacher pair half of them); "
                             "served, each labelled view with the node's hints for it, the network's pixels weighed "
                             "by --served-weight and best.pt chosen on them (docs/training.md)")
    parser.add_argument("--served-weight", type=float, default=4.0, metavar="W",
                        help="with --hints served: loss weight of the pixels the guide's fusion leaves to the "
                             "network (the others 1)")
    parser.add_argument("--served-scale-fraction", type=float, default=0.25,
                        help="with --hints served: share of views whose hints are made as at input_scale 0.5")
    parser.add_argument("--hint-free-fraction", type=float, default=HINT_FREE_FRACTION,
                        help="with --hints: share of samples trained without hints, so the network still stands "
                             "alone where the matcher is silent")
    parser.add_argument("--hint-lr-scale", type=float, default=10.0, metavar="FACTOR",
                        help="with --hints: the hint weights (each refinement's hint_input, starting at zero) learn "
                             "at this multiple of --lr, the trained weights around them at --lr")
    parser.add_argument("--freeze-matching", action="store_true",
                        help="train only the refinement networks: the feature network and the cost filter keep "
                             "their weights and batch statistics (a step costs their forward pass only)")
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
    parser.add_argument("--teacher-uniqueness", type=int, default=MatcherSettings.uniqueness,
                        help="SGBM uniqueness ratio (percent) of the teacher's labels")
    parser.add_argument("--teacher-cache", type=pathlib.Path, default=None,
                        help="folder of cached teacher labels (default: $STEREONET_TEACHER_CACHE, else "
                             "$XDG_CACHE_HOME/stereonet_ros/teacher, ~/.cache by default)")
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


def parse_settings(argv: list[str] | None) -> TrainSettings:
    """The command line (parse_arguments, resume defaults included) as the run's frozen settings."""
    return TrainSettings.from_namespace(parse_arguments(argv))
