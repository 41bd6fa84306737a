import pytest
import torch

from stereonet_ros.core.model import (
    StereoNetConfig,
    build_stereonet,
    count_parameters,
    difference_cost_volume,
    soft_argmin,
    stereonet_k3_multi,
    stereonet_k3_single,
    stereonet_k4_multi,
    stereonet_k4_single,
    upsample_disparity,
)

VARIANTS = [(k, levels) for k in (3, 4) for levels in range(k + 1)]


@pytest.mark.parametrize("k,levels", VARIANTS)
def test_forward_shapes_every_variant(k, levels):
    torch.manual_seed(0)
    model = build_stereonet(k=k, refinement_levels=levels, max_disparity=63, channels=8).eval()
    height, width = 2 ** k * 3, 2 ** k * 5
    left, right = torch.randn(2, 1, 3, height, width)
    with torch.no_grad():
        out = model(left, right)
    assert len(out["disparities"]) == levels + 1
    assert out["disparities"][0].shape == (1, 1, height // 2 ** k, width // 2 ** k)
    expected_scales = [2 ** level for level in reversed(range(levels))]
    for disparity, scale in zip(out["disparities"][1:], expected_scales):
        assert disparity.shape == (1, 1, height // scale, width // scale)
    assert out["disparity"].shape == (1, 1, height, width)
    assert out["confidence"].shape == (1, 1, height, width)
    assert float(out["confidence"].min()) >= 0 and float(out["confidence"].max()) <= 1
    assert (out["disparity"] >= 0).all()


def test_rejects_sizes_not_multiple_of_downsampling():
    model = build_stereonet(k=3, refinement_levels=1, channels=8)
    with pytest.raises(ValueError, match="multiples of 2\\^K = 8"):
        model(torch.zeros(1, 3, 20, 24), torch.zeros(1, 3, 20, 24))
    with pytest.raises(ValueError, match="equal shape"):
        model(torch.zeros(1, 3, 16, 24), torch.zeros(1, 3, 16, 32))


def test_config_validation():
    with pytest.raises(ValueError, match="k must be 3 or 4"):
        StereoNetConfig(k=2)
    with pytest.raises(ValueError, match="refinement_levels must be in 0..k=3"):
        StereoNetConfig(k=3, refinement_levels=4)
    assert StereoNetConfig(k=3, max_disparity=192).num_candidates == 24
    assert StereoNetConfig(k=4, max_disparity=192).num_candidates == 12
    assert StereoNetConfig(k=3, refinement_levels=3).variant_name == "k3_multi"
    assert StereoNetConfig(k=4, refinement_levels=1).variant_name == "k4_single"


def test_parameter_counts_match_published_reimplementation():
    # Published figures: ~0.40 M (K=3 single), ~0.62 M (K=3 multi), +0.11 M per refinement network,
    # +0.026 M per extra downsampling convolution. Allow 3 %.
    assert count_parameters(stereonet_k3_single()) == pytest.approx(0.40e6, rel=0.03)
    assert count_parameters(stereonet_k3_multi()) == pytest.approx(0.62e6, rel=0.03)
    two_levels = build_stereonet(k=3, refinement_levels=2)
    per_refinement = count_parameters(stereonet_k3_multi()) - count_parameters(two_levels)
    assert per_refinement == pytest.approx(0.11e6, rel=0.03)
    per_downsample = count_parameters(stereonet_k4_single()) - count_parameters(stereonet_k3_single())
    assert per_downsample == pytest.approx(0.026e6, rel=0.03)
    assert count_parameters(stereonet_k4_multi()) == count_parameters(stereonet_k4_single()) + 3 * per_refinement


def test_soft_argmin_recovers_known_disparity():
    candidates = torch.arange(24.0).view(1, -1, 1, 1)
    # A sharp cost minimum at candidate 7: the softmax is one-hot to float precision.
    cost = 50.0 * (candidates - 7.0) ** 2
    disparity, confidence = soft_argmin(cost.expand(1, 24, 2, 3))
    assert torch.allclose(disparity, torch.full((1, 1, 2, 3), 7.0), atol=1e-5)
    assert torch.allclose(confidence, torch.ones(1, 1, 2, 3), atol=1e-5)
    # A cost symmetric about 12.5: the expectation is exactly the subpixel centre.
    cost = 4.0 * (candidates - 12.5) ** 2
    disparity, confidence = soft_argmin(cost)
    assert float(disparity) == pytest.approx(12.5, abs=1e-4)
    # A flat cost gives the mean candidate and a low confidence.
    disparity, confidence = soft_argmin(torch.zeros(1, 24, 1, 1))
    assert float(disparity) == pytest.approx(11.5, abs=1e-4)
    assert float(confidence) == pytest.approx(2 / 24, abs=1e-4)  # candidates 11 and 12


def test_cost_volume_is_feature_difference_with_zero_outside():
    left = torch.randn(1, 4, 3, 10)
    right = torch.randn(1, 4, 3, 10)
    volume = difference_cost_volume(left, right, 5)
    assert volume.shape == (1, 4, 5, 3, 10)
    for d in range(5):
        assert torch.equal(volume[:, :, d, :, d:], left[..., d:] - right[..., : 10 - d])
        assert torch.count_nonzero(volume[:, :, d, :, :d]) == 0


def test_upsampling_scales_disparity_values():
    coarse = torch.full((1, 1, 4, 6), 3.25)
    up = upsample_disparity(coarse, (16, 24))
    assert torch.allclose(up, torch.full((1, 1, 16, 24), 13.0))


@pytest.mark.parametrize("k,levels", [(3, 3), (3, 1), (4, 4), (4, 2)])
def test_constant_disparity_keeps_its_value_through_every_level(k, levels):
    # With the residual heads zeroed, each refinement must pass the disparity through, scaled only
    # by the upsampling factor: in full-resolution pixels every level equals the coarse value.
    model = build_stereonet(k=k, refinement_levels=levels, channels=8).eval()
    for refinement in model.refinements:
        torch.nn.init.zeros_(refinement.output.weight)
        torch.nn.init.zeros_(refinement.output.bias)
    with torch.no_grad():
        torch.nn.init.zeros_(model.cost_filter.layers[-1].weight)
        model.cost_filter.layers[-1].bias.fill_(0.0)
    height, width = 2 ** k * 2, 2 ** k * 4
    left, right = torch.randn(2, 1, 3, height, width)
    with torch.no_grad():
        out = model(left, right)
    # Zero cost everywhere -> coarse soft argmin is the mean candidate.
    coarse_value = (model.config.num_candidates - 1) / 2
    for disparity in out["disparities"]:
        full_res_pixels = disparity * (width / disparity.shape[-1])
        assert torch.allclose(full_res_pixels, torch.full_like(disparity, coarse_value * 2 ** k), atol=1e-4)
    assert torch.allclose(out["disparity"], torch.full_like(out["disparity"], coarse_value * 2 ** k), atol=1e-4)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    model = build_stereonet(k=3, refinement_levels=3, max_disparity=63, channels=8).train()
    left, right = torch.randn(2, 2, 3, 32, 48)
    out = model(left, right)
    loss = sum(d.mean() for d in out["disparities"])
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()
               or float(p.grad.abs().sum()) == 0.0]
    assert not missing, f"parameters without gradient: {missing}"
