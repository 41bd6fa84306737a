"""Benchmark readers on the real shared samples (skipped where ../shared is absent) and on files
written here in each format."""

import csv
import re

import cv2
import numpy as np
import pytest

from stereonet_ros.data import readers


def photometric_error(sample, sign=-1):
    height, width = sample.disparity.shape
    valid = np.isfinite(sample.disparity)
    map_x = (np.arange(width)[None, :] + sign * np.nan_to_num(sample.disparity)).astype(np.float32)
    map_y = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    warped = cv2.remap(sample.right.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    inside = valid & (map_x >= 0)
    return np.abs(warped - sample.left.astype(np.float32)).mean(axis=2)[inside].mean()


EXPECTED = {  # name: (shape, valid fraction range, disparity range)
    "sceneflow/frames_cleanpass/TEST/A/0000/left/0006": ((540, 960), (0.99, 1.0), (1.0, 100.0)),
    "kitti2012/000000_10": ((370, 1226), (0.3, 0.45), (4.0, 71.0)),
    "kitti2015/000000_10": ((375, 1242), (0.15, 0.25), (4.0, 66.0)),
    "middlebury2014/TeddyH": ((750, 900), (0.95, 1.0), (29.0, 107.0)),
    "middlebury2014/MotorcycleQ": ((500, 741), (0.85, 1.0), (7.0, 61.0)),
    "middlebury/cones": ((375, 450), (0.95, 1.0), (5.0, 56.0)),
    "middlebury/teddy": ((375, 450), (0.95, 1.0), (12.0, 53.0)),
}


def test_shared_samples_values_scales_and_invalid_markers(shared_stereo):
    samples = {found.name: found.load() for found in readers.read_shared_benchmarks(shared_stereo)}
    assert all(sample.name == name for name, sample in samples.items())
    assert set(samples) == set(EXPECTED)
    for name, (shape, (lo_valid, hi_valid), (lo, hi)) in EXPECTED.items():
        sample = samples[name]
        assert sample.left.shape == shape + (3,) and sample.right.shape == shape + (3,), name
        valid = np.isfinite(sample.disparity)
        assert lo_valid <= valid.mean() <= hi_valid, (name, valid.mean())
        assert lo <= np.nanmin(sample.disparity) and np.nanmax(sample.disparity) <= hi, name
        assert not (sample.disparity[valid] <= 0).any(), name  # 0 / inf markers became NaN
        # Direction and scale: warping the right view by the ground truth matches the left view
        # much better than the opposite direction.
        assert photometric_error(sample) < 0.6 * photometric_error(sample, sign=+1), name
    assert samples["middlebury/cones"].nonoccluded is not None
    assert samples["middlebury/cones"].max_disparity == pytest.approx(63.75)


def test_pfm_round_trip_and_orientation(tmp_path):
    array = np.arange(12, dtype=np.float32).reshape(3, 4)
    readers.write_pfm(tmp_path / "a.pfm", array)
    np.testing.assert_array_equal(readers.read_pfm(tmp_path / "a.pfm"), array)
    raw = (tmp_path / "a.pfm").read_bytes()
    (tmp_path / "b.pfm").write_bytes(raw[:-8])
    with pytest.raises(ValueError, match="truncated"):
        readers.read_pfm(tmp_path / "b.pfm")
    (tmp_path / "c.pfm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00")
    with pytest.raises(ValueError, match="not a PFM"):
        readers.read_pfm(tmp_path / "c.pfm")


def test_kitti_layout_written_here(tmp_path):
    training = tmp_path / "training"
    for folder in ("image_2", "image_3", "disp_occ_0", "disp_noc_0"):
        (training / folder).mkdir(parents=True)
    image = np.zeros((4, 6, 3), np.uint8)
    for folder in ("image_2", "image_3"):
        cv2.imwrite(str(training / folder / "000001_10.png"), image)
    occ = np.zeros((4, 6), np.uint16)
    occ[1, 2] = 256 * 10 + 128  # 10.5 px
    occ[2, 3] = 256 * 3
    noc = occ.copy()
    noc[2, 3] = 0  # occluded: only in the occ map
    cv2.imwrite(str(training / "disp_occ_0" / "000001_10.png"), occ)
    cv2.imwrite(str(training / "disp_noc_0" / "000001_10.png"), noc)
    (found,) = readers.read_kitti(tmp_path, year=2015)
    sample = found.load()
    assert sample.disparity[1, 2] == 10.5 and sample.disparity[2, 3] == 3.0
    assert np.isnan(sample.disparity[0, 0])
    assert sample.nonoccluded[1, 2] and not sample.nonoccluded[2, 3]


def test_folder_layout_and_dataset(tmp_path):
    for folder in ("left", "right", "disparity"):
        (tmp_path / folder).mkdir()
    cv2.imwrite(str(tmp_path / "left" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "right" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    disparity = np.full((8, 8), 2.5, np.float32)
    disparity[0, 0] = np.inf
    np.save(tmp_path / "disparity" / "a.npy", disparity)
    dataset = readers.open_dataset("folder", tmp_path)
    item = dataset[0]
    assert item["left"].shape == (3, 8, 8) and float(item["disparity"][0, 1, 1]) == 2.5
    assert np.isnan(float(item["disparity"][0, 0, 0]))
    with pytest.raises(ValueError, match="unknown dataset"):
        readers.open_dataset("nope", tmp_path)


def test_open_dataset_lists_thousands_of_pairs_without_reading_them(tmp_path):
    """Listing reads no pixel: every file here is garbage, so any read would raise. Only the item
    that is asked for is read, and its error names the file."""
    count = 3000
    for folder in ("left", "right", "disparity"):
        (tmp_path / folder).mkdir()
    for index in range(count):
        for folder, suffix in (("left", ".png"), ("right", ".png"), ("disparity", ".png")):
            (tmp_path / folder / f"{index:05d}{suffix}").write_bytes(b"not an image")
    dataset = readers.open_dataset("folder", tmp_path)
    assert len(dataset) == count
    assert dataset.files[1234].name == "folder/01234"
    with pytest.raises(ValueError, match="01234.png"):
        dataset[1234]


def test_training_pairs_csv_reader(shared_train):
    """The labelled training pairs: every row of pairs.csv (counted here independently, so the test
    follows the file as it grows: 35 rows in round two, 53 now), at its stated scale, with
    Middlebury's right-view maps; lazily listed."""
    with open(shared_train / "pairs.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    files = list(readers.read_pairs_csv(shared_train))
    assert len(files) == len(rows) >= 53
    assert all((shared_train / row[column]).is_file() for row in rows for column in ("left", "right", "disp_left"))
    middlebury = next(f for f in files if "middlebury2006/ThirdSize/Baby1" in f.name).load()
    assert middlebury.disparity_right is not None and middlebury.left.shape == (370, 413, 3)
    assert 10 < np.nanmax(middlebury.disparity) <= 255 / 3
    kitti = next(f for f in files if "kitti2015" in f.name).load()
    assert 0.05 < np.isfinite(kitti.disparity).mean() < 0.5 and np.nanmax(kitti.disparity) < 256
    middlebury2001 = next(f for f in files if "middlebury2001" in f.name).load()
    assert middlebury2001.disparity_right is not None and 2 < np.nanmax(middlebury2001.disparity) <= 255 / 8
    middlebury2014 = next(f for f in files if "middlebury2014" in f.name).load()
    assert middlebury2014.disparity.shape == middlebury2014.left.shape[:2]
    assert np.isfinite(middlebury2014.disparity).mean() > 0.5


def test_unlabelled_pairs_written_here(tmp_path):
    image = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    for scene in ("b/scene", "a"):
        (tmp_path / scene).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / scene / "im0.png"), image)
        cv2.imwrite(str(tmp_path / scene / "im1.png"), image[:, ::-1])
    (tmp_path / "lonely").mkdir()
    cv2.imwrite(str(tmp_path / "lonely" / "im0.png"), image)  # no right view: not a pair
    (tmp_path / "mismatched").mkdir()
    cv2.imwrite(str(tmp_path / "mismatched" / "im0.png"), image)
    cv2.imwrite(str(tmp_path / "mismatched" / "im1.png"), image[:10])
    files = list(readers.read_unlabelled_pairs(tmp_path))
    assert [f.name for f in files] == ["unlabelled/a", "unlabelled/b/scene", "unlabelled/mismatched"]
    sample = files[0].load()
    assert sample.left.shape == (20, 30, 3) and np.isnan(sample.disparity).all()
    assert np.array_equal(sample.left, image[..., ::-1])
    with pytest.raises(ValueError, match="views differ in size"):
        files[2].load()


def test_sequence_pairs_written_here(tmp_path):
    image = np.random.default_rng(1).integers(0, 255, (12, 40, 3), dtype=np.uint8)
    for sequence, frames in (("kitti/seq_b", ("000000", "000002")), ("euroc/seq_a", ("000001",))):
        for side in ("left", "right"):
            (tmp_path / sequence / side).mkdir(parents=True)
        for frame in frames:
            cv2.imwrite(str(tmp_path / sequence / "left" / f"{frame}.png"), image)
            cv2.imwrite(str(tmp_path / sequence / "right" / f"{frame}.png"), image[:, ::-1])
    cv2.imwrite(str(tmp_path / "kitti/seq_b/left/000009.png"), image)  # no right view: not a pair
    (tmp_path / "kitti/seq_b/calib.txt").write_text("fx 707.09\n")
    (tmp_path / "lonely/left").mkdir(parents=True)  # no right folder at all
    cv2.imwrite(str(tmp_path / "lonely/left/000000.png"), image)
    files = list(readers.read_sequence_pairs(tmp_path))
    assert [f.name for f in files] == ["sequences/euroc/seq_a/000001", "sequences/kitti/seq_b/000000",
                                       "sequences/kitti/seq_b/000002"]
    assert [readers.scene_of(f.name) for f in files] == ["sequences/euroc/seq_a", "sequences/kitti/seq_b",
                                                         "sequences/kitti/seq_b"]
    sample = files[1].load()
    assert np.array_equal(sample.right, image[:, ::-1, ::-1]) and np.isnan(sample.disparity).all()
    assert readers.open_dataset("sequences", tmp_path)[2]["left"].shape == (3, 12, 40)


def test_shared_sequence_pairs(shared_train):
    files = list(readers.read_sequence_pairs(shared_train / "sequences"))
    # The count follows the folder's own README heading ("... (126 pairs)"), so growing the data
    # set does not break the reader's test; the sequence count is the table's folders (36 today).
    heading = (shared_train / "sequences" / "README.md").read_text().splitlines()[0]
    assert len(files) == int(re.search(r"\((\d+) pairs\)", heading).group(1))
    scenes = {readers.scene_of(f.name) for f in files}
    assert len(scenes) == 36 and "sequences/euroc_kimera/V1_01_easy_micro" in scenes
    sample = files[0].load()
    assert sample.left.shape == sample.right.shape and np.isnan(sample.disparity).all()


def test_shared_unlabelled_pairs(shared_train):
    files = list(readers.read_unlabelled_pairs(shared_train / "unlabelled"))
    assert len(files) == 52  # SOURCES.md: 52 pairs
    sample = next(f for f in files if "eth3d" in f.name).load()
    assert sample.left.shape == sample.right.shape and np.isnan(sample.disparity).all()


def test_frame_folders_written_here(tmp_path):
    image = np.random.default_rng(2).integers(0, 255, (10, 30, 3), dtype=np.uint8)
    disparity = np.zeros((10, 30), np.uint16)
    disparity[2:5, 3:9] = 5 * 256 + 128  # 5.5 px
    for frame, with_truth in (("drive_b", True), ("drive_a", False)):
        (tmp_path / frame).mkdir()
        cv2.imwrite(str(tmp_path / frame / "left.jpg"), image)
        cv2.imwrite(str(tmp_path / frame / "right.png"), image)
        if with_truth:
            cv2.imwrite(str(tmp_path / frame / "disparity.png"), disparity)
    (tmp_path / "no_right").mkdir()
    cv2.imwrite(str(tmp_path / "no_right" / "left.jpg"), image)
    files = list(readers.read_frame_folders(tmp_path))
    assert [f.name for f in files] == ["frames/drive_a", "frames/drive_b"]
    unlabelled, labelled = (f.load() for f in files)
    assert np.isnan(unlabelled.disparity).all() and unlabelled.left.shape == (10, 30, 3)
    assert np.nanmax(labelled.disparity) == 5.5 and np.isfinite(labelled.disparity).sum() == 18


def test_shared_adaptation_frames(shared_train):
    root = shared_train.parent / "adapt" / "drivingstereo"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    files = list(readers.read_frame_folders(root))
    assert len(files) == 12  # adapt/README.md: 12 frames
    sample = files[0].load()
    assert sample.left.shape == (400, 881, 3) and 0.1 < np.isfinite(sample.disparity).mean() < 0.4
