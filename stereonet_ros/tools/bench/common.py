"""What the benchmarks share: the bundled pair at any size, and the model-only timing they
compare the end-to-end figures with."""

from __future__ import annotations

import statistics
import time

import cv2
import numpy as np

from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.pipeline.parameters import SPECS


def add_node_defaults(parser) -> None:
    """--k, --refinement-levels and --precision with the node's own defaults (the parameter
    table's), so a bare benchmark run measures what the node serves."""
    parser.add_argument("--k", type=int, default=SPECS["k"].default)
    parser.add_argument("--refinement-levels", type=int, default=SPECS["refinement_levels"].default)
    parser.add_argument("--precision", default=SPECS["precision"].default)


def scaled_sample(width: int, height: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """The bundled pair resized to width x height (area filter) and its calibration scaled to it:
    fx, fy, cx_left, cx_right, cy in pixels, baseline in metres."""
    sample = load_sample_pair()
    scale = width / sample.left.shape[1]
    left, right = (cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
                   for image in (sample.left, sample.right))
    return left, right, {"fx": sample.fx * scale, "fy": sample.fx * scale, "cx_left": sample.cx_left * scale,
                         "cx_right": sample.cx_right * scale, "cy": sample.cy * scale, "baseline": sample.baseline}


STAGES = ("matcher", "network", "wait", "fusion")  # core/guide.py: StageSeconds


def guide_frame_ms(predictor: StereoPredictor, left: np.ndarray, right: np.ndarray, *, input_scale: float = 1.0,
                   repeats: int = 5, matcher_scale: float = 0.0) -> dict[str, float]:
    """The frame's work (StereoPipeline.infer) without and with the guide, in this process on the
    same pair, alternating so that both see the same machine, after one warm-up call each: medians
    in ms of the frame (``none``, ``sgbm``) and of the guided frame's stages (core/guide.py:
    StageSeconds: ``matcher`` on its own thread, ``network``, ``wait`` for the matcher after it,
    ``fusion``; network + wait + fusion is the guided frame but for the hand-over), and
    ``pipelined``: the frame time a pipeline that matches frame N+1 while the network runs frame
    N would hold, max(matcher, network + fusion)."""
    from stereonet_ros.pipeline.frame import PreparedFrame, StereoPipeline
    pipeline = StereoPipeline(predictor, matcher_scale=matcher_scale)
    prepared = [PreparedFrame(frame=None, left=left, right=right, color_order="rgb", geometry=None,
                              calibration_error=None)]
    times: dict[str, list[float]] = {name: [] for name in ("none", "sgbm", *STAGES, "pipelined")}
    for index in range(repeats + 1):
        for guide in ("none", "sgbm"):
            pipeline.guide = guide
            _, seconds = pipeline.infer(prepared, input_scale=input_scale)
            if index:
                times[guide].append(seconds)
                if guide == "sgbm":
                    stages = pipeline.stages
                    for name in STAGES:
                        times[name].append(getattr(stages, name))
                    times["pipelined"].append(max(stages.matcher, stages.network + stages.fusion))
    return {name: statistics.median(values) * 1e3 for name, values in times.items()}


def model_only_ms(predictor: StereoPredictor, left: np.ndarray, right: np.ndarray, *, repeats: int = 5) -> float:
    """Median ms of predictor.predict on one pair, after one warm-up call (allocation, compilation)."""
    predictor.predict(left, right)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        predictor.predict(left, right)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3
