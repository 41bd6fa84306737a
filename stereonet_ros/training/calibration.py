"""Fitting the confidence calibration (core/confidence.py) and checking it: how well confidence
ranks errors and whether its values are the probabilities they claim to be.

The fit: on labelled pairs (the training pairs, never the development set), every ground-truth
pixel's raw score and whether the network's disparity is within ``error_px`` of the truth; the
scores are cut into equally populated bins, and isotonic regression (scipy) on the bins' hit rates
gives the non-decreasing knots that the checkpoint then carries. The second map (issue 48) is
fitted the same way on the pixels the network decides under the default guide, from its
calibrated confidence to whether the served disparity there is within ``error_px``
(collect_decided).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np
import torch

from stereonet_ros.core import fusion
from stereonet_ros.core.confidence import ConfidenceCalibration, calibration_score
from stereonet_ros.core.guide import Guide
from stereonet_ros.core.loss import valid_ground_truth
from stereonet_ros.core.predictor import Prediction, StereoPredictor
from stereonet_ros.data.readers import StereoSample


@dataclasses.dataclass
class ConfidencePixels:
    """Ground-truth pixels of several scenes: confidence as the predictor gives it (0..1) and the
    disparity's absolute error (px)."""

    confidence: np.ndarray
    error: np.ndarray


def collect(predictor: StereoPredictor, samples: Iterable[StereoSample], *, raw: bool = False,
            pixels_per_scene: int = 200_000, seed: int = 0) -> ConfidencePixels:
    """Confidence and error at (up to ``pixels_per_scene``, drawn at random) ground-truth pixels of
    each scene, so that large scenes do not drown small ones. ``raw``: the uncalibrated mass."""
    rng = np.random.default_rng(seed)
    calibration, scenes = predictor.calibration, []
    if raw:
        predictor.calibration = None
    try:
        for sample in samples:
            output = predictor.predict(sample.left, sample.right)
            scenes.append(scene_pixels(output, sample, max_disparity=predictor.config.max_disparity, rng=rng,
                                       pixels_per_scene=pixels_per_scene))
    finally:
        predictor.calibration = calibration
    return merge(scenes)


def collect_decided(predictor: StereoPredictor, samples: Iterable[StereoSample], *,
                    pixels_per_scene: int = 200_000, seed: int = 0) -> ConfidencePixels:
    """Under the default guide, where the network decides (core/fusion.py: network_decided): the
    network's calibrated confidence and the served disparity's error (snap included), at up to
    ``pixels_per_scene`` ground-truth pixels of each scene: what the second map is fitted on."""
    rng, guide, scenes = np.random.default_rng(seed), Guide(predictor), []
    for sample in samples:
        hints = torch.from_numpy(guide.hints(sample.left, sample.right)[0])[None]
        output = predictor.predict(sample.left, sample.right)
        served, _ = fusion.fuse(torch.from_numpy(output.disparity)[None], torch.from_numpy(output.confidence)[None],
                                hints)
        decided = fusion.network_decided(hints)[0].numpy()
        own = Prediction(disparity=np.where(decided, served[0].numpy(), np.nan), confidence=output.confidence)
        scenes.append(scene_pixels(own, sample, max_disparity=predictor.config.max_disparity, rng=rng,
                                   pixels_per_scene=pixels_per_scene))
    return merge(scenes)


def scene_pixels(output: Prediction, sample: StereoSample, *, max_disparity: float, rng: np.random.Generator,
                 pixels_per_scene: int = 200_000) -> ConfidencePixels:
    """One scene's ground-truth pixels (up to ``pixels_per_scene`` drawn at random) of a prediction."""
    valid = valid_ground_truth(sample.disparity, max_disparity) & np.isfinite(output.disparity)
    index = np.flatnonzero(valid)
    if index.size > pixels_per_scene:
        index = rng.choice(index, pixels_per_scene, replace=False)
    return ConfidencePixels(confidence=output.confidence.ravel()[index],
                            error=np.abs(output.disparity - sample.disparity).ravel()[index])


