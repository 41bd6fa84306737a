"""The hierarchical training loss of StereoNet (section 3.3)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from stereonet_ros.core.model import upsample_disparity

PAPER_LOSS_SCALE = 2.0  # the robust loss's c in pixels (section 3.3)


def robust_loss(residual: torch.Tensor, *, alpha: float = 1.0, scale: float = PAPER_LOSS_SCALE) -> torch.Tensor:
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
                      valid: torch.Tensor | None = None, scale: float = PAPER_LOSS_SCALE,
                      weights: Sequence[float] | None = None,
                      pixel_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over levels of the mean robust loss against ground truth (paper eq. 4).

    scale: the robust function's c in pixels (paper: 2). Below about c the loss is nearly quadratic,
    so a smaller c keeps a near-constant pull on sub-c errors, the ones that decide bad-1 and bad-2.
    weights: one per level, coarse first (default all 1: the paper's plain sum).

    disparities: per-level predictions (B, 1, h_l, w_l), each in pixels of its own resolution.
    target: (B, 1, H, W) ground-truth disparity in pixels at full resolution; non-finite values,
    values <= 0 and values > max_disparity count as "no ground truth" and are ignored, as is any
    pixel where ``valid`` (B, 1, H, W bool) is False. Each prediction is bilinearly upsampled
    (and rescaled) to H x W first. ``pixel_weights`` (B, 1, H, W, >= 0) makes each level's mean a
    weighted one (issue 48: the pixels the guide leaves to the network count more). Returns a
    scalar; zero (with a gradient) if nothing is valid.
    """
    if target.dim() != 4 or target.shape[1] != 1:
        raise ValueError(f"target must be (B, 1, H, W), got {tuple(target.shape)}")
    weights = level_weights(weights, len(disparities))
    mask = valid_ground_truth(target, max_disparity)
    if valid is not None:
        mask &= valid.bool()
    safe_target = torch.where(mask, target, torch.zeros_like(target))
    share = mask.float() if pixel_weights is None else mask * pixel_weights.float()
    count = share.sum().clamp(min=1)
    total = target.new_zeros(())
    for weight, prediction in zip(weights, disparities):
        full = upsample_disparity(prediction.float(), tuple(target.shape[-2:]))
        total = total + weight * (robust_loss(full - safe_target, scale=scale) * share).sum() / count
    return total


