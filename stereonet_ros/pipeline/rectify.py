"""Raw camera input: undistortion and stereo rectification before the network, and a check that
tells from the images whether input called rectified really is.

Most stereo cameras publish ``image_raw`` with a calibrated CameraInfo (distortion D, rectification
R, projection P). ``Rectifier`` builds OpenCV's undistort-rectify maps once per calibration (from
K, D, R and the rectified P of each camera; ``plumb_bob`` and ``rational_polynomial`` through
``cv2.initUndistortRectifyMap``, ``equidistant`` through ``cv2.fisheye.initUndistortRectifyMap``)
and remaps each pair; a new calibration (a driver restart) builds them again. The rectified
images are in the frame of P, so their calibration is P with no distortion and R = I
(``rectified_info``); depth, points and the depth CameraInfo follow it.

``RectificationCheck`` looks at a few early pairs of input that is supposed to be rectified: ORB
features matched between left and right with a ratio test; in a rectified pair a match stays on
its row, so a median vertical offset over 1 px means the input is not rectified. The CameraInfo
cannot tell (``image_rect`` comes with the raw camera's CameraInfo, whose D and R describe the
raw image): the images can.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np

from stereonet_ros.core.geometry import CameraInfoError
from stereonet_ros.pipeline.messages import camera_matrix, check_rectified_projections

PINHOLE_MODELS = ("plumb_bob", "rational_polynomial")
FISHEYE_MODEL = "equidistant"


@dataclasses.dataclass(frozen=True)
class RectifiedInfo:
    """The CameraInfo fields of a rectified image (what stereo_geometry and the depth CameraInfo
    read): no distortion, R = I, K = P[:3, :3]; sizes and P as calibrated."""

    width: int
    height: int
    k: tuple
    d: tuple
    r: tuple
    p: tuple
    distortion_model: str = "plumb_bob"


def rectified_info(info: Any) -> RectifiedInfo:
    p = camera_matrix(info.p, 3, 4, "p")
    return RectifiedInfo(width=int(info.width), height=int(info.height), k=tuple(p[:, :3].reshape(-1)), d=(),
                         r=tuple(np.eye(3).reshape(-1)), p=tuple(p.reshape(-1)))


def _calibration_key(info: Any) -> tuple:
    return (int(info.width), int(info.height), str(info.distortion_model), tuple(np.asarray(info.k, float).tolist()),
            tuple(np.asarray(info.d, float).tolist()), tuple(np.asarray(info.r, float).tolist()),
            tuple(np.asarray(info.p, float).tolist()))


def undistort_rectify_maps(info: Any, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's fixed-point remap tables (CV_16SC2 + CV_16UC1) taking a raw image of this camera
    to its rectified image; image_size (height, width). Raises CameraInfoError naming the field."""
    height, width = image_size
    if (int(info.height), int(info.width)) not in ((height, width), (0, 0)):
        raise CameraInfoError(f"CameraInfo is {info.width}x{info.height} but the raw image is {width}x{height}")
    k = camera_matrix(info.k, 3, 3, "k")
    r = camera_matrix(info.r, 3, 3, "r")
    p = camera_matrix(info.p, 3, 4, "p")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise CameraInfoError(f"CameraInfo.k has no focal length ({k[0, 0]}, {k[1, 1]}): the camera is not calibrated")
    if not np.isfinite(r).all() or not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
        raise CameraInfoError(f"CameraInfo.r is not a rotation: {r.reshape(-1).tolist()}")
    distortion = np.asarray(info.d, dtype=np.float64)
    model = str(info.distortion_model) or "plumb_bob"
    if model == FISHEYE_MODEL:
        if distortion.size != 4:
            raise CameraInfoError(f"CameraInfo.d has {distortion.size} values; the equidistant model takes 4")
        return cv2.fisheye.initUndistortRectifyMap(k, distortion, r, p[:, :3], (width, height), cv2.CV_16SC2)
    if model not in PINHOLE_MODELS:
        raise CameraInfoError(f"CameraInfo.distortion_model '{model}' is not supported (plumb_bob, "
                              "rational_polynomial, equidistant)")
    if distortion.size not in (0, 4, 5, 8, 12, 14):
        raise CameraInfoError(f"CameraInfo.d has {distortion.size} values, not a {model} distortion")
    return cv2.initUndistortRectifyMap(k, distortion, r, p[:, :3], (width, height), cv2.CV_16SC2)


