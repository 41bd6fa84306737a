"""Readers for the stereo benchmarks users have, each in its own layout and format.

Every reader lists what it finds as SampleFile (a name and a loader) without reading pixels;
``load()`` gives a StereoSample (numpy, left-image disparity convention x_right = x_left - d,
NaN = no ground truth). open_dataset() wraps a reader as a lazy torch Dataset for the trainer
and evaluator, so Scene Flow's 35,000 pairs cost a file list, not 100 GB of memory.

* Scene Flow (FlyingThings3D, Driving, Monkaa): frames_cleanpass|frames_finalpass/**/left/*.png
  with disparity/**/left/*.pfm (and right/*.pfm when present). Dense float PFM.
* KITTI 2012 (colored_0, colored_1, disp_occ|disp_noc) and 2015 (image_2, image_3,
  disp_occ_0|disp_noc_0): uint16 PNG, d = value / 256, 0 = no ground truth. The non-occluded mask
  comes from the noc map when the folder has it.
* Middlebury 2014 (im0.png, im1.png, disp0GT.pfm or disp0.pfm, calib.txt with ndisp): inf = unknown.
* Middlebury 2001-2006 (imL.png/imR.png or view1/view5, groundtruth.png or disp*.png, 8-bit scaled:
  d = value / scale with scale from info.txt, 0 = unknown; nonocc.png mask when present).
* A plain folder: left/, right/, disparity/ with matching names (PNG/PFM/NPY disparity; PNG uint16
  is read as value / 256 like KITTI, 8-bit PNG as value).
* Unlabelled pairs (the self-supervised term, the teacher): every folder below the root holding
  im0.png and im1.png (the Middlebury 2014 and ETH3D two-view layout); their disparity is all NaN.
* Sequences without ground truth: every ``left/`` folder below the root with a ``right/`` beside it
  holding the same file names (``<source>/<sequence>/{left,right}/NNNNNN.png``); disparity all NaN.
  A sequence's frames are alike, so :func:`scene_of` names the sequence, for splits by scene.
* Frame folders (DrivingStereo as ``../shared/data/adapt`` holds it): each folder under the root
  with left.(png|jpg) and right.(png|jpg), and disparity.png (uint16: d = value / 256; 8-bit: d =
  value; 0 = unknown) where there is ground truth.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import re
from collections.abc import Callable

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from stereonet_ros.core.predictor import image_to_tensor
from stereonet_ros.data.datasets import disparity_tensor


@dataclasses.dataclass
class StereoSample:
    """left, right: (H, W, 3) uint8 RGB; disparity: (H, W) float32 px, NaN = unknown;
    nonoccluded: (H, W) bool or None; max_disparity: the benchmark's stated range, or None;
    hints: (H, W) float32 px, the guide's matcher's confident pixels (NaN elsewhere), or None."""

    name: str
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    nonoccluded: np.ndarray | None = None
    max_disparity: float | None = None
    disparity_right: np.ndarray | None = None
    hints: np.ndarray | None = None


def read_pfm(path: str | pathlib.Path) -> np.ndarray:
    """A PFM file as (H, W) or (H, W, 3) float32, top row first (PFM stores rows bottom-up; a
    negative scale means little-endian)."""
    with open(path, "rb") as handle:
        header = handle.readline().decode("ascii").strip()
        if header not in ("Pf", "PF"):
            raise ValueError(f"{path}: not a PFM file (header {header!r})")
        dimensions = handle.readline().decode("ascii")
        while dimensions.startswith("#"):
            dimensions = handle.readline().decode("ascii")
        width, height = (int(v) for v in dimensions.split())
        scale = float(handle.readline().decode("ascii").strip())
        channels = 3 if header == "PF" else 1
        data = np.fromfile(handle, dtype="<f4" if scale < 0 else ">f4", count=width * height * channels)
    if data.size != width * height * channels:
        raise ValueError(f"{path}: truncated PFM ({data.size} of {width * height * channels} values)")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: str | pathlib.Path, array: np.ndarray) -> None:
    array = np.asarray(array, dtype="<f4")
    header = "PF" if array.ndim == 3 else "Pf"
    with open(path, "wb") as handle:
        handle.write(f"{header}\n{array.shape[1]} {array.shape[0]}\n-1.0\n".encode("ascii"))
        np.flipud(array).tofile(handle)


def _rgb(path: pathlib.Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read image {path}")
    return image[..., ::-1].copy()


def _kitti_disparity(path: pathlib.Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise ValueError(f"{path}: expected a 16-bit KITTI disparity PNG")
    disparity = raw.astype(np.float32) / 256.0
    disparity[raw == 0] = np.nan
    return disparity


@dataclasses.dataclass(frozen=True)
class SampleFile:
    """One pair found on disk and not read yet: listing a dataset costs a directory scan, and
    ``load()`` reads the pair's files (StereoSample) when it is used."""

    name: str
    load: Callable[[], StereoSample]