def level_weights(weights: Sequence[float] | None, levels: int) -> list[float]:
    """Per-level loss weights, coarse first: ``weights`` checked against the number of levels, or all 1."""
    if weights is None or len(weights) == 0:
        return [1.0] * levels
    if len(weights) != levels or any(w < 0 for w in weights):
        raise ValueError(f"{len(weights)} level weights {list(weights)} for {levels} levels: give one non-negative "
                         "weight per level (refinement levels + 1), coarse first")
    return [float(w) for w in weights]


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The right view resampled at each left pixel's match (x_right = x_left - d), bilinearly.

    right: (B, C, H, W); disparity: (B, 1, H, W) left disparity in pixels at the same size.
    Returns the warped image (B, C, H, W) and where the match lies inside the right view (B, 1, H, W bool).
    """
    if disparity.shape[-2:] != right.shape[-2:] or disparity.shape[1] != 1:
        raise ValueError(f"disparity {tuple(disparity.shape)} must be (B, 1, H, W) for images {tuple(right.shape)}")
    height, width = right.shape[-2:]
    columns = torch.arange(width, device=right.device, dtype=disparity.dtype).view(1, 1, 1, width)
    rows = torch.arange(height, device=right.device, dtype=disparity.dtype).view(1, 1, height, 1)
    source_x = columns - disparity
    grid = torch.stack([2.0 * source_x / max(width - 1, 1) - 1.0,
                        (2.0 * rows / max(height - 1, 1) - 1.0).expand_as(source_x)], dim=-1)[:, 0]
    warped = torch.nn.functional.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return warped, (source_x >= 0) & (source_x <= width - 1)


def _ssim_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM) / 2 over 3x3 windows (as in Monodepth), images in [0, 1]; (B, C, H, W) -> same."""
    pool = lambda t: torch.nn.functional.avg_pool2d(  # noqa: E731
        torch.nn.functional.pad(t, (1, 1, 1, 1), mode="reflect"), 3, stride=1)
    mu_x, mu_y = pool(x), pool(y)
    sigma_x, sigma_y = pool(x * x) - mu_x ** 2, pool(y * y) - mu_y ** 2
    sigma_xy = pool(x * y) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ssim = ((2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def self_supervised_loss(disparities: Sequence[torch.Tensor], left: torch.Tensor, right: torch.Tensor, *,
                         samples: torch.Tensor | None = None, ssim_weight: float = 0.85,
                         smoothness_weight: float = 0.1) -> torch.Tensor:
    """Photometric reconstruction of the left view from the right, for pairs without ground truth.

    Not in the paper (StereoNet is supervised): an optional term for the unlabelled real pairs.
    Per level (each prediction upsampled to full size like the supervised loss): the SSIM + L1
    distance between the left image and the right image warped by the disparity, over pixels
    whose match lies inside the right view, plus an edge-aware smoothness of the mean-normalised
    disparity (weaker where the left image has edges). Summed over levels.

    disparities: per-level (B, 1, h_l, w_l) in pixels of their own resolution; left, right:
    (B, 3, H, W) network inputs in [-1, 1]; samples: (B,) bool, which samples the term applies to
    (default all). Returns a scalar; zero (with a gradient) when no sample is selected.
    """
    left01, right01 = (left + 1) / 2, (right + 1) / 2
    selected = torch.ones(left.shape[0], dtype=torch.bool, device=left.device) if samples is None else samples
    weight = selected.to(left.dtype).view(-1, 1, 1, 1)
    total = left.new_zeros(())
    for prediction in disparities:
        full = upsample_disparity(prediction.float(), tuple(left.shape[-2:]))
        warped, inside = warp_right_to_left(right01, full)
        distance = ssim_weight * _ssim_distance(left01, warped) + (1 - ssim_weight) * (left01 - warped).abs()
        mask = inside * weight
        photometric = (distance.mean(1, keepdim=True) * mask).sum() / mask.sum().clamp(min=1)
        normalised = full / full.mean(dim=(2, 3), keepdim=True).clamp(min=1e-3)
        image_dx = (left01[..., 1:] - left01[..., :-1]).abs().mean(1, keepdim=True)
        image_dy = (left01[..., 1:, :] - left01[..., :-1, :]).abs().mean(1, keepdim=True)
        smooth_x = ((normalised[..., 1:] - normalised[..., :-1]).abs() * torch.exp(-image_dx)).mean(dim=(1, 2, 3))
        smooth_y = ((normalised[..., 1:, :] - normalised[..., :-1, :]).abs() * torch.exp(-image_dy)).mean(dim=(1, 2, 3))
        smoothness = ((smooth_x + smooth_y) * weight.flatten()).sum() / weight.sum().clamp(min=1)
        total = total + photometric + smoothness_weight * smoothness
    return total


@torch.no_grad()
def visible_in_right_view(disparity: torch.Tensor, *, tolerance_px: float = 0.5) -> torch.Tensor:
    """Where a left disparity map says the pixel is seen by the right camera: (B, 1, H, W) px ->
    (B, 1, H, W) bool.

    A left pixel x matches x - d(x) in the right view; it is occluded there when a pixel to its
    right lands left of that match or less than ``tolerance_px`` right of it (a nearer surface
    covers it: on a visible surface the next column lands about 1 px further right, less only
    where the disparity grows by more than 1 - tolerance px a column). This is what a left-right
    consistency check finds at occlusions, read from the one disparity map the training step has
    (a right map would cost a second forward pass). Matches outside the right view are not visible.
    """
    width = disparity.shape[-1]
    columns = torch.arange(width, device=disparity.device, dtype=disparity.dtype)
    match = columns - disparity
    suffix_min = torch.flip(torch.cummin(torch.flip(match, dims=[-1]), dim=-1).values, dims=[-1])
    right_of = torch.cat([suffix_min[..., 1:], torch.full_like(suffix_min[..., :1], float("inf"))], dim=-1)
    return (right_of >= match + tolerance_px) & (match >= 0)


def masked_photometric_loss(disparities: Sequence[torch.Tensor], left: torch.Tensor, right: torch.Tensor,
                            where: torch.Tensor, *, ssim_weight: float = 0.85,
                            weights: Sequence[float] | None = None) -> torch.Tensor:
    """Photometric reconstruction on chosen pixels: per level (upsampled to full size), the SSIM +
    L1 distance (Monodepth's 0.85 / 0.15) between the left view and the right view warped by the
    disparity, averaged over the pixels of ``where`` whose match lies inside the right view; summed
    over levels with ``weights`` (default all 1).

    disparities: per-level (B, 1, h_l, w_l) px; left, right: (B, 3, H, W) in [-1, 1]; where:
    (B, 1, H, W) bool (e.g. unlabelled by the teacher and visible_in_right_view). Returns a scalar;
    zero (with a gradient) when no pixel is chosen.
    """
    left01, right01 = (left + 1) / 2, (right + 1) / 2
    total = left.new_zeros(())
    for weight, prediction in zip(level_weights(weights, len(disparities)), disparities):
        full = upsample_disparity(prediction.float(), tuple(left.shape[-2:]))
        warped, inside = warp_right_to_left(right01, full)
        distance = ssim_weight * _ssim_distance(left01, warped) + (1 - ssim_weight) * (left01 - warped).abs()
        mask = (where & inside).to(distance.dtype)
        total = total + weight * (distance.mean(1, keepdim=True) * mask).sum() / mask.sum().clamp(min=1)
    return total
