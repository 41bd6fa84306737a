"""Image / CameraInfo / DisparityImage <-> numpy, in one place, for the node and the replay.

Works on message *fields* only (height, width, encoding, step, data, ...), which rclpy's and
rosbags' message classes share, so neither ROS nor rosbags is imported here. Building a message
is left to the adapter: this module returns plain field values.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

import cv2
import numpy as np

from stereonet_ros.core.geometry import CameraInfoError, StereoGeometry

# encoding -> (dtype, channels, colour order of the first three channels or None for grey)
INPUT_ENCODINGS: dict[str, tuple[np.dtype, int, str | None]] = {
    "mono8": (np.dtype(np.uint8), 1, None),
    "8UC1": (np.dtype(np.uint8), 1, None),
    "mono16": (np.dtype(np.uint16), 1, None),
    "16UC1": (np.dtype(np.uint16), 1, None),
    "rgb8": (np.dtype(np.uint8), 3, "rgb"),
    "bgr8": (np.dtype(np.uint8), 3, "bgr"),
    "8UC3": (np.dtype(np.uint8), 3, "bgr"),  # OpenCV's convention for untyped 3-channel images
    "rgba8": (np.dtype(np.uint8), 4, "rgb"),
    "bgra8": (np.dtype(np.uint8), 4, "bgr"),
}
HOST_IS_BIGENDIAN = sys.byteorder == "big"


class ImageConversionError(ValueError):
    """An Image message that cannot be read as a stereo input (encoding, size, step, data)."""


@dataclasses.dataclass(frozen=True)
class ImageFields:
    """Field values of a sensor_msgs/Image, ready to assign (data as bytes)."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (either library) -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def image_to_numpy(msg: Any) -> tuple[np.ndarray, str]:
    """A sensor_msgs/Image (rclpy or rosbags) -> (array, colour order).

    Returns (H, W) for grey, (H, W, 3) for colour (alpha dropped), in host byte order, and
    "rgb" or "bgr" (grey reports "rgb"; it does not matter). Honours ``step`` row padding and
    ``is_bigendian``. Raises ImageConversionError naming the problem.
    """
    encoding = str(msg.encoding)
    if encoding not in INPUT_ENCODINGS:
        raise ImageConversionError(f"unsupported image encoding '{encoding}' (supported: "
                                   f"{', '.join(INPUT_ENCODINGS)})")
    dtype, channels, order = INPUT_ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"image is empty ({width}x{height})")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise ImageConversionError(f"step {step} is smaller than one row of {width} x {encoding} "
                                   f"({row_bytes} bytes)")
    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    if buffer.size < step * (height - 1) + row_bytes:
        raise ImageConversionError(f"data holds {buffer.size} bytes, {width}x{height} {encoding} with step "
                                   f"{step} needs {step * (height - 1) + row_bytes}")
    if step * height <= buffer.size:
        rows = buffer[: step * height].reshape(height, step)
    else:  # last row unpadded: legal, and some drivers do it
        rows = np.lib.stride_tricks.as_strided(buffer, shape=(height, step), strides=(step, 1))
    pixels = rows[:, :row_bytes]
    if dtype.itemsize > 1:
        wire = dtype.newbyteorder(">" if msg.is_bigendian else "<")
        pixels = np.ascontiguousarray(pixels).view(wire).astype(dtype, copy=False)
    image = pixels.reshape(height, width, channels) if channels > 1 else pixels.reshape(height, width)
    if channels == 4:
        image = image[..., :3]
    return image, order or "rgb"


def decode_image(msg: Any) -> tuple[np.ndarray, str]:
    """sensor_msgs/Image (any supported encoding) or CompressedImage (jpeg/png) -> (array, order).

    Not rosbags-image (compared, version 0.10.4): its raw path ignores ``step`` row padding, and
    its compressed path decodes with IMREAD_ANYCOLOR, which turns a 16-bit PNG into 8 bits, and
    reports a corrupt payload by a bare ``assert`` (nothing at all under ``python -O``). Here a
    raw image goes through the node's own checks (image_to_numpy) and a compressed one keeps its
    depth and fails with an ImageConversionError that says what was wrong.
    """
    if not hasattr(msg, "format"):
        return image_to_numpy(msg)
    form = str(msg.format).lower()
    if "compresseddepth" in form:
        raise ImageConversionError(f"compressedDepth images are not stereo inputs (format '{msg.format}')")
    if "jpeg" not in form and "jpg" not in form and "png" not in form and form.strip():
        raise ImageConversionError(f"unsupported CompressedImage format '{msg.format}' (jpeg or png expected)")
    payload = np.frombuffer(msg.data, dtype=np.uint8)
    if payload.size == 0:
        raise ImageConversionError(f"CompressedImage has no data (format '{msg.format}')")
    try:
        image = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED)
    except cv2.error as error:  # OpenCV raises for some malformed headers instead of returning None
        raise ImageConversionError(f"CompressedImage data could not be decoded (format '{msg.format}', "
                                   f"{payload.size} bytes): {str(error).strip().splitlines()[-1]}") from error
    if image is None:
        raise ImageConversionError(f"CompressedImage data could not be decoded (format '{msg.format}', "
                                   f"{len(msg.data)} bytes)")
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    # OpenCV decodes colour as BGR; the format string's "rgb8" describes the source, not the decode.
    return image, "bgr"


