"""The hierarchical training loss of StereoNet (section 3.3)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from stereonet_ros.core.model import upsample_disparity


def robust_loss(residual: torch.Tensor, *, alpha: float = 1.0, scale: float = 2.0) -> torch.Tensor:
    """Barron's general robust function rho(x, alpha, c) (CVPR 2019, eq. 1), elementwise.

    The paper uses alpha = 1, c = 2, where it reduces to sqrt((x/c)^2 + 1) - 1, a smoothed L1.
    alpha = 0 and alpha = 2 are the formula's limits (Cauchy-like log and L2) and are special-cased.
    """
    squared = (residual / scale) ** 2
    if alpha == 2.0:
        return 0.5 * squared
    if alpha == 0.0:
        return torch.log1p(0.5 * squared)
    beta = abs(alpha - 2.0)
    return beta / alpha * ((squared / beta + 1.0) ** (alpha / 2.0) - 1.0)


FLOAT32_MAX = 3.4028234663852886e38


def valid_ground_truth(target, max_disparity: float):
    """Where a ground-truth disparity map (torch tensor or numpy array, pixels) can be used: values
    in (0, max_disparity], the network's search range D. NaN, infinity, zero and negative values
    mean "no ground truth" in every format we read; the comparisons are False for them (the bound
    is capped at the largest float32, so an unbounded range still rejects infinity)."""
    return (target > 0) & (target <= min(max_disparity, FLOAT32_MAX))


def hierarchical_loss(disparities: Sequence[torch.Tensor], target: torch.Tensor, *, max_disparity: float,
                      valid: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over levels of the mean robust loss against ground truth (paper eq. 4).

    disparities: per-level predictions (B, 1, h_l, w_l), each in pixels of its own resolution.
    target: (B, 1, H, W) ground-truth disparity in pixels at full resolution; non-finite values,
    values <= 0 and values > max_disparity count as "no ground truth" and are ignored, as is any
    pixel where ``valid`` (B, 1, H, W bool) is False. Each prediction is bilinearly upsampled
    (and rescaled) to H x W first. Returns a scalar; zero (with a gradient) if nothing is valid.
    """
    if target.dim() != 4 or target.shape[1] != 1:
        raise ValueError(f"target must be (B, 1, H, W), got {tuple(target.shape)}")
    mask = valid_ground_truth(target, max_disparity)
    if valid is not None:
        mask &= valid.bool()
    safe_target = torch.where(mask, target, torch.zeros_like(target))
    count = mask.sum().clamp(min=1)
    total = target.new_zeros(())
    for prediction in disparities:
        full = upsample_disparity(prediction.float(), tuple(target.shape[-2:]))
        total = total + (robust_loss(full - safe_target) * mask).sum() / count
    return total
