"""The guide parameter in the replay: the node's YAML with guide: sgbm replays a recording with
SGBM's confident pixels in each frame's disparity, and the summary names the guide."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from bag_helpers import write_recording
from ros_helpers import CONSTANT_D, CONSTANT_DISPARITY, write_constant_checkpoint
from test_replay import read_bag

from stereonet_ros.bag import replay
from stereonet_ros.core.guide import matcher_settings
from stereonet_ros.core.matcher import confident_disparity, fuse_with_hints
from stereonet_ros.data.sample import load_sample_pair

WIDTH, HEIGHT = 320, 240  # the bundled 640 x 480 pair, halved: a real textured scene, quick to match
# The bundled calibration, halved with the images.
CALIBRATION = {"fx": 225.5, "fy": 225.5, "cx_left": 149.5, "cx_right": 149.5, "cy": 127.6, "baseline": 0.075}


@pytest.fixture(scope="module")
def chair(tmp_path_factory):
    """The bundled pair at 320 x 240 on disk, as the bag writer reads pairs: (name, left, right)."""
    folder, sample = tmp_path_factory.mktemp("chair"), load_sample_pair()
    paths = [folder / "chair_left.png", folder / "chair_right.png"]
    for path, image in zip(paths, (sample.left, sample.right)):
        cv2.imwrite(str(path), cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA))
    return [("chair", *paths)]


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("w") / "const.pt")  # K = 3 single: 28 px everywhere


def replayed(tmp_path, bag, weights, guide, capsys) -> tuple[list[np.ndarray], str]:
    """The disparities a replay with the YAML's ``guide`` writes, and its printed summary."""
    params = tmp_path / f"{guide}.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    k: 3\n    refinement_levels: 1\n    weights: {weights}\n"
                      f"    max_disparity: {CONSTANT_D}\n    guide: {guide}\n")
    capsys.readouterr()
    # the YAML's guide as the user wrote it (run_replay pins the network alone)
    assert replay.main([str(bag), str(tmp_path / f"out_{guide}"), "--params-file", str(params), "--no-progress",
                        "--no-compile"]) == 0
    disparities = [np.frombuffer(message.image.data, np.float32).reshape(HEIGHT, WIDTH)
                   for _, message, _ in read_bag(tmp_path / f"out_{guide}")["/stereo/disparity"]]
    return disparities, capsys.readouterr().out


def test_guide_sgbm_in_the_yaml_guides_every_frame_and_the_summary_names_it(tmp_path, chair, weights, capsys):
    """guide: none gives the constant network's 28 px everywhere and no guide line; guide: sgbm
    puts SGBM's confident pixels (the scene's few px) into much of each frame, the rest the
    network's, and the summary says the guide and its matcher's time per frame."""
    bag = write_recording(tmp_path / "chair_run", chair, CALIBRATION, frames=2)
    unguided, unguided_summary = replayed(tmp_path, bag, weights, "none", capsys)
    guided, guided_summary = replayed(tmp_path, bag, weights, "sgbm", capsys)
    assert len(unguided) == len(guided) == 2
    np.testing.assert_allclose(np.stack(unguided), CONSTANT_DISPARITY, atol=1e-3)
    assert not re.search(r"^guide:", unguided_summary, re.M), unguided_summary
    # What the frame must serve, from the recorded pixels (grey, as the bag holds them): the guide's
    # matcher's confident pixels, the background in its occlusion-like holes, the network's 28 px elsewhere.
    _, left_path, right_path = chair[0]
    left, right = (cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) for path in (left_path, right_path))
    hints = confident_disparity(left, right, matcher_settings(CONSTANT_D))
    assert np.isfinite(hints).mean() > 0.3  # SGBM is confident on much of the textured scene
    expected = fuse_with_hints(np.full(hints.shape, CONSTANT_DISPARITY, np.float32), hints)
    for frame in guided:
        np.testing.assert_allclose(frame, expected, atol=1e-3)
    found = re.search(r"^guide: sgbm .*matcher time per frame \(median\): ([0-9.]+) ms", guided_summary, re.M)
    assert found and float(found.group(1)) > 0, guided_summary
    # The frame time says what it includes: the guide's matcher and fusion with the guide, not without.
    # (two frames: the second's time is the median, the first, compiled or not, apart)
    assert re.search(r"^frame time \(network \+ guide sgbm: matcher and fusion \+ confidence calibration; outputs "
                     r"not included\): median [0-9.]+ ms over frame 2, the first [0-9.]+ ms", guided_summary,
                     re.M), guided_summary
    assert re.search(r"^frame time \(network \+ confidence calibration; outputs not included\): median [0-9.]+ ms",
                     unguided_summary, re.M), unguided_summary
