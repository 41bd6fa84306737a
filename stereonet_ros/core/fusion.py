"""The guide's fusion in torch, on the network's device (issue 49): batched, so a GPU frame is
not capped by serial numpy work after the network (~50 ms a frame at 960x540 in numpy).

The same rules as core/matcher.py's numpy reference (occlusion_fill, fuse_with_hints), which the
tests hold this code to: the matcher's confident pixels where it has them, the background in its
occlusion-like holes, the network elsewhere; the confidence of each pixel follows who decided it.
On the CPU this is the same code (torch on the CPU): no second implementation to keep in step.
"""

from __future__ import annotations

import torch

from stereonet_ros.core.matcher import HINT_CONFIDENCE, OCCLUSION_CONFIDENCE, OCCLUSION_MARGIN_PX


def _check(name: str, tensor: torch.Tensor, shape: torch.Size) -> None:
    if tensor.shape != shape:
        raise ValueError(f"{name} of shape {tuple(tensor.shape)} does not match the disparity's {tuple(shape)}")


def _nearest_known_left(hints: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, H, W) -> the value and column of the nearest known pixel at or left of each pixel in its
    row (column -1 and value NaN where there is none)."""
    width = hints.shape[-1]
    # int32 columns: half the memory traffic of int64 (cummax and gather take both)
    columns = torch.arange(width, device=hints.device, dtype=torch.int32).expand_as(hints)
    columns = torch.where(known, columns, -1).cummax(dim=-1).values
    values = hints.gather(-1, columns.clamp(min=0).long())
    return torch.where(columns >= 0, values, torch.nan), columns


def occlusion_fill(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """The matcher's occlusion-like holes filled with the background (core/matcher.py:
    occlusion_fill's rule). hints: (B, H, W) float32 px, NaN where the matcher is silent ->
    (B, H, W) float32 px, the left neighbour's disparity in filled pixels, NaN elsewhere."""
    width = hints.shape[-1]
    known = torch.isfinite(hints)
    left_value, left_column = _nearest_known_left(hints, known)
    right_value, right_column = (a.flip(-1) for a in _nearest_known_left(hints.flip(-1), known.flip(-1)))
    right_column = width - 1 - right_column  # back to this image's columns (width where none)
    length = right_column - left_column - 1
    jump = right_value - left_value  # NaN where a side has no known pixel: every comparison is false
    occluded = ~known & (left_column >= 0) & (right_column < width) & (jump > 1.0) & (length <= jump + margin_px)
    return torch.where(occluded, left_value, torch.nan)


def network_decided(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """Where the served output is the network's own: neither hinted nor occlusion-filled.
    hints: (..., H, W) float px, NaN where the matcher is silent -> bool of the same shape. What
    the trainer weights up and its model selection scores (issue 48)."""
    return ~torch.isfinite(hints) & ~torch.isfinite(occlusion_fill(hints, margin_px=margin_px))


def fuse(disparity: torch.Tensor, confidence: torch.Tensor, hints: torch.Tensor, *,
         margin_px: float = OCCLUSION_MARGIN_PX) -> tuple[torch.Tensor, torch.Tensor]:
    """The served output of a guided batch. disparity, confidence: (B, H, W) float32, the
    network's (px; probability within 2 px); hints: (B, H, W) float32 px, NaN where the matcher is
    silent; all on one device. -> (disparity, confidence), (B, H, W) float32: a hinted pixel takes
    its hint and HINT_CONFIDENCE, an occlusion-filled one the background and OCCLUSION_CONFIDENCE,
    every other pixel the network's values."""
    _check("confidence", confidence, disparity.shape)
    _check("hints", hints, disparity.shape)
    hints = hints.to(disparity.dtype)
    hinted = torch.isfinite(hints)
    background = occlusion_fill(hints, margin_px=margin_px)
    filled = torch.isfinite(background)
    fused = torch.where(filled, background, torch.where(hinted, hints, disparity))
    trust = torch.where(hinted, HINT_CONFIDENCE, torch.where(filled, OCCLUSION_CONFIDENCE, confidence))
    return fused, trust.to(torch.float32)
