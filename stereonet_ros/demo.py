"""`stereonet_demo`: the model on the bundled sample pair -> colourised disparity PNG + a summary."""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys
import time

import cv2
import numpy as np
import torch

from stereonet_ros.camera import StereoGeometry
from stereonet_ros.checkpoint import CheckpointError, resolve_weights
from stereonet_ros.model import build_stereonet
from stereonet_ros.predictor import StereoPredictor
from stereonet_ros.sample import load_sample_pair
from stereonet_ros.visualize import colorize_confidence, colorize_disparity, side_by_side


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_demo", description=__doc__)
    parser.add_argument("--output", type=pathlib.Path, default=pathlib.Path("demo_output"),
                        help="folder for the PNGs (default: ./demo_output)")
    parser.add_argument("--k", type=int, choices=(3, 4), default=3, help="downsampling convolutions K")
    parser.add_argument("--refinement-levels", type=int, default=None, help="0..K (default K, the paper's multi)")
    parser.add_argument("--max-disparity", type=int, default=192, help="search range D in pixels")
    parser.add_argument("--weights", default="", help="checkpoint path (default: the shipped weights)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "fp16", "bf16"))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    levels = args.k if args.refinement_levels is None else args.refinement_levels
    try:
        path = resolve_weights(args.weights, k=args.k, refinement_levels=levels)
        predictor = StereoPredictor.from_checkpoint(path, expected={"k": args.k, "refinement_levels": levels},
                                                    max_disparity=args.max_disparity, device=args.device,
                                                    precision=args.precision)
        trained = True
    except CheckpointError as error:
        if args.weights:
            print(f"error: {error}", file=sys.stderr)
            return 2
        # No shipped weights for this variant yet: still show the pipeline end to end, loudly.
        print(f"WARNING: {error}\nWARNING: running an UNTRAINED network (seed 0); the picture shows the "
              "pipeline, not depth quality.", file=sys.stderr)
        torch.manual_seed(0)
        predictor = StereoPredictor(build_stereonet(k=args.k, refinement_levels=levels,
                                                    max_disparity=args.max_disparity),
                                    device=args.device, precision=args.precision)
        trained = False
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    sample = load_sample_pair()
    predictor.predict(sample.left, sample.right)  # warm-up: first call pays allocation and kernel choice
    start = time.perf_counter()
    prediction = predictor.predict(sample.left, sample.right)
    elapsed = time.perf_counter() - start

    geometry = StereoGeometry(fx=sample.fx, baseline=sample.baseline, cx_offset=sample.cx_left - sample.cx_right)
    depth = geometry.disparity_to_depth(prediction.disparity - geometry.cx_offset)
    args.output.mkdir(parents=True, exist_ok=True)
    out = args.output / f"{sample.name}_{predictor.config.variant_name}.png"
    picture = side_by_side(sample.left, colorize_disparity(prediction.disparity,
                                                           max_disparity=float(predictor.config.max_disparity) / 2),
                           colorize_confidence(prediction.confidence))
    if not cv2.imwrite(str(out), picture):
        print(f"error: could not write {out}", file=sys.stderr)
        return 1

    height, width = sample.left.shape
    finite = np.isfinite(depth)
    print(predictor.describe())
    print(f"input: bundled OAK-D Lite pair '{sample.name}', {width}x{height} grey, fx={sample.fx:.1f} px, "
          f"baseline={sample.baseline:.3f} m")
    print(f"weights: {'trained' if trained else 'UNTRAINED (no shipped checkpoint for this variant)'}")
    print(f"model time: {elapsed * 1000:.0f} ms for one frame (after one warm-up)")
    print(f"disparity: median {np.median(prediction.disparity):.2f} px, range "
          f"{prediction.disparity.min():.2f}..{prediction.disparity.max():.2f} px; "
          f"confidence median {np.median(prediction.confidence):.2f}")
    if finite.any():
        print(f"depth (Z = f*T/d): median {np.median(depth[finite]):.2f} m over {finite.mean() * 100:.0f}% of pixels")
    print(f"wrote {out} (left | disparity, turbo colour map | confidence)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
