"""One frame's outputs beyond disparity: the point cloud and confidence masking (ROS-free)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from ros_helpers import CONSTANT_D, make_image, make_info, write_constant_checkpoint

from stereonet_ros.core.geometry import CameraInfoError, StereoGeometry
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.frame import StereoPipeline
from stereonet_ros.pipeline.messages import point_cloud_fields
from stereonet_ros.pipeline.sync import StereoFrame

CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])


def test_points_follow_the_pinhole_model():
    geometry = StereoGeometry(fx=400.0, baseline=0.1, fy=410.0, cx=50.0, cy=30.0)
    depth = np.full((4, 6), 2.0, np.float32)
    depth[1, 2] = np.nan
    points = geometry.points(depth)
    assert points.shape == (4, 6, 3) and points.dtype == np.float32
    v, u = 3, 5
    assert points[v, u] == pytest.approx([(u - 50.0) * 2.0 / 400.0, (v - 30.0) * 2.0 / 410.0, 2.0])
    assert np.isnan(points[1, 2]).all() and np.isfinite(points[0, 0]).all()
    with pytest.raises(CameraInfoError, match="fy"):
        StereoGeometry(fx=400.0, baseline=0.1).points(depth)


def test_cloud_packs_rgb_as_stereo_image_proc_does():
    points = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[0, 1] = (10, 20, 30)  # B, G, R
    cloud = np.frombuffer(point_cloud_fields(points, bgr, "bgr").data, CLOUD_DTYPE).reshape(2, 3)
    assert cloud["rgb"][0, 1] == (30 << 16) | (20 << 8) | 10
    assert cloud["z"][1, 2] == points[1, 2, 2]
    grey = np.full((2, 3), 7, np.uint8)
    fields = point_cloud_fields(points, grey, "rgb")
    assert (fields.height, fields.width, fields.point_step, fields.row_step) == (2, 3, 16, 48)
    assert (np.frombuffer(fields.data, CLOUD_DTYPE)["rgb"] == (7 << 16) | (7 << 8) | 7).all()


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    weights = write_constant_checkpoint(tmp_path_factory.mktemp("w") / "c.pt")
    return StereoPipeline(StereoPredictor.from_checkpoint(weights, device="cpu", max_disparity=CONSTANT_D))


def _frame(stamp=1_000):
    return StereoFrame(stamp_ns=stamp, left_image=make_image(stamp, seed=1), right_image=make_image(stamp, seed=2),
                       left_info=make_info(stamp, side="left"), right_info=make_info(stamp, side="right"))


def test_cloud_z_is_the_depth_and_nan_where_depth_is(pipeline):
    prepared = pipeline.prepare(_frame())
    (prediction,), _ = pipeline.infer([prepared])
    # The constant network's 28 px is 2.0 m here (f*T / (d - (cx_left - cx_right)) = 48 / 24); its
    # right half set to 10 px (8 m) is beyond a 3 m limit: one half kept, the other NaN.
    disparity = prediction.disparity.copy()
    disparity[:, 48:] = 10.0
    outputs = pipeline.outputs(prepared, dataclasses.replace(prediction, disparity=disparity), points=True,
                               max_depth=3.0)
    np.testing.assert_allclose(outputs.depth[:, :48], 2.0, rtol=1e-5)
    assert np.isnan(outputs.depth[:, 48:]).all()
    cloud = np.frombuffer(outputs.points.data, CLOUD_DTYPE).reshape(64, 96)
    np.testing.assert_array_equal(np.isnan(cloud["z"]), np.isnan(outputs.depth))
    finite = np.isfinite(outputs.depth)
    np.testing.assert_allclose(cloud["z"][finite], outputs.depth[finite])
    no_points = pipeline.outputs(prepared, prediction)
    assert no_points.points is None


def test_confidence_threshold_masks_every_output_but_confidence(pipeline):
    prepared = pipeline.prepare(_frame())
    (prediction,), _ = pipeline.infer([prepared])
    level = float(np.median(prediction.confidence))  # the constant network is equally sure everywhere
    kept = pipeline.outputs(prepared, prediction, points=True, confidence_threshold=level * 0.5)
    masked = pipeline.outputs(prepared, prediction, points=True, confidence_threshold=min(level * 2, 1.0))
    disparity = np.frombuffer(masked.disparity.image.data, np.float32)
    assert (disparity == masked.disparity.min_disparity - 1).all()
    assert np.isnan(masked.depth).all()
    assert np.isnan(np.frombuffer(masked.points.data, CLOUD_DTYPE)["z"]).all()
    np.testing.assert_array_equal(masked.confidence, prediction.confidence)
    kept_disparity = np.frombuffer(kept.disparity.image.data, np.float32)
    assert (kept_disparity > kept.disparity.min_disparity).all() and np.isfinite(kept.depth).all()
