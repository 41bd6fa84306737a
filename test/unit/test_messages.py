"""Image and CameraInfo conversion: encodings, sizes, step padding, endianness, and what hostile
input may hold (property-based)."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stereonet_ros.core.geometry import CameraInfoError, StereoGeometry
from stereonet_ros.pipeline.messages import (
    INPUT_ENCODINGS,
    ImageConversionError,
    decode_image,
    depth_image_fields,
    disparity_fields,
    float_image_fields,
    image_to_numpy,
    stereo_geometry,
)

PNG_HEAD = cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes()[:40]  # a valid start, cut short
JPEG_HEAD = cv2.imencode(".jpg", np.zeros((8, 8), np.uint8))[1].tobytes()[:60]


def encode(pixels, encoding, *, padding=0, bigendian=False):
    dtype, channels, _ = INPUT_ENCODINGS[encoding]
    height, width = pixels.shape[:2]
    wire = pixels.astype(dtype.newbyteorder(">" if bigendian else "<"))
    rows = wire.reshape(height, -1).view(np.uint8).reshape(height, -1)
    padded = np.concatenate([rows, np.full((height, padding), 0xAB, np.uint8)], axis=1)
    return SimpleNamespace(height=height, width=width, encoding=encoding, is_bigendian=int(bigendian),
                           step=rows.shape[1] + padding, data=padded.tobytes())


@settings(max_examples=150, deadline=None)
@given(encoding=st.sampled_from(sorted(INPUT_ENCODINGS)), height=st.integers(1, 12), width=st.integers(1, 12),
       padding=st.integers(0, 9), bigendian=st.booleans(), seed=st.integers(0, 2 ** 16))
def test_round_trip_any_encoding_step_and_endianness(encoding, height, width, padding, bigendian, seed):
    dtype, channels, order = INPUT_ENCODINGS[encoding]
    rng = np.random.default_rng(seed)
    shape = (height, width, channels) if channels > 1 else (height, width)
    pixels = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=np.uint64).astype(dtype)
    image, colour_order = image_to_numpy(encode(pixels, encoding, padding=padding, bigendian=bigendian))
    expected = pixels[..., :3] if channels == 4 else pixels
    assert image.shape == expected.shape and image.dtype == dtype and image.dtype.isnative
    np.testing.assert_array_equal(image, expected)
    assert colour_order == (order or "rgb")


@settings(max_examples=100, deadline=None)
@given(height=st.integers(1, 8), width=st.integers(1, 8), step_delta=st.integers(-8, -1),
       missing=st.integers(1, 30), encoding=st.sampled_from(sorted(INPUT_ENCODINGS)))
def test_short_step_or_data_is_a_clear_error(height, width, step_delta, missing, encoding):
    dtype, channels, _ = INPUT_ENCODINGS[encoding]
    pixels = np.zeros((height, width, channels) if channels > 1 else (height, width), dtype)
    msg = encode(pixels, encoding)
    short_step = SimpleNamespace(**{**vars(msg), "step": msg.step + step_delta})
    with pytest.raises(ImageConversionError, match="step"):
        image_to_numpy(short_step)
    truncated = SimpleNamespace(**{**vars(msg), "data": msg.data[:max(0, len(msg.data) - missing)]})
    with pytest.raises(ImageConversionError, match="data holds"):
        image_to_numpy(truncated)


@pytest.mark.parametrize("encoding", ["yuv422", "32FC1", "bayer_rggb8", "", "16SC1"])
def test_unsupported_encodings_are_named(encoding):
    msg = SimpleNamespace(height=2, width=2, encoding=encoding, is_bigendian=0, step=8, data=bytes(16))
    with pytest.raises(ImageConversionError, match=f"unsupported image encoding '{encoding}'"):
        image_to_numpy(msg)


def test_last_row_without_padding_is_accepted():
    msg = encode(np.arange(12, dtype=np.uint8).reshape(3, 4), "mono8", padding=4)
    msg.data = msg.data[:-4]
    np.testing.assert_array_equal(image_to_numpy(msg)[0], np.arange(12).reshape(3, 4))


def test_empty_image_is_an_error():
    with pytest.raises(ImageConversionError, match="empty"):
        image_to_numpy(SimpleNamespace(height=0, width=4, encoding="mono8", is_bigendian=0, step=4, data=b""))


def test_float_image_fields():
    fields = float_image_fields(np.array([[1.5, np.nan]], np.float32))
    assert (fields.height, fields.width, fields.encoding, fields.step) == (1, 2, "32FC1", 8)
    assert np.frombuffer(fields.data, np.float32)[0] == 1.5


def test_depth_in_millimetres_marks_invalid_and_too_far_with_zero():
    metres = np.array([[np.nan, 0.0004, 1.2346, 65.535], [65.5356, -1.0, np.inf, 0.0]], np.float32)
    fields = depth_image_fields(metres, "16UC1")
    assert (fields.height, fields.width, fields.encoding, fields.step) == (2, 4, "16UC1", 8)
    np.testing.assert_array_equal(np.frombuffer(fields.data, np.uint16).reshape(2, 4),
                                  [[0, 0, 1235, 65535], [0, 0, 0, 0]])
    assert depth_image_fields(metres, "32FC1") == float_image_fields(metres)
    with pytest.raises(ValueError, match="one of"):
        depth_image_fields(metres, "16UC2")


def info(side, *, fx=500.0, cx=320.0, cy=240.0, baseline=0.1, width=640, height=480, d=(0.0,) * 5, rectified=True):
    tx = 0.0 if side == "left" else -fx * baseline
    k = [fx, 0, cx, 0, fx, cy, 0, 0, 1]
    r = [1, 0, 0, 0, 1, 0, 0, 0, 1] if not rectified else [0.9998, 0.02, 0, -0.02, 0.9998, 0, 0, 0, 1]
    return SimpleNamespace(width=width, height=height, d=list(d), k=k, r=r,
                           p=[fx, 0, cx, tx, 0, fx, cy, 0, 0, 0, 1, 0])


def test_geometry_from_camera_info():
    geometry = stereo_geometry(info("left", cx=322.0), info("right", cx=318.0), image_size=(480, 640))
    assert geometry.fx == 500.0 and geometry.baseline == pytest.approx(0.1) and geometry.cx_offset == 4.0
    depth = geometry.disparity_to_depth(np.array([[50.0, 0.0, -1.0, 5.0]]), max_depth=5.0)
    assert depth[0, 0] == pytest.approx(1.0) and np.isnan(depth[0, 1:]).all()


@pytest.mark.parametrize("left,right,message", [
    (info("left"), info("right", baseline=0.0), "baseline must be positive"),
    (info("left"), info("right", baseline=-0.1), "baseline must be positive"),
    (info("left", width=320), info("right"), "left CameraInfo is 320x480 but the image is 640x480"),
    (info("left"), info("right", cy=250.0), r"cy \(P\[1,2\]\) differ"),
    (info("left"), info("right", fx=510.0), r"fx \(P\[0,0\]\) differ"),
    (info("left"), SimpleNamespace(**{**vars(info("right")), "p": [500.0, 0, 320, -50, 0, 520, 240, 0, 0, 0, 1, 0]}),
     r"fy \(P\[1,1\]\) differ"),
    (info("left"), SimpleNamespace(**{**vars(info("right")), "p": [500.0, 0, 320, -50, 0, 500, 240, 3, 0, 0, 1, 0]}),
     r"Ty \(P\[1,3\]\) = 3.0"),
    (info("left", d=(0.1, 0, 0, 0, 0), rectified=False), info("right"), "looks unrectified"),
    (info("right"), info("left"), "left .* swapped"),
    (SimpleNamespace(**{**vars(info("left")), "p": [float("nan")] * 12}), info("right"), "NaN or infinity"),
    (info("left", cx=float("inf")), info("right"), "NaN or infinity"),
    (SimpleNamespace(**{**vars(info("left")), "p": [0.0] * 12}), info("right"), "empty projection"),
    (info("left", cx=1500.0), info("right", cx=1500.0), "outside the 640x480 image"),
])
def test_inconsistent_camera_info_is_rejected(left, right, message):
    with pytest.raises(CameraInfoError, match=message):
        stereo_geometry(left, right, image_size=(480, 640))


def test_disparity_fields_correct_for_principal_point_offset():
    geometry = StereoGeometry(fx=500.0, baseline=0.1, cx_offset=4.0)
    fields = disparity_fields(np.full((2, 3), 24.0, np.float32), geometry=geometry, max_search=192, delta_d=0.1)
    assert np.frombuffer(fields.image.data, np.float32).tolist() == [20.0] * 6
    assert (fields.f, fields.t, fields.min_disparity, fields.max_disparity) == (500.0, 0.1, -4.0, 188.0)
    assert fields.valid_window == (0, 0, 3, 2)
    unknown = disparity_fields(np.ones((2, 2), np.float32), geometry=None, max_search=192, delta_d=0.1)
    assert unknown.f == 0.0 and unknown.t == 0.0


# What a camera driver, a network or a damaged bag can hand the decoders: random field values and
# payloads. Only our typed errors may come out, and nothing is allocated from a declared size
# before the data is checked against it (absurd sizes with a few bytes of data must fail at once).
@settings(max_examples=300, deadline=None)
@given(encoding=st.one_of(st.sampled_from(sorted(INPUT_ENCODINGS)), st.text(max_size=8)),
       height=st.integers(-5, 2 ** 31), width=st.integers(-5, 2 ** 31), step=st.integers(-5, 2 ** 33),
       bigendian=st.integers(0, 1), data=st.binary(max_size=256))
def test_image_decoder_raises_only_typed_errors(encoding, height, width, step, bigendian, data):
    msg = SimpleNamespace(encoding=encoding, height=height, width=width, step=step, is_bigendian=bigendian, data=data)
    try:
        image, _ = image_to_numpy(msg)
    except ImageConversionError:
        return
    assert image.nbytes <= len(data) * 4  # (at most a widening to the host's byte order)


@settings(max_examples=150, deadline=None)
@given(form=st.sampled_from(["jpeg", "png", "rgb8; jpeg compressed bgr8", "", "tiff", "compressedDepth png"]),
       data=st.one_of(st.binary(max_size=512), st.sampled_from([PNG_HEAD, JPEG_HEAD])))
def test_compressed_decoder_raises_only_typed_errors(form, data):
    try:
        decode_image(SimpleNamespace(format=form, data=data))
    except ImageConversionError:
        pass


@settings(max_examples=200, deadline=None)
@given(values=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10)),
                       min_size=0, max_size=14),
       width=st.integers(-2, 5000), height=st.integers(-2, 5000))
def test_camera_info_checks_raise_only_typed_errors(values, width, height):
    left = SimpleNamespace(width=width, height=height, d=[], k=values[:9], r=values[:9], p=values)
    right = SimpleNamespace(width=width, height=height, d=[], k=values[:9], r=values[:9], p=values[::-1])
    try:
        geometry = stereo_geometry(left, right, image_size=(480, 640))
    except CameraInfoError:
        return
    assert np.isfinite([geometry.fx, geometry.baseline, geometry.cx_offset]).all()
