"""Shared fixtures. ROS traffic never leaves this machine: discovery is limited to localhost and
each test session gets its own domain id and log folder (set before rclpy is imported). HOME,
ROS_HOME and the XDG folders point into a temporary folder of the session, so no test (nor any
process it starts: they inherit the environment) writes into the user's ~/.ros or ~/.cache."""

from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import sys
import tempfile

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
# 1-101: within the 0-101 that ROS documents as safe on Linux (higher ids can collide with
# ephemeral ports); 0 stays free for whatever else runs on this machine.
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 101))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="stereonet_ros_log_"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


def _private_home() -> pathlib.Path:
    """A throw-away HOME with its ROS_HOME and XDG folders, removed when the session ends. torch's
    inductor cache is unaffected (it lives in the temporary folder, named after the user)."""
    home = pathlib.Path(tempfile.mkdtemp(prefix="stereonet_ros_home_"))
    atexit.register(shutil.rmtree, home, ignore_errors=True)
    os.environ["HOME"] = str(home)
    os.environ["ROS_HOME"] = str(home / ".ros")
    for name, folder in (("XDG_CACHE_HOME", ".cache"), ("XDG_CONFIG_HOME", ".config"),
                         ("XDG_DATA_HOME", ".local/share"), ("XDG_STATE_HOME", ".local/state")):
        os.environ[name] = str(home / folder)
    os.environ.pop("STEREONET_TEACHER_CACHE", None)  # the teacher's labels go under XDG_CACHE_HOME
    return home


PRIVATE_HOME = _private_home()

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
# The helpers beside this file (ros_helpers) are shared by the tests of every layer folder.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
SHARED_STEREO = REPO_ROOT.parent / "shared" / "data" / "stereo"
SHARED_TRAIN = REPO_ROOT.parent / "shared" / "data" / "train"


@pytest.fixture(scope="session")  # a path: module fixtures may build on it
def shared_stereo() -> pathlib.Path:
    """The shared real benchmark samples; tests using it skip cleanly where it is absent."""
    if not SHARED_STEREO.is_dir():
        pytest.skip(f"shared stereo data not present at {SHARED_STEREO}")
    return SHARED_STEREO


@pytest.fixture(scope="session")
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
