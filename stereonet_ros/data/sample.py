"""The sample stereo pair bundled with the package (an OAK-D Lite capture, MIT licence)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import cv2
import numpy as np

SAMPLE_DIR = pathlib.Path(__file__).resolve().parents[1] / "sample_data"


@dataclasses.dataclass
class SamplePair:
    """left, right: (H, W) uint8 rectified grey images; fx in pixels, baseline in metres."""

    left: np.ndarray
    right: np.ndarray
    fx: float
    cx_left: float
    cx_right: float
    cy: float
    baseline: float
    name: str


def load_calibration(path: pathlib.Path) -> dict:
    """A calibration JSON in the OAK-D "stereodemo" format (fx, cx0, cx1, cy, baseline_meters,
    optional fy) -> fx, fy, cx_left, cx_right, cy (pixels), baseline (metres). ValueError if bad."""
    try:
        values = json.loads(path.read_text())
        calibration = {"fx": float(values["fx"]), "fy": float(values.get("fy", values["fx"])),
                       "cx_left": float(values["cx0"]), "cx_right": float(values.get("cx1", values["cx0"])),
                       "cy": float(values["cy"]), "baseline": float(values["baseline_meters"])}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"calibration {path} unreadable or incomplete (need fx, cx0, cy, baseline_meters): "
                         f"{error}") from error
    if calibration["baseline"] <= 0 or calibration["fx"] <= 0:
        raise ValueError(f"calibration {path}: fx and baseline_meters must be positive")
    return calibration


def load_sample_pair(name: str = "bedroom_chair") -> SamplePair:
    calibration = load_calibration(SAMPLE_DIR / "oakd_lite_calibration.json")
    images = []
    for side in ("left", "right"):
        path = SAMPLE_DIR / f"{name}_{side}.png"
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise FileNotFoundError(f"sample image missing or unreadable: {path}")
        images.append(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    return SamplePair(left=images[0], right=images[1], fx=calibration["fx"], cx_left=calibration["cx_left"],
                      cx_right=calibration["cx_right"], cy=calibration["cy"], baseline=calibration["baseline"],
                      name=name)
