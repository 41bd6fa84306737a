"""16-bit recordings of 10- and 12-bit cameras through the replay (pipeline/bit_depth.py): the
bundled pair recorded as mono16 / 16UC1 gives the disparity of its mono8 recording, with the
node's defaults (the shipped network, the guide); the YAML's input_bit_depth reaches the replay."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from bag_helpers import rewrite_bag, write_recording
from test_replay import read_bag

from stereonet_ros.bag import replay
from stereonet_ros.bag.io import MessageFactory
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.pipeline.messages import image_fields, image_to_numpy

# The bundled pair halved, its calibration halved with it (as test_replay_guide.py writes it).
WIDTH, HEIGHT = 320, 240
CALIBRATION = {"fx": 225.5, "fy": 225.5, "cx_left": 149.5, "cx_right": 149.5, "cy": 127.6, "baseline": 0.075}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """The bundled pair as a mono8 recording and as a 12-bit (mono16) and 10-bit (16UC1) camera
    would record it (values v * (2^bits - 1) / 255)."""
    folder, sample = tmp_path_factory.mktemp("bits"), load_sample_pair()
    paths = [folder / "chair_left.png", folder / "chair_right.png"]
    for path, image in zip(paths, (sample.left, sample.right)):
        cv2.imwrite(str(path), cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA))
    eight = write_recording(folder / "mono8", [("chair", *paths)], CALIBRATION, frames=1)
    factory = MessageFactory()

    def deeper(bits: int, encoding: str):
        def change(connection, timestamp, msg):
            if connection.msgtype != "sensor_msgs/msg/Image":
                return timestamp, msg
            image, _ = image_to_numpy(msg)
            deep = np.rint(image.astype(np.float64) * (2 ** bits - 1) / 255.0).astype(np.uint16)
            fields = dataclasses.replace(image_fields(deep, "rgb"), encoding=encoding)
            return timestamp, factory.image(msg.header, fields)
        return change

    return {8: eight, 12: rewrite_bag(eight, folder / "mono16_12bit", deeper(12, "mono16")),
            10: rewrite_bag(eight, folder / "16uc1_10bit", deeper(10, "16UC1"))}


def replayed(tmp_path, bag, name: str, yaml_lines: str = "") -> np.ndarray:
    """The disparity the replay writes for the bag's one frame, with the node's defaults and
    ``yaml_lines`` in its parameter file."""
    params = tmp_path / f"{name}.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    compile: false\n{yaml_lines}")
    assert replay.main([str(bag), str(tmp_path / name), "--params-file", str(params), "--no-progress"]) == 0
    ((_, message, _),) = read_bag(tmp_path / name)["/stereo/disparity"]
    return np.frombuffer(message.image.data, np.float32).reshape(HEIGHT, WIDTH)


def test_a_12_and_a_10_bit_recording_replay_as_their_8_bit_recording(tmp_path, recordings):
    """Auto bit depth (the default): within 1 px of the mono8 recording's disparity on 99 % of the
    pixels (issue 50 asks 95 %). Read as 16-bit (``input_bit_depth: 16``, the old scaling) the
    12-bit recording is 16 times too dark and far from it: the YAML's value reaches the pipeline."""
    reference = replayed(tmp_path, recordings[8], "eight")
    for bits in (12, 10):
        deep = replayed(tmp_path, recordings[bits], f"auto{bits}")
        within = float((np.abs(deep - reference) <= 1.0).mean())
        assert within >= 0.99, f"{bits}-bit recording: {within:.1%} within 1 px of the 8-bit one"
    dark = replayed(tmp_path, recordings[12], "as16", "    input_bit_depth: 16\n")
    within = float((np.abs(dark - reference) <= 1.0).mean())
    assert within < 0.9, f"read as 16 bits, the 12-bit recording is {within:.1%} within 1 px of the 8-bit one"
