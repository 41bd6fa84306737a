"""Confidence calibration: the map a checkpoint carries, its fit on labelled pixels, the figures
that say whether confidence ranks errors and means a probability, and the predictor applying it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import save_checkpoint
from stereonet_ros.core.confidence import ConfidenceCalibration, calibration_score
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.training import calibration


def test_the_map_interpolates_between_knots_and_is_flat_beyond_them():
    fitted = ConfidenceCalibration(scores=(1.0, 3.0, 5.0), probabilities=(0.2, 0.6, 0.9))
    mass = torch.tensor([0.0, 0.9, 0.99, 0.999, 0.9999, 0.99999, 1.0])
    expected = np.interp(calibration_score(mass.numpy()), [1.0, 3.0, 5.0], [0.2, 0.6, 0.9])
    np.testing.assert_allclose(fitted.apply(mass).numpy(), expected, atol=1e-5)
    assert fitted.apply(torch.tensor([0.0])).item() == pytest.approx(0.2)  # below the first knot
    assert fitted.apply(torch.tensor([1.0])).item() == pytest.approx(0.9)  # score 6, beyond the last


@pytest.mark.parametrize("scores,probabilities,message", [
    ((1.0,), (0.5,), "at least two knots"),
    ((1.0, 1.0), (0.2, 0.3), "increase strictly"),
    ((1.0, 2.0), (0.6, 0.3), "must not decrease"),
    ((1.0, 2.0), (0.5, 1.5), "0..1"),
    ((1.0, float("nan")), (0.2, 0.3), "non-finite"),
])
def test_a_malformed_map_is_refused(scores, probabilities, message):
    with pytest.raises(ValueError, match=message):
        ConfidenceCalibration(scores=scores, probabilities=probabilities)


def test_metadata_round_trip_and_a_damaged_entry():
    fitted = ConfidenceCalibration(scores=(0.5, 4.0), probabilities=(0.1, 0.8), fitted_on="pairs_csv train")
    assert ConfidenceCalibration.from_metadata(fitted.to_metadata()) == fitted
    assert ConfidenceCalibration.from_metadata({}) is None
    with pytest.raises(ValueError, match="malformed"):
        ConfidenceCalibration.from_metadata({"confidence_calibration": {"scores": [1, 2]}})


def synthetic_pixels(count=200_000, seed=0):
    """Masses whose true P(error <= 2 px) is a known increasing function of the score."""
    rng = np.random.default_rng(seed)
    score = rng.uniform(0.0, 6.0, count)
    mass = 1.0 - 10.0 ** (-score) + 1e-6
    truth = 1.0 / (1.0 + np.exp(-(score - 3.0)))
    error = np.where(rng.random(count) < truth, rng.uniform(0, 2, count), rng.uniform(2.1, 20, count))
    return calibration.ConfidencePixels(confidence=np.clip(mass, 0, 1).astype(np.float32), error=error), truth


def test_the_fit_recovers_a_known_probability_and_calibrates():
    pixels, truth = synthetic_pixels()
    fitted = calibration.fit(pixels)
    assert list(fitted.probabilities) == sorted(fitted.probabilities)
    claimed = fitted.apply(torch.from_numpy(pixels.confidence)).numpy()
    assert np.abs(claimed - truth).mean() < 0.03
    raw, calibrated = (calibration.report(calibration.ConfidencePixels(c, pixels.error)) for c in
                       (pixels.confidence, claimed))
    assert calibrated.calibration_error < 0.02 < 0.2 < raw.calibration_error
    assert calibrated.auroc == pytest.approx(raw.auroc, abs=0.01) and calibrated.auroc > 0.75  # ranking kept
    bad = [row["bad_pct"] for row in calibrated.deciles]
    assert bad == sorted(bad, reverse=True) and len(bad) == 10


def test_auroc_is_one_for_a_perfect_ranking_and_a_half_for_none():
    error = np.repeat([0.5, 5.0], 500)
    assert calibration._auroc(-error, error > 2) == 1.0
    assert calibration._auroc(np.ones_like(error), error > 2) == 0.5  # all tied
    assert calibration._auroc(np.random.default_rng(0).random(1000), error > 2) == pytest.approx(0.5, abs=0.05)


def test_the_predictor_applies_the_checkpoints_calibration(tmp_path):
    torch.manual_seed(0)
    model = build_stereonet(k=3, refinement_levels=1).eval()
    fitted = ConfidenceCalibration(scores=(0.0, 2.0, 6.0), probabilities=(0.05, 0.5, 0.95))
    plain = save_checkpoint(tmp_path / "plain.pt", model)
    calibrated = save_checkpoint(tmp_path / "calibrated.pt", model, metadata=fitted.to_metadata())
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    options = {"device": "cpu", "precision": "fp32"}
    raw = StereoPredictor.from_checkpoint(plain, **options).predict(left, right)
    output = StereoPredictor.from_checkpoint(calibrated, **options).predict(left, right)
    np.testing.assert_array_equal(output.disparity, raw.disparity)
    expected = np.interp(calibration_score(raw.confidence), fitted.scores, fitted.probabilities)
    np.testing.assert_allclose(output.confidence, expected, atol=1e-5)
    assert 0.05 <= output.confidence.min() and output.confidence.max() <= 0.95
