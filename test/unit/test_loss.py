import math

import pytest
import torch

from stereonet_ros.core.loss import hierarchical_loss, robust_loss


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


def test_hierarchical_loss_with_nothing_valid_is_zero():
    target = torch.zeros(1, 1, 4, 4)
    prediction = torch.ones(1, 1, 4, 4, requires_grad=True)
    loss = hierarchical_loss([prediction], target, max_disparity=192)
    assert loss.item() == 0.0
    loss.backward()
