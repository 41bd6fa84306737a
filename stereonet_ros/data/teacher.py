"""The teacher: a classical matcher's confident pixels as labels for real pairs without ground truth.

A network trained on a few labelled scenes is imprecise on the real images it has not seen; a
classical matcher with a left-right check is precise where it answers (on the round-two training
pairs SGBM's surviving pixels had bad-2 7 % at 76 % density, the network 36 % everywhere). So every
real pair without ground truth gets SGBM's surviving disparities as its ground truth, NaN elsewhere,
and trains exactly like a labelled pair: scaled, cropped and masked by the same code (Tonioni et
al., "Unsupervised Adaptation for Deep Stereo", ICCV 2017, adapted a network with a classical
matcher's confidence-filtered disparities the same way).

Labels are computed once per pair and kept in a cache folder outside the data (the shared data is
read-only in CI), keyed by a hash of the decoded pixels and of the matcher's settings: a changed
image or setting is a new key, never a stale label.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import tempfile

import cv2
import numpy as np

SGBM_INVALID = -16  # OpenCV's fixed-point "no disparity" for minDisparity = 0: (0 - 1) * 16


@dataclasses.dataclass(frozen=True)
class TeacherSettings:
    """OpenCV StereoSGBM's settings for the labels (3-way, P1 = 8 b^2, P2 = 32 b^2 on grey images).

    max_disparity: search range in pixels of the pair as stored (rounded up to a multiple of 16 and
    kept below the image width). uniqueness: percent by which the best cost must beat the second
    (SGBM's uniquenessRatio; the evaluator's baseline uses 10, the labels a stricter 15).
    left_right_px: largest left-right disparity difference kept (disp12MaxDiff). speckle_window,
    speckle_range: blobs of fewer pixels, within that disparity range, are removed.
    """

    max_disparity: int = 192
    block_size: int = 5
    uniqueness: int = 15
    left_right_px: int = 1
    speckle_window: int = 100
    speckle_range: int = 2

    def search_range(self, width: int) -> int:
        wanted = int(np.ceil(max(self.max_disparity, 16) / 16.0) * 16)
        below_width = (width - 1) // 16 * 16
        if below_width < 16:
            raise ValueError(f"an image {width} px wide is too narrow for the teacher (at least 17 px)")
        return min(wanted, below_width)

    def key(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


def make_sgbm(num_disparities: int, *, block_size: int = 5, uniqueness: int = 10, left_right_px: int = 1,
              speckle_window: int = 100, speckle_range: int = 2, mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY):
    """OpenCV StereoSGBM with the smoothness penalties of OpenCV's sample (P1 = 8 b^2, P2 = 32 b^2)."""
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
                                 P1=8 * block_size ** 2, P2=32 * block_size ** 2, disp12MaxDiff=left_right_px,
                                 uniquenessRatio=uniqueness, speckleWindowSize=speckle_window,
                                 speckleRange=speckle_range, mode=mode)


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) grey uint8 -> (H, W) grey uint8."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def teacher_raw(left: np.ndarray, right: np.ndarray, settings: TeacherSettings) -> np.ndarray:
    """SGBM's fixed-point output, (H, W) int16, 1/16 px; SGBM_INVALID (or below) where it gave up."""
    if left.shape != right.shape:
        raise ValueError(f"views differ in size ({left.shape[1]}x{left.shape[0]} vs {right.shape[1]}x{right.shape[0]})")
    matcher = make_sgbm(settings.search_range(left.shape[1]), block_size=settings.block_size,
                        uniqueness=settings.uniqueness, left_right_px=settings.left_right_px,
                        speckle_window=settings.speckle_window, speckle_range=settings.speckle_range)
    return matcher.compute(grey(left), grey(right))


def labels_from_raw(raw: np.ndarray) -> np.ndarray:
    """(H, W) float32 px: SGBM's disparity where it kept a positive match, NaN elsewhere."""
    labels = raw.astype(np.float32) / 16.0
    labels[raw <= 0] = np.nan
    return labels


def teacher_labels(left: np.ndarray, right: np.ndarray, settings: TeacherSettings = TeacherSettings()) -> np.ndarray:
    """The teacher's labels for one rectified pair: left, right (H, W, 3) RGB uint8 -> (H, W)
    float32 px of the left view (x_right = x_left - d), NaN where SGBM kept no match."""
    return labels_from_raw(teacher_raw(left, right, settings))


def pixels_hash(*images: np.ndarray) -> str:
    """sha256 of the decoded pixels with their shapes and types (a re-encoded PNG keeps its key)."""
    digest = hashlib.sha256()
    for image in images:
        digest.update(f"{image.shape}{image.dtype}".encode())
        digest.update(np.ascontiguousarray(image).tobytes())
    return digest.hexdigest()


def default_cache_dir() -> pathlib.Path:
    """$STEREONET_TEACHER_CACHE, else $XDG_CACHE_HOME/stereonet_ros/teacher (~/.cache by default)."""
    if os.environ.get("STEREONET_TEACHER_CACHE"):
        return pathlib.Path(os.environ["STEREONET_TEACHER_CACHE"])
    base = pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache")
    return base / "stereonet_ros" / "teacher"


class TeacherCache:
    """Labels on disk, one ``<key>.npy`` (SGBM's int16 output, exact) per pair and settings; a
    label is written to a temporary file and renamed, so a killed run leaves no half-written one."""

    def __init__(self, folder: pathlib.Path | None = None, settings: TeacherSettings = TeacherSettings()) -> None:
        self.folder = pathlib.Path(folder) if folder is not None else default_cache_dir()
        self.settings = settings
        self.computed = 0  # labels computed (not found in the cache) by this object

    def key(self, left: np.ndarray, right: np.ndarray) -> str:
        return hashlib.sha256((pixels_hash(left, right) + self.settings.key()).encode()).hexdigest()

    def labels(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """teacher_labels(left, right, settings), from the cache when it holds them."""
        path = self.folder / f"{self.key(left, right)}.npy"
        if path.is_file():
            raw = np.load(path, allow_pickle=False)
            if raw.shape == left.shape[:2] and raw.dtype == np.int16:
                return labels_from_raw(raw)
        raw = teacher_raw(left, right, self.settings)
        self.folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=self.folder, suffix=".tmp", delete=False) as handle:
            np.save(handle, raw, allow_pickle=False)
        os.replace(handle.name, path)
        self.computed += 1
        return labels_from_raw(raw)


def with_teacher_labels(files: list, cache: TeacherCache) -> list:
    """SampleFiles of pairs without ground truth -> SampleFiles whose samples carry the teacher's
    labels as their disparity (named ``teacher/<name>``), computed or read from ``cache`` on load."""
    from stereonet_ros.data.readers import SampleFile
    return [SampleFile(f"teacher/{found.name}", functools.partial(_load_with_labels, found, cache)) for found in files]


def _load_with_labels(found, cache: TeacherCache):
    sample = found.load()
    return dataclasses.replace(sample, name=f"teacher/{sample.name}", disparity=cache.labels(sample.left, sample.right),
                               nonoccluded=None, disparity_right=None)


def without_labelled_images(files: list, labelled: list) -> tuple[list, list[str]]:
    """``files`` less the pairs whose left image has the same pixels as a labelled pair's (Middlebury
    2014's training scenes are in both sets: ground truth beats the teacher). Returns (kept, dropped
    names). Reads every image once."""
    labelled_hashes = {pixels_hash(found.load().left) for found in labelled}
    kept, dropped = [], []
    for found in files:
        (dropped if pixels_hash(found.load().left) in labelled_hashes else kept).append(found)
    return kept, [found.name for found in dropped]
