"""One frame's work, shared by the node and the replay: decode, check, infer, derive outputs.

ROS-free: a StereoFrame holds messages of either library (their fields are the same); the
results are plain arrays and message field values that each adapter wraps in its own classes.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import numpy as np

from stereonet_ros.core.geometry import CameraInfoError, StereoGeometry
from stereonet_ros.core.guide import Guide, StageSeconds
from stereonet_ros.core.matcher import GUIDES
from stereonet_ros.core.predictor import Prediction, StereoPredictor
from stereonet_ros.pipeline.bit_depth import InputBitDepth
from stereonet_ros.pipeline.messages import (
    DisparityFields,
    ImageConversionError,
    PointCloudFields,
    decode_image,
    disparity_fields,
    point_cloud_fields,
    stereo_geometry,
)
from stereonet_ros.pipeline.rectify import RectificationCheck, Rectifier, rectified_info
from stereonet_ros.pipeline.sync import StereoFrame

DEFAULT_DELTA_D = 0.25  # px: the classical subpixel figure; used when a checkpoint measured none


class FrameSkipped(Exception):
    """A frame that cannot be processed. kind: short counter name; side: "left" or "right" when
    one image is at fault (an adapter names its topic), else None; str(): the full reason."""

    def __init__(self, kind: str, message: str, *, side: str | None = None) -> None:
        super().__init__(message)
        self.kind, self.side = kind, side


@dataclasses.dataclass
class PreparedFrame:
    """Decoded inputs. left/right: (H, W) or (H, W, 3) arrays; geometry None when the calibration
    is unusable (calibration_error says why): disparity is then published without scale."""

    frame: StereoFrame
    left: np.ndarray
    right: np.ndarray
    color_order: str
    geometry: StereoGeometry | None
    calibration_error: str | None
    rectified_infos: tuple | None = None  # (left, right) RectifiedInfo when the pair was rectified here

    @property
    def size(self) -> tuple[int, int]:
        return self.left.shape[:2]


@dataclasses.dataclass
class FrameOutputs:
    """disparity: DisparityImage fields; depth: (H, W) float32 metres with NaN, or None when the
    calibration is unusable or not asked for; confidence: (H, W) float32 in 0..1, never masked;
    points: the organised cloud, or None when not asked for or without calibration."""

    disparity: DisparityFields
    depth: np.ndarray | None
    confidence: np.ndarray
    points: PointCloudFields | None = None


class StereoPipeline:
    """One frame's work for a predictor. ``guide`` ("none" or "sgbm", core/matcher.py: GUIDES)
    may be changed between frames: with "sgbm" the classical matcher's confident pixels guide the
    result (see infer). ``input_bit_depth``: the 16-bit inputs' sensor bits, 0 = auto
    (pipeline/bit_depth.py); prepare brings them to 16-bit full scale."""

    def __init__(self, predictor: StereoPredictor, *, guide: str = "none", matcher_scale: float = 0.0,
                 input_bit_depth: int = 0) -> None:
        self.predictor = predictor
        self.bit_depth = InputBitDepth(input_bit_depth)
        metrics = predictor.metadata.get("metrics")
        measured = metrics.get("subpixel_precision_px") if isinstance(metrics, dict) else None
        self.delta_d = float(measured) if measured else DEFAULT_DELTA_D
        self.guide = guide
        self._guided = Guide(predictor, matcher_scale=matcher_scale)
        self.stages: StageSeconds | None = None  # the last guided infer's stages (None without the guide)

    @classmethod
    def from_params(cls, predictor: StereoPredictor, params: dict) -> StereoPipeline:
        """The pipeline the node and the replay serve with, from the parameter table's values."""
        return cls(predictor, guide=params["guide"], matcher_scale=params["matcher_scale"],
                   input_bit_depth=params["input_bit_depth"])

    @property
    def matcher_scale(self) -> float:
        """The guide's matcher scale (core/guide.py: Guide), changeable between frames."""
        return self._guided.matcher_scale

    @matcher_scale.setter
    def matcher_scale(self, value: float) -> None:
        self._guided.matcher_scale = value

    def warm_up(self, shape: tuple[int, ...], dtype, color_order: str, *, input_scale: float = 1.0) -> None:
        """One frame of zeros of the camera's shape, dtype and colour order through infer, as a
        frame will be served (the guide's hints to a hint-aware network, the input_scale), so a
        compiled network meets its first real frame already compiled."""
        blank = np.zeros(shape, dtype)
        self.infer([PreparedFrame(frame=None, left=blank, right=blank, color_order=color_order, geometry=None,
                                  calibration_error=None)], input_scale=input_scale)

    @property
    def guide(self) -> str:
        return self._guide

    @guide.setter
    def guide(self, value: str) -> None:
        if value not in GUIDES:
            raise ValueError(f"guide must be one of {', '.join(GUIDES)}, got {value!r}")
        self._guide = value

    def prepare(self, frame: StereoFrame, *, rectifier: Rectifier | None = None,
                check: RectificationCheck | None = None) -> PreparedFrame:
        """Decode (sensor_msgs/Image or CompressedImage, see decode_image) and check one frame;
        raises FrameSkipped naming the problem, the side and the stamp. With ``rectifier``, the
        images are raw: they are undistorted and rectified with their CameraInfo first, and the
        geometry is the rectified one. Without, ``check`` (while undecided) looks at the pair to
        tell whether it really is rectified. 16-bit images come out at 16-bit full scale
        (``input_bit_depth``), so the network and the matcher see what an 8-bit camera gives."""
        stamp = frame.stamp_ns
        decoded = []
        for side, msg in (("left", frame.left_image), ("right", frame.right_image)):
            try:
                decoded.append(decode_image(msg))
            except ImageConversionError as error:
                raise FrameSkipped("bad_image", f"frame at stamp {stamp} ns skipped: {side} image: {error}",
                                   side=side) from error
        (left, order), (right, right_order) = decoded
        if left.shape[:2] != right.shape[:2]:
            raise FrameSkipped("size_mismatch", f"frame at stamp {stamp} ns skipped: left is "
                               f"{left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}")
        if left.ndim != right.ndim or order != right_order:
            raise FrameSkipped("encoding_mismatch", f"frame at stamp {stamp} ns skipped: left and right "
                               "encodings differ (grey/colour or RGB/BGR)")
        if min(left.shape[:2]) < self.predictor.minimum_size:
            raise FrameSkipped("too_small", f"frame at stamp {stamp} ns skipped: {left.shape[1]}x{left.shape[0]} is "
                               f"smaller than {self.predictor.minimum_size} pixels")
        left, right = self.bit_depth.normalise(left, right)  # after the checks: a skipped frame sets no scale
        infos = (frame.left_info, frame.right_info)
        if rectifier is not None:
            try:
                left, right = rectifier.rectify(left, right, *infos)
            except CameraInfoError as error:
                raise FrameSkipped("rectification", f"frame at stamp {stamp} ns skipped: raw images cannot be "
                                   f"rectified: {error}") from error
            infos = tuple(rectified_info(info) for info in infos)
        elif check is not None and not check.done:
            check.offer(left, right)
        try:
            geometry, problem = stereo_geometry(*infos, image_size=left.shape[:2]), None
        except CameraInfoError as error:
            geometry = None
            problem = f"CameraInfo at stamp {stamp} ns unusable, disparity without f/T, no depth: {error}"
        return PreparedFrame(frame=frame, left=left, right=right, color_order=order, geometry=geometry,
                             calibration_error=problem, rectified_infos=infos if rectifier is not None else None)

    def match(self, prepared: Sequence[PreparedFrame], *, input_scale: float = 1.0) -> list | None:
        """Start the guide's matcher on frames and return at once (None without the guide): infer
        (matched=...) takes the jobs up. A pipelined caller starts frame N+1's while the network
        runs frame N, so the slower stage, not their sum, sets the rate."""
        if self.guide == "none":
            return None
        return self._guided.match([p.left for p in prepared], [p.right for p in prepared],
                                  color_order=prepared[0].color_order, input_scale=input_scale)

    def infer(self, prepared: Sequence[PreparedFrame], *, input_scale: float = 1.0,
              matched: list | None = None) -> tuple[list[Prediction], float]:
        """Predictions for frames of one size and colour order in one pass, and the seconds taken;
        input_scale < 1 runs the network at that fraction of the resolution (see predict_batch).
        With the guide, the classical matcher's pixels guide them (core/guide.py: Guide), and
        matcher_seconds is the matcher's time, overlapped or not; ``matched``: these frames'
        matcher jobs from match (ignored when the guide was turned off since)."""
        start = time.perf_counter()
        lefts, rights = [p.left for p in prepared], [p.right for p in prepared]
        order = prepared[0].color_order
        if self.guide == "none":
            for job in matched or ():
                job.cancel()
            self.stages = None
            predictions = self.predictor.predict_batch(lefts, rights, color_order=order, input_scale=input_scale)
        else:
            predictions = self._guided.predict_batch(lefts, rights, color_order=order, input_scale=input_scale,
                                                     matched=matched)
            self.stages = self._guided.stages
        return predictions, time.perf_counter() - start

    @property
    def matcher_seconds(self) -> float:
        """The last infer's matcher time (s; 0 without the guide), overlapped or not."""
        return self.stages.matcher if self.stages is not None else 0.0

    @property
    def matcher_failures(self) -> int:
        """Frames the guide's matcher failed on (each served by the network alone) since this
        pipeline was made."""
        return self._guided.matcher_failures

    @property
    def last_matcher_failure(self) -> str:
        """The last matcher failure's type and message ("" if none)."""
        return self._guided.last_failure

    def outputs(self, prepared: PreparedFrame, prediction: Prediction, *, depth: bool = True,
                points: bool = False, min_depth: float = 0.0, max_depth: float = 0.0,
                confidence_threshold: float = 0.0, input_scale: float = 1.0) -> FrameOutputs:
        """The frame's outputs. Pixels whose confidence is below ``confidence_threshold`` are
        invalid in every output (disparity min_disparity - 1, depth and points NaN); the
        confidence image itself is never masked. ``points`` needs depth, so it computes it."""
        geometry = prepared.geometry
        invalid = prediction.confidence < confidence_threshold if confidence_threshold > 0 else None
        depth_image = None
        if (depth or points) and geometry is not None:
            depth_image = geometry.disparity_to_depth(prediction.disparity - geometry.cx_offset,
                                                      min_depth=min_depth, max_depth=max_depth)
            if invalid is not None:
                depth_image[invalid] = np.nan
        fields = disparity_fields(prediction.disparity, geometry=geometry, invalid=invalid,
                                  max_search=float(self.predictor.config.max_disparity) / min(input_scale, 1.0),
                                  delta_d=self.delta_d)
        cloud = None
        if points and depth_image is not None:
            cloud = point_cloud_fields(geometry.points(depth_image), prepared.left, prepared.color_order)
        return FrameOutputs(disparity=fields, depth=depth_image if depth else None, confidence=prediction.confidence,
                            points=cloud)


def batchable(first: PreparedFrame, other: PreparedFrame) -> bool:
    """Frames that can share one forward pass."""
    return first.size == other.size and first.color_order == other.color_order and first.left.ndim == other.left.ndim


