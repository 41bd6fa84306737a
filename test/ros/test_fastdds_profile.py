"""The shipped Fast DDS profile carries 1.5 MB best-effort images between processes."""

import os
import pathlib
import subprocess
import sys
import textwrap

REPO = pathlib.Path(__file__).resolve().parents[2]
PROFILE = REPO / "config" / "fastdds_large_shm.xml"

SUBSCRIBER = textwrap.dedent("""
    import time, rclpy
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image
    rclpy.init(); node = Node("profile_sub"); got = []
    node.create_subscription(Image, "big_image", lambda m: got.append(len(m.data)), qos_profile_sensor_data)
    print("ready", flush=True)
    end = time.time() + 12
    while time.time() < end and len(got) < 30:
        rclpy.spin_once(node, timeout_sec=0.05)
    print("received", len(got), flush=True)
""")
PUBLISHER = textwrap.dedent("""
    import array, time, rclpy
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image
    rclpy.init(); node = Node("profile_pub")
    pub = node.create_publisher(Image, "big_image", qos_profile_sensor_data)
    deadline = time.time() + 10
    while pub.get_subscription_count() == 0 and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    msg = Image(height=540, width=960, encoding="rgb8", step=2880)
    msg.data = array.array("B", bytes(540 * 2880))  # 1.55 MB, a 960x540 colour frame
    for _ in range(30):
        pub.publish(msg)
        time.sleep(0.066)
""")


def test_profile_delivers_large_best_effort_images():
    assert PROFILE.is_file()
    env = {**os.environ, "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE)}
    subscriber = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
    assert subscriber.stdout.readline().strip() == "ready"
    publisher = subprocess.run([sys.executable, "-c", PUBLISHER], env=env, capture_output=True, text=True,
                               timeout=60)
    assert publisher.returncode == 0, publisher.stderr
    output, _ = subscriber.communicate(timeout=30)
    received = int(output.strip().split()[-1])
    assert received >= 27, f"only {received} of 30 large images arrived with the profile:\n{output}"
