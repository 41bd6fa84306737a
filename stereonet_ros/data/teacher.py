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
import os
import pathlib
import tempfile

import numpy as np

from stereonet_ros.core.matcher import MatcherSettings, confident_from_raw, sgbm_raw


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

    def __init__(self, folder: pathlib.Path | None = None, settings: MatcherSettings = MatcherSettings()) -> None:
        self.folder = pathlib.Path(folder) if folder is not None else default_cache_dir()
        self.settings = settings
        self.computed = 0  # labels computed (not found in the cache) by this object

    def key(self, left: np.ndarray, right: np.ndarray) -> str:
        return hashlib.sha256((pixels_hash(left, right) + self.settings.key()).encode()).hexdigest()

    def labels(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """confident_disparity(left, right, settings), from the cache when it holds them."""
        path = self.folder / f"{self.key(left, right)}.npy"
        if path.is_file():
            raw = np.load(path, allow_pickle=False)
            if raw.shape == left.shape[:2] and raw.dtype == np.int16:
                return confident_from_raw(raw)
        raw = sgbm_raw(left, right, self.settings)
        self.folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=self.folder, suffix=".tmp", delete=False) as handle:
            np.save(handle, raw, allow_pickle=False)
        os.replace(handle.name, path)
        self.computed += 1
        return confident_from_raw(raw)


def with_teacher_labels(files: list, cache: TeacherCache) -> list:
    """SampleFiles of pairs without ground truth -> SampleFiles whose samples carry the teacher's
    labels as their disparity (named ``teacher/<name>``), computed or read from ``cache`` on load."""
    from stereonet_ros.data.readers import SampleFile
    return [SampleFile(f"teacher/{found.name}", functools.partial(_load_with_labels, found, cache)) for found in files]


def _load_with_labels(found, cache: TeacherCache):
    sample = found.load()
    return dataclasses.replace(sample, name=f"teacher/{sample.name}", disparity=cache.labels(sample.left, sample.right),
                               nonoccluded=None, disparity_right=None)


def with_hints(files: list, cache: TeacherCache) -> list:
    """SampleFiles -> SampleFiles whose samples also carry the guide's hints (the matcher's
    confident pixels of ``cache``'s settings, computed or read from it on load), for training and
    validating a hint-aware network; names, images and labels unchanged."""
    from stereonet_ros.data.readers import SampleFile
    return [SampleFile(found.name, functools.partial(_load_with_hints, found, cache)) for found in files]


def _load_with_hints(found, cache: TeacherCache):
    sample = found.load()
    return dataclasses.replace(sample, hints=cache.labels(sample.left, sample.right))


def without_labelled_images(files: list, labelled: list) -> tuple[list, list[str]]:
    """``files`` less the pairs whose left image has the same pixels as a labelled pair's (Middlebury
    2014's training scenes are in both sets: ground truth beats the teacher). Returns (kept, dropped
    names). Reads every image once."""
    labelled_hashes = {pixels_hash(found.load().left) for found in labelled}
    kept, dropped = [], []
    for found in files:
        (dropped if pixels_hash(found.load().left) in labelled_hashes else kept).append(found)
    return kept, [found.name for found in dropped]
