"""The guide's fusion in torch, on the network's device (issue 49): batched, so a GPU frame is
not capped by serial numpy work after the network (~50 ms a frame at 960x540 in numpy).

The same rules as core/matcher.py's numpy reference (occlusion_fill, snap_to_hints,
fuse_with_hints), which the tests hold this code to: the matcher's confident pixels where it has
them, the background in its occlusion-like holes, elsewhere the network's choice between the
nearest hints left and right of the pixel (or its own value where neither is near it); the
confidence of each pixel follows who decided it.
On the CPU this is the same code (torch on the CPU): no second implementation to keep in step.
"""

from __future__ import annotations

import torch

from stereonet_ros.core.confidence import ConfidenceCalibration
from stereonet_ros.core.matcher import HINT_CONFIDENCE, OCCLUSION_CONFIDENCE, OCCLUSION_MARGIN_PX, SNAP_PX


def _check(name: str, tensor: torch.Tensor, shape: torch.Size) -> None:
    if tensor.shape != shape:
        raise ValueError(f"{name} of shape {tuple(tensor.shape)} does not match the disparity's {tuple(shape)}")


def _neighbours(hints: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(B, H, W) hints and their known mask -> the column and the value of the nearest known pixel
    at or left of each pixel in its row, and at or right of it: (left_column, right_column,
    left_value, right_value), a value NaN where there is none (the sentinels below)."""
    width = hints.shape[-1]
    # int32 columns: half the memory traffic of int64 (cummax, cummin and flip take them)
    columns = torch.arange(width, device=hints.device, dtype=torch.int32).expand_as(hints)
    left_column = torch.where(known, columns, 0).cummax(dim=-1).values
    right_column = torch.where(known, columns, width - 1).flip(-1).cummin(dim=-1).values.flip(-1)
    return left_column, right_column, hints.gather(-1, left_column.long()), hints.gather(-1, right_column.long())


def _occlusion(neighbours: tuple[torch.Tensor, ...], margin_px: float) -> torch.Tensor:
    """The matcher's holes that the occlusion rule fills (B, H, W) bool, from _neighbours.

    Sentinels instead of masks: a row with no known pixel to the left points at column 0 and one
    with none to the right at column W - 1; that column is then unknown too, so its value is NaN,
    the jump NaN and every comparison false. A known pixel has length -1 and jump 0: never filled.
    (Fewer full-frame passes: fuse() at 960x540 on a 2-core Zen 3 went from 13.8 to 8.6 ms.)"""
    left_column, right_column, left_value, right_value = neighbours
    jump = right_value - left_value
    return (jump > 1.0) & ((right_column - left_column - 1) <= jump + margin_px)


def _known(hints: torch.Tensor) -> torch.Tensor:
    return hints == hints  # not NaN: hints are finite or NaN, and one comparison is a quarter of isfinite's work


def occlusion_fill(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """The matcher's occlusion-like holes filled with the background (core/matcher.py:
    occlusion_fill's rule). hints: (B, H, W) float32 px, NaN where the matcher is silent ->
    (B, H, W) float32 px, the left neighbour's disparity in filled pixels, NaN elsewhere."""
    neighbours = _neighbours(hints, _known(hints))
    return torch.where(_occlusion(neighbours, margin_px), neighbours[2], torch.nan)


def network_decided(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """Where the served output is the network's own: neither hinted nor occlusion-filled.
    hints: (..., H, W) float px, NaN where the matcher is silent -> bool of the same shape. What
    the trainer weights up and its model selection scores (issue 48)."""
    known = _known(hints)
    return ~known & ~_occlusion(_neighbours(hints, known), margin_px)


def fuse(disparity: torch.Tensor, confidence: torch.Tensor, hints: torch.Tensor, *,
         margin_px: float = OCCLUSION_MARGIN_PX, snap_px: float | None = SNAP_PX,
         decided: ConfidenceCalibration | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The served output of a guided batch. disparity, confidence: (B, H, W) float32, the
    network's (px; probability within 2 px); hints: (B, H, W) float32 px, NaN where the matcher is
    silent; all on one device. -> (disparity, confidence), (B, H, W) float32: a hinted pixel takes
    its hint and HINT_CONFIDENCE, an occlusion-filled one the background and OCCLUSION_CONFIDENCE;
    where the network decides, the row's nearest hint on the side nearer the network's value when
    within ``snap_px`` (core/matcher.py: snap_to_hints; None: not), else the network's value, with
    the network's confidence either way, through ``decided`` where the checkpoint carries that map
    (core/confidence.py: DECIDED_METADATA_KEY; the confidence ranks the snapped pixels too, within
    2 px at 39 % of its lowest fifth and 75 % of its highest on the training pairs), except in a
    frame without any hint, which is the network's alone (its confidence as it is)."""
    _check("confidence", confidence, disparity.shape)
    _check("hints", hints, disparity.shape)
    hints = hints.to(disparity.dtype)
    hinted = _known(hints)
    neighbours = _neighbours(hints, hinted)
    filled, left_value, right_value = _occlusion(neighbours, margin_px), neighbours[2], neighbours[3]
    own_px = ~(filled | hinted)  # where the network decides
    fused = torch.where(own_px, disparity, left_value)  # left_value is the hint at a hinted pixel
    if snap_px is not None:
        # NaN (no hint on that side) is never nearer; a tie takes the left, as the numpy reference
        to_left = (left_value - disparity).abs().nan_to_num(nan=torch.inf)
        to_right = (right_value - disparity).abs().nan_to_num(nan=torch.inf)
        snapped = own_px & (torch.minimum(to_left, to_right) <= snap_px)
        fused = torch.where(snapped, torch.where(to_left <= to_right, left_value, right_value), fused)
    own = confidence
    if decided is not None:  # a frame without any hint (a failed or blank matcher) is the network's alone
        matched = hinted.flatten(1).any(dim=1).view(-1, *([1] * (hinted.dim() - 1)))
        own = torch.where(matched, decided.apply_to_probabilities(confidence), confidence)
    trust = torch.where(hinted, HINT_CONFIDENCE, torch.where(filled, OCCLUSION_CONFIDENCE, own))
    return fused, trust.to(torch.float32)
