"""Shared fixtures. ROS traffic never leaves this machine: discovery is limited to localhost and
each test session gets its own domain id and log folder (set before rclpy is imported)."""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="stereonet_ros_log_"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
# The helpers beside this file (ros_helpers) are shared by the tests of every layer folder.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
SHARED_STEREO = REPO_ROOT.parent / "shared" / "data" / "stereo"
SHARED_TRAIN = REPO_ROOT.parent / "shared" / "data" / "train"


@pytest.fixture
def shared_stereo() -> pathlib.Path:
    """The shared real benchmark samples; tests using it skip cleanly where it is absent."""
    if not SHARED_STEREO.is_dir():
        pytest.skip(f"shared stereo data not present at {SHARED_STEREO}")
    return SHARED_STEREO


@pytest.fixture
def shared_train() -> pathlib.Path:
    """The shared training pairs (pairs.csv and its files); skips cleanly where absent."""
    if not (SHARED_TRAIN / "pairs.csv").is_file():
        pytest.skip(f"shared training data not present at {SHARED_TRAIN}")
    return SHARED_TRAIN


@pytest.fixture
def context():
    """An rclpy context of the test's own, shut down after it (rclpy imported here, not at the top:
    the unit tests of the ROS-free layers run without ROS)."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)
