"""`stereonet_export`: ONNX export of a checkpoint, checked against PyTorch on real inputs.

The exported graph is the fast path's network in fp32 (batch norm folded into the
convolutions): inputs ``left`` and ``right``, (1, 3, H, W) float32 RGB in [-1, 1] with H and W
multiples of 2^K (pad as the predictor does); outputs ``disparity`` and ``confidence``,
(1, 1, H, W), in pixels and 0..1. Height and width are dynamic unless --fixed-size is given
(TensorRT on a Jetson builds fastest from a fixed size: trtexec --onnx=model.onnx --fp16).
The check runs ONNX Runtime (when installed) on the bundled real pair and prints the max and
mean difference from PyTorch.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import warnings

import cv2
import numpy as np
import torch

from stereonet_ros.core.checkpoint import CheckpointError, load_checkpoint, resolve_weights
from stereonet_ros.core.fast import fold_batchnorm
from stereonet_ros.core.model import pad_to_multiple
from stereonet_ros.core.predictor import image_to_tensor
from stereonet_ros.data.sample import load_sample_pair


class ExportWrapper(torch.nn.Module):
    """Tensors in, a (disparity, confidence) tuple out: ONNX graphs return tuples, not dicts."""

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        output = self.network(left, right)
        return output["disparity"], output["confidence"]


def export_onnx(checkpoint_path, output: pathlib.Path, *, max_disparity: int | None = None,
                fixed_size: tuple[int, int] | None = None, opset: int = 17,
                expected: dict | None = None) -> ExportWrapper:
    checkpoint = load_checkpoint(checkpoint_path, expected=expected)
    wrapper = ExportWrapper(fold_batchnorm(checkpoint.build_model(max_disparity=max_disparity))).eval()
    for parameter in wrapper.parameters():
        parameter.requires_grad_(False)
    factor = checkpoint.config.downsample_factor
    width, height = fixed_size or (factor * 20, factor * 12)
    if width % factor or height % factor:
        raise ValueError(f"--fixed-size {width}x{height} must be a multiple of 2^K = {factor} in both dimensions")
    example = (torch.zeros(1, 3, height, width), torch.zeros(1, 3, height, width))
    dynamic = None if fixed_size else {name: {2: "height", 3: "width"}
                                       for name in ("left", "right", "disparity", "confidence")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on Python ints are expected here
        torch.onnx.export(wrapper, example, str(output), input_names=["left", "right"],
                          output_names=["disparity", "confidence"], dynamic_axes=dynamic, opset_version=opset,
                          dynamo=False)
    return wrapper


def check_against_torch(wrapper: ExportWrapper, onnx_path: pathlib.Path, *, size: tuple[int, int],
                        factor: int) -> dict | None:
    """Max/mean |ONNX Runtime - PyTorch| disparity on the bundled real pair at ``size``; None
    when onnxruntime is not installed."""
    try:
        import onnxruntime
    except ImportError:
        return None
    sample = load_sample_pair()
    width, height = size
    tensors = []
    for image in (sample.left, sample.right):
        resized = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        tensor = image_to_tensor(resized)[None]
        tensors.append(pad_to_multiple(tensor, factor))
    with torch.inference_mode():
        reference = wrapper(*tensors)[0].numpy()
    session = onnxruntime.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    result = session.run(["disparity"], {"left": tensors[0].numpy(), "right": tensors[1].numpy()})[0]
    difference = np.abs(result - reference)
    return {"max_px": float(difference.max()), "mean_px": float(difference.mean()),
            "shape": list(result.shape)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="stereonet_export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default="",
                        help="checkpoint (default: the shipped one for --k/--refinement-levels)")
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--refinement-levels", type=int, default=None)
    parser.add_argument("--max-disparity", type=int, default=192)
    parser.add_argument("--output", type=pathlib.Path, required=True)
    parser.add_argument("--fixed-size", default="", metavar="WxH", help="export for one size (default: dynamic)")
    parser.add_argument("--opset", type=int, default=17)
    parser.add_argument("--check-size", default="640x480", metavar="WxH", help="size of the real-input check")
    args = parser.parse_args(argv)
    levels = args.k if args.refinement_levels is None else args.refinement_levels
    fixed = tuple(int(v) for v in args.fixed_size.split("x")) if args.fixed_size else None
    try:
        weights = resolve_weights(args.weights, k=args.k, refinement_levels=levels)
        wrapper = export_onnx(weights, args.output, max_disparity=args.max_disparity, fixed_size=fixed,
                              opset=args.opset, expected={"k": args.k, "refinement_levels": levels})
    except (CheckpointError, ValueError) as error:
        print(f"stereonet_export: error: {error}", file=sys.stderr)
        return 2
    factor = wrapper.network.config.downsample_factor
    check_size = fixed or tuple(int(v) for v in args.check_size.split("x"))
    print(f"wrote {args.output} ({args.output.stat().st_size / 1e6:.2f} MB, opset {args.opset}, "
          f"{'fixed ' + args.fixed_size if fixed else 'dynamic height/width'}) from {weights}")
    check = check_against_torch(wrapper, args.output, size=check_size, factor=factor)
    if check is None:
        print("onnxruntime not installed: skipped the check against PyTorch (pip install onnxruntime)")
    else:
        print(f"ONNX Runtime vs PyTorch on the bundled pair at {check_size[0]}x{check_size[1]}: max "
              f"{check['max_px']:.2e} px, mean {check['mean_px']:.2e} px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
