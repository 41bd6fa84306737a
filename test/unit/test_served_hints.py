"""`stereonet_train --hints served` (issue 48): the trainer's hints are the node's on the same pair,
the loss weights the pixels the fusion leaves to the network, and a run trains and selects on
those pixels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import shipped_weights_path
from stereonet_ros.core.fusion import network_decided
from stereonet_ros.core.guide import Guide
from stereonet_ros.core.loss import hierarchical_loss
from stereonet_ros.core.predictor import StereoPredictor, image_to_tensor
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.training.train import steps
from stereonet_ros.training.train.hints import ServedHints, as_uint8


@pytest.fixture(scope="module")
def node_guide():
    predictor = StereoPredictor.from_checkpoint(shipped_weights_path(k=3, refinement_levels=3), device="cpu",
                                                precision="fp32")
    return Guide(predictor)


def _sample(left, right, disparity):
    return {"left": image_to_tensor(left).contiguous(), "right": image_to_tensor(right).contiguous(),
            "disparity": torch.from_numpy(disparity.astype(np.float32))[None]}


def test_the_trainers_hints_are_the_nodes_on_the_same_pair(node_guide):
    sample = load_sample_pair()  # grey, as a mono8 camera gives it: the trainer's RGB views hold the same grey
    view = _sample(sample.left, sample.right, np.full(sample.left.shape, np.nan))
    assert np.array_equal(as_uint8(view["left"])[..., 0], sample.left)
    made = ServedHints(max_disparity=192).hints(view["left"], view["right"])[0].numpy()
    node, _ = node_guide.hints(sample.left, sample.right)
    assert np.isfinite(node).mean() > 0.3
    np.testing.assert_array_equal(made, node)


def test_training_views_carry_the_served_hints_and_weight_the_networks_pixels(node_guide):
    """A generated scene gets hints too (made from the view as cropped), and the loss weights are
    W exactly where the fusion leaves the pixel to the network."""
    scene = generate_pair(5, SceneConfig(height=96, width=256, max_disparity=30))
    served = ServedHints(max_disparity=192, hint_free_fraction=0.0, weight=4.0, scale_fraction=0.0)
    generator = torch.Generator().manual_seed(0)
    left, right, target, labelled, teacher, hints, weights = steps.training_views(
        [_sample(scene.left, scene.right, scene.disparity_left)], crop="64x192", both_views=False, factor=8,
        generator=generator, hints=True, served=served)
    assert hints.shape == weights.shape == target.shape == (1, 1, 64, 192)
    node, _ = node_guide.hints(as_uint8(left[0]), as_uint8(right[0]))  # the crop, as a frame of its own
    np.testing.assert_array_equal(hints[0, 0].numpy(), node)
    decided = network_decided(hints[0, 0])
    assert 0.02 < decided.float().mean() < 0.9
    torch.testing.assert_close(weights[0, 0], torch.where(decided, 4.0, 1.0))


def test_a_teacher_view_gets_no_hints_and_plain_weights():
    scene = generate_pair(6, SceneConfig(height=48, width=128, max_disparity=20))
    view = {**_sample(scene.left, scene.right, scene.disparity_left), "teacher": torch.tensor(True)}
    hints, weights = ServedHints(max_disparity=64, hint_free_fraction=0.0).for_view(view, torch.Generator())
    assert not torch.isfinite(hints).any() and torch.equal(weights, torch.ones_like(weights))


def test_hints_at_input_scale_are_the_views_disparities():
    """At input_scale 0.5 the view is half a frame: the hints are matched on the frame (the view
    brought up to it) and area-averaged back, so they are in the view's pixels, as precise as at
    scale 1 (the node's scaled_hints way)."""
    scene = generate_pair(8, SceneConfig(height=96, width=256, max_disparity=24, texture_kinds=("natural",)))
    view = _sample(scene.left, scene.right, scene.disparity_left)
    served = ServedHints(max_disparity=64)
    for scale in (1.0, 0.5):
        hints = served.hints(view["left"], view["right"], input_scale=scale)[0].numpy()
        found = np.isfinite(hints)
        assert hints.shape == scene.disparity_left.shape and found.mean() > 0.6
        assert np.mean(np.abs(hints - scene.disparity_left)[found] <= 1.0) > 0.9, scale


def test_pixel_weights_make_the_loss_a_weighted_mean():
    target = torch.tensor([[[[1.0, 1.0, float("nan")]]]])
    prediction = torch.tensor([[[[1.0, 3.0, 9.0]]]])
    plain = hierarchical_loss([prediction], target, max_disparity=10, scale=2.0)
    weighted = hierarchical_loss([prediction], target, max_disparity=10, scale=2.0,
                                 pixel_weights=torch.tensor([[[[1.0, 3.0, 5.0]]]]))
    # one pixel right, one 2 px off: the off one counts 3 of 4 instead of 1 of 2
    assert weighted.item() == pytest.approx(plain.item() * 2 * 3 / 4, rel=1e-6)