def float_image_fields(array: np.ndarray) -> ImageFields:
    """(H, W) float array -> 32FC1 Image fields in host byte order (REP 118 depth, disparity...)."""
    if array.ndim != 2:
        raise ValueError(f"expected a (H, W) array, got shape {array.shape}")
    data = np.ascontiguousarray(array, dtype=np.float32)
    return ImageFields(height=data.shape[0], width=data.shape[1], encoding="32FC1",
                       is_bigendian=int(HOST_IS_BIGENDIAN), step=data.shape[1] * 4, data=data.tobytes())


DEPTH_ENCODINGS = ("32FC1", "16UC1")
MAX_16UC1_DEPTH_MM = np.iinfo(np.uint16).max  # 65.535 m


def depth_image_fields(depth: np.ndarray, encoding: str = "32FC1") -> ImageFields:
    """(H, W) float depth in metres, NaN where invalid -> Image fields in ``encoding``: 32FC1
    metres as given (REP 118), or 16UC1 millimetres (rounded), where 0 marks invalid pixels and
    depths that do not fit (beyond 65.535 m), as OpenNI-style drivers and their consumers expect."""
    if encoding == "32FC1":
        return float_image_fields(depth)
    if encoding != "16UC1":
        raise ValueError(f"depth encoding must be one of {DEPTH_ENCODINGS}, got {encoding!r}")
    if depth.ndim != 2:
        raise ValueError(f"expected a (H, W) array, got shape {depth.shape}")
    millimetres = np.rint(np.asarray(depth, dtype=np.float64) * 1000.0)
    fits = np.isfinite(millimetres) & (millimetres > 0) & (millimetres <= MAX_16UC1_DEPTH_MM)
    data = np.where(fits, millimetres, 0).astype(np.uint16)
    return ImageFields(height=data.shape[0], width=data.shape[1], encoding="16UC1",
                       is_bigendian=int(HOST_IS_BIGENDIAN), step=data.shape[1] * 2, data=data.tobytes())


def image_fields(array: np.ndarray, color_order: str) -> ImageFields:
    """A decoded image ((H, W) uint8/uint16 grey, or (H, W, 3) uint8 in ``color_order``) -> Image
    fields: mono8, mono16, rgb8 or bgr8, rows unpadded, host byte order."""
    data = np.ascontiguousarray(array)
    if data.ndim == 3 and data.dtype == np.uint8:
        encoding, channels = ("rgb8" if color_order == "rgb" else "bgr8"), 3
    elif data.ndim == 2 and data.dtype in (np.uint8, np.uint16):
        encoding, channels = ("mono8" if data.dtype == np.uint8 else "mono16"), 1
    else:
        raise ValueError(f"no Image encoding for shape {data.shape}, dtype {data.dtype}")
    return ImageFields(height=data.shape[0], width=data.shape[1], encoding=encoding,
                       is_bigendian=int(HOST_IS_BIGENDIAN and data.dtype.itemsize > 1),
                       step=data.shape[1] * channels * data.dtype.itemsize, data=data.tobytes())


def mono8_image_fields(array: np.ndarray) -> ImageFields:
    """(H, W) uint8 array -> mono8 Image fields (rows unpadded)."""
    if array.ndim != 2 or array.dtype != np.uint8:
        raise ValueError(f"expected a (H, W) uint8 array, got shape {array.shape}, dtype {array.dtype}")
    return ImageFields(height=array.shape[0], width=array.shape[1], encoding="mono8", is_bigendian=0,
                       step=array.shape[1], data=np.ascontiguousarray(array).tobytes())


