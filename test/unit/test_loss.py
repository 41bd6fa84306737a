import math

import pytest
import torch

from stereonet_ros.core.loss import (
    hierarchical_loss,
    masked_photometric_loss,
    robust_loss,
    self_supervised_loss,
    visible_in_right_view,
    warp_right_to_left,
)


def test_robust_loss_is_barron_alpha1_c2():
    x = torch.tensor([0.0, 2.0, -2.0, 200.0])
    values = robust_loss(x)
    assert float(values[0]) == 0.0
    assert float(values[1]) == pytest.approx(math.sqrt(2) - 1)
    assert float(values[2]) == pytest.approx(math.sqrt(2) - 1)
    assert float(values[3]) == pytest.approx(100.0 - 1.0, rel=1e-3)  # ~ |x|/c - 1 for large x: smoothed L1
    assert float(robust_loss(torch.tensor(2.0), alpha=2.0)) == pytest.approx(0.5)


def test_hierarchical_loss_sums_levels_and_ignores_invalid():
    target = torch.full((1, 1, 8, 8), 4.0)
    target[0, 0, 0, 0] = float("nan")
    target[0, 0, 0, 1] = 0.0          # no ground truth
    target[0, 0, 0, 2] = 500.0        # beyond D
    exact_full = torch.full((1, 1, 8, 8), 4.0)
    exact_half = torch.full((1, 1, 4, 4), 2.0)  # 2 px at half resolution = 4 px at full
    assert float(hierarchical_loss([exact_half, exact_full], target, max_disparity=192)) == pytest.approx(0, abs=1e-6)
    off_by_two = torch.full((1, 1, 8, 8), 6.0, requires_grad=True)
    loss = hierarchical_loss([off_by_two, off_by_two], target, max_disparity=192)
    assert loss.item() == pytest.approx(2 * (math.sqrt(2) - 1), rel=1e-5)
    loss.backward()
    assert torch.isfinite(off_by_two.grad).all()
    assert float(off_by_two.grad[0, 0, 0, 0]) == 0.0


def test_smaller_loss_scale_pulls_harder_on_subpixel_errors():
    target = torch.full((1, 1, 4, 4), 4.0)
    gradients = {}
    for scale in (2.0, 0.5):
        half_pixel_off = torch.full((1, 1, 4, 4), 4.5, requires_grad=True)
        loss = hierarchical_loss([half_pixel_off], target, max_disparity=192, scale=scale)
        assert loss.item() == pytest.approx(math.sqrt((0.5 / scale) ** 2 + 1) - 1, rel=1e-5)
        loss.backward()
        gradients[scale] = float(half_pixel_off.grad.sum())  # d(mean rho)/dx summed = rho'(0.5)
    # rho'(x) = x / c^2 / sqrt((x/c)^2 + 1): 0.12 at c = 2, 1.41 at c = 0.5.
    assert gradients[2.0] == pytest.approx(0.5 / 4 / math.sqrt(1.0625), rel=1e-4)
    assert gradients[0.5] == pytest.approx(2 / math.sqrt(2), rel=1e-4)


def test_hierarchical_loss_with_nothing_valid_is_zero():
    target = torch.zeros(1, 1, 4, 4)
    prediction = torch.ones(1, 1, 4, 4, requires_grad=True)
    loss = hierarchical_loss([prediction], target, max_disparity=192)
    assert loss.item() == 0.0
    loss.backward()


def _textured_pair(shift: int, *, height: int = 24, width: int = 64):
    """A random texture and the same texture seen with disparity ``shift`` (x_right = x_left - d)."""
    torch.manual_seed(0)
    wide = torch.nn.functional.avg_pool2d(torch.rand(1, 3, height, width + shift), 3, stride=1, padding=1) * 2 - 1
    return wide[..., :width], wide[..., shift:]


def test_warp_right_to_left_recovers_the_left_view():
    left, right = _textured_pair(3)
    warped, inside = warp_right_to_left(right, torch.full((1, 1, 24, 64), 3.0))
    assert torch.allclose(warped[..., 3:], left[..., 3:], atol=1e-5)
    assert not inside[..., :3].any() and inside[..., 3:].all()


