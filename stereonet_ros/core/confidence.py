"""Calibrated confidence: the cost volume's softmax mass mapped to the probability that the
disparity is right (within ``error_px`` of the truth), so that a threshold means a probability.

The network's own confidence (soft_argmin: the softmax mass within one candidate, 2^K px, of the
chosen disparity) ranks errors but saturates: most pixels of a scene read above 0.999 while one in
ten of them is off by more than 2 px. A checkpoint may carry a monotone mapping fitted on labelled
training pairs (training/calibration.py), applied here on the score -log10(1 - mass + 1e-6), which
spreads the saturated end over 0..6. Checkpoints without one give the raw mass, as before.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import torch

METADATA_KEY = "confidence_calibration"
# A second map, for the pixels the network decides under the guide (core/fusion.py): from the
# network's calibrated confidence to the probability that the served disparity there is within
# error_px (issue 48: the first map, fitted on every pixel, is off by a tenth on that class).
DECIDED_METADATA_KEY = "decided_confidence_calibration"
SATURATION = 1e-6  # the score's floor: masses closer to 1 than this are one score (6)


def calibration_score(mass: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """-log10(1 - mass + 1e-6) for softmax masses in 0..1: 0 (no mass) to 6 (all of it)."""
    if isinstance(mass, torch.Tensor):
        return -torch.log10((1.0 - mass.float()).clamp_min(0.0) + SATURATION)
    return -np.log10(np.clip(1.0 - np.asarray(mass, np.float64), 0.0, None) + SATURATION)


@dataclasses.dataclass(frozen=True)
class ConfidenceCalibration:
    """A non-decreasing piecewise-linear map from score (strictly increasing knots) to the
    probability that the error is at most ``error_px``; constant beyond the first and last knot."""

    scores: tuple[float, ...]
    probabilities: tuple[float, ...]
    error_px: float = 2.0
    fitted_on: str = ""

    def __post_init__(self) -> None:
        if len(self.scores) < 2 or len(self.scores) != len(self.probabilities):
            raise ValueError(f"confidence calibration needs at least two knots and one probability per knot "
                             f"(got {len(self.scores)} scores, {len(self.probabilities)} probabilities)")
        if any(not math.isfinite(v) for v in (*self.scores, *self.probabilities)):
            raise ValueError("confidence calibration has a non-finite knot")
        if any(b <= a for a, b in zip(self.scores, self.scores[1:])):
            raise ValueError("confidence calibration scores must increase strictly")
        if any(b < a for a, b in zip(self.probabilities, self.probabilities[1:])):
            raise ValueError("confidence calibration probabilities must not decrease (the map is monotone)")
        if not (0.0 <= self.probabilities[0] and self.probabilities[-1] <= 1.0):
            raise ValueError("confidence calibration probabilities must lie in 0..1")

    @classmethod
    def from_metadata(cls, metadata: dict, key: str = METADATA_KEY) -> ConfidenceCalibration | None:
        """The calibration a checkpoint's metadata carries under ``key``, None if it has none;
        ValueError if it is malformed."""
        entry = metadata.get(key)
        if entry is None:
            return None
        try:
            return cls(scores=tuple(float(v) for v in entry["scores"]),
                       probabilities=tuple(float(v) for v in entry["probabilities"]),
                       error_px=float(entry.get("error_px", 2.0)), fitted_on=str(entry.get("fitted_on", "")))
        except (KeyError, TypeError) as error:
            raise ValueError(f"checkpoint metadata '{key}' is malformed: {error!r}") from error

    def to_metadata(self, key: str = METADATA_KEY) -> dict:
        source = "softmax mass within one candidate" if key == METADATA_KEY else "calibrated confidence"
        return {key: {"scores": list(self.scores), "probabilities": list(self.probabilities),
                      "error_px": self.error_px, "fitted_on": self.fitted_on,
                      "score": f"-log10(1 - {source} + 1e-6)"}}

    def apply_to_probabilities(self, confidence: torch.Tensor, *, size: int = 4096) -> torch.Tensor:
        """apply() for inputs that are already probabilities in 0..1 (the second map's inputs),
        through a lookup table of ``size`` entries over 0..1 (each input rounded to the nearest
        entry: at most 1 / (2 * (size - 1)) away; the shipped map then within 2.2e-3 of apply, 3e-5
        on average), at a fifth of apply's cost on a whole frame."""
        table = _lookup_table(self, size, confidence.device)
        index = (confidence * (size - 1)).round_().clamp_(0, size - 1).long()
        return table[index]

    def apply(self, mass: torch.Tensor) -> torch.Tensor:
        """Softmax masses (any shape, any device) -> probabilities of the same shape, float32."""
        score = calibration_score(mass)
        knots = torch.tensor(self.scores, dtype=torch.float32, device=score.device)
        values = torch.tensor(self.probabilities, dtype=torch.float32, device=score.device)
        upper = torch.bucketize(score, knots).clamp(1, len(knots) - 1)
        low, high = knots[upper - 1], knots[upper]
        weight = ((score - low) / (high - low)).clamp(0.0, 1.0)
        return values[upper - 1] + weight * (values[upper] - values[upper - 1])


@functools.lru_cache(maxsize=8)
def _lookup_table(calibration: ConfidenceCalibration, size: int, device: torch.device) -> torch.Tensor:
    """calibration.apply over ``size`` evenly spaced probabilities 0..1, on ``device`` (one per map and device)."""
    return calibration.apply(torch.linspace(0.0, 1.0, size, device=device))
