"""`stereonet_fake_camera --frames`: a folder's real pairs, looped, over real DDS."""

from __future__ import annotations

import subprocess
import sys
import threading

import cv2
import numpy as np
from rclpy.node import Node
from ros_helpers import RELIABLE, Spinner, wait_until
from sensor_msgs.msg import CameraInfo, Image


def test_a_folder_of_pairs_is_sent_in_order_and_looped(context, tmp_path):
    rng = np.random.default_rng(0)
    frames = []
    for index in range(2):
        folder = tmp_path / "frames" / f"frame_{index}"
        folder.mkdir(parents=True)
        left, right = (rng.integers(0, 256, (40, 72, 3), dtype=np.uint8) for _ in range(2))
        cv2.imwrite(str(folder / "left.png"), left[..., ::-1])  # OpenCV writes BGR: the pixels are RGB
        cv2.imwrite(str(folder / "right.png"), right[..., ::-1])
        frames.append((left, right))
    peer = Node("fake_camera_peer", context=context)
    lock, received = threading.Lock(), {"left": [], "right": [], "info": []}

    def keep(side):
        def callback(msg):
            with lock:
                received[side].append(msg)
        return callback
    for side in ("left", "right"):
        peer.create_subscription(Image, f"{side}/image_rect", keep(side), RELIABLE)
    peer.create_subscription(CameraInfo, "right/camera_info", keep("info"), RELIABLE)
    peer.create_subscription(CameraInfo, "left/camera_info", lambda msg: None, RELIABLE)
    spinner = Spinner(peer, context=context)
    try:
        camera = subprocess.run([sys.executable, "-m", "stereonet_ros.ros.fake_camera", "--frames",
                                 str(tmp_path / "frames"), "--count", "3", "--rate", "5", "--fx", "400",
                                 "--baseline", "0.2"], capture_output=True, text=True, timeout=120)
        assert camera.returncode == 0 and "sent 3" in camera.stdout, camera.stdout + camera.stderr
        assert wait_until(lambda: len(received["left"]) == 3 and len(received["right"]) == 3, timeout=10)
    finally:
        spinner.stop()
        peer.destroy_node()
    for index, msg in enumerate(received["left"]):
        assert (msg.width, msg.height, msg.encoding) == (72, 40, "rgb8")
        expected = frames[index % 2][0]  # frame 0, frame 1, frame 0 again
        np.testing.assert_array_equal(np.frombuffer(msg.data, np.uint8).reshape(40, 72, 3), expected)
    np.testing.assert_array_equal(np.frombuffer(received["right"][1].data, np.uint8).reshape(40, 72, 3),
                                  frames[1][1])
    info = received["info"][0]
    assert info.p[0] == 400.0 and info.p[3] == -400.0 * 0.2


def test_an_empty_folder_is_refused(tmp_path):
    camera = subprocess.run([sys.executable, "-m", "stereonet_ros.ros.fake_camera", "--frames", str(tmp_path)],
                            capture_output=True, text=True, timeout=60)
    assert camera.returncode == 2 and "no pairs" in camera.stderr
