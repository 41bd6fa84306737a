"""`stereonet_bench model`: model-only latency of every variant, next to OpenCV SGBM in the same run.

For each variant (K = 3/4 x refinement levels), size and option the device supports (reference
fp32; fast path fp32 and bf16 on CPU, fp16 on CUDA; with and without torch.compile), batch 1,
after warm-up: median latency and spread (p10-p90) over repeats, peak memory (process RSS high
water mark on CPU, max allocated on CUDA), and the ratio to StereoSGBM on the same frame, timed in
the same process so a noisy machine cannot fake the comparison. --breakdown times each stage
(features, cost volume, filtering, soft argmin, each refinement level), like the paper's
figure 8. --input-scales also times the predictor's input_scale (the network on the frame
resized by that factor, outputs brought back to the frame's size: resizing included). Table on
stdout, --json for a file.

GPU (under five minutes, needs only torch and this package):
    stereonet_bench model --device cuda --sizes 1280x720,960x540 --json gpu_bench.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import statistics
import sys
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stereonet_ros.core.fast import input_transform
from stereonet_ros.core.model import (
    build_stereonet,
    difference_cost_volume,
    pad_to_multiple,
    soft_argmin,
    upsample_disparity,
)
from stereonet_ros.core.predictor import StereoPredictor, image_to_tensor, resolve_device
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.training.baselines import sgbm_matcher, stereo_image_proc_matcher

ALL_VARIANTS = ("k3_single", "k3_multi", "k4_single", "k4_multi")


def parse_variant(name: str) -> tuple[int, int]:
    k = int(name[1])
    tag = name.split("_")[1]
    levels = k if tag == "multi" else 1 if tag == "single" else int(tag.lstrip("l"))
    return k, levels


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench model", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default=",".join(ALL_VARIANTS), help="comma list, e.g. k3_multi,k4_l2")
    parser.add_argument("--sizes", default="640x480,960x540,1280x720", help="comma list of WxH")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--options", default="", help="comma list of reference-fp32, fp32, bf16, fp16, and "
                                                      "+compile variants (default: all the device supports)")
    parser.add_argument("--max-disparity", type=int, default=192)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--input-scales", default="1", help="comma list of input_scale values to time, e.g. 1,0.75,0.5")
    parser.add_argument("--breakdown", action="store_true", help="per-stage times for each variant (fast path)")
    parser.add_argument("--no-sgbm", action="store_true")
    parser.add_argument("--json", type=pathlib.Path)
    return parser


def default_options(device: torch.device) -> list[str]:
    if device.type == "cuda":
        return ["reference-fp32", "fp32", "fp16", "fp16+compile"]
    return ["reference-fp32", "fp32", "bf16", "bf16+compile"]


def _time(fn, *, repeats: int, warmup: int, sync) -> list[float]:
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return times


def _summary(times: list[float]) -> dict:
    ordered = sorted(times)
    return {"median_ms": statistics.median(ordered) * 1e3, "p10_ms": ordered[int(0.1 * (len(ordered) - 1))] * 1e3,
            "p90_ms": ordered[int(0.9 * (len(ordered) - 1))] * 1e3}


def _peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    for line in pathlib.Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def classical_matchers(max_disparity: int) -> dict:
    """The matchers the network is compared with (training/baselines.py): SGBM as stereo_image_proc
    runs it in its SGBM mode (MODE_SGBM unless full_dp is set), OpenCV's faster 3-way variant,
    and stereo_image_proc's default block matcher."""
    return {"sgbm": sgbm_matcher(max_disparity, mode=cv2.STEREO_SGBM_MODE_SGBM),
            "sgbm-3way": sgbm_matcher(max_disparity),
            "stereo_image_proc-bm": stereo_image_proc_matcher(max_disparity)}


