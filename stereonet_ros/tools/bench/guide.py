"""`stereonet_bench guide`: the guided frame's cost by stage, for each setting, in one process.

For each size, input_scale and matcher_scale (the node's parameters), the frame's work
(StereoPipeline.infer) with `guide: sgbm` and with `guide: none`, alternating on the bundled pair
(tools/bench/common.py: guide_frame_ms), the guided frame's stages apart (the matcher on its own
thread, the network, the wait for the matcher, the fusion on the network's device) and the rate a
pipelined node holds (max(matcher, network + fusion): the GPU way, ros/node_worker.py); beside them,
in the same process, plain OpenCV SGBM as `stereonet_eval --baseline sgbm` runs it (holes filled
from the left), the frame a CPU user compares the default with. Medians; nothing of ROS.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from stereonet_ros.core.checkpoint import shipped_or_random_weights
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.tools.bench.common import add_node_defaults, guide_frame_ms, scaled_sample
from stereonet_ros.training.baselines import BASELINES


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench guide", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="960x540", help="comma-separated WxH list")
    add_node_defaults(parser)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--compile", action="store_true", help="torch.compile the network (the node's compile)")
    parser.add_argument("--input-scales", default="1,0.75,0.5", metavar="S,S,...")
    parser.add_argument("--matcher-scales", default="0,1", metavar="S,S,...",
                        help="the node's matcher_scale values (0: the network's input_scale)")
    parser.add_argument("--repeats", type=int, default=5)
    return parser


def plain_sgbm_ms(left, right, *, repeats: int, max_disparity: float = 192.0) -> float:
    """Median ms of the sgbm baseline (stereonet_eval's) on one pair, after one warm-up call."""
    method = BASELINES["sgbm"]()
    method(left, right, max_disparity)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        method(left, right, max_disparity)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def run(args: argparse.Namespace) -> int:
    path, trained = shipped_or_random_weights(k=args.k, refinement_levels=args.refinement_levels,
                                              folder=tempfile.mkdtemp(prefix="stereonet_bench_"))
    predictor = StereoPredictor.from_checkpoint(path, device=args.device, precision=args.precision,
                                                compile_model=args.compile)
    print(f"stereonet_bench guide: {predictor.describe()}{'' if trained else ' (random weights: timing only)'}")
    print(f"{'size':>9} | {'input_scale':>11} | {'matcher_scale':>13} | {'none ms':>8} | {'sgbm ms':>8} | "
          f"{'ratio':>6} | {'matcher':>7} | {'network':>7} | {'wait':>6} | {'fusion':>6} | {'pipelined ms':>12} | "
          f"{'plain SGBM ms':>13} | {'x SGBM':>6}")
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        left, right, _ = scaled_sample(width, height)
        matcher_scales = [float(v) for v in args.matcher_scales.split(",")]
        for scale in (float(v) for v in args.input_scales.split(",")):
            for matcher_scale in matcher_scales:
                if scale >= 1.0 and matcher_scale == 1.0 and 0.0 in matcher_scales:
                    continue  # at full size 0 (the network's scale) is 1: measured once
                t = guide_frame_ms(predictor, left, right, input_scale=scale, matcher_scale=matcher_scale,
                                   repeats=args.repeats)
                sgbm = plain_sgbm_ms(left, right, repeats=args.repeats)  # beside it, on the same machine state
                print(f"{size:>9} | {scale:11g} | {matcher_scale:13g} | {t['none']:8.0f} | {t['sgbm']:8.0f} | "
                      f"{t['sgbm'] / t['none']:5.2f}x | {t['matcher']:7.1f} | {t['network']:7.1f} | {t['wait']:6.1f} | "
                      f"{t['fusion']:6.1f} | {t['pipelined']:12.0f} | {sgbm:13.0f} | {t['sgbm'] / sgbm:5.2f}x",
                      flush=True)
    return 0