def read_sceneflow(root: pathlib.Path, *, passes: tuple[str, ...] = ("frames_cleanpass", "frames_finalpass")):
    for pass_name in passes:
        for left in sorted((root / pass_name).rglob("left/*.png")):
            relative = left.relative_to(root / pass_name)
            disparity_path = (root / "disparity" / relative).with_suffix(".pfm")
            if disparity_path.is_file():
                name = f"sceneflow/{pass_name}/{relative.with_suffix('')}"
                yield SampleFile(name, functools.partial(_load_sceneflow, name, left, disparity_path))


def _load_sceneflow(name: str, left: pathlib.Path, disparity_path: pathlib.Path) -> StereoSample:
    right_disparity = pathlib.Path(str(disparity_path).replace("/left/", "/right/"))
    return StereoSample(name=name, left=_rgb(left), right=_rgb(pathlib.Path(str(left).replace("/left/", "/right/"))),
                        disparity=read_pfm(disparity_path),
                        disparity_right=read_pfm(right_disparity) if right_disparity.is_file() else None)


def read_kitti(root: pathlib.Path, *, year: int):
    training = root / "training" if (root / "training").is_dir() else root
    folders = (("colored_0", "colored_1", "disp_occ", "disp_noc") if year == 2012 else
               ("image_2", "image_3", "disp_occ_0", "disp_noc_0"))
    for disparity_path in sorted((training / folders[2]).glob("*_10.png")):
        name = f"kitti{year}/{disparity_path.stem}"
        yield SampleFile(name, functools.partial(_load_kitti, name, training, folders, disparity_path.name))


def _load_kitti(name: str, training: pathlib.Path, folders: tuple[str, ...], filename: str) -> StereoSample:
    left_dir, right_dir, occ, noc = folders
    noc_path = training / noc / filename
    return StereoSample(name=name, left=_rgb(training / left_dir / filename),
                        right=_rgb(training / right_dir / filename),
                        disparity=_kitti_disparity(training / occ / filename),
                        nonoccluded=np.isfinite(_kitti_disparity(noc_path)) if noc_path.is_file() else None)


def read_middlebury2014(root: pathlib.Path):
    for scene in sorted(p for p in [root, *root.iterdir()] if p.is_dir() and (p / "im0.png").is_file()):
        ground_truth = next((scene / n for n in ("disp0GT.pfm", "disp0.pfm") if (scene / n).is_file()), None)
        if ground_truth is not None:
            name = f"middlebury2014/{scene.name}"
            yield SampleFile(name, functools.partial(_load_middlebury2014, name, scene, ground_truth))


def _load_middlebury2014(name: str, scene: pathlib.Path, ground_truth: pathlib.Path) -> StereoSample:
    disparity = read_pfm(ground_truth)
    disparity[~np.isfinite(disparity)] = np.nan
    max_disparity = None
    calib = scene / "calib.txt"
    if calib.is_file():
        match = re.search(r"ndisp\s*=\s*(\d+)", calib.read_text())
        max_disparity = float(match.group(1)) if match else None
    mask_path = scene / "mask0nocc.png"
    nonoccluded = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) == 255 if mask_path.is_file() else None
    return StereoSample(name=name, left=_rgb(scene / "im0.png"), right=_rgb(scene / "im1.png"), disparity=disparity,
                        nonoccluded=nonoccluded, max_disparity=max_disparity)