class Rectifier:
    """Raw pair -> rectified pair, with the maps built once per calibration (``builds`` counts)."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._maps: list | None = None
        self.builds = 0

    def rectify(self, left: np.ndarray, right: np.ndarray, left_info: Any, right_info: Any
                ) -> tuple[np.ndarray, np.ndarray]:
        """left, right: raw (H, W) or (H, W, C) images -> rectified, same size and type (bilinear).
        Raises CameraInfoError for a calibration that cannot rectify this pair."""
        if left_info is None or right_info is None:
            raise CameraInfoError("no CameraInfo yet: raw images cannot be rectified without the calibration")
        key = (_calibration_key(left_info), _calibration_key(right_info), left.shape[:2])
        if key != self._key:
            check_rectified_projections(camera_matrix(left_info.p, 3, 4, "p"), camera_matrix(right_info.p, 3, 4, "p"))
            self._maps = [undistort_rectify_maps(info, image.shape[:2])
                          for info, image in ((left_info, left), (right_info, right))]
            self._key = key
            self.builds += 1
        return tuple(cv2.remap(image, *maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                     for image, maps in zip((left, right), self._maps))


def median_vertical_offset(left: np.ndarray, right: np.ndarray, *, features: int = 1500,
                           ratio: float = 0.75) -> tuple[float | None, int]:
    """Median |y_left - y_right| in pixels of ORB matches that pass Lowe's ratio test, and their
    number (None when fewer than 20: too little texture to judge)."""
    grey = [cv2.cvtColor(view, cv2.COLOR_RGB2GRAY) if view.ndim == 3 else view for view in (left, right)]
    grey = [view if view.dtype == np.uint8 else cv2.normalize(view, None, 0, 255, cv2.NORM_MINMAX, cv2.CV_8U)
            for view in grey]
    orb = cv2.ORB_create(nfeatures=features)
    (points_left, descriptors_left), (points_right, descriptors_right) = (orb.detectAndCompute(view, None)
                                                                          for view in grey)
    if descriptors_left is None or descriptors_right is None or len(points_right) < 2:
        return None, 0
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(descriptors_left, descriptors_right, k=2)
    good = [first for first, second in (p for p in pairs if len(p) == 2) if first.distance < ratio * second.distance]
    if len(good) < 20:
        return None, len(good)
    offsets = [abs(points_left[m.queryIdx].pt[1] - points_right[m.trainIdx].pt[1]) for m in good]
    return float(np.median(offsets)), len(good)


class RectificationCheck:
    """Judges the first pairs of input that should be rectified (``pairs`` with enough matches):
    ``verdict`` is None until then, else the median vertical offset in px; ``not_rectified`` once
    it is over ``threshold_px``. Afterwards it costs nothing."""

    def __init__(self, *, pairs: int = 3, threshold_px: float = 1.0, max_tries: int = 10) -> None:
        self.pairs_wanted, self.threshold_px, self.max_tries = pairs, threshold_px, max_tries
        self.offsets: list[float] = []
        self.tries = 0
        self.verdict: float | None = None

    @property
    def done(self) -> bool:
        return self.verdict is not None or self.tries >= self.max_tries

    @property
    def not_rectified(self) -> bool:
        return self.verdict is not None and self.verdict > self.threshold_px

    def offer(self, left: np.ndarray, right: np.ndarray) -> bool:
        """Look at one pair while undecided; returns True when this pair decided the verdict."""
        if self.done:
            return False
        self.tries += 1
        offset, _ = median_vertical_offset(left, right)
        if offset is not None:
            self.offsets.append(offset)
        if len(self.offsets) >= self.pairs_wanted:
            self.verdict = float(np.median(self.offsets))
            return True
        return False

    def message(self, parameter_hint: str) -> str:
        return (f"the input does not look rectified: matched features between left and right are "
                f"{self.verdict:.1f} px apart vertically (median of {len(self.offsets)} pairs; rectified pairs "
                f"stay under {self.threshold_px:g} px). Depth from it is wrong. {parameter_hint}")
