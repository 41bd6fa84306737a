"""The classical matcher: OpenCV SGBM with a left-right check, and its confident pixels.

One home for the teacher's labels (data/teacher.py), the evaluator's baselines
(training/baselines.py) and, later, the frame's guide: each runs the same matcher with the same
settings. Pure OpenCV and numpy, no torch or ROS.
"""

from __future__ import annotations

import dataclasses
import json
import warnings

import cv2
import numpy as np

SGBM_INVALID = -16  # OpenCV's fixed-point "no disparity" for minDisparity = 0: (0 - 1) * 16


@dataclasses.dataclass(frozen=True)
class MatcherSettings:
    """OpenCV StereoSGBM's settings for confident pixels (3-way, P1 = 8 b^2, P2 = 32 b^2 on grey images).

    max_disparity: search range in pixels of the pair as stored (rounded up to a multiple of 16 and
    kept below the image width). uniqueness: percent by which the best cost must beat the second
    (SGBM's uniquenessRatio; the evaluator's baseline uses 10, the teacher's labels a stricter 15).
    left_right_px: largest left-right disparity difference kept (disp12MaxDiff). speckle_window,
    speckle_range: blobs of fewer pixels, within that disparity range, are removed. pad_left:
    both views are first extended on the left by the search range (edge replication), so the
    leftmost columns, which SGBM leaves empty (no candidate fits in the image), are matched too;
    a match that falls in the extension (x - d < 0) is refused, and so is one in that band, or
    landing in the right view's first search columns, that the right view, matched on its own,
    does not confirm (sgbm_raw: the band's refusal) (the guide's matcher; the teacher's labels are
    without it).
    """

    max_disparity: int = 192
    block_size: int = 5
    uniqueness: int = 15
    left_right_px: int = 1
    speckle_window: int = 100
    speckle_range: int = 2
    pad_left: bool = False

    def search_range(self, width: int) -> int:
        wanted = int(np.ceil(max(self.max_disparity, 16) / 16.0) * 16)
        below_width = (width - 1) // 16 * 16
        if below_width < 16:
            raise ValueError(f"an image {width} px wide is too narrow for the teacher (at least 17 px)")
        return min(wanted, below_width)

    def key(self) -> str:
        values = dataclasses.asdict(self)
        if not self.pad_left:  # the cache keys of labels computed before the option existed
            del values["pad_left"]
        else:  # pad_left's answers changed with the band's refusal (issue 48), and again when it
            # reached the matches landing in the right view's first columns: no cache may mix them
            values["band_refusal"] = 2
        return json.dumps(values, sort_keys=True)


def guide_matcher(max_disparity: int) -> MatcherSettings:
    """The guide's matcher: the teacher's settings over the network's search range, the leftmost
    columns matched too (pad_left)."""
    return MatcherSettings(max_disparity=max_disparity, pad_left=True)


def make_sgbm(num_disparities: int, *, block_size: int = 5, uniqueness: int = 10, left_right_px: int = 1,
              speckle_window: int = 100, speckle_range: int = 2, mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY):
    """OpenCV StereoSGBM with the smoothness penalties of OpenCV's sample (P1 = 8 b^2, P2 = 32 b^2)."""
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
                                 P1=8 * block_size ** 2, P2=32 * block_size ** 2, disp12MaxDiff=left_right_px,
                                 uniquenessRatio=uniqueness, speckleWindowSize=speckle_window,
                                 speckleRange=speckle_range, mode=mode)


