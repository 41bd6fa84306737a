"""Starting and stopping `stereonet_node` as its own process (the demo and the node benchmark)."""

from __future__ import annotations

import signal
import subprocess
import sys


def start_node(ros_args: list[str], **popen_kwargs) -> subprocess.Popen:
    """`stereonet_node --ros-args ROS_ARGS` with this interpreter, as a user would run it."""
    return subprocess.Popen([sys.executable, "-m", "stereonet_ros.ros.node", "--ros-args", *ros_args], **popen_kwargs)


def stop_node(process: subprocess.Popen, *, timeout: float = 20.0) -> None:
    """SIGINT (the node shuts down cleanly), then kill if it has not ended within ``timeout``."""
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
