"""The guide's fusion in torch, on the network's device (issue 49): batched, so a GPU frame is
not capped by serial numpy work after the network (~50 ms a frame at 960x540 in numpy).

The same rules as core/matcher.py's numpy reference (occlusion_fill, snap_to_hints,
fuse_with_hints), which the tests hold this code to: the matcher's confident pixels where it has
them, the background in its occlusion-like holes, left of each row's first hint the band line,
elsewhere the network's choice between the nearest hints left and right of the pixel (or its own
value where neither is near it); the confidence of each pixel follows who decided it.
On the CPU this is the same code (torch on the CPU): no second implementation to keep in step.
"""

from __future__ import annotations

import dataclasses

import torch

from stereonet_ros.core.confidence import ConfidenceCalibration
from stereonet_ros.core.matcher import (
    BAND_LINE_CONFIDENCE,
    BAND_LINE_REACH_PX,
    BAND_LINE_RESIDUAL_PX,
    BAND_LINE_ROWS,
    BAND_LINE_SPREAD,
    BAND_LINE_WINDOW_PX,
    HINT_CONFIDENCE,
    OCCLUSION_CONFIDENCE,
    OCCLUSION_MARGIN_PX,
    SNAP_PX,
)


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


def _band_pixels(hints: torch.Tensor, neighbours: tuple[torch.Tensor, ...],
                 reach_px: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The pixels the band line serves and their values: (B, H, W) hints and their _neighbours ->
    (flat indices into the (B, H, W) frame, float32 px), each of up to B * H * reach_px entries.
    The line is computed over each row's reach only and written with index_put: the fusion's
    budget is a few milliseconds a frame (issue 49)."""
    batch, height, width = hints.shape
    # the nearest hint at or right of column 0 is the row's first (a row without any: NaN there)
    first, has_hint = neighbours[1][..., 0].long(), neighbours[3][..., 0] == neighbours[3][..., 0]
    first = torch.where(has_hint, first, width)
    offsets = torch.arange(BAND_LINE_WINDOW_PX, device=hints.device)
    columns = first[..., None] + offsets
    values = hints.gather(-1, columns.clamp(max=width - 1)).double()
    inside = (columns < width) & (values == values)
    count = inside.sum(dim=-1).double()
    x = torch.where(inside, offsets.double(), 0.0)
    d = torch.where(inside, values, 0.0)
    sum_x, sum_xx, sum_d, sum_xd = x.sum(-1), (x * x).sum(-1), d.sum(-1), (x * d).sum(-1)
    slope = (count * sum_xd - sum_x * sum_d) / (count * sum_xx - sum_x ** 2)
    intercept = (sum_d - slope * sum_x) / count
    residual = torch.where(inside, (intercept[..., None] + slope[..., None] * offsets - d).abs(), 0.0).sum(-1) / count
    fits = has_hint & (count >= 0.75 * BAND_LINE_WINDOW_PX) & (residual <= BAND_LINE_RESIDUAL_PX)
    rows = BAND_LINE_ROWS
    padded = torch.nn.functional.pad(torch.where(fits, slope, torch.nan), (rows, rows), value=float("nan"))
    window = padded.unfold(-1, 2 * rows + 1, 1)  # (B, H, 2 * rows + 1): the rows around each row
    low, median, high = torch.nanquantile(window, torch.tensor([0.25, 0.5, 0.75], dtype=window.dtype,
                                                                device=window.device), dim=-1)
    agreeing = fits & ((window == window).sum(dim=-1) >= rows) & (high - low <= BAND_LINE_SPREAD)
    distance = torch.arange(1, reach_px + 1, device=hints.device)  # px left of the row's first hint
    target = first[..., None] - distance  # (B, H, reach_px) columns
    served = agreeing[..., None] & (target >= 0)
    # the row fits in float64, the line in float32: as the numpy reference computes them
    line = (intercept.float()[..., None] - median.float()[..., None] * distance.float()).clamp_(min=0.0)
    row_start = torch.arange(batch * height, device=hints.device).view(batch, height, 1) * width
    return (row_start + target)[served], line[served]


def band_line(hints: torch.Tensor, *, reach_px: int = BAND_LINE_REACH_PX) -> torch.Tensor:
    """The band line (core/matcher.py: band_line's rule): left of each row's first hint, up to
    ``reach_px`` from it, the line through the row's first hints with the slope its neighbouring
    rows agree on. hints: (..., H, W) float32 px, NaN where the matcher is silent -> the same shape,
    float32 px, NaN where the rule does not apply. The row fits are in float64: one window per
    row, cheap on any device."""
    flat = hints.reshape(-1, *hints.shape[-2:])
    index, values = _band_pixels(flat, _neighbours(flat, _known(flat)), reach_px)
    line = torch.full_like(flat, torch.nan)
    line.view(-1)[index] = values
    return line.reshape(hints.shape)


def network_decided(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX) -> torch.Tensor:
    """Where the served output is the network's own: neither hinted nor occlusion-filled nor on
    the band line. hints: (..., H, W) float px, NaN where the matcher is silent -> bool of the same
    shape. What the trainer weights up and its model selection scores (issue 48)."""
    return prepare(hints.reshape(-1, *hints.shape[-2:]), margin_px=margin_px).decided().reshape(hints.shape)


def _snap(fused: torch.Tensor, disparity: torch.Tensor, own_px: torch.Tensor, left_value: torch.Tensor,
          right_value: torch.Tensor, snap_px: float) -> torch.Tensor:
    """The served disparity with the snap where the network decides (core/matcher.py:
    snap_to_hints). A NaN side (no hint there) is never near, and never nearer: its comparisons
    are false; a tie takes the left, as the numpy reference (no nan_to_num or fmin: fewer slow
    passes)."""
    to_left = (left_value - disparity).abs_()
    to_right = (right_value - disparity).abs_()
    near_left = to_left <= snap_px
    snapped = own_px & (near_left | (to_right <= snap_px))
    take_left = near_left & ~(to_right < to_left)
    return torch.where(snapped, torch.where(take_left, left_value, right_value), fused)


@dataclasses.dataclass(frozen=True)
class Prepared:
    """What the fusion needs of a batch's hints alone (prepare): everything but the network's
    output, so the guide computes it on the matcher's thread while the network still runs, and
    only the rest (fuse) follows the network (issue 49). Tensors (B, H, W) on the hints' device,
    except the band line's pixels (flat indices and values, core/fusion.py: _band_pixels)."""

    hints: torch.Tensor
    hinted: torch.Tensor
    filled: torch.Tensor
    left_value: torch.Tensor
    right_value: torch.Tensor
    matched: torch.Tensor  # (B,) bool: the frame has at least one hint
    band: tuple[torch.Tensor, torch.Tensor] | None

    def lined(self) -> torch.Tensor:
        """(B, H, W) bool: the pixels the band line serves."""
        mask = torch.zeros_like(self.hinted)
        if self.band is not None:
            mask.view(-1)[self.band[0]] = True
        return mask

    def decided(self) -> torch.Tensor:
        """(B, H, W) bool: the pixels the network decides (network_decided)."""
        return ~(self.hinted | self.filled | self.lined())


def prepare(hints: torch.Tensor, *, margin_px: float = OCCLUSION_MARGIN_PX, band: bool = True) -> Prepared:
    """The hints' part of the fusion: (B, H, W) float32 px, NaN where the matcher is silent ->
    Prepared (the hinted and occlusion-filled pixels, the row's nearest hints, the band line)."""
    if hints.dim() != 3:
        raise ValueError(f"expected hints of shape (B, H, W), got {tuple(hints.shape)}")
    hinted = _known(hints)
    neighbours = _neighbours(hints, hinted)
    return Prepared(hints=hints, hinted=hinted, filled=_occlusion(neighbours, margin_px),
                    left_value=neighbours[2], right_value=neighbours[3], matched=hinted.flatten(1).any(dim=1),
                    band=_band_pixels(hints, neighbours, BAND_LINE_REACH_PX) if band else None)


def fuse(disparity: torch.Tensor, confidence: torch.Tensor, hints: torch.Tensor | None = None, *,
         margin_px: float = OCCLUSION_MARGIN_PX, snap_px: float | None = SNAP_PX, band: bool = True,
         decided: ConfidenceCalibration | None = None,
         prepared: Prepared | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The served output of a guided batch. disparity, confidence: (B, H, W) float32, the
    network's (px; probability within 2 px); hints: (B, H, W) float32 px, NaN where the matcher is
    silent, or ``prepared``: prepare(hints) made earlier (then margin_px and band are its own);
    all on one device. -> (disparity, confidence), (B, H, W) float32: a hinted pixel takes
    its hint and HINT_CONFIDENCE, an occlusion-filled one the background and OCCLUSION_CONFIDENCE;
    where the network decides, the row's nearest hint on the side nearer the network's value when
    within ``snap_px`` (core/matcher.py: snap_to_hints; None: not), else the network's value, with
    the network's confidence either way; with ``band`` the band line left of each row's first hint
    (band_line) and BAND_LINE_CONFIDENCE there; through ``decided`` where the checkpoint carries that map
    (core/confidence.py: DECIDED_METADATA_KEY; the confidence ranks the snapped pixels too, within
    2 px at 39 % of its lowest fifth and 75 % of its highest on the training pairs), except in a
    frame without any hint, which is the network's alone (its confidence as it is). Other shapes
    (..., H, W) are taken as a batch of H x W frames."""
    if prepared is None:
        if hints is None:
            raise ValueError("fuse needs the hints or their prepare()")
        _check("hints", hints, disparity.shape)
        prepared = prepare(hints.to(disparity.dtype).reshape(-1, *hints.shape[-2:]), margin_px=margin_px, band=band)
    _check("confidence", confidence, disparity.shape)
    shape = disparity.shape
    if prepared.hints.numel() != disparity.numel() or prepared.hints.shape[-2:] != shape[-2:]:
        raise ValueError(f"hints of shape {tuple(prepared.hints.shape)} do not match the disparity's {tuple(shape)}")
    disparity, confidence = disparity.reshape(prepared.hints.shape), confidence.reshape(prepared.hints.shape)
    hinted, filled = prepared.hinted, prepared.filled
    left_value, right_value = prepared.left_value, prepared.right_value
    own_px = ~(filled | hinted)  # where the network decides
    fused = torch.where(own_px, disparity, left_value)  # left_value is the hint at a hinted pixel
    if snap_px is not None:
        fused = _snap(fused, disparity, own_px, left_value, right_value, snap_px)
    if prepared.band is not None:  # left of the row's first hint: never hinted, never occlusion-filled
        lined, line = prepared.band
        fused = fused.contiguous()  # this function's own tensor (a no-op unless strided): written in place
        fused.view(-1)[lined] = line
    own = confidence
    if decided is not None:  # a frame without any hint (a failed or blank matcher) is the network's alone
        own = torch.where(prepared.matched.view(-1, 1, 1), decided.apply_to_probabilities(confidence), confidence)
    trust = torch.where(hinted, HINT_CONFIDENCE, torch.where(filled, OCCLUSION_CONFIDENCE, own))
    if prepared.band is not None:  # the band line's pixels are neither hinted nor filled
        trust = trust.contiguous()
        trust.view(-1)[lined] = BAND_LINE_CONFIDENCE
    return fused.reshape(shape), trust.to(torch.float32).reshape(shape)