GUIDES = ("none", "sgbm")  # the guide parameter's values: no matcher, or SGBM's confident pixels
# The confidence of a pixel the guide's hint decides: the guide's matcher (pad_left, the band's
# refusal, range 192) within 2 px of the truth at 93.4 % of its pixels on the 53 labelled training
# pairs (issue 48; 95.7 % in the left band; the development set and DrivingStereo were not used;
# 93.5 % since the refusal also checks the matches landing in the right view's first columns).
HINT_CONFIDENCE = 0.93
# The confidence of a pixel the occlusion fill decides: within 2 px at 73.7 % of them on the same
# training pairs (75.4 % on the development set, 56.3 % on the DrivingStereo frames: a car camera's
# occlusions are filled worse; docs/guide.md).
OCCLUSION_CONFIDENCE = 0.74
# px: how much longer than the disparity jump a hole may be and still be filled as an occlusion;
# 2-32 measured within 0.1 point of bad-2 of each other on both sets (docs/guide.md), 8 chosen.
OCCLUSION_MARGIN_PX = 8.0
# px: where the matcher is silent and the network decides, the row's nearest hint on the side
# whose value is nearer the network's is served when it is within this of it (the network picks
# the surface, the matcher gives its value; snap_to_hints). Chosen on the development set and the
# 53 training pairs (issue 48: 16-64 within 0.05 point of bad-2 of each other there; 24 the best
# margin over the matcher's own fill), the DrivingStereo frames judging.
SNAP_PX = 24.0
# The band line (band_line): where a row's first hint is, the line through its next
# BAND_LINE_WINDOW_PX columns of hints is carried up to BAND_LINE_REACH_PX px to its left, when the
# window is at least three-quarters hinted, the line fits it within BAND_LINE_RESIDUAL_PX px (mean),
# and the rows within BAND_LINE_ROWS above and below agree on its slope (at least BAND_LINE_ROWS of
# them fit, their slopes' interquartile range at most BAND_LINE_SPREAD px/px; their median is used).
# Chosen on the development set and the 53 training pairs (issue 48: a reach of 48-96 px, windows of
# 16-64 px and looser fits measured, docs/guide.md), the DrivingStereo frames judging.
BAND_LINE_WINDOW_PX = 32
BAND_LINE_REACH_PX = 64
BAND_LINE_RESIDUAL_PX = 0.3
BAND_LINE_ROWS = 16
BAND_LINE_SPREAD = 0.05
# The confidence of a pixel the band line decides: within 2 px at 72.1 % of them on the 53 training
# pairs (79.1 % on the development set, 80.4 % on the DrivingStereo frames).
BAND_LINE_CONFIDENCE = 0.72


def grey(image: np.ndarray, color_order: str = "rgb") -> np.ndarray:
    """(H, W, 3) uint8 in ``color_order`` ("rgb" or "bgr") or (H, W) grey -> (H, W) grey uint8."""
    if image.ndim != 3:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if color_order == "bgr" else cv2.COLOR_RGB2GRAY)


def sgbm_raw(left: np.ndarray, right: np.ndarray, settings: MatcherSettings) -> np.ndarray:
    """SGBM's fixed-point output, (H, W) int16, 1/16 px; SGBM_INVALID (or below) where it gave up."""
    if left.shape != right.shape:
        raise ValueError(f"views differ in size ({left.shape[1]}x{left.shape[0]} vs {right.shape[1]}x{right.shape[0]})")
    search = settings.search_range(left.shape[1])
    matcher = make_sgbm(search, block_size=settings.block_size,
                        uniqueness=settings.uniqueness, left_right_px=settings.left_right_px,
                        speckle_window=settings.speckle_window, speckle_range=settings.speckle_range)
    if not settings.pad_left:
        return matcher.compute(grey(left), grey(right))
    left, right = grey(left), grey(right)
    views = (cv2.copyMakeBorder(view, 0, 0, search, 0, cv2.BORDER_REPLICATE) for view in (left, right))
    raw = matcher.compute(*views)[:, search:]
    # Only the band (x < search) can hold a match in the extension (d < search), and only the
    # first two search ranges a match landing in the right view's first search columns: the rest
    # is SGBM's ordinary output, left untouched (full-frame numpy passes cost the matcher ~20 ms).
    band = raw[:, :search]
    # A match in the extension is no match: the right view's pixel x - d must be in the image.
    band[band.astype(np.int32) > 16 * np.arange(band.shape[1], dtype=np.int32)[None, :]] = SGBM_INVALID
    _band_refusal(raw, left, right, matcher, search, settings.left_right_px)
    return raw


