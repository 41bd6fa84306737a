"""`stereonet_bench replay`: frames/s of `stereonet_replay` next to the model alone, same run.

For each size, writes a temporary bag of the bundled pair resized (raw mono8, mcap), replays it
with the given variant and reports the replay's frames/s and ms per frame next to the model-only
median measured in this process on the same frame (the network alone: the gap is the guide,
when on, and the bag I/O, decoding and message building), and the replay's own "frame time" (its
summary: the network with the tensor conversions and the confidence calibration around it, and
with the guide its matcher and fusion; not the outputs) against OpenCV SGBM (MODE_SGBM, as
stereo_image_proc runs it) on the same frame in the same process. The replay runs with the
node's defaults (the parameter table's: guide, input_scale, matcher_scale, ...) except what the
options set.
--breakdown times each stage of one frame's work outside the network (the same functions the
node and the replay call), as ms and as % of the network's own time (predict: normalisation,
padding, forward pass, confidence calibration and copy back):

    decode (bag message -> numpy), checks (sizes, encodings, CameraInfo -> geometry),
    inside predict(): normalisation (to the network's tensor), network forward, calibration
    (the confidence's), copy back (to numpy); outside: depth, disparity fields, confidence fields,
    cloud (points2, when asked), serialisation (the CDR of each output message).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import pathlib
import statistics
import sys
import tempfile
import time

import cv2
import torch

from stereonet_ros.bag import replay
from stereonet_ros.bag.io import MessageFactory, bag_reader
from stereonet_ros.bag.sample_bag import write_bag
from stereonet_ros.core.checkpoint import shipped_or_random_weights
from stereonet_ros.core.fast import input_transform
from stereonet_ros.core.matcher import GUIDES
from stereonet_ros.core.model import pad_to_multiple
from stereonet_ros.core.predictor import StereoPredictor, image_to_tensor
from stereonet_ros.pipeline.frame import StereoPipeline
from stereonet_ros.pipeline.messages import (
    decode_image,
    disparity_fields,
    float_image_fields,
    point_cloud_fields,
    stereo_geometry,
)
from stereonet_ros.pipeline.parameters import SPECS, load_params_file
from stereonet_ros.pipeline.sync import StereoFrame
from stereonet_ros.tools.bench.common import add_node_defaults, model_only_ms, scaled_sample
from stereonet_ros.training.baselines import sgbm_matcher


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="640x480,960x540")
    parser.add_argument("--frames", type=int, default=10)
    add_node_defaults(parser)
    parser.add_argument("--guide", choices=GUIDES, default=SPECS["guide"].default,
                        help="the replay's guide parameter (default: the node's, %(default)s)")
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument("--breakdown", action="store_true", help="also time each stage outside the network")
    return parser


def run(args: argparse.Namespace) -> int:
    workdir = pathlib.Path(tempfile.mkdtemp(prefix="stereonet_bench_replay_"))
    weights, trained = shipped_or_random_weights(k=args.k, refinement_levels=args.refinement_levels, folder=workdir)
    rows = []
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.split("x"))
        row = _bench_size(args, weights, workdir / size, width, height)
        if row is None:
            print(f"replay failed at {size}", file=sys.stderr)
            return 1
        rows.append((size, *row))
    print(f"stereonet_bench replay: K={args.k}, refinement_levels={args.refinement_levels}, {args.precision}"
          f"{'' if args.no_compile else ' compiled'}, guide {args.guide}, "
          f"{args.frames} frames per size, weights {'shipped' if trained else 'random (timing only)'}")
    print(f"{'size':>9} | {'model-only ms':>13} | {'replay frames/s':>15} | {'replay ms/frame':>15} | overhead | "
          f"replay frame time ms | SGBM ms | frame time / SGBM")
    for size, model_ms, fps, per_frame, replay_model_ms, sgbm_ms in rows:
        print(f"{size:>9} | {model_ms:13.0f} | {fps:15.2f} | {per_frame:15.0f} | {per_frame / model_ms - 1:+7.1%} | "
              f"{replay_model_ms:20.1f} | {sgbm_ms:7.1f} | {replay_model_ms / sgbm_ms:16.2f}x")
    return 0


def _bench_size(args, weights, folder: pathlib.Path, width: int, height: int) -> tuple[float, ...] | None:
    """(model-only ms, replay frames/s, replay ms/frame, the replay's median frame time (network,
    calibration and, with the guide, its matcher and fusion) in ms, SGBM's median ms on the same
    frame) for a bag of the pair at this size."""
    folder.mkdir()
    left, right, calibration = scaled_sample(width, height)
    for side, image in (("left", left), ("right", right)):
        cv2.imwrite(str(folder / f"s_{side}.png"), image)
    write_bag(folder / "in", [("s", folder / "s_left.png", folder / "s_right.png")], calibration, frames=args.frames)
    predictor = StereoPredictor.from_checkpoint(weights, device="cpu", precision=args.precision,
                                                compile_model=not args.no_compile)
    model_ms = model_only_ms(predictor, left, right)
    if args.breakdown:
        _print_breakdown(folder / "in", predictor, model_ms)
    grey = [cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image for image in (left, right)]
    sgbm = sgbm_matcher(192, mode=cv2.STEREO_SGBM_MODE_SGBM)
    try:
        sgbm_ms = statistics.median(_timed_ms(lambda: sgbm.compute(*grey)) for _ in range(5))
    except cv2.error:  # narrower than SGBM's search range: nothing to compare with
        sgbm_ms = float("nan")
    replay_args = replay.build_parser().parse_args([str(folder / "in"), str(folder / "out"), "--no-progress"])
    params = {**load_params_file(None), "k": args.k, "refinement_levels": args.refinement_levels,
              "weights": str(weights), "device": "cpu", "precision": args.precision, "compile": not args.no_compile,
              "guide": args.guide}
    start = time.perf_counter()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            result = replay.replay(replay_args, params=params)
    except replay.ReplayError:
        return None
    wall = time.perf_counter() - start
    # The first frame waits for compilation; the median of the rest is the steady state.
    replay_model_ms = statistics.median(result.summary.model_s[1:] or result.summary.model_s) * 1e3
    return model_ms, args.frames / wall, wall / args.frames * 1e3, replay_model_ms, sgbm_ms


def _timed_ms(function) -> float:
    start = time.perf_counter()
    function()
    return (time.perf_counter() - start) * 1e3


INSIDE_PREDICT = ("normalisation", "network forward", "calibration", "copy back")


def _print_breakdown(bag: pathlib.Path, predictor: StereoPredictor, model_ms: float, repeats: int = 5) -> None:
    frame = _first_frame(bag)
    pipeline, factory = StereoPipeline(predictor), MessageFactory()
    prepared = pipeline.prepare(frame)
    prediction = predictor.predict(prepared.left, prepared.right)
    outputs = pipeline.outputs(prepared, prediction, points=True)
    header = frame.left_image.header
    stages = {
        "decode": lambda: (decode_image(frame.left_image), decode_image(frame.right_image)),
        "checks": lambda: stereo_geometry(frame.left_info, frame.right_info, image_size=prepared.size),
        **_predict_stages(predictor, prepared),
        "depth": lambda: prepared.geometry.disparity_to_depth(prediction.disparity),
        "disparity fields": lambda: disparity_fields(prediction.disparity, geometry=prepared.geometry,
                                                     max_search=192.0, delta_d=0.25),
        "confidence fields": lambda: float_image_fields(prediction.confidence),
        "cloud": lambda: point_cloud_fields(prepared.geometry.points(outputs.depth), prepared.left, "rgb"),
        "serialisation": lambda: [factory.serialize(msg) for msg in (
            factory.disparity(header, outputs.disparity), factory.image(header, float_image_fields(outputs.depth)),
            factory.image(header, float_image_fields(outputs.confidence)),
            factory.point_cloud(header, outputs.points))],
    }
    height, width = prepared.size
    print(f"  {width}x{height}, one frame's stages (predict(), all of the first four: {model_ms:.0f} ms):")
    total = 0.0
    for name, stage in stages.items():
        stage()
        ms = statistics.median(_timed_ms(stage) for _ in range(repeats))
        total += ms if name not in INSIDE_PREDICT else 0.0
        print(f"    {name:18} {ms:7.2f} ms  {100 * ms / model_ms:5.1f} %")
    print(f"    {'outside predict()':18} {total:7.2f} ms  {100 * total / model_ms:5.1f} %")


def _first_frame(bag: pathlib.Path) -> StereoFrame:
    with bag_reader(bag) as reader:
        roles = {"/stereo/left/image_rect": "left_image", "/stereo/right/image_rect": "right_image",
                 "/stereo/left/camera_info": "left_info", "/stereo/right/camera_info": "right_info"}
        first = {}
        for connection, _, raw in reader.messages():
            role = roles.get(connection.topic)
            if role and role not in first:
                first[role] = reader.deserialize(raw, connection.msgtype)
    return StereoFrame(stamp_ns=0, **first)


def _predict_stages(predictor: StereoPredictor, prepared) -> dict:
    """What predict_batch does, stage by stage (INSIDE_PREDICT), as callables to time."""
    height, width = prepared.size

    def network_input():
        batch = pad_to_multiple(torch.stack([image_to_tensor(prepared.left), image_to_tensor(prepared.right)]),
                                predictor.config.downsample_factor)
        return input_transform(batch, dtype=predictor._dtype, channels_last=predictor._channels_last).chunk(2)

    inputs = network_input()

    def network_output():
        with torch.inference_mode():
            return predictor._forward(*inputs)

    forward = network_output()
    return {
        "normalisation": network_input,
        "network forward": network_output,
        "calibration": lambda: None if predictor.calibration is None else predictor.calibration.apply(
            forward["confidence"]),
        "copy back": lambda: [t[:, 0, :height, :width].float().cpu().numpy()
                              for t in (forward["disparity"], forward["confidence"])],
    }

