"""16-bit inputs from 10- and 12-bit sensors (pipeline/bit_depth.py): the rule, and the bundled
pair through the pipeline giving its 8-bit disparity, with the network alone and with the guide."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from stereonet_ros.core.guide import matcher_settings
from stereonet_ros.core.matcher import guide_hints
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.pipeline.bit_depth import InputBitDepth
from stereonet_ros.pipeline.frame import StereoPipeline
from stereonet_ros.pipeline.messages import image_fields
from stereonet_ros.pipeline.parameters import SPECS, load_params_file, predictor_from_params
from stereonet_ros.pipeline.sync import StereoFrame

WIDTH, HEIGHT = 320, 240  # the bundled 640 x 480 pair, halved: a real scene, quick on a CPU


def grey16(values) -> np.ndarray:
    return np.asarray(values, dtype=np.uint16).reshape(1, -1)


def as_bits(image: np.ndarray, bits: int) -> np.ndarray:
    """An 8-bit image as a ``bits``-bit sensor's driver publishes it in mono16 (0..2^bits - 1)."""
    return np.rint(image.astype(np.float64) * (2 ** bits - 1) / 255.0).astype(np.uint16)


def test_auto_takes_the_smallest_depth_holding_the_largest_value_so_far_and_never_falls():
    depth = InputBitDepth()
    (out,) = depth.normalise(grey16([0, 1000, 1023]))
    assert depth.current == 10 and out.tolist() == [[0, 64062, 65535]]  # 1000 * 65535 / 1023, rounded
    depth.normalise(grey16([3000]))
    assert depth.current == 12
    (out,) = depth.normalise(grey16([500, 900]))  # a darker frame (all below 1024) keeps the scale
    assert depth.current == 12 and out.tolist() == [[8002, 14403]]
    image = grey16([0, 20000])
    (out,) = depth.normalise(image)
    assert depth.current == 16 and out is image  # full scale already: the image itself, no copy


def test_a_dark_first_frame_is_read_as_10_bits_not_8():
    depth = InputBitDepth()
    (out,) = depth.normalise(grey16([200]))
    assert depth.current == 10 and out.tolist() == [[12812]]  # 200 * 65535 / 1023; as 8 bits it would be 51400


def test_declared_bits_saturate_above_their_range_and_one_scale_serves_both_views():
    left, right = InputBitDepth(12).normalise(grey16([0, 2048, 4095, 5000]), grey16([900, 100, 0, 1]))
    assert left.tolist() == [[0, 32776, 65535, 65535]]
    assert right.tolist() == [[14403, 1600, 0, 16]]
    left, right = InputBitDepth().normalise(grey16([4000]), grey16([900]))  # auto: the pair's largest value
    assert right.tolist() == [[14403]]
    (colour,) = InputBitDepth(12).normalise(np.array([[[4095, 2048, 0]]], np.uint16))  # a 16-bit png's colour
    assert colour.tolist() == [[[65535, 32776, 0]]]


def test_8_bit_and_float_images_are_not_touched():
    grey, colour = np.full((2, 3), 7, np.uint8), np.full((2, 3), 0.5, np.float32)
    depth = InputBitDepth(12)
    out = depth.normalise(grey, colour)
    assert out[0] is grey and out[1] is colour and depth.largest == 0


@pytest.mark.parametrize("bad", [-1, 17, True, 12.0, "12"])
def test_a_bit_depth_that_is_not_0_to_16_is_refused(bad):
    with pytest.raises(ValueError, match="input_bit_depth must be 0 \\(auto\\) or the sensor's bits, 1..16"):
        InputBitDepth(bad)


def test_the_parameter_defaults_to_auto_and_is_fixed_at_start():
    spec = SPECS["input_bit_depth"]
    assert spec.default == 0 and not spec.runtime_changeable and not spec.node_only
    assert spec.validate(12) == 12
    with pytest.raises(ValueError, match="input_bit_depth"):
        spec.validate(17)


@pytest.fixture(scope="module")
def predictor():
    params = load_params_file(None)  # the node's defaults: the shipped K = 3 multi
    params.update(device="cpu", precision="fp32", compile=False)
    return predictor_from_params(params)


@pytest.fixture(scope="module")
def chair():
    sample = load_sample_pair()
    return [cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA) for image in (sample.left, sample.right)]


def disparity(predictor, guide, left, right, encoding=None, input_bit_depth=0) -> np.ndarray:
    """The disparity one frame of (left, right) gets through the pipeline, from Image messages
    (in ``encoding`` where given: 16UC1 for mono16's twin)."""
    pipeline = StereoPipeline(predictor, guide=guide, input_bit_depth=input_bit_depth)
    messages = [image_fields(view, "rgb") for view in (left, right)]
    if encoding:
        messages = [dataclasses.replace(message, encoding=encoding) for message in messages]
    prepared = pipeline.prepare(StereoFrame(stamp_ns=1, left_image=messages[0], right_image=messages[1],
                                            left_info=None, right_info=None))
    (prediction,), _ = pipeline.infer([prepared])
    return prediction.disparity


@pytest.fixture(scope="module")
def eight_bit(predictor, chair):
    return {guide: disparity(predictor, guide, *chair) for guide in ("none", "sgbm")}


def test_the_matcher_sees_a_12_bit_pair_at_full_scale_as_the_8_bit_pair(chair):
    """The guide's matcher takes 8 bits: the full-scale 12-bit pair (each value within 0.03 of an
    8-bit level) is rounded onto exactly the 8-bit pair, so its hints are the 8-bit pair's."""
    settings = matcher_settings(192)
    deep = InputBitDepth().normalise(*(as_bits(view, 12) for view in chair))
    np.testing.assert_array_equal(guide_hints(*deep, settings), guide_hints(*chair, settings))


@pytest.mark.parametrize("guide", ["none", "sgbm"])
@pytest.mark.parametrize(("bits", "encoding"), [(12, "mono16"), (10, "16UC1")])
def test_a_10_or_12_bit_pair_gives_the_disparity_of_its_8_bit_version(predictor, chair, eight_bit, guide, bits,
                                                                      encoding):
    """The bundled pair as a 12-bit (mono16) and a 10-bit (16UC1) camera publish it, auto bit
    depth: within 1 px of the 8-bit pair's disparity on at least 99 % of the pixels (issue 50 asks
    95 %; measured 99.9 to 100 %, and 96 % where the matcher truncated to 8 bits)."""
    deep = disparity(predictor, guide, *(as_bits(view, bits) for view in chair), encoding=encoding)
    within = float((np.abs(deep - eight_bit[guide]) <= 1.0).mean())
    assert within >= 0.99, f"{bits}-bit {encoding}, guide {guide}: {within:.1%} within 1 px of the 8-bit disparity"
