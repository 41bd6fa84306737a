"""The sample stereo pair bundled with the package (an OAK-D Lite capture, MIT licence)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import cv2
import numpy as np

SAMPLE_DIR = pathlib.Path(__file__).resolve().parent / "sample_data"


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


def load_sample_pair(name: str = "bedroom_chair") -> SamplePair:
    calibration = json.loads((SAMPLE_DIR / "oakd_lite_calibration.json").read_text())
    images = []
    for side in ("left", "right"):
        path = SAMPLE_DIR / f"{name}_{side}.png"
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise FileNotFoundError(f"sample image missing or unreadable: {path}")
        images.append(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    return SamplePair(left=images[0], right=images[1], fx=calibration["fx"], cx_left=calibration["cx0"],
                      cx_right=calibration["cx1"], cy=calibration["cy"], baseline=calibration["baseline_meters"],
                      name=name)