def _band_refusal(raw: np.ndarray, left: np.ndarray, right: np.ndarray, matcher, search: int,
                  tolerance_px: int) -> None:
    """The padded matcher's band (x < search, the columns only the extension lets SGBM match),
    and every match landing in the right view's first search columns (x - d < search), kept only
    where the right view, matched on its own, agrees: |d_R(x - d) - d| <= tolerance_px.

    There SGBM's own left-right check shares the extension's costs. In the band a pixel whose true
    match lies outside the right view (x < its disparity) takes a false match, often near zero,
    that the occlusion fill then spreads along the row (issue 48: the bundled bedroom pair's
    streak); just right of the band, a bare wall takes false matches at the far end of the range
    (the same pair: a column of 191 px hints at x = 192, rows 160-196, which the snap then spread
    as a bar). d_R comes from the pair mirrored (right view first, both flipped) over the first
    2 * search columns: there the right view's first search columns are SGBM's ordinary columns,
    the left view's extension out of reach; checking the matches that land there too lowered the
    served EPE and bad-2 on all three sets (docs/guide.md, "The refusal beside the band"). raw,
    left, right: (H, W) int16 (1/16 px) and grey uint8; the refused pixels of raw become
    SGBM_INVALID, in place."""
    width = min(raw.shape[1], 2 * search)
    # narrower than two search ranges: the mirrored pair gets an extension of its own, so that every
    # one of the right view's first search columns has its candidates
    pad = 2 * search - width
    views = (cv2.copyMakeBorder(np.ascontiguousarray(view[:, width - 1::-1]), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
             for view in (right, left))
    mirrored = matcher.compute(*views)[:, pad:][:, ::-1]  # (H, width): d_R (1/16 px) by the right view's column
    # d < search, so a match landing in the right view's first search columns lies in x < width
    region = raw[:, :width].astype(np.int32)
    columns = np.arange(width)[None, :]
    x_right = columns - np.rint(region / 16.0).astype(np.int32)
    confirmed = mirrored[np.arange(raw.shape[0])[:, None], np.clip(x_right, 0, width - 1)].astype(np.int32)
    agree = (confirmed > 0) & (np.abs(confirmed - region) <= 16 * tolerance_px)
    checked = (region > 0) & ((columns < search) | (x_right < search))
    raw[:, :width][checked & ~agree] = SGBM_INVALID


def confident_from_raw(raw: np.ndarray) -> np.ndarray:
    """(H, W) float32 px: SGBM's disparity where it kept a positive match, NaN elsewhere."""
    labels = np.multiply(raw, np.float32(1 / 16), dtype=np.float32)  # one pass (1/16 is exact)
    labels[raw <= 0] = np.nan
    return labels


def confident_disparity(left: np.ndarray, right: np.ndarray,
                        settings: MatcherSettings = MatcherSettings()) -> np.ndarray:
    """SGBM's confident pixels for one rectified pair (the teacher's labels): left, right (H, W, 3)
    RGB or (H, W) grey uint8 -> (H, W) float32 px of the left view (x_right = x_left - d), NaN
    where SGBM kept no match."""
    return confident_from_raw(sgbm_raw(left, right, settings))


def guide_hints(left: np.ndarray, right: np.ndarray, settings: MatcherSettings, *,
                color_order: str = "rgb") -> np.ndarray:
    """The guide's hints for one frame: confident_disparity of the pair (uint8 or uint16 images,
    grey or in ``color_order``), (H, W) float32 px, NaN where the matcher is silent. A pair the
    matcher cannot take (narrower than 17 px) has no hints: all NaN."""
    if left.dtype != np.uint8:  # SGBM takes 8-bit images: uint16 at full scale (pipeline/bit_depth.py), floats 0..1
        scale = 255.0 / 65535.0 if left.dtype == np.uint16 else 255.0
        # rounded, not truncated: an 8-bit level v at 16 bits (about v * 257) lands on v, not on v - 1
        left, right = ((view.astype(np.float32) * scale + 0.5).clip(0, 255).astype(np.uint8) for view in (left, right))
    try:
        raw = sgbm_raw(grey(left, color_order), grey(right, color_order), settings)
    except ValueError:
        return np.full(left.shape[:2], np.nan, dtype=np.float32)
    return confident_from_raw(raw)


def _nearest_known(hints: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel the value and column of the nearest known pixel at or left of it in its row
    (column -1 and value NaN where there is none)."""
    height, width = hints.shape
    columns = np.maximum.accumulate(np.where(known, np.arange(width)[None, :], -1), axis=1)
    values = np.where(columns >= 0, hints[np.arange(height)[:, None], np.maximum(columns, 0)], np.nan)
    return values, columns


def occlusion_fill(hints: np.ndarray, *, margin_px: float = OCCLUSION_MARGIN_PX) -> np.ndarray:
    """The matcher's holes that look like occlusions, filled with the background: a run of
    silent pixels in a row whose right neighbour is nearer (larger disparity dR) than its left one
    (dL) by more than 1 px, and no longer than dR - dL + ``margin_px`` (what the foreground hides
    of the background in the left view), takes dL. (H, W) float32 px, NaN elsewhere."""
    known = np.isfinite(hints)
    left_value, left_column = _nearest_known(hints, known)
    right_value, right_column = (a[:, ::-1] for a in _nearest_known(hints[:, ::-1], known[:, ::-1]))
    right_column = hints.shape[1] - 1 - right_column  # back to this image's columns (width where none)
    length = right_column - left_column - 1
    jump = right_value - left_value
    with np.errstate(invalid="ignore"):
        occluded = ~known & (left_column >= 0) & (right_column < hints.shape[1]) & (jump > 1.0) & \
            (length <= jump + margin_px)
    return np.where(occluded, left_value, np.nan).astype(np.float32)


def snap_to_hints(disparity: np.ndarray, hints: np.ndarray, *, snap_px: float = SNAP_PX) -> np.ndarray:
    """The row's nearest known hint to the left or to the right of each pixel, whichever is nearer
    the network's ``disparity`` there (the left one on a tie), where it is within ``snap_px`` of
    it; NaN elsewhere. disparity, hints: (H, W) float px (hints NaN where the matcher is silent)
    -> (H, W) float32 px. The fusion serves it where the network decides (issue 48: there the
    network's own value was wrong by more than 2 px at 63 % / 42 % of the pixels; its choice of
    side, with the matcher's value, at 48 % / 28 %)."""
    known = np.isfinite(hints)
    left_value, _ = _nearest_known(hints, known)
    right_value = _nearest_known(hints[:, ::-1], known[:, ::-1])[0][:, ::-1]
    with np.errstate(invalid="ignore"):
        to_left = np.nan_to_num(np.abs(left_value - disparity), nan=np.inf)
        to_right = np.nan_to_num(np.abs(right_value - disparity), nan=np.inf)
        nearer = np.where(to_left <= to_right, left_value, right_value)
        return np.where(np.minimum(to_left, to_right) <= snap_px, nearer, np.nan).astype(np.float32)


def band_line(hints: np.ndarray, *, reach_px: int = BAND_LINE_REACH_PX) -> np.ndarray:
    """The band line: the pixels left of each row's first hint (the left band, where the match
    often lies outside the right view and the matcher has nothing to say), up to ``reach_px`` from
    it, take the line through the row's first BAND_LINE_WINDOW_PX columns of hints, with the
    slope its neighbouring rows agree on (the thresholds: BAND_LINE_* above), clipped at 0.
    A slanted surface keeps its slant into the band, where the snap would hold the first hint's
    value (issue 48). hints: (H, W) float px, NaN where the matcher is silent -> (H, W) float32 px,
    NaN where the rule does not apply. core/fusion.py: band_line is the same rule in torch."""
    height, width = hints.shape
    known = np.isfinite(hints)
    has_hint = known.any(axis=1)
    first = np.where(has_hint, known.argmax(axis=1), width)
    offsets = np.arange(BAND_LINE_WINDOW_PX)
    columns = first[:, None] + offsets[None, :]
    values = hints[np.arange(height)[:, None], np.minimum(columns, width - 1)].astype(np.float64)
    inside = (columns < width) & np.isfinite(values)
    count = inside.sum(axis=1)
    x = np.where(inside, offsets[None, :], 0.0)
    d = np.where(inside, values, 0.0)
    sum_x, sum_xx, sum_d, sum_xd = x.sum(1), (x * x).sum(1), d.sum(1), (x * d).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = (count * sum_xd - sum_x * sum_d) / (count * sum_xx - sum_x ** 2)
        intercept = (sum_d - slope * sum_x) / count
        fitted = intercept[:, None] + slope[:, None] * offsets[None, :]
        residual = np.where(inside, np.abs(fitted - d), 0.0).sum(1) / count
    fits = has_hint & (count >= 0.75 * BAND_LINE_WINDOW_PX) & (residual <= BAND_LINE_RESIDUAL_PX)
    padded = np.pad(np.where(fits, slope, np.nan), BAND_LINE_ROWS, constant_values=np.nan)
    window = np.lib.stride_tricks.sliding_window_view(padded, 2 * BAND_LINE_ROWS + 1)  # (H, 2 * rows + 1)
    agreeing = np.isfinite(window).sum(axis=1) >= BAND_LINE_ROWS
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows: refused below
        low, median, high = np.nanpercentile(window, (25, 50, 75), axis=1)
    agreeing &= fits & (high - low <= BAND_LINE_SPREAD)
    distance = np.where(agreeing, first, 0)[:, None] - np.arange(width)[None, :]
    inside_reach = (distance > 0) & (distance <= reach_px)
    # the line in float32, the row fits in float64: as core/fusion.py computes it, to the bit
    line = np.maximum(intercept.astype(np.float32)[:, None]
                      - median.astype(np.float32)[:, None] * distance.astype(np.float32), np.float32(0))
    return np.where(inside_reach, line, np.float32(np.nan)).astype(np.float32)


def fuse_with_hints(disparity: np.ndarray, hints: np.ndarray, *, occlusions: bool = True,
                    background: np.ndarray | None = None, snap_px: float | None = SNAP_PX,
                    band: bool = True) -> np.ndarray:
    """The guide's fusion (no training): the matcher's confident pixels where it has them, with
    ``occlusions`` the background in its occlusion-like holes (occlusion_fill; ``background`` if
    already computed), with ``snap_px`` the nearer side's hint where the network's value picks one
    (snap_to_hints; None: not), with ``band`` the band line left of each row's first hint
    (band_line), the network's disparity elsewhere. disparity: (H, W) float px, the network's;
    hints: (H, W) float px, NaN where the matcher is silent (confident_disparity)."""
    if disparity.shape != hints.shape:
        raise ValueError(f"hints {hints.shape[1]}x{hints.shape[0]} do not match the disparity "
                         f"{disparity.shape[1]}x{disparity.shape[0]}")
    fused = np.where(np.isfinite(hints), hints, disparity)
    if snap_px is not None:
        snapped = snap_to_hints(disparity, hints, snap_px=snap_px)
        fused = np.where(np.isfinite(snapped), snapped, fused)
    if band:  # left of the row's first hint: never hinted, never occlusion-filled
        line = band_line(hints)
        fused = np.where(np.isfinite(line), line, fused)
    if occlusions:
        background = occlusion_fill(hints) if background is None else background
        fused = np.where(np.isfinite(background), background, fused)
    return fused.astype(np.float32)


def fill_from_left(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """KITTI devkit-style hole filling: each invalid pixel takes the nearest valid value to its left
    in the same row (rows starting invalid take the first valid value, the nearest to their right;
    a row with no valid pixel is 0). disparity, valid: (H, W) -> (H, W) float32 px."""
    filled = disparity.astype(np.float32).copy()
    height, width = filled.shape
    columns = np.where(valid, np.arange(width)[None, :], -1)
    last_valid = np.maximum.accumulate(columns, axis=1)
    rows = np.arange(height)[:, None]
    has_left = last_valid >= 0
    filled = np.where(has_left, filled[rows, np.maximum(last_valid, 0)], filled)
    first_valid = np.argmax(valid, axis=1)
    any_valid = valid.any(axis=1)
    leading = ~has_left & any_valid[:, None]
    filled[leading] = np.broadcast_to(filled[np.arange(height), first_valid][:, None], filled.shape)[leading]
    filled[~any_valid] = 0.0
    return filled


def matcher_fill(hints: np.ndarray, *, margin_px: float = OCCLUSION_MARGIN_PX) -> np.ndarray:
    """The guide's matcher with no network (issue 48's yardstick for what the network adds): its
    confident pixels, the background in its occlusion-like holes (occlusion_fill), every other
    hole from the nearest known pixel to its left in the row, those with none to their left from
    the nearest to their right (fill_from_left; a row without any hint is 0).
    hints: (H, W) float px, NaN where the matcher is silent -> (H, W) float32 px, every pixel set."""
    background = occlusion_fill(hints, margin_px=margin_px)
    known = np.isfinite(hints) | np.isfinite(background)
    return fill_from_left(np.where(np.isfinite(hints), hints, np.where(known, background, 0.0)), known)