def rectified_camera_info_fields(*, width: int, height: int, fx: float, cx: float, cy: float, fy: float | None = None,
                                 tx: float = 0.0) -> dict[str, Any]:
    """Field values of a rectified sensor_msgs/CameraInfo: no distortion, R = I, K from fx, fy,
    cx, cy and P = [fx 0 cx tx; 0 fy cy 0; 0 0 1 0] (tx = -fx * baseline for the right camera,
    in pixels x metres). Arrays are float64, which rclpy's and rosbags' classes both accept."""
    fy = fx if fy is None else fy
    return {"width": int(width), "height": int(height), "distortion_model": "plumb_bob", "d": np.zeros(5),
            "k": np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64), "r": np.eye(3).reshape(-1),
            "p": np.array([fx, 0, cx, tx, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)}


POINT_FIELDS = (("x", 0), ("y", 4), ("z", 8), ("rgb", 12))  # name, byte offset; all FLOAT32, count 1
POINTFIELD_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32


@dataclasses.dataclass(frozen=True)
class PointCloudFields:
    """Field values of an organised sensor_msgs/PointCloud2 (the header is the caller's): fields
    x, y, z (float32 metres) and rgb (float32-packed 0x00RRGGBB, as stereo_image_proc writes it),
    16 bytes a point, row-major, NaN coordinates for invalid points (so is_dense is False)."""

    height: int
    width: int
    point_step: int
    row_step: int
    data: bytes
    is_bigendian: bool = False
    is_dense: bool = False


