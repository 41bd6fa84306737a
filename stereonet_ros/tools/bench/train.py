"""`stereonet_bench train`: the trainer's step speed for each option, in one process.

Every option runs the trainer's own step (``Trainer.train_step``: autocast, the hierarchical loss,
backward, the optimiser) on the same generated crops, after warm-up (which is where torch.compile
compiles), and is reported as the median seconds a step, kilo-pixels a second (the left images of
the step's views) and the ratio to the first option, measured in the same process so that a busy
or different machine cannot fake the comparison. FLOPs a step are counted once per batch size with
torch's FlopCounterMode (convolutions and matrix products, forward and backward), so GFLOPS is
FLOPs / median step time. torch.compile's gradients are compared with the eager ones on the same
weights and inputs before it is timed (relative L2 difference of all gradients, at most 1e-3).

    stereonet_bench train --options threads1,threads2,batch2,channels-last,compile --precision fp32

An option is a '+'-joined set of: threads1/threads2/threadsN, batchN, channels-last, compile, fp32
or bf16 (e.g. threads2+batch2+compile, threads2+batch2+bf16); what it leaves out is the baseline's
(threads 1, batch 1, eager, contiguous, --precision). Run it with nothing else on the machine.

``--loop adaptation`` times the adaptation's step instead (``Adaptation.train_step``: what
`stereonet_adapt` and the node's online worker run) on the teacher's labels of real frames
(``--frames``, a folder of left/right pairs) or generated scenes, with two more option parts:
photometric (the photometric term where the teacher is silent), average-teacher (the moving
average's labels there), band-gradient (the weight gradients as band products,
adaptation/conv_backward.py, as stereonet_adapt and the worker use them on a CPU in fp32; without it
the step is torch's own convolution backward) and aten-gradient (the band path's modules, their
weight gradient from aten with oneDNN off: im2col + GEMM). Without channels-last the 2D
convolutions run NCHW, oneDNN's blocked kernels, where the band path does not apply:

    stereonet_bench train --loop adaptation --frames ../shared/data/adapt/drivingstereo \
        --options threads1,threads1+batch2+channels-last --crop 128x320
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import statistics
import sys
import tempfile
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from stereonet_ros.data.datasets import SyntheticStereo
from stereonet_ros.data.synthetic import SceneConfig
from stereonet_ros.training.train.options import parse_settings
from stereonet_ros.training.train.runtime import setup_runtime
from stereonet_ros.training.train.trainer import Trainer


@dataclasses.dataclass(frozen=True)
class StepOption:
    """One row of the table: what the trainer is asked to do differently from the baseline."""

    name: str
    threads: int = 1
    batch: int = 1
    channels_last: bool = False
    compile: bool = False
    photometric: bool = False
    average_teacher: bool = False
    band_gradient: bool = False
    aten_gradient: bool = False  # the band path's weight gradient from aten with oneDNN off instead
    precision: str | None = None  # None: --precision's


def parse_option(text: str) -> StepOption:
    fields = {"name": text}
    for part in text.split("+"):
        if part.startswith("threads") and part[7:].isdigit():
            fields["threads"] = int(part[7:])
        elif part.startswith("batch") and part[5:].isdigit():
            fields["batch"] = int(part[5:])
        elif part == "channels-last":
            fields["channels_last"] = True
        elif part in ("compile", "photometric", "average-teacher", "band-gradient", "aten-gradient"):
            fields[part.replace("-", "_")] = True
        elif part in ("fp32", "bf16"):
            fields["precision"] = part
        else:
            raise argparse.ArgumentTypeError(f"unknown option part {part!r} in {text!r} (threadsN, batchN, "
                                             "channels-last, compile, photometric, average-teacher, band-gradient, "
                                             "aten-gradient, fp32, bf16)")
    if fields.get("threads", 1) < 1 or fields.get("batch", 1) < 1:
        raise argparse.ArgumentTypeError(f"{text}: threads and batch must be at least 1")
    return StepOption(**fields)


def parse_options(text: str) -> list[StepOption]:
    """--options: the comma list, each parsed by parse_option (argparse reports what is wrong)."""
    options = [parse_option(part) for part in text.split(",") if part]
    if not options:
        raise argparse.ArgumentTypeError("names nothing")
    return options


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--options", type=parse_options,
                        default="threads1,threads2,threads2+batch2,threads2+channels-last,threads2+compile",
                        help="comma list; the first is the baseline of the ratios")
    parser.add_argument("--crop", default="128x320", metavar="HxW", help="the step's view size")
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--refinement-levels", type=int, default=None, help="default k (multi)")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                        help="the trainer's autocast (auto: bf16 on CPUs with native bf16, else fp32)")
    parser.add_argument("--both-views", action="store_true",
                        help="add each pair's swapped, mirrored view (the recipe trains with --no-both-views)")
    parser.add_argument("--loop", choices=("trainer", "adaptation"), default="trainer",
                        help="whose step: stereonet_train's, or the adaptation's (stereonet_adapt, the online worker)")
    parser.add_argument("--frames", type=pathlib.Path, default=None,
                        help="with --loop adaptation: real pairs to adapt on (left.*/right.* per folder; default: "
                             "generated scenes twice the crop)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first (compilation happens here)")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per option")
    return parser


def trainer_for(option: StepOption, args, out: pathlib.Path) -> Trainer:
    """The trainer as `stereonet_train` builds it for this option, on generated scenes at the crop
    size, batch norm frozen as in every fine-tune (--finetune, --init-from)."""
    argv = ["--out", str(out), "--k", str(args.k), "--synthetic-size", args.crop,
            "--precision", option.precision or args.precision,
            "--batch-size", str(option.batch), "--channels-last", "on" if option.channels_last else "off",
            "--validation-size", "1", "--freeze-bn-after", "0", "--seed", "0"]
    if args.refinement_levels is not None:
        argv += ["--refinement-levels", str(args.refinement_levels)]
    if not args.both_views:
        argv.append("--no-both-views")
    if option.compile:
        argv.append("--compile")
    return Trainer(parse_settings(argv), setup_runtime())


def step_samples(args, batch: int) -> list[dict]:
    height, width = (int(v) for v in args.crop.split("x"))
    scenes = SyntheticStereo(length=batch, seed=7, config=SceneConfig(height=height, width=width,
                                                                      max_disparity=0.9 * 192))
    return [scenes[index] for index in range(batch)]


def step_flops(trainer: Trainer, samples: list[dict]) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        trainer.train_step(samples)
    return counter.get_total_flops()


def gradient_difference(option: StepOption, args, out: pathlib.Path, samples: list[dict]) -> float:
    """||compiled - eager|| / ||eager|| over all parameters' gradients (one vector), after one step
    from the same weights on the same samples."""
    gradients = []
    for compiled in (False, True):
        trainer = trainer_for(dataclasses.replace(option, compile=compiled), args, out / f"grad{int(compiled)}")
        trainer.train_step(samples)
        gradients.append(torch.cat([p.grad.detach().flatten() for p in trainer.model.parameters()]).double())
    eager, compiled = gradients
    return float((compiled - eager).norm() / eager.norm())


def measure(option: StepOption, args, out: pathlib.Path, samples: list[dict]) -> list[float]:
    trainer = trainer_for(option, args, out)
    for _ in range(args.warmup):
        trainer.train_step(samples)
    times = []
    for _ in range(args.steps):
        started = time.perf_counter()
        trainer.train_step(samples)
        times.append(time.perf_counter() - started)
    return times


def adaptation_pairs(args) -> list[tuple[str, object, object]]:
    """(name, left, right) RGB uint8 views the adaptation step trains on."""
    from stereonet_ros.adaptation.loop import image_pairs_from_samples
    from stereonet_ros.data.readers import read_frame_folders
    if args.frames is not None:
        pairs = image_pairs_from_samples([found.load() for found in read_frame_folders(args.frames)])
        if len(pairs) < 4:
            raise SystemExit(f"stereonet_bench train: {args.frames} holds {len(pairs)} pairs; the adaptation needs 4")
        return pairs
    height, width = (2 * int(v) for v in args.crop.split("x"))
    scenes = [SyntheticStereo(length=8, seed=11, config=SceneConfig(height=height, width=width, max_disparity=120),
                              augment=False)[index] for index in range(8)]
    to_uint8 = lambda t: ((t.permute(1, 2, 0).numpy() + 1) * 127.5).clip(0, 255).astype("uint8")  # noqa: E731
    return [(f"generated_{index}", to_uint8(scene["left"]), to_uint8(scene["right"]))
            for index, scene in enumerate(scenes)]


def run_adaptation(args: argparse.Namespace) -> int:
    """--loop adaptation: the adaptation's step for each option, ratios to the first."""
    from stereonet_ros.adaptation.conv_backward import BandGradientConv2d
    from stereonet_ros.adaptation.loop import Adaptation, AdaptationSettings
    from stereonet_ros.core.checkpoint import load_checkpoint, shipped_or_random_weights
    height, width = (int(v) for v in args.crop.split("x"))
    pairs = adaptation_pairs(args)
    levels = args.k if args.refinement_levels is None else args.refinement_levels
    rows = []
    with tempfile.TemporaryDirectory(prefix="stereonet_bench_adapt_") as folder:
        weights, _ = shipped_or_random_weights(k=args.k, refinement_levels=levels, folder=pathlib.Path(folder))
        for option in args.options:
            torch.set_num_threads(option.threads)
            settings = AdaptationSettings(crop=(height, width), batch_size=option.batch,
                                          channels_last=option.channels_last,
                                          precision=option.precision or args.precision,
                                          photometric_weight=1.0 if option.photometric else 0.0,
                                          average_teacher_decay=0.99 if option.average_teacher else 0.0,
                                          band_gradients=option.band_gradient or option.aten_gradient)
            adaptation = Adaptation(load_checkpoint(weights).build_model(), pairs, settings)
            if option.aten_gradient:
                for module in adaptation.model.modules():
                    if isinstance(module, BandGradientConv2d):
                        module.weight_route = "aten"
            for _ in range(args.warmup):
                adaptation.train_step()
            times = []
            for _ in range(args.steps):
                started = time.perf_counter()
                adaptation.train_step()
                times.append(time.perf_counter() - started)
            median = statistics.median(times)
            rows.append((option, median, min(times), max(times), option.batch * height * width / median / 1e3))
            print(f"{option.name}: {median:.3f} s/step", file=sys.stderr, flush=True)
    baseline = rows[0][4]
    print(f"| option | s/step (median, min-max) | kpixel/s | vs {rows[0][0].name} | steps a minute |")
    print("|---|---|---|---|---|")
    for option, median, low, high, rate in rows:
        print(f"| {option.name} | {median:.3f} ({low:.3f}-{high:.3f}) | {rate:.1f} | {rate / baseline:.2f}x | "
              f"{60 / median:.1f} |")
    source = f"frames of {args.frames}" if args.frames else "generated scenes"
    print(f"the adaptation's step on {len(pairs)} {source}, crop {args.crop}, K = {args.k}, precision "
          f"{args.precision}, {args.steps} timed steps after {args.warmup}; torch {torch.__version__}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.loop == "adaptation":
        return run_adaptation(args)
    options = args.options
    height, width = (int(v) for v in args.crop.split("x"))
    views = 1 if not args.both_views else 2
    rows, flops_by_batch = [], {}
    with tempfile.TemporaryDirectory(prefix="stereonet_bench_train_") as folder:
        out = pathlib.Path(folder)
        for index, option in enumerate(options):
            torch.set_num_threads(option.threads)
            samples = step_samples(args, option.batch)
            if option.batch not in flops_by_batch:
                eager = dataclasses.replace(option, compile=False)  # the same arithmetic, counted where it runs
                flops_by_batch[option.batch] = step_flops(trainer_for(eager, args, out / "flops"), samples)
            check = ""
            if option.compile:
                difference = gradient_difference(option, args, out, samples)
                check = f"gradients vs eager: relative difference {difference:.1e}"
                if not math.isfinite(difference) or difference > 1e-3:
                    print(f"stereonet_bench train: {option.name}: compiled gradients differ from eager "
                          f"({difference:.2e}); not timed", file=sys.stderr)
                    return 1
            times = measure(option, args, out / f"run{index}", samples)
            median = statistics.median(times)
            pixels = option.batch * views * height * width
            rows.append((option, median, min(times), max(times), pixels / median / 1e3,
                         flops_by_batch[option.batch] / median / 1e9, check))
            print(f"{option.name}: {median:.3f} s/step {check}", file=sys.stderr, flush=True)
    baseline = rows[0][4]
    print(f"| option | s/step (median, min-max) | kpixel/s | vs {rows[0][0].name} | GFLOPS | note |")
    print("|---|---|---|---|---|---|")
    for option, median, low, high, rate, gflops, check in rows:
        print(f"| {option.name} | {median:.3f} ({low:.3f}-{high:.3f}) | {rate:.1f} | {rate / baseline:.2f}x | "
              f"{gflops:.1f} | {check} |")
    for batch, flops in flops_by_batch.items():
        print(f"FLOPs a step, batch {batch}: {flops / 1e9:.1f} G (FlopCounterMode, forward and backward)")
    print(f"crop {args.crop}, K = {args.k}, precision {args.precision}, {views} view(s) a pair, "
          f"{args.steps} timed steps after {args.warmup}; torch {torch.__version__}")
    return 0