def merge(scenes: list[ConfidencePixels]) -> ConfidencePixels:
    if not scenes or not sum(scene.error.size for scene in scenes):
        raise ValueError("no labelled pixels to measure confidence on")
    return ConfidencePixels(confidence=np.concatenate([scene.confidence for scene in scenes]),
                            error=np.concatenate([scene.error for scene in scenes]))


def fit(pixels: ConfidencePixels, *, error_px: float = 2.0, bins: int = 48,
        fitted_on: str = "") -> ConfidenceCalibration:
    """The monotone map from raw mass (``pixels.confidence`` must be raw) to P(error <= error_px)."""
    score = calibration_score(pixels.confidence)
    hit = (pixels.error <= error_px).astype(np.float64)
    order = np.argsort(score, kind="stable")
    score, hit = score[order], hit[order]
    groups = [group for group in np.array_split(np.arange(score.size), bins) if group.size]
    centres = np.array([score[group].mean() for group in groups])
    rates = np.array([hit[group].mean() for group in groups])
    counts = np.array([group.size for group in groups], dtype=np.float64)
    # Bins whose scores coincide (the saturated end) are merged: the knots must increase strictly.
    keep = np.concatenate([[True], np.diff(centres) > 1e-9])
    merged = np.cumsum(keep) - 1
    weights = np.bincount(merged, counts)
    centres = np.bincount(merged, centres * counts) / weights
    rates = np.bincount(merged, rates * counts) / weights
    # Here, not at the top: scipy is the 'train' extra, and evaluating needs no fit.
    from scipy.optimize import isotonic_regression  # noqa: PLC0415

    fitted = isotonic_regression(rates, weights=weights, increasing=True).x
    if centres.size == 1:  # one distinct score: a flat map
        centres, fitted = np.array([centres[0], centres[0] + 1.0]), np.repeat(fitted, 2)
    return ConfidenceCalibration(scores=tuple(float(v) for v in centres),
                                 probabilities=tuple(float(np.clip(v, 0.0, 1.0)) for v in fitted),
                                 error_px=error_px, fitted_on=fitted_on)


@dataclasses.dataclass
class ConfidenceReport:
    """How confidence relates to errors on some scenes: per decile of confidence its range, the
    mean confidence, the observed share within ``error_px`` and bad-2; the area under the ROC curve
    of confidence against bad-``error_px`` (0.5: confidence says nothing; 1: it ranks perfectly);
    the expected calibration error (the pixel-weighted mean |claimed - observed| over the deciles)."""

    deciles: list[dict]
    auroc: float
    calibration_error: float
    error_px: float


def report(pixels: ConfidencePixels, *, error_px: float = 2.0) -> ConfidenceReport:
    """The ranking and calibration figures of ``pixels`` (see ConfidenceReport)."""
    confidence, good = pixels.confidence.astype(np.float64), pixels.error <= error_px
    order = np.argsort(confidence, kind="stable")
    rows, gap = [], 0.0
    for group in np.array_split(order, 10):
        if not group.size:
            continue
        observed = float(good[group].mean())
        claimed = float(confidence[group].mean())
        gap += abs(claimed - observed) * group.size
        rows.append({"low": float(confidence[group[0]]), "high": float(confidence[group[-1]]),
                     "mean_confidence": claimed, "within_px": observed, "bad_pct": 100.0 * (1.0 - observed),
                     "pixels": int(group.size)})
    return ConfidenceReport(deciles=rows, auroc=_auroc(confidence, ~good), calibration_error=gap / confidence.size,
                            error_px=error_px)


def _auroc(score: np.ndarray, bad: np.ndarray) -> float:
    """P(a good pixel's score > a bad pixel's), ties counted half (the Mann-Whitney statistic)."""
    bads, goods = int(bad.sum()), int((~bad).sum())
    if not bads or not goods:
        return float("nan")
    _, inverse, counts = np.unique(score, return_inverse=True, return_counts=True)
    ranks = (np.cumsum(counts) - (counts - 1) / 2.0)[inverse]  # average rank of ties, from 1
    return float((ranks[~bad].sum() - goods * (goods + 1) / 2.0) / (goods * bads))
