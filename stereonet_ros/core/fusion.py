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


def _occlusion(hints: torch.Tensor, known: torch.Tensor, margin_px: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, H, W) hints and their known mask -> (occluded, background): the matcher's holes that
    the occlusion rule fills, and the nearest known value at or left of each pixel in its row.

    Sentinels instead of masks: a row with no known pixel to the left points at column 0 and one
    with none to the right at column W - 1; that column is then unknown too, so its value is NaN,
    the jump NaN and every comparison false. A known pixel has length -1 and jump 0: never filled.
    (Fewer full-frame passes: fuse() at 960x540 on a 2-core Zen 3 went from 13.8 to 8.6 ms.)"""
    width = hints.shape[-1]
    # int32 columns: half the memory traffic of int64 (cummax, cummin and flip take them)
    columns = torch.arange(width, device=hints.device, dtype=torch.int32).expand_as(hints)
    left_column = torch.where(known, columns, 0).cummax(dim=-1).values
    right_column = torch.where(known, columns, width - 1).flip(-1).cummin(dim=-1).values.flip(-1)
    left_value = hints.gather(-1, left_column.long())
    jump = hints.gather(-1, right_column.long()) - left_value
    occluded = (jump > 1.0) & ((right_column - left_column - 1) <= jump + margin_px)
    return occluded, left_value


def _known(hints: torch.Tensor) -> torch.Tensor:
    return hints == hints  # not NaN: hints are finite or NaN, and one comparison is a quarter of isfinite's work


def occlusion_fill(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """The matcher's occlusion-like holes filled with the background (core/matcher.py:
    occlusion_fill's rule). hints: (B, H, W) float32 px, NaN where the matcher is silent ->
    (B, H, W) float32 px, the left neighbour's disparity in filled pixels, NaN elsewhere."""
    occluded, background = _occlusion(hints, _known(hints), margin_px)
    return torch.where(occluded, background, torch.nan)


def network_decided(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """Where the served output is the network's own: neither hinted nor occlusion-filled.
    hints: (..., H, W) float px, NaN where the matcher is silent -> bool of the same shape. What
    the trainer weights up and its model selection scores (issue 48)."""
    known = _known(hints)
    return ~known & ~_occlusion(hints, known, margin_px)[0]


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
    hinted = _known(hints)
    filled, background = _occlusion(hints, hinted, margin_px)
    fused = torch.where(filled | hinted, background, disparity)  # background is the hint at a hinted pixel
    trust = torch.where(hinted, HINT_CONFIDENCE, torch.where(filled, OCCLUSION_CONFIDENCE, confidence))
    return fused, trust.to(torch.float32)
