"""The guide's hints in the network (issue 43, ways b and c): a hint-aware file made from an
unguided one gives exactly its output until trained; the hints at each scale; the guided cost
volume; and the predictor carrying hints to the network (at input_scale too)."""

import numpy as np
import pytest
import torch

from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint, shipped_weights_path
from stereonet_ros.core.model import (
    StereoNetConfig,
    build_stereonet,
    guide_cost_volume,
    hints_at_scale,
    make_hint_aware,
)
from stereonet_ros.core.predictor import StereoPredictor, scaled_hints

SHIPPED = shipped_weights_path(k=3, refinement_levels=3)


def _pair(height=64, width=128, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(1, 3, height, width, generator=generator) * 2 - 1,
            torch.rand(1, 3, height, width, generator=generator) * 2 - 1)


def _some_hints(height=64, width=128):
    hints = torch.full((1, 1, height, width), float("nan"))
    hints[..., 8:40, 16:96] = 12.5
    return hints


@pytest.mark.parametrize("k,levels", [(3, 3), (3, 1), (4, 4)])
def test_a_hint_aware_file_at_step_0_equals_its_unguided_source(k, levels):
    source = build_stereonet(k=k, refinement_levels=levels).eval()
    torch.manual_seed(1)
    for parameter in source.parameters():  # weights far from the zeros the new channels get
        parameter.data.normal_(0, 0.1)
    aware = make_hint_aware(source).eval()
    assert aware.config.hints == 1 and source.config.hints == 0
    left, right = _pair()
    with torch.no_grad():
        expected = source(left, right)["disparities"]
        for hints in (None, _some_hints()):
            got = aware(left, right, hints)["disparities"]
            for want, have in zip(expected, got):
                # equal but for the summation order of a wider convolution (exact on some CPUs)
                torch.testing.assert_close(have, want, rtol=0, atol=1e-5)
    # ... and the hint weights are the only difference, and they learn
    hint_weights = aware.refinements[0].hint_input.weight
    assert hint_weights.shape[1] == 2 and not hint_weights.any()
    assert {name for name in aware.state_dict() if name not in source.state_dict()} == {
        f"refinements.{index}.hint_input.weight" for index in range(levels)}
    aware.train()
    aware(left, right, _some_hints())["disparity"].mean().backward()
    assert hint_weights.grad.abs().sum() > 0


def test_the_shipped_file_made_hint_aware_serves_its_own_output(tmp_path):
    checkpoint = load_checkpoint(SHIPPED)
    aware = make_hint_aware(checkpoint.build_model())
    path = tmp_path / "aware.pt"
    save_checkpoint(path, aware, metadata=dict(checkpoint.metadata))
    assert load_checkpoint(path).config.hints == 1
    plain = StereoPredictor.from_checkpoint(SHIPPED, device="cpu", precision="fp32")
    guided = StereoPredictor.from_checkpoint(path, device="cpu", precision="fp32")
    assert guided.hint_aware and not plain.hint_aware and "hint-aware" in guided.describe()
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (48, 80, 3), dtype=np.uint8) for _ in range(2))
    hints = np.where(rng.random((48, 80)) < 0.5, 9.0, np.nan).astype(np.float32)
    want = plain.predict(left, right).disparity
    np.testing.assert_allclose(guided.predict(left, right).disparity, want, atol=1e-5)
    np.testing.assert_allclose(guided.predict(left, right, hints=hints).disparity, want, atol=1e-5)


def test_unguided_checkpoints_keep_their_config_and_hints_are_checked():
    assert "hints" not in StereoNetConfig().to_dict()  # files older releases read stay as they were
    assert StereoNetConfig.from_dict({**StereoNetConfig().to_dict(), "hints": 1}).hints == 1
    with pytest.raises(ValueError, match="hints must be 0"):
        StereoNetConfig(hints=2)
    with pytest.raises(ValueError, match="hint-aware already"):
        make_hint_aware(build_stereonet(hints=1))
    left, right = _pair()
    with pytest.raises(ValueError, match="hints of shape"):
        build_stereonet(hints=1).eval()(left, right, torch.zeros(1, 1, 32, 128))


def test_hints_at_each_scale_are_block_means_of_the_hinted_pixels():
    hints = torch.full((1, 1, 4, 4), float("nan"))
    hints[0, 0, 0, 0], hints[0, 0, 0, 1], hints[0, 0, 1, 1] = 8.0, 10.0, 12.0  # 3 of the first block's 4
    disparity, share = hints_at_scale(hints, 2)
    assert share[0, 0].tolist() == [[0.75, 0.0], [0.0, 0.0]]
    assert disparity[0, 0, 0, 0].item() == pytest.approx(10.0 / 2)  # mean 10 px, in px of the half scale
    assert disparity[0, 0, 1, 1].item() == 0.0
    full, full_share = hints_at_scale(hints, 1)
    assert full[0, 0, 0, 1].item() == 10.0 and full_share.sum().item() == 3


def test_the_guided_cost_volume_pulls_the_soft_argmin_to_the_hint():
    from stereonet_ros.core.model import soft_argmin
    cost = torch.zeros(1, 24, 2, 2)  # a flat cost: the soft argmin is the middle candidate
    hints = torch.full((1, 1, 16, 16), float("nan"))
    hints[..., :8, :8] = 40.0  # the top-left coarse cell, at 1/8: candidate 5
    disparity, _ = soft_argmin(guide_cost_volume(cost, hints, gain=1000.0, width=0.5))
    assert disparity[0, 0, 0, 0].item() == pytest.approx(5.0, abs=0.05)
    assert disparity[0, 0, 1, 1].item() == pytest.approx(11.5)  # unhinted cells are unchanged


def test_hints_follow_the_network_to_a_smaller_input_scale():
    hints = np.full((40, 80), np.nan, np.float32)
    hints[:, :40] = 20.0
    small = scaled_hints(hints, (40, 20), 0.5)
    assert small.shape == (20, 40)
    np.testing.assert_array_equal(small[:, :20], 10.0)  # values in px of the smaller image
    assert not np.isfinite(small[:, 21:]).any()
