"""Colourised disparity and confidence images for people to look at (PNG output of the tools)."""

from __future__ import annotations

import cv2
import numpy as np


def colorize_disparity(disparity: np.ndarray, *, max_disparity: float | None = None) -> np.ndarray:
    """(H, W) float disparity in pixels -> (H, W, 3) uint8 BGR (turbo colour map, near = warm).

    Scaled to 0..max_disparity, or to the 99th percentile of finite values when not given, so a
    few outliers do not wash out the picture. Non-finite pixels are black.
    """
    finite = np.isfinite(disparity)
    if max_disparity is None:
        max_disparity = float(np.percentile(disparity[finite], 99)) if finite.any() else 1.0
    scale = 255.0 / max(max_disparity, 1e-6)
    levels = np.clip(np.where(finite, disparity, 0.0) * scale, 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)
    colour[~finite] = 0
    return colour


def colorize_confidence(confidence: np.ndarray) -> np.ndarray:
    """(H, W) confidence in 0..1 -> (H, W, 3) uint8 BGR grey ramp (white = confident)."""
    grey = np.clip(np.nan_to_num(confidence) * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def side_by_side(*images_bgr: np.ndarray) -> np.ndarray:
    """Concatenate same-height images horizontally (grey ones converted to BGR)."""
    return np.hstack([cv2.cvtColor(i, cv2.COLOR_GRAY2BGR) if i.ndim == 2 else i for i in images_bgr])


def beside_sgbm(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, confidence: np.ndarray, *,
                max_disparity: int, network: np.ndarray | None = None) -> np.ndarray:
    """The demo's picture of one pair: left | the served disparity | (with ``network``, the network
    alone's, when the served one is guided) | OpenCV SGBM's on the same colour scale, holes black |
    the served confidence. left, right: (H, W) or (H, W, 3) uint8 views; disparity, network (px),
    confidence (0..1): (H, W) float32. Returns (H, 4 W or 5 W, 3) uint8 BGR."""
    from stereonet_ros.training.baselines import sgbm_matcher
    sgbm = sgbm_matcher(max_disparity).compute(left, right).astype(np.float32) / 16.0
    scale = float(np.percentile(disparity, 99))
    alone = () if network is None else (colorize_disparity(network, max_disparity=scale),)
    return side_by_side(left, colorize_disparity(disparity, max_disparity=scale), *alone,
                        colorize_disparity(np.where(sgbm > 0, sgbm, np.nan), max_disparity=scale),
                        colorize_confidence(confidence))


def picture_of(predictor, left: np.ndarray, right: np.ndarray, *, guide: str):
    """(picture, served prediction) of one pair as the node serves it with ``guide``: beside_sgbm
    with the guided output, the network alone and SGBM when the guide is on."""
    from stereonet_ros.core.guide import Guide
    network = predictor.predict(left, right)
    served = Guide(predictor).predict_batch([left], [right])[0] if guide == "sgbm" else network
    picture = beside_sgbm(left, right, served.disparity, served.confidence,
                          max_disparity=predictor.config.max_disparity,
                          network=network.disparity if guide == "sgbm" else None)
    return picture, served