def read_middlebury_scaled(root: pathlib.Path):
    """Middlebury 2001-2006: 8-bit PNG ground truth scaled by an integer factor."""
    for scene in sorted(p for p in [root, *root.iterdir()] if p.is_dir()):
        left = next((scene / n for n in ("imL.png", "view1.png", "im2.png") if (scene / n).is_file()), None)
        right = next((scene / n for n in ("imR.png", "view5.png", "im6.png") if (scene / n).is_file()), None)
        ground_truth = next((scene / n for n in ("groundtruth.png", "disp1.png", "disp2.png")
                             if (scene / n).is_file()), None)
        if left and right and ground_truth:
            name = f"middlebury/{scene.name}"
            yield SampleFile(name, functools.partial(_load_middlebury_scaled, name, scene, left, right, ground_truth))


def _load_middlebury_scaled(name: str, scene: pathlib.Path, left: pathlib.Path, right: pathlib.Path,
                            ground_truth: pathlib.Path) -> StereoSample:
    info = scene / "info.txt"
    scale = float(info.read_text().split()[0]) if info.is_file() else 4.0
    raw = cv2.imread(str(ground_truth), cv2.IMREAD_GRAYSCALE)
    if raw is None:
        raise ValueError(f"cannot read disparity {ground_truth}")
    disparity = raw.astype(np.float32) / scale
    disparity[raw == 0] = np.nan
    mask = scene / "nonocc.png"
    nonoccluded = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) == 255 if mask.is_file() else None
    return StereoSample(name=name, left=_rgb(left), right=_rgb(right), disparity=disparity, nonoccluded=nonoccluded,
                        max_disparity=255.0 / scale)


def read_motorcycle_npz(root: pathlib.Path):
    """The scikit-image copy of Middlebury 2014 Motorcycle (quarter size): *_left.png, *_right.png,
    *_disp.npz (key arr_0, inf = unknown)."""
    for disparity_path in sorted(root.glob("*_disp.npz")):
        name = f"middlebury2014/{root.name}"
        yield SampleFile(name, functools.partial(_load_motorcycle_npz, name, root, disparity_path))


def _load_motorcycle_npz(name: str, root: pathlib.Path, disparity_path: pathlib.Path) -> StereoSample:
    stem = disparity_path.name[: -len("_disp.npz")]
    disparity = np.load(disparity_path)["arr_0"].astype(np.float32)
    disparity[~np.isfinite(disparity)] = np.nan
    return StereoSample(name=name, left=_rgb(root / f"{stem}_left.png"), right=_rgb(root / f"{stem}_right.png"),
                        disparity=disparity)


def read_folder(root: pathlib.Path):
    for left in sorted((root / "left").iterdir()):
        candidates = [root / "disparity" / (left.stem + suffix) for suffix in (".pfm", ".npy", ".png")]
        disparity_path = next((c for c in candidates if c.is_file()), None)
        if disparity_path is not None:
            name = f"folder/{left.stem}"
            yield SampleFile(name, functools.partial(_load_folder, name, root, left, disparity_path))