def test_self_supervised_loss_is_lowest_at_the_true_disparity_and_its_gradient_finds_it():
    left, right = _textured_pair(4)
    losses = {d: float(self_supervised_loss([torch.full((1, 1, 24, 64), float(d))], left, right)) for d in (0, 2, 4, 6)}
    assert min(losses, key=losses.get) == 4, losses
    # A 1x1 coarse level: the loss upsamples it to 64 columns, scaling it by 64 (3 px to start).
    disparity = torch.full((1, 1, 1, 1), 3.0 / 64, requires_grad=True)
    optimiser = torch.optim.Adam([disparity], lr=0.1 / 64)
    for _ in range(80):
        optimiser.zero_grad()
        self_supervised_loss([disparity], left, right, smoothness_weight=0.0).backward()
        optimiser.step()
    assert abs(64 * disparity.item() - 4.0) < 0.2


def test_self_supervised_loss_only_counts_selected_samples():
    left, right = _textured_pair(4)
    both_left, both_right = torch.cat([left, left]), torch.cat([right, right])
    wrong = torch.cat([torch.full((1, 1, 24, 64), 4.0), torch.full((1, 1, 24, 64), 0.0)])
    selected = self_supervised_loss([wrong], both_left, both_right, samples=torch.tensor([True, False]))
    alone = self_supervised_loss([wrong[:1]], left, right)
    assert torch.allclose(selected, alone)
    nothing = self_supervised_loss([wrong], both_left, both_right, samples=torch.tensor([False, False]))
    assert float(nothing) == 0.0


def test_level_weights_scale_each_level_and_are_checked():
    target = torch.full((1, 1, 8, 8), 4.0)
    coarse_off = torch.full((1, 1, 4, 4), 3.0)  # 6 px at full resolution: 2 px off
    exact = torch.full((1, 1, 8, 8), 4.0)
    plain = hierarchical_loss([coarse_off, exact], target, max_disparity=192)
    assert plain.item() == pytest.approx(math.sqrt(2) - 1, rel=1e-5)
    assert hierarchical_loss([coarse_off, exact], target, max_disparity=192, weights=[0.5, 3.0]).item() == \
        pytest.approx(0.5 * plain.item(), rel=1e-5)
    assert hierarchical_loss([coarse_off, exact], target, max_disparity=192, weights=[0.0, 1.0]).item() == 0.0
    for bad in ([1.0], [1.0, 1.0, 1.0], [1.0, -1.0]):
        with pytest.raises(ValueError, match="one non-negative weight per level"):
            hierarchical_loss([coarse_off, exact], target, max_disparity=192, weights=bad)


def test_visible_in_right_view_marks_the_background_a_nearer_surface_covers():
    # One row: background at 2 px, a foreground block at 6 px over columns 10..15. The right camera
    # sees the foreground 6 px to the left (columns 4..9), so background columns whose match falls
    # under it (x - 2 in 4..9, i.e. x = 6..9 left of the block) are occluded; x < 2 matches outside.
    disparity = torch.full((1, 1, 1, 20), 2.0)
    disparity[..., 10:16] = 6.0
    visible = visible_in_right_view(disparity)[0, 0, 0].tolist()
    occluded = [x for x, seen in enumerate(visible) if not seen]
    assert occluded == [0, 1, 6, 7, 8, 9]
    # A slanted surface (disparity falling 0.5 px a column) hides nothing.
    slant = torch.linspace(12.0, 2.5, 20).view(1, 1, 1, 20)
    assert visible_in_right_view(slant)[0, 0, 0, 12:].all()


def test_masked_photometric_loss_is_zero_at_the_true_disparity_and_only_where_asked():
    generator = torch.Generator().manual_seed(0)
    right = torch.rand((1, 3, 16, 48), generator=generator) * 2 - 1
    true = torch.full((1, 1, 16, 48), 3.0)
    left, inside = warp_right_to_left(right, true)  # the left view that 3 px explains exactly
    where = torch.zeros((1, 1, 16, 48), dtype=torch.bool)
    where[..., 8:40] = True
    assert masked_photometric_loss([true], left, right, where).item() == pytest.approx(0.0, abs=1e-5)
    wrong = torch.full((1, 1, 16, 48), 5.0, requires_grad=True)
    loss = masked_photometric_loss([wrong], left, right, where)
    assert loss.item() > 0.05
    loss.backward()
    # (SSIM's 3x3 window reaches one column past the chosen pixels)
    assert wrong.grad[..., :7].abs().sum() == 0 and wrong.grad[..., 8:40].abs().sum() > 0
    assert masked_photometric_loss([wrong], left, right, torch.zeros_like(where)).item() == 0.0
