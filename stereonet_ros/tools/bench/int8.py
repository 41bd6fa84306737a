"""`stereonet_bench int8`: the int8 CPU trial (issue 29; README "Speed"), post-training
quantization of the fast path against fp32 + torch.compile, on this CPU. Measured, not shipped: it
needs torchao (`pip install torchao==0.18.0`, the release for torch 2.13), which the package does
not depend on; without it the command says so (exit 2).

The fast path's network (batch norm folded, fp32) is exported (torch.export), its 2D convolutions
annotated by torchao's X86InductorQuantizer (the default static config: int8 activations per
tensor, weights per channel; the 3D cost-volume filter, soft argmin and refinement sums stay fp32,
and the quantizer's global mode fails on the network's boolean masks), calibrated on real training
pairs without ground truth (--calibration-data: one folder per pair holding im0.png and im1.png,
two levels down), converted and compiled with inductor freezing, as fp32 is. Prints the median
latency of both (one pair, batch 1, after warm-up), the speed-up and the int8 network's disparity
change against fp32 on the timed pair.

    stereonet_bench int8 --variant k4_single --size 960x540
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import time

import cv2
import torch
from torch import nn

from stereonet_ros.core.fast import fold_batchnorm
from stereonet_ros.core.model import pad_to_multiple
from stereonet_ros.core.predictor import StereoPredictor, image_to_tensor
from stereonet_ros.training.evaluate import shared_root_candidates


class DisparityAndConfidence(nn.Module):
    """The network with tensor outputs (export needs no dict)."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        output = self.network(left, right)
        return output["disparity"], output["confidence"]


def default_calibration_data() -> pathlib.Path:
    """The unlabelled training pairs beside a checkout or the working directory (../shared/data/
    train/unlabelled), the first that exists (else the first place looked)."""
    candidates = [root.parent / "train" / "unlabelled" for root in shared_root_candidates()]
    return next((path for path in candidates if path.is_dir()), candidates[0])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench int8", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="k4_single", choices=("k3_single", "k3_multi", "k4_single", "k4_multi"))
    parser.add_argument("--size", default="960x540")
    parser.add_argument("--calibration-pairs", type=int, default=8)
    parser.add_argument("--calibration-data", type=pathlib.Path, default=None,
                        help="folder of the calibration pairs (<source>/<pair>/im0.png, im1.png; default: "
                             "../shared/data/train/unlabelled)")
    parser.add_argument("--repeats", type=int, default=5)
    return parser


def pair_tensors(left_path: pathlib.Path, size: tuple[int, int], factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    images = [cv2.resize(cv2.imread(str(path)), size, interpolation=cv2.INTER_AREA)
              for path in (left_path, left_path.with_name("im1.png"))]
    batch = pad_to_multiple(torch.stack([image_to_tensor(image, color_order="bgr") for image in images]), factor)
    return batch[:1].contiguous(), batch[1:].contiguous()


def median_ms(network, inputs, repeats: int):
    with torch.inference_mode():
        for _ in range(2):  # compilation, then one warm call
            output = network(*inputs)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            output = network(*inputs)
            times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3, output


def run(args: argparse.Namespace) -> int:
    import torch._inductor.config as inductor_config
    import torchao.quantization.pt2e.quantizer.x86_inductor_quantizer as x86
    from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e

    size = tuple(int(v) for v in args.size.split("x"))
    k = int(args.variant[1])
    predictor = StereoPredictor.from_weights("", k=k, refinement_levels=1 if "single" in args.variant else k,
                                             device="cpu", precision="fp32")
    factor = predictor.config.downsample_factor
    folder = args.calibration_data or default_calibration_data()
    pairs = sorted(folder.glob("*/*/im0.png"))[:args.calibration_pairs]
    if not pairs:
        raise SystemExit(f"stereonet_bench int8: no calibration pairs (*/*/im0.png) under {folder}; pass "
                         "--calibration-data FOLDER")
    calibration = [pair_tensors(path, size, factor) for path in pairs]
    network = DisparityAndConfidence(fold_batchnorm(predictor.model)).eval()
    inductor_config.freezing = True  # prepacked weights, as the product's fp32 + compile path

    fp32_ms, fp32_out = median_ms(torch.compile(network, dynamic=False), calibration[0], args.repeats)
    config = x86.get_default_x86_inductor_quantization_config()
    quantizer = x86.X86InductorQuantizer().set_module_type_qconfig(nn.Conv2d, config)
    prepared = prepare_pt2e(torch.export.export(network, calibration[0]).module(), quantizer)
    with torch.no_grad():
        for inputs in calibration:
            prepared(*inputs)
    torch._dynamo.reset()
    int8_ms, int8_out = median_ms(torch.compile(convert_pt2e(prepared), dynamic=False), calibration[0], args.repeats)
    change = (int8_out[0] - fp32_out[0]).abs()
    print(f"{args.variant} {args.size}, {torch.get_num_threads()} threads: fp32 + compile {fp32_ms:.0f} ms, int8 + "
          f"compile {int8_ms:.0f} ms, speed-up {fp32_ms / int8_ms:.2f}x; disparity change median "
          f"{change.median():.3f} px, mean {change.mean():.3f} px")
    return 0