def _load_folder(name: str, root: pathlib.Path, left: pathlib.Path, disparity_path: pathlib.Path) -> StereoSample:
    if disparity_path.suffix == ".pfm":
        disparity = read_pfm(disparity_path)
    elif disparity_path.suffix == ".npy":
        disparity = np.load(disparity_path).astype(np.float32)
    else:
        raw = cv2.imread(str(disparity_path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"cannot read disparity {disparity_path}")
        disparity = raw.astype(np.float32) / (256.0 if raw.dtype == np.uint16 else 1.0)
        disparity[raw == 0] = np.nan
    disparity[~np.isfinite(disparity)] = np.nan
    return StereoSample(name=name, left=_rgb(left), right=_rgb(root / "right" / left.name), disparity=disparity)


def _scaled_disparity(path: pathlib.Path, scale_text: str) -> np.ndarray:
    """A ground-truth file of ``pairs.csv``: PFM (inf = unknown) or an integer PNG holding
    d * scale (0 = unknown), with ``scale_text`` as the CSV writes it (``disparity=value/3``)."""
    if path.suffix == ".pfm":
        disparity = read_pfm(path)
        disparity[~np.isfinite(disparity)] = np.nan
        return disparity
    match = re.fullmatch(r"disparity=value(?:/(\d+(?:\.\d+)?))?", scale_text.strip())
    if match is None:
        raise ValueError(f"{path}: unknown disparity scale {scale_text!r}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot read disparity {path}")
    disparity = raw.astype(np.float32) / float(match.group(1) or 1.0)
    disparity[raw == 0] = np.nan
    return disparity


RIGHT_VIEW_MAPS = {"disp1.png": "disp5.png", "disp2.png": "disp6.png"}  # Middlebury's left map -> right map


def read_pairs_csv(root: pathlib.Path):
    """Every labelled pair that ``root/pairs.csv`` lists (``../shared/data/train``): columns
    benchmark, scene, left, right, disp_left (paths relative to root) and disp_scale. Middlebury's
    right-view maps (disp5.png beside disp1.png, 2005/2006; disp6.png beside disp2.png, 2001) are
    read too, so the swapped pair trains as well."""
    import csv
    with open(root / "pairs.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        name = f"train/{row['left']}"
        yield SampleFile(name, functools.partial(_load_pairs_csv_row, name, root, row))


def _load_pairs_csv_row(name: str, root: pathlib.Path, row: dict) -> StereoSample:
    disparity_path = root / row["disp_left"]
    right_name = RIGHT_VIEW_MAPS.get(disparity_path.name)
    right_path = disparity_path.with_name(right_name) if right_name else None
    return StereoSample(name=name, left=_rgb(root / row["left"]), right=_rgb(root / row["right"]),
                        disparity=_scaled_disparity(disparity_path, row["disp_scale"]),
                        disparity_right=(_scaled_disparity(right_path, row["disp_scale"])
                                         if right_path is not None and right_path.is_file() else None))


def read_unlabelled_pairs(root: pathlib.Path):
    """Rectified pairs without ground truth: each folder under ``root`` with im0.png (left) and
    im1.png (right), in sorted order."""
    for left in sorted(pathlib.Path(root).rglob("im0.png")):
        if (left.parent / "im1.png").is_file():
            name = f"unlabelled/{left.parent.relative_to(root).as_posix()}"
            yield SampleFile(name, functools.partial(_load_unlabelled, name, left, left.parent / "im1.png"))


def _load_unlabelled(name: str, left_path: pathlib.Path, right_path: pathlib.Path) -> StereoSample:
    left, right = _rgb(left_path), _rgb(right_path)
    if left.shape != right.shape:
        raise ValueError(f"{name}: views differ in size ({left.shape[1]}x{left.shape[0]} vs "
                         f"{right.shape[1]}x{right.shape[0]})")
    return StereoSample(name=name, left=left, right=right,
                        disparity=np.full(left.shape[:2], np.nan, dtype=np.float32))


def read_sequence_pairs(root: pathlib.Path):
    """Rectified pairs without ground truth laid out as sequences: each ``left/`` folder under
    ``root`` with a ``right/`` beside it; frames are the image files present in both, sorted."""
    root = pathlib.Path(root)
    for left_dir in sorted(root.rglob("left")):
        right_dir = left_dir.parent / "right"
        if not (left_dir.is_dir() and right_dir.is_dir()):
            continue
        sequence = left_dir.parent.relative_to(root).as_posix()
        for left in sorted(p for p in left_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            if (right_dir / left.name).is_file():
                name = f"sequences/{sequence}/{left.stem}"
                yield SampleFile(name, functools.partial(_load_unlabelled, name, left, right_dir / left.name))


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp")


def read_frame_folders(root: pathlib.Path):
    """Each folder under ``root`` (sorted) holding a left and a right image; disparity.png optional."""
    root = pathlib.Path(root)
    for folder in sorted(p for p in [root, *root.rglob("*")] if p.is_dir()):
        views = [next((path for suffix in IMAGE_SUFFIXES if (path := folder / f"{side}{suffix}").is_file()), None)
                 for side in ("left", "right")]
        if all(views):
            name = f"frames/{folder.relative_to(root).as_posix()}" if folder != root else f"frames/{root.name}"
            yield SampleFile(name, functools.partial(_load_frame_folder, name, *views, folder / "disparity.png"))


def _load_frame_folder(name: str, left_path: pathlib.Path, right_path: pathlib.Path,
                       disparity_path: pathlib.Path) -> StereoSample:
    sample = _load_unlabelled(name, left_path, right_path)
    if disparity_path.is_file():
        raw = cv2.imread(str(disparity_path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.shape != sample.left.shape[:2]:
            raise ValueError(f"{disparity_path}: unreadable, or not the size of the images")
        sample.disparity = raw.astype(np.float32) / (256.0 if raw.dtype == np.uint16 else 1.0)
        sample.disparity[raw == 0] = np.nan
    return sample


def scene_of(name: str) -> str:
    """The scene a listed pair belongs to, for splits that keep a scene's pairs together: a
    sequence's frames are one scene (``sequences/kitti/seq_1/000003`` -> ``sequences/kitti/seq_1``);
    every other pair is its own scene."""
    return name.rsplit("/", 1)[0] if name.startswith("sequences/") else name


READERS = {
    "pairs_csv": read_pairs_csv,
    "sceneflow": read_sceneflow,
    "kitti2012": lambda root: read_kitti(root, year=2012),
    "kitti2015": lambda root: read_kitti(root, year=2015),
    "middlebury2014": lambda root: list(read_middlebury2014(root)) or list(read_motorcycle_npz(root)),
    "middlebury2003": read_middlebury_scaled,
    "folder": read_folder,
    "unlabelled": read_unlabelled_pairs,
    "sequences": read_sequence_pairs,
    "frames": read_frame_folders,
}


def read_shared_benchmarks(root: pathlib.Path):
    """Every scene of ../shared/data/stereo/ (the project's development set), in a fixed order."""
    yield from read_sceneflow(root / "flyingthings3d")
    yield from read_kitti(root / "kitti2012", year=2012)
    yield from read_kitti(root / "kitti2015", year=2015)
    yield from read_middlebury2014(root / "middlebury2014")
    for scene in sorted((root / "middlebury2014").iterdir()) if (root / "middlebury2014").is_dir() else []:
        if scene.is_dir():
            yield from read_motorcycle_npz(scene)
    yield from read_middlebury_scaled(root / "middlebury2003")


class BenchmarkDataset(Dataset):
    """Listed pairs (SampleFile) as training/evaluation tensors (see datasets.py for the keys),
    each read from disk when it is used. ``cache``: keep what was read (small real sets that a
    trainer revisits thousands of times; each DataLoader worker holds its own copy)."""

    def __init__(self, files: list[SampleFile], *, cache: bool = False) -> None:
        if not files:
            raise ValueError("no samples found")
        self.files = files
        self._load = functools.lru_cache(maxsize=None)(self._read) if cache else self._read

    def __len__(self) -> int:
        return len(self.files)

    def _read(self, index: int) -> StereoSample:
        return self.files[index].load()

    def __getitem__(self, index: int) -> dict:
        sample = self._load(int(index))
        item = {"left": image_to_tensor(sample.left), "right": image_to_tensor(sample.right),
                "disparity": disparity_tensor(sample.disparity), "name": sample.name}
        if sample.disparity_right is not None:
            item["disparity_right"] = disparity_tensor(sample.disparity_right)
        if sample.nonoccluded is not None:
            item["valid_noc"] = torch.from_numpy(sample.nonoccluded)[None]
        if sample.hints is not None:
            item["hints"] = disparity_tensor(sample.hints)
        return item


def open_dataset(name: str, root: pathlib.Path, *, cache: bool = False) -> BenchmarkDataset:
    """The pairs a reader lists under ``root``, read lazily (see BenchmarkDataset)."""
    if name not in READERS:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(READERS)}")
    files = list(READERS[name](pathlib.Path(root)))
    if not files:
        raise ValueError(f"no {name} samples under {root}")
    return BenchmarkDataset(files, cache=cache)
