"""The procedural generator: views agree with the ground truth, determinism, occlusions."""

import dataclasses

import cv2
import numpy as np
import pytest

from stereonet_ros.data.datasets import SyntheticStereo, swap_and_flip
from stereonet_ros.data.synthetic import SceneConfig, generate_pair, occlusion_mask, photometric_augment

CONFIG = SceneConfig(height=96, width=192, max_disparity=48)


def warp(image, disparity, sign):
    """Sample ``image`` at x + sign * d (bilinear)."""
    height, width = disparity.shape
    map_x = (np.arange(width)[None, :] + sign * disparity).astype(np.float32)
    map_y = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    return cv2.remap(image.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_warping_right_by_ground_truth_reproduces_left(seed):
    # Smooth textures: resampling (render, then warp back) adds almost nothing, so what is left is
    # geometry. The same scenes with fine textures are checked for direction below.
    pair = generate_pair(seed, dataclasses.replace(CONFIG, texture_kinds=("smooth", "flat")))
    warped = warp(pair.right, pair.disparity_left, -1)
    visible = ~pair.occlusion_left
    # Away from surface edges (where a bilinear sample mixes two surfaces) the views agree to a
    # few grey levels; a wrong disparity convention or scale gives tens.
    interior = cv2.erode(visible.astype(np.uint8), np.ones((3, 5), np.uint8)).astype(bool)
    error = np.abs(warped - pair.left.astype(np.float32)).mean(axis=2)[interior]
    assert np.median(error) < 1.5 and error.mean() < 3.0  # grey levels of 255; uint8 rounding is ~0.5
    wrong = np.abs(warp(pair.right, pair.disparity_left, +1) - pair.left.astype(np.float32)).mean(axis=2)[interior]
    assert wrong.mean() > 3 * error.mean()


def test_deterministic_by_seed_and_different_across_seeds():
    a, b, c = generate_pair(7, CONFIG), generate_pair(7, CONFIG), generate_pair(8, CONFIG)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.disparity_left, b.disparity_left)
    assert not np.array_equal(a.left, c.left)


def test_scene_content_and_ranges():
    pair = generate_pair(5, CONFIG)
    assert pair.left.shape == (96, 192, 3) and pair.left.dtype == np.uint8
    assert np.isfinite(pair.disparity_left).all() and (pair.disparity_left > 0).all()
    assert pair.disparity_left.max() <= CONFIG.max_disparity * 1.6  # slanted surfaces may exceed the centre range
    assert len(np.unique(np.round(pair.disparity_left, 3))) > 100  # subpixel, many surfaces and slants


@pytest.mark.parametrize("seed", [0, 4])
def test_occlusion_mask_matches_left_right_check(seed):
    pair = generate_pair(seed, CONFIG)
    # Left-right consistency: at a visible left pixel, the right disparity at x - d is the same d.
    back = warp(pair.disparity_right[..., None].repeat(3, axis=2), pair.disparity_left, -1)[..., 0]
    consistent = np.abs(back - pair.disparity_left) < 0.5
    visible = ~pair.occlusion_left
    inside = (np.arange(192)[None, :] - pair.disparity_left) >= 1
    agreement = (consistent == visible)[inside]
    assert agreement.mean() > 0.97
    assert pair.occlusion_left[:, :5].mean() > 0.9  # the left border has no match
    assert np.array_equal(occlusion_mask(pair.disparity_left, pair.disparity_right), pair.occlusion_left)


def test_photometric_augmentation_changes_views_independently():
    pair = generate_pair(1, CONFIG)
    rng = np.random.default_rng(0)
    left, right = photometric_augment(pair.left, rng), photometric_augment(pair.right, rng)
    assert left.dtype == np.uint8 and not np.array_equal(left, pair.left)
    assert abs(float(left.mean()) - float(pair.left.mean())) < 60
    # The two views get different draws: the change from the original differs between them.
    left_change = left.astype(np.float32) - pair.left
    right_change = right.astype(np.float32) - pair.right
    assert abs(float(left_change.mean()) - float(right_change.mean())) > 0.1 or \
        abs(float(left_change.std()) - float(right_change.std())) > 0.1


def test_dataset_and_swap_flip():
    dataset = SyntheticStereo(length=3, seed=11, config=CONFIG)
    sample = dataset[1]
    assert sample["left"].shape == (3, 96, 192)
    assert -1 <= float(sample["left"].min()) <= float(sample["left"].max()) <= 1
    assert sample["disparity"].shape == (1, 96, 192) and sample["valid_noc"].dtype.is_floating_point is False
    batch = {k: v[None] for k, v in sample.items() if k != "name"}
    swapped = swap_and_flip(batch)
    assert swapped["left"].shape == batch["left"].shape
    assert (swapped["disparity"][0, 0, :, 0] == batch["disparity_right"][0, 0, :, -1]).all()
