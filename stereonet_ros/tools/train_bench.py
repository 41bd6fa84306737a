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

An option is a '+'-joined set of: threads1/threads2/threadsN, batchN, channels-last, compile
(e.g. threads2+batch2+compile); what it leaves out is the baseline's (threads 1, batch 1, eager,
contiguous). Run it with nothing else on the machine.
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
from stereonet_ros.training import train


@dataclasses.dataclass(frozen=True)
class StepOption:
    """One row of the table: what the trainer is asked to do differently from the baseline."""

    name: str
    threads: int = 1
    batch: int = 1
    channels_last: bool = False
    compile: bool = False


def parse_option(text: str) -> StepOption:
    fields = {"name": text}
    for part in text.split("+"):
        if part.startswith("threads") and part[7:].isdigit():
            fields["threads"] = int(part[7:])
        elif part.startswith("batch") and part[5:].isdigit():
            fields["batch"] = int(part[5:])
        elif part == "channels-last":
            fields["channels_last"] = True
        elif part == "compile":
            fields["compile"] = True
        else:
            raise argparse.ArgumentTypeError(f"unknown option part {part!r} in {text!r} (threadsN, batchN, "
                                             "channels-last, compile)")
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
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first (compilation happens here)")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per option")
    return parser


def trainer_for(option: StepOption, args, out: pathlib.Path) -> train.Trainer:
    """The trainer as `stereonet_train` builds it for this option, on generated scenes at the crop
    size, batch norm frozen as in every fine-tune (--finetune, --init-from)."""
    argv = ["--out", str(out), "--k", str(args.k), "--synthetic-size", args.crop, "--precision", args.precision,
            "--batch-size", str(option.batch), "--channels-last", "on" if option.channels_last else "off",
            "--validation-size", "1", "--freeze-bn-after", "0", "--seed", "0"]
    if args.refinement_levels is not None:
        argv += ["--refinement-levels", str(args.refinement_levels)]
    if not args.both_views:
        argv.append("--no-both-views")
    if option.compile:
        argv.append("--compile")
    return train.Trainer(train.parse_arguments(argv), train.setup_runtime())


def step_samples(args, batch: int) -> list[dict]:
    height, width = (int(v) for v in args.crop.split("x"))
    scenes = SyntheticStereo(length=batch, seed=7, config=SceneConfig(height=height, width=width,
                                                                      max_disparity=0.9 * 192))
    return [scenes[index] for index in range(batch)]


def step_flops(trainer: train.Trainer, samples: list[dict]) -> int:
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


def run(args: argparse.Namespace) -> int:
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