def stage_breakdown(predictor: StereoPredictor, left: np.ndarray, right: np.ndarray, *, repeats: int) -> dict:
    """Milliseconds per stage of the fast path (eager), the median over repeats."""
    network = predictor.network
    config = predictor.config
    batch = torch.stack([image_to_tensor(left), image_to_tensor(right)]).to(predictor.device)
    batch = pad_to_multiple(batch, config.downsample_factor)
    batch = input_transform(batch, dtype=predictor._dtype, channels_last=predictor._channels_last)
    sync = (lambda: torch.cuda.synchronize(predictor.device)) if predictor.device.type == "cuda" else (lambda: None)
    results: dict[str, list[float]] = {}

    def timed(name, fn):
        sync()
        start = time.perf_counter()
        value = fn()
        sync()
        results.setdefault(name, []).append((time.perf_counter() - start) * 1e3)
        return value

    with torch.inference_mode():
        for _ in range(repeats + 1):
            height, width = batch.shape[-2:]
            features = timed("features", lambda: network.features(batch))
            left_f, right_f = features.chunk(2, dim=0)
            volume = timed("cost volume", lambda: difference_cost_volume(left_f, right_f, config.num_candidates))
            cost = timed("filtering", lambda: network.cost_filter(volume))
            disparity, _ = timed("soft argmin", lambda: soft_argmin(cost))
            guide_full = batch[:1]
            for index, (scale, refine) in enumerate(zip(network.refinement_scales(), network.refinements)):
                size = (height // scale, width // scale)

                def level(d=disparity, s=scale, r=refine, size=size):
                    guide = guide_full if s == 1 else F.avg_pool2d(guide_full, s)
                    return r(upsample_disparity(d, size), guide)
                disparity = timed(f"refinement {index + 1} (1/{scale})", level)
    return {name: statistics.median(values[1:]) for name, values in results.items()}


def run(args: argparse.Namespace) -> int:
    device = resolve_device(args.device)
    options = [o for o in args.options.split(",") if o] or default_options(device)
    sizes = [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",")]
    variants = [v for v in args.variants.split(",") if v]
    scales = [float(v) for v in args.input_scales.split(",") if v]
    sample = load_sample_pair()
    rows, breakdowns = [], {}
    device_name = f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    print(f"stereonet_bench model on {device}{device_name}"
          f", torch {torch.__version__}, {torch.get_num_threads()} threads; batch 1, {args.repeats} repeats after "
          f"{args.warmup} warm-up; D = {args.max_disparity}; random weights (speed does not depend on values)",
          flush=True)
    for width, height in sizes:
        left = cv2.resize(sample.left, (width, height), interpolation=cv2.INTER_AREA)
        right = cv2.resize(sample.right, (width, height), interpolation=cv2.INTER_AREA)
        sgbm_ms = {} if args.no_sgbm else _bench_classical(args, left, right, rows)
        for variant in variants:
            k, levels = parse_variant(variant)
            torch.manual_seed(0)
            model = build_stereonet(k=k, refinement_levels=levels, max_disparity=args.max_disparity)
            for option, scale in itertools.product(options, scales):
                row, predictor = _bench_option(args, model, variant, option, device, left, right, input_scale=scale)
                if row is None:
                    continue
                row["ratio_to_sgbm"] = row["median_ms"] / sgbm_ms["sgbm"] if sgbm_ms else None
                rows.append(row)
                _print_row(row)
                last_eager = option == options[-1].replace("+compile", "")
                if args.breakdown and last_eager and scale == 1.0 and (variant, width) not in breakdowns:
                    breakdowns[(variant, width)] = _breakdown(predictor, left, right, option, args.repeats)
    if args.json:
        args.json.write_text(json.dumps({"device": str(device), "torch": torch.__version__, "rows": rows,
                                         "breakdowns": [{"variant": v, **b} for (v, _), b in breakdowns.items()]},
                                        indent=2))
    return 0


def _bench_classical(args, left: np.ndarray, right: np.ndarray, rows: list) -> dict[str, float]:
    """Time each classical matcher on the pair; returns their median ms by name."""
    medians = {}
    height, width = left.shape
    for name, matcher in classical_matchers(args.max_disparity).items():
        summary = _summary(_time(lambda m=matcher: m.compute(left, right), repeats=args.repeats, warmup=1,
                                 sync=lambda: None))
        medians[name] = summary["median_ms"]
        rows.append({"variant": name, "size": f"{width}x{height}", "option": "opencv", **summary,
                     "peak_memory_mb": _peak_memory_mb(torch.device("cpu")), "ratio_to_sgbm": None})
        _print_row(rows[-1])
    return medians


def _bench_option(args, model, variant: str, option: str, device: torch.device, left: np.ndarray,
                  right: np.ndarray, *, input_scale: float = 1.0) -> tuple[dict | None, StereoPredictor | None]:
    """One row: the variant with one option (precision, fast path or reference, compiled or not)
    at one input_scale; (None, None) where this machine cannot run the option."""
    precision = option.replace("reference-", "").replace("+compile", "")
    if (precision == "fp16" and device.type != "cuda") or (precision == "bf16" and device.type == "cuda"
                                                            and not torch.cuda.is_bf16_supported()):
        return None, None
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    if option.endswith("+compile"):
        torch._dynamo.reset()  # a fresh compile per row: one model, many sizes, no recompile limit
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    try:
        predictor = StereoPredictor(model, device=str(device), precision=precision,
                                    optimize=not option.startswith("reference"),
                                    compile_model=option.endswith("+compile"))
        summary = _summary(_time(lambda: predictor.predict_batch([left], [right], input_scale=input_scale),
                                 repeats=args.repeats,
                                 warmup=args.warmup + (2 if option.endswith("+compile") else 0), sync=sync))
    except Exception as error:  # an option this machine cannot run: report, go on
        height, width = left.shape
        print(f"  {variant} {option} at {width}x{height} failed: {type(error).__name__}: {error}", file=sys.stderr)
        return None, None
    height, width = left.shape
    return {"variant": variant, "size": f"{width}x{height}", "option": option, "input_scale": input_scale,
            **summary, "peak_memory_mb": _peak_memory_mb(device)}, predictor


def _breakdown(predictor: StereoPredictor, left: np.ndarray, right: np.ndarray, option: str, repeats: int) -> dict:
    stages = stage_breakdown(predictor, left, right, repeats=max(3, repeats // 2))
    total = sum(stages.values())
    print("    breakdown: " + ", ".join(f"{n} {ms:.1f} ms ({100 * ms / total:.0f}%)" for n, ms in stages.items()),
          flush=True)
    height, width = left.shape
    return {"size": f"{width}x{height}", "option": option, "stages_ms": stages}


def _print_row(row: dict) -> None:
    ratio = f"{row['ratio_to_sgbm']:5.2f}x SGBM" if row.get("ratio_to_sgbm") else ""
    option = row["option"] + (f" @{row['input_scale']:g}" if row.get("input_scale", 1.0) != 1.0 else "")
    print(f"{row['variant']:10} {row['size']:>9} {option:16} median {row['median_ms']:8.1f} ms "
          f"(p10 {row['p10_ms']:7.1f}, p90 {row['p90_ms']:7.1f})  peak {row['peak_memory_mb']:7.0f} MB  {ratio}",
          flush=True)

