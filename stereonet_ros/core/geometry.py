"""Rectified stereo geometry: focal length, baseline, principal-point offset, disparity -> depth.

Works on plain numbers and arrays; the node and the replay build it from CameraInfo fields.
"""

from __future__ import annotations

import dataclasses

import numpy as np


class CameraInfoError(ValueError):
    """Calibration that cannot give metric depth (zero baseline, unrectified, inconsistent...)."""


@dataclasses.dataclass(frozen=True)
class StereoGeometry:
    """fx: focal length in pixels (rectified, both views). baseline: metres, positive.
    cx_offset: cx_left - cx_right in pixels (non-zero for verged principal points), so that the
    disparity of a point at depth Z is d = fx * baseline / Z = (x_l - x_r) - cx_offset.
    fy, cx, cy: the left (reference) camera's, pixels, for points in its optical frame (0 = not
    known: points() refuses)."""

    fx: float
    baseline: float
    cx_offset: float = 0.0
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.fx) or self.fx <= 0:
            raise CameraInfoError(f"focal length must be positive and finite, got fx={self.fx}")
        if not np.isfinite(self.baseline) or self.baseline <= 0:
            raise CameraInfoError(f"baseline must be positive and finite, got {self.baseline} m "
                                  f"(is the right camera's P[0,3] = -fx*T set and negative?)")

    @classmethod
    def from_projections(cls, p_left, p_right) -> StereoGeometry:
        """From the rectified 3x4 projection matrices (row-major 12 values or 3x4 arrays).

        T = -P_right[0,3] / P_right[0,0] (sensor_msgs/CameraInfo: P_right[0,3] = -fx * T).
        """
        left = np.asarray(p_left, dtype=np.float64).reshape(3, 4)
        right = np.asarray(p_right, dtype=np.float64).reshape(3, 4)
        fx = right[0, 0]
        if fx <= 0 or left[0, 0] <= 0:
            raise CameraInfoError(f"projection matrices have non-positive fx (left {left[0, 0]}, right {fx}); "
                                  "is CameraInfo.p filled?")
        if not np.isclose(left[0, 0], fx, rtol=1e-3):
            raise CameraInfoError(f"left and right fx differ ({left[0, 0]} vs {fx}): not a rectified pair")
        baseline = -right[0, 3] / fx
        return cls(fx=float(fx), baseline=float(baseline), cx_offset=float(left[0, 2] - right[0, 2]),
                   fy=float(left[1, 1]), cx=float(left[0, 2]), cy=float(left[1, 2]))

    def points(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth in metres (NaN = none) -> (H, W, 3) float32 X, Y, Z in the left optical
        frame (x right, y down, z forward): X = (u - cx) Z / fx, Y = (v - cy) Z / fy, NaN where
        the depth is NaN. One vectorised pass."""
        if not self.fy > 0:
            raise CameraInfoError("no fy for the left camera: points need the left projection matrix")
        depth = np.asarray(depth, dtype=np.float32)
        height, width = depth.shape
        u = (np.arange(width, dtype=np.float32) - np.float32(self.cx)) / np.float32(self.fx)
        v = (np.arange(height, dtype=np.float32) - np.float32(self.cy)) / np.float32(self.fy)
        points = np.empty((height, width, 3), dtype=np.float32)
        np.multiply(depth, u[None, :], out=points[..., 0])
        np.multiply(depth, v[:, None], out=points[..., 1])
        points[..., 2] = depth
        return points

    def disparity_to_depth(self, disparity: np.ndarray, *, min_depth: float = 0.0,
                           max_depth: float = 0.0) -> np.ndarray:
        """(H, W) disparity in pixels (already corrected by cx_offset) -> (H, W) float32 depth in
        metres, Z = fx * T / d; NaN where d <= 0 or non-finite, or outside [min_depth, max_depth]
        (a bound of 0 means none), following REP 118."""
        disparity = np.asarray(disparity, dtype=np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(self.fx * self.baseline) / disparity
        invalid = ~(disparity > 0) | ~np.isfinite(depth)
        if min_depth > 0:
            invalid |= depth < min_depth
        if max_depth > 0:
            invalid |= depth > max_depth
        depth[invalid] = np.nan
        return depth