def point_cloud_fields(points: np.ndarray, colour: np.ndarray, color_order: str) -> PointCloudFields:
    """points: (H, W, 3) float32 X, Y, Z in metres (NaN = invalid); colour: the left image, (H, W)
    grey (grey points) or (H, W, 3) in ``color_order`` ("rgb" or "bgr"), uint8 or uint16."""
    height, width = points.shape[:2]
    if colour.shape[:2] != (height, width):
        raise ValueError(f"colour image {colour.shape[:2]} and points {(height, width)} differ in size")
    if colour.dtype == np.uint16:
        colour = (colour >> 8).astype(np.uint8)
    colour = colour.astype(np.uint32)
    if colour.ndim == 2:
        red = green = blue = colour
    else:
        red, green, blue = (colour[..., i] for i in ((0, 1, 2) if color_order == "rgb" else (2, 1, 0)))
    cloud = np.empty((height, width), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    cloud["x"], cloud["y"], cloud["z"] = points[..., 0], points[..., 1], points[..., 2]
    cloud["rgb"] = (red << 16) | (green << 8) | blue
    return PointCloudFields(height=height, width=width, point_step=16, row_step=16 * width, data=cloud.tobytes())


@dataclasses.dataclass(frozen=True)
class DisparityFields:
    """Field values of a stereo_msgs/DisparityImage (the header is the caller's)."""

    image: ImageFields
    f: float
    t: float
    valid_window: tuple[int, int, int, int]  # x_offset, y_offset, width, height
    min_disparity: float
    max_disparity: float
    delta_d: float


def disparity_fields(disparity: np.ndarray, *, geometry: StereoGeometry | None, max_search: float,
                     delta_d: float, invalid: np.ndarray | None = None) -> DisparityFields:
    """The DisparityImage for a model output.

    disparity: (H, W) float32 x_l - x_r in pixels, as the network predicts it. The message holds
    d = x_l - x_r - (cx_l - cx_r) (its definition), so the principal-point offset is subtracted.
    geometry None (calibration unusable) gives f = t = 0: consumers computing Z = f*T/d get 0,
    never a wrong scale. max_search: the model's search range D in pixels. invalid: (H, W) bool,
    pixels to mark invalid: they hold min_disparity - 1, outside [min, max] as the message
    definition says, as stereo_image_proc marks its own.
    """
    offset = geometry.cx_offset if geometry is not None else 0.0
    corrected = disparity - np.float32(offset) if offset else disparity
    if invalid is not None and invalid.any():
        corrected = np.where(invalid, np.float32(-offset - 1.0), corrected).astype(np.float32)
    height, width = disparity.shape
    return DisparityFields(
        image=float_image_fields(corrected),
        f=geometry.fx if geometry is not None else 0.0,
        t=geometry.baseline if geometry is not None else 0.0,
        # The network predicts every pixel (the left border, where no match exists, is filled by
        # learned context and flagged by a low confidence), so the whole image is defined.
        valid_window=(0, 0, width, height),
        min_disparity=float(-offset),
        max_disparity=float(max_search - offset),
        delta_d=float(delta_d),
    )


def camera_matrix(values: Any, rows: int, cols: int, name: str) -> np.ndarray:
    """A CameraInfo matrix field (``name``: k, r or p) as a (rows, cols) float64 array, checked."""
    try:
        array = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as error:
        raise CameraInfoError(f"CameraInfo.{name} is not a list of numbers: {error}") from error
    if array.size != rows * cols:
        raise CameraInfoError(f"CameraInfo.{name} has {array.size} values, expected {rows * cols}")
    return array.reshape(rows, cols)


def stereo_geometry(left_info: Any, right_info: Any, *, image_size: tuple[int, int]) -> StereoGeometry:
    """Geometry from the two CameraInfo messages (rclpy or rosbags), checked against the images.

    image_size: (height, width) of the rectified images. Raises CameraInfoError for: a size that
    disagrees with the image, a projection that looks unrectified (distortion given, R identity
    and P equal to K: P was copied from an unrectified camera), rows not aligned (cy or fy differ),
    zero or negative baseline, left camera with a translation.
    """
    height, width = image_size
    if left_info is None or right_info is None:
        raise CameraInfoError("no CameraInfo for this frame")
    for side, info in (("left", left_info), ("right", right_info)):
        if (int(info.height), int(info.width)) not in ((height, width), (0, 0)):
            raise CameraInfoError(f"{side} CameraInfo is {info.width}x{info.height} but the image is {width}x{height}")
        p = camera_matrix(info.p, 3, 4, "p")
        if not np.isfinite(p).all():
            raise CameraInfoError(f"{side} CameraInfo P holds NaN or infinity: {p.reshape(-1).tolist()}")
        if p[0, 0] == 0:
            raise CameraInfoError(f"{side} CameraInfo has an empty projection matrix P (uncalibrated camera?)")
        if not (0 <= p[0, 2] <= width and 0 <= p[1, 2] <= height):
            raise CameraInfoError(f"{side} CameraInfo P puts the principal point at ({p[0, 2]:g}, {p[1, 2]:g}), "
                                  f"outside the {width}x{height} image: P does not belong to these images")
        distortion = np.asarray(info.d, dtype=np.float64)
        k = camera_matrix(info.k, 3, 3, "k")
        r = camera_matrix(info.r, 3, 3, "r")
        if distortion.size and np.any(distortion != 0) and np.allclose(r, np.eye(3)) and np.allclose(p[:, :3], k):
            raise CameraInfoError(f"{side} CameraInfo looks unrectified: non-zero distortion but R is identity and "
                                  "P equals K; feed rectified images with their rectified calibration")
    p_left = camera_matrix(left_info.p, 3, 4, "p")
    p_right = camera_matrix(right_info.p, 3, 4, "p")
    check_rectified_projections(p_left, p_right)
    return StereoGeometry.from_projections(p_left, p_right)


def check_rectified_projections(p_left: np.ndarray, p_right: np.ndarray) -> None:
    """The two 3x4 projection matrices must describe one rectified pair: the same fx (P[0,0]), fy
    (P[1,1]) and cy (P[1,2]), no vertical offset (Ty: P[1,3] = 0), and the left camera as the
    reference (its Tx, P[0,3], = 0). Raises CameraInfoError naming the field. The one check for
    rectified input and for the calibration that rectifies raw input."""
    if p_left[0, 3] != 0:
        raise CameraInfoError(f"left CameraInfo has P[0,3] = {p_left[0, 3]}: the left (reference) camera should "
                              "have none (are left and right swapped?)")
    for name, (row, column), tolerance in (("fx (P[0,0])", (0, 0), {"rtol": 1e-3}),
                                           ("fy (P[1,1])", (1, 1), {"rtol": 1e-3}),
                                           ("cy (P[1,2])", (1, 2), {"atol": 0.5})):
        if not np.isclose(p_left[row, column], p_right[row, column], **tolerance):
            raise CameraInfoError(f"left and right {name} differ ({p_left[row, column]} vs {p_right[row, column]}): "
                                  "the two projection matrices do not describe a rectified pair")
    for side, p in (("left", p_left), ("right", p_right)):
        if p[1, 3] != 0:
            raise CameraInfoError(f"{side} CameraInfo has Ty (P[1,3]) = {p[1, 3]}: a rectified pair has no vertical "
                                  "offset between its cameras")
