"""Offline replay on real bags written and read by rosbags; play into a running node."""

from __future__ import annotations

import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import yaml
from bag_helpers import right_camera_late, write_empty_recording, write_recording
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ros_helpers import BASELINE, CONSTANT_D, CONSTANT_DISPARITY, write_constant_checkpoint

from stereonet_ros.bag import replay
from stereonet_ros.bag.io import BagError, MessageDecodeError, bag_reader, bag_writer, decode_message, resolve_topics
from stereonet_ros.bag.sample_bag import START_NS, write_bag
from stereonet_ros.pipeline.messages import ImageConversionError, decode_image

REPO = pathlib.Path(__file__).resolve().parents[2]
FX, CX0, CX1, CY = 80.0, 48.0, 45.0, 32.0
CALIBRATION = {"fx": FX, "fy": FX, "cx_left": CX0, "cx_right": CX1, "cy": CY, "baseline": BASELINE}


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("w") / "const.pt", levels=3)  # the YAML default variant


@pytest.fixture(scope="module")
def large_pair(tmp_path_factory):
    """One 320 x 240 grey pair, (name, left PNG, right PNG): ~150 kB a frame in a bag, so that a
    few frames fill an mcap chunk (1 MiB) and weigh ~1 MB in memory with their outputs."""
    folder = tmp_path_factory.mktemp("large")
    image = np.random.default_rng(3).integers(0, 256, (240, 320), dtype=np.uint8)
    cv2.imwrite(str(folder / "a_left.png"), image)
    cv2.imwrite(str(folder / "a_right.png"), np.roll(image, -3, axis=1))
    return [("a", folder / "a_left.png", folder / "a_right.png")]


@pytest.fixture(scope="module")
def unrefined(tmp_path_factory):
    """(checkpoint, YAML) of the constant model without refinement, searching 8 candidates: the
    cheapest frames, for tests about the bag rather than the network."""
    folder = tmp_path_factory.mktemp("unrefined")
    (folder / "p.yaml").write_text(f"/**:\n  ros__parameters:\n    refinement_levels: 0\n"
                                   f"    max_disparity: {CONSTANT_D}\n")
    return write_constant_checkpoint(folder / "const.pt", levels=0), folder / "p.yaml"


def make_bag(path, pairs, **kwargs):
    kwargs.setdefault("frames", 5)
    write_bag(path, pairs, CALIBRATION, **kwargs)
    return path


def read_bag(path):
    """Topic -> list of (bag time, message) using rosbags."""
    out = {}
    with bag_reader(path) as reader:
        for connection, timestamp, raw in reader.messages():
            out.setdefault(connection.topic, []).append((timestamp, reader.deserialize(raw, connection.msgtype), raw))
    return out


def run_process(command, *, timeout, **kwargs) -> subprocess.CompletedProcess:
    """subprocess.run, in a session of its own that is killed whole in a finally if the command
    has not ended (a timeout, an error here): a shell's children go with it."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, **kwargs)
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    finally:
        if process.returncode is None:  # not reaped yet, so its process group id is still its own
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def run_replay(*args):
    """The replay of the network alone (its constant checkpoints' answers are exact); the guide has
    its own tests (test_replay_guide.py)."""
    guide = [] if "--guide" in args else ["--guide", "none"]
    return replay.main([str(a) for a in args] + ["--no-progress", "--no-compile", *guide])


@pytest.mark.parametrize("storage,compress", [("mcap", "none"), ("sqlite3", "none"), ("mcap", "jpeg"),
                                              ("sqlite3", "png")])
def test_replay_writes_every_output(tmp_path, pairs, weights, storage, compress):
    source = make_bag(tmp_path / "in", pairs, storage=storage, compress=compress)
    before = sorted((p.name, p.stat().st_size) for p in source.iterdir())
    output = tmp_path / "out"
    assert run_replay(source, output, "--weights", weights, "--storage", storage,
                      "--params-file", REPO / "config" / "stereonet.yaml") == 0
    assert sorted((p.name, p.stat().st_size) for p in source.iterdir()) == before  # input untouched
    assert not list(tmp_path.glob(".out.partial-*"))
    bag = read_bag(output)
    assert set(bag) == {"/stereo/disparity", "/stereo/depth/image", "/stereo/depth/camera_info", "/stereo/confidence"}
    stamps = [START_NS + int(i * 1e8) for i in range(5)]
    for topic, messages in bag.items():
        assert [t for t, _, _ in messages] == stamps, topic  # bag time = input stamp
        assert [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for _, m, _ in messages] == stamps
        assert all(m.header.frame_id == "stereo_left_optical" for _, m, _ in messages)
    disparity = bag["/stereo/disparity"][0][1]
    assert disparity.f == pytest.approx(FX) and disparity.t == pytest.approx(BASELINE)
    assert disparity.min_disparity == pytest.approx(-(CX0 - CX1))
    assert disparity.max_disparity == pytest.approx(192 - (CX0 - CX1))  # the YAML's D
    values = np.frombuffer(disparity.image.data, np.float32).reshape(64, 96)
    # D = 192 from the YAML searches 24 candidates: zero cost gives the mean, 11.5 * 8 = 92 px.
    np.testing.assert_allclose(values, 92.0 - (CX0 - CX1), atol=1e-3)
    depth = np.frombuffer(bag["/stereo/depth/image"][0][1].data, np.float32).reshape(64, 96)
    np.testing.assert_allclose(depth, FX * BASELINE / values, rtol=1e-5)
    # Named as rosbag2 names a recording: OUTPUT/OUTPUT_0.<ext> beside metadata.yaml.
    suffix = ".mcap" if storage == "mcap" else ".db3"
    assert sorted(p.name for p in output.iterdir()) == sorted(["metadata.yaml", f"out_0{suffix}"])
    metadata = yaml.safe_load((output / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["relative_file_paths"] == [f"out_0{suffix}"]


def test_replay_writes_the_cloud_and_masks_by_confidence_when_the_yaml_asks(tmp_path, pairs, weights):
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    publish_points: true\n    confidence_threshold: 1.0\n"
                      f"    max_disparity: 192\n    weights: {weights}\n")
    output = tmp_path / "out"
    assert run_replay(make_bag(tmp_path / "in", pairs, frames=2), output, "--params-file", params) == 0
    bag = read_bag(output)
    clouds = bag["/stereo/points2"]
    assert [t for t, _, _ in clouds] == [t for t, _, _ in bag["/stereo/disparity"]]
    cloud = clouds[0][1]
    assert (cloud.height, cloud.width, cloud.point_step) == (64, 96, 16)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]
    # Threshold 1: every pixel is below it, so every output is invalid; confidence is not masked.
    assert np.isnan(np.frombuffer(cloud.data.tobytes(), np.float32).reshape(-1, 4)[:, :3]).all()
    disparity = bag["/stereo/disparity"][0][1]
    assert (np.frombuffer(disparity.image.data.tobytes(), np.float32) == disparity.min_disparity - 1).all()
    confidence = np.frombuffer(bag["/stereo/confidence"][0][1].data.tobytes(), np.float32)
    assert (confidence > 0).all()


def test_replay_writes_depth_in_millimetres_when_the_yaml_asks(tmp_path, pairs, weights):
    metres_out, millimetres_out, params = tmp_path / "m", tmp_path / "mm", tmp_path / "p.yaml"
    bag = make_bag(tmp_path / "in", pairs, frames=2)
    assert run_replay(bag, metres_out, "--weights", weights) == 0
    # The node's online-adaptation parameters ride along: the replay reads and ignores them.
    params.write_text(f"/**:\n  ros__parameters:\n    depth_encoding: 16UC1\n    weights: {weights}\n"
                      f"    adapt: true\n    adapt_output: {tmp_path / 'never.pt'}\n    adapt_frames: 8\n")
    assert run_replay(bag, millimetres_out, "--params-file", params) == 0
    assert not (tmp_path / "never.pt").exists()
    metres, millimetres = read_bag(metres_out)["/stereo/depth/image"], read_bag(millimetres_out)["/stereo/depth/image"]
    assert len(millimetres) == len(metres) == 2
    for (_, in_metres, _), (_, in_millimetres, _) in zip(metres, millimetres):
        assert (in_millimetres.encoding, in_millimetres.step) == ("16UC1", in_millimetres.width * 2)
        values = np.frombuffer(in_metres.data.tobytes(), np.float32).astype(np.float64) * 1000
        expected = np.where(np.isfinite(values) & (values <= 65535), np.rint(np.nan_to_num(values)), 0)
        np.testing.assert_array_equal(np.frombuffer(in_millimetres.data.tobytes(), np.uint16), expected)
        assert expected.any()


def test_an_independent_mcap_reader_decodes_our_output(tmp_path, pairs, weights):
    """The mcap package (not rosbags) reads the finished file and decodes its messages with the
    schemas stored in it: the values are those rosbags reads."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    output = tmp_path / "out"
    assert run_replay(make_bag(tmp_path / "in", pairs, frames=2), output, "--weights", weights) == 0
    expected = read_bag(output)
    with open(output / "out_0.mcap", "rb") as handle:
        decoded = [(channel.topic, message.log_time, ros)
                   for _, channel, message, ros in make_reader(handle, decoder_factories=[DecoderFactory()])
                   .iter_decoded_messages()]
    assert sorted({topic for topic, _, _ in decoded}) == sorted(expected)
    for topic, log_time, ros in decoded:
        if topic == "/stereo/disparity":
            ours = next(m for t, m, _ in expected[topic] if t == log_time)
            assert (ros.f, ros.t, ros.image.width, ros.image.encoding) == (ours.f, ours.t, 96, "32FC1")
            assert bytes(ros.image.data) == bytes(ours.image.data)


def test_staging_left_by_a_killed_replay_is_removed(tmp_path, pairs, weights):
    """A replay killed with SIGKILL leaves its hidden staging folder; the next run removes it (its
    process is gone) and succeeds; a folder of a live process, or of a process on another host
    sharing the filesystem, is left alone."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        dead.wait(timeout=60)
    finally:
        dead.kill()  # a no-op once it has exited
    host = socket.gethostname()
    stale = tmp_path / f".out.partial-{host}-{dead.pid}"
    (stale / "out_0").mkdir(parents=True)
    alive = tmp_path / f".out.partial-{host}-{os.getppid()}"  # another replay, still running
    alive.mkdir()
    elsewhere = tmp_path / f".out.partial-another-host-{dead.pid}"  # its pid means nothing here
    elsewhere.mkdir()
    assert run_replay(make_bag(tmp_path / "in", pairs, frames=1), tmp_path / "out", "--weights", weights) == 0
    assert not stale.exists() and (tmp_path / "out" / "out_0.mcap").is_file()
    assert alive.is_dir() and elsewhere.is_dir()


def test_copy_inputs_and_rclpy_can_read_what_we_wrote(tmp_path, pairs, weights):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image
    from stereo_msgs.msg import DisparityImage

    source = make_bag(tmp_path / "in", pairs, frames=2)
    output = tmp_path / "out"
    assert run_replay(source, output, "--weights", weights, "--copy-inputs", "--storage", "sqlite3") == 0
    bag = read_bag(output)
    assert len(bag["/stereo/left/image_rect"]) == 2 and len(bag["/stereo/right/camera_info"]) == 2
    _, ours, raw = bag["/stereo/disparity"][0]
    theirs = deserialize_message(bytes(raw), DisparityImage)
    # Compare fields, not bytes: rclpy leaves padding bytes uninitialised.
    assert (theirs.f, theirs.t, theirs.delta_d) == pytest.approx((ours.f, ours.t, ours.delta_d))
    assert (theirs.image.width, theirs.image.height, theirs.image.encoding) == (96, 64, "32FC1")
    assert bytes(theirs.image.data) == ours.image.data.tobytes()
    assert theirs.valid_window.width == 96 and theirs.header.frame_id == ours.header.frame_id
    depth = deserialize_message(bytes(bag["/stereo/depth/image"][0][2]), Image)
    assert depth.encoding == "32FC1" and depth.step == 96 * 4


def test_bag_without_camera_info_gives_disparity_only(tmp_path, pairs, weights, capsys):
    source = make_bag(tmp_path / "in", pairs, frames=3, with_info=False)
    assert run_replay(source, tmp_path / "out", "--weights", weights) == 0
    bag = read_bag(tmp_path / "out")
    assert len(bag["/stereo/disparity"]) == 3 and "/stereo/depth/image" not in bag
    assert bag["/stereo/disparity"][0][1].f == 0.0
    assert "no camera_info topic" in capsys.readouterr().err


def test_existing_output_is_refused_unless_overwrite(tmp_path, pairs, weights, capsys):
    source = make_bag(tmp_path / "in", pairs, frames=1)
    output = tmp_path / "out"
    output.mkdir()
    (output / "precious.txt").write_text("keep")
    assert run_replay(source, output, "--weights", weights) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert (output / "precious.txt").read_text() == "keep"
    assert run_replay(source, output, "--weights", weights, "--overwrite") == 0
    assert not (output / "precious.txt").exists() and len(read_bag(output)["/stereo/disparity"]) == 1
    assert not list(tmp_path.glob(".out*"))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_rosbag2_folder_named_run_bag_replays(tmp_path, pairs, weights, storage, capsys):
    """`ros2 bag record -o run.bag` makes a rosbag2 folder named run.bag (run.bag/run.bag_0.mcap):
    a folder is rosbag2 whatever its name, so it replays in full (not as a ROS 1 file, nor as a
    damaged mcap recording)."""
    source = write_recording(tmp_path / "run.bag", pairs, CALIBRATION, frames=3, storage=storage)
    suffix = ".mcap" if storage == "mcap" else ".db3"
    assert sorted(p.name for p in source.iterdir()) == sorted(["metadata.yaml", f"run.bag_0{suffix}"])
    assert run_replay(source, tmp_path / "out", "--weights", weights) == 0
    assert "damaged" not in capsys.readouterr().out
    assert [t for t, _, _ in read_bag(tmp_path / "out")["/stereo/disparity"]] == [START_NS + i * 100_000_000
                                                                                  for i in range(3)]


def test_a_file_named_bag_is_still_read_as_ros1(tmp_path):
    """Only a folder is taken for rosbag2: a file named *.bag is a ROS 1 bag, read by rosbags'
    ROS 1 reader and deserialised from ROS 1 serialisation."""
    from rosbags.rosbag1 import Writer as Ros1Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    header = types["std_msgs/msg/Header"](seq=7, stamp=types["builtin_interfaces/msg/Time"](sec=3, nanosec=5),
                                          frame_id="left")
    image = types["sensor_msgs/msg/Image"](header=header, height=1, width=2, encoding="mono8", is_bigendian=0,
                                           step=2, data=np.array([1, 2], np.uint8))
    path = tmp_path / "old.bag"
    with Ros1Writer(path) as writer:
        connection = writer.add_connection("/left/image_rect", "sensor_msgs/msg/Image", typestore=store)
        writer.write(connection, 3_000_000_005, store.serialize_ros1(image, "sensor_msgs/msg/Image"))
    assert path.is_file()
    with bag_reader(path) as reader:
        assert not reader.is2
        [(connection, timestamp, raw)] = list(reader.messages())
        msg, stamp = decode_message(reader, raw, connection.msgtype)
    assert (connection.topic, timestamp, stamp, msg.header.seq, bytes(msg.data)) == (
        "/left/image_rect", 3_000_000_005, 3_000_000_005, 7, b"\x01\x02")


def test_a_recording_with_no_message_exits_2_listing_the_topics_and_writes_nothing(tmp_path, pairs, weights,
                                                                                     capsys):
    """Started and stopped at once: the stereo topics are there, without a message. Exit 2 with
    the bag's image and camera_info topics, their message counts and the options that pick
    topics; no output bag (an existing one, with --overwrite, is left as it was), no staging."""
    source = write_empty_recording(tmp_path / "empty.bag", pairs, CALIBRATION)
    output = tmp_path / "out"
    assert run_replay(source, output, "--weights", weights) == 2
    out, err = capsys.readouterr()
    assert "no stereo pair in" in err and "/stereo/left/image_rect and /stereo/right/image_rect hold no message" in err
    assert ("image topics in the bag: /stereo/left/image_rect (0 messages), /stereo/right/image_rect (0 messages)"
            in err)
    assert "camera_info topics in the bag: /stereo/left/camera_info (0 messages)" in err
    assert "--left-image" in err and "--right-image" in err and "no output written" in err
    assert "nan" not in out + err and "pairs found" not in out
    assert not output.exists() and not list(tmp_path.glob(".out*"))
    output.mkdir()
    (output / "earlier.txt").write_text("kept")
    assert run_replay(source, output, "--weights", weights, "--overwrite") == 2
    assert [p.name for p in output.iterdir()] == ["earlier.txt"] and not list(tmp_path.glob(".out*"))


def test_cameras_that_never_pair_exit_2_naming_the_tolerance(tmp_path, pairs, weights, capsys):
    """The right camera stamps every frame 30 ms after the left: exact sync (the default) finds no
    pair; the error says so, with the counts, and names the tolerance (slop, sync in
    --params-file); with that tolerance widened the same bag replays."""
    source = right_camera_late(make_bag(tmp_path / "in", pairs, frames=4), tmp_path / "late", 30_000_000)
    output = tmp_path / "out"
    assert run_replay(source, output, "--weights", weights) == 2
    out, err = capsys.readouterr()
    assert ("/stereo/left/image_rect and /stereo/right/image_rect never paired within the sync rule (exact stamps)"
            in err)
    assert "/stereo/left/image_rect (4 messages), /stereo/right/image_rect (4 messages)" in err
    assert "slop" in err and "sync: approximate" in err and "--params-file" in err
    assert "nan" not in out + err and not output.exists() and not list(tmp_path.glob(".out*"))
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    sync: approximate\n    slop: 0.02\n")
    assert run_replay(source, output, "--weights", weights, "--params-file", params) == 2
    assert "(approximate, slop 0.02 s)" in capsys.readouterr().err
    params.write_text("/**:\n  ros__parameters:\n    sync: approximate\n    slop: 0.05\n")
    assert run_replay(source, output, "--weights", weights, "--params-file", params) == 0
    assert len(read_bag(output)["/stereo/disparity"]) == 4


def test_missing_topics_are_listed_with_a_suggestion(tmp_path, pairs, weights, capsys):
    source = make_bag(tmp_path / "in", pairs, frames=1, namespace="/cam")
    assert run_replay(source, tmp_path / "out", "--weights", weights, "--left-image", "/nope") == 2
    err = capsys.readouterr().err
    assert "topic /nope (--left-image) is not in the bag" in err
    assert "image topics in the bag: /cam/left/image_rect, /cam/right/image_rect" in err
    assert "try: --left-image /cam/left/image_rect" in err
    assert not (tmp_path / "out").exists()
    # Defaults find the node's names under any namespace.
    topics = resolve_topics({"/cam/left/image_rect": "sensor_msgs/msg/Image",
                             "/cam/right/image_rect": "sensor_msgs/msg/Image",
                             "/cam/left/camera_info": "sensor_msgs/msg/CameraInfo",
                             "/cam/right/camera_info": "sensor_msgs/msg/CameraInfo"})
    assert topics.namespace == "/cam" and topics.output("disparity") == "/cam/disparity"
    with pytest.raises(BagError, match="no topic ending in 'left/image_rect'"):
        resolve_topics({"/x": "sensor_msgs/msg/Image"})


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_bag_with_nothing_readable_fails_clearly_and_writes_nothing(tmp_path, pairs, weights, storage, capsys):
    source = make_bag(tmp_path / "in", pairs, frames=5, storage=storage)
    data = next(p for p in source.iterdir() if p.suffix in (".mcap", ".db3"))
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    before = data.read_bytes()
    code = run_replay(source, tmp_path / "out", "--weights", weights)
    assert code == 1
    err = capsys.readouterr().err
    assert "error:" in err and ("corrupt" in err or "cannot open bag" in err), err
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))
    assert data.read_bytes() == before


def test_a_recording_cut_short_keeps_everything_before_the_damage(tmp_path, large_pair, unrefined, capsys):
    """An mcap recording whose last 40 % is missing (a recorder killed mid-write): rosbags cannot
    open it, the replay streams it from the start, processes every pair before the damage, says
    so and exits 3; the output is a complete bag of those pairs. (20 large frames: three 1 MiB
    chunks, of which the cut leaves the first whole: ~7 frames)."""
    source = make_bag(tmp_path / "in", large_pair, frames=20)
    data = next(source.glob("*.mcap"))
    data.write_bytes(data.read_bytes()[: int(data.stat().st_size * 0.6)])
    output = tmp_path / "out"
    weights, params = unrefined
    assert run_replay(source, output, "--weights", weights, "--params-file", params) == 3
    out = capsys.readouterr().out
    assert "WARNING: the input bag is damaged" in out
    stamps = [t for t, _, _ in read_bag(output)["/stereo/disparity"]]
    assert 5 <= len(stamps) < 20
    assert stamps == [START_NS + i * 100_000_000 for i in range(len(stamps))]  # from the start, none missing


def test_one_damaged_message_costs_only_its_pair(tmp_path, pairs, weights, capsys):
    """A truncated CDR payload in the middle of an otherwise good bag: that pair is skipped and
    named (topic, bag time, reason) in the summary; the pairs before and after it are processed."""
    good = make_bag(tmp_path / "good", pairs, frames=5)
    damaged_time = START_NS + 2 * 100_000_000
    with bag_reader(good) as reader, bag_writer(tmp_path / "damaged", "mcap") as writer:
        copies = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest,
                                              serialization_format="cdr") for c in reader.connections}
        for connection, timestamp, raw in reader.messages():
            if connection.topic == "/stereo/left/image_rect" and timestamp == damaged_time:
                raw = raw[: len(raw) // 3]  # the camera's message cut short
            writer.write(copies[connection.id], timestamp, raw)
    output = tmp_path / "out"
    assert run_replay(tmp_path / "damaged", output, "--weights", weights) == 0
    out = capsys.readouterr().out
    assert "undecodable_message" in out and f"/stereo/left/image_rect at bag time {damaged_time} ns" in out
    stamps = [t for t, _, _ in read_bag(output)["/stereo/disparity"]]
    assert stamps == [START_NS + i * 100_000_000 for i in (0, 1, 3, 4)]


def test_full_disk_stops_with_the_cause_and_leaves_nothing(tmp_path, pairs, weights):
    """The output folder on a 256 KiB tmpfs (its own mount namespace, so nothing outside sees it):
    the replay stops with exit 1 and a message naming the cause; no output that looks complete,
    no staging folder, the input untouched."""
    if subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode != 0:
        pytest.skip("no mount namespaces here (unshare -m not allowed)")
    source = make_bag(tmp_path / "in", pairs, frames=20)
    before = sorted((p.name, p.read_bytes()) for p in source.iterdir())
    small = tmp_path / "small"
    small.mkdir()
    script = (f"mount -t tmpfs -o size=256k tmpfs {small} && {sys.executable} -m stereonet_ros.bag.replay {source} "
              f"{small}/out --weights {weights} --no-progress --no-compile; code=$?; ls -A {small}; exit $code")
    result = run_process(["unshare", "-m", "sh", "-c", script], cwd=REPO, timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "No space left on device" in result.stderr and "no output written" in result.stderr, result.stderr
    assert result.stdout.strip() == "", f"left on the full disk: {result.stdout}"
    assert sorted((p.name, p.read_bytes()) for p in source.iterdir()) == before


PEAK_MEMORY = """
import resource, sys
from stereonet_ros.bag import replay
code = replay.main(sys.argv[1:])
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux
sys.exit(code)
"""


def test_memory_stays_flat_on_long_bags(tmp_path, large_pair, unrefined):
    """The replay streams: the peak memory of a 50-frame bag is that of a 5-frame one, within 4 MiB.
    A frame of 320 x 240 weighs 150 kB as input messages and ~1 MB with its outputs: keeping the
    45 extra frames' input messages alone added 4.6 MiB when tried, their outputs tens of MB; and
    the frames take seconds of model time (no refinement, 8 candidates). glibc's malloc is told
    to map every large block on its own (MALLOC_MMAP_THRESHOLD_), so that freed image buffers
    leave the process: the peak is then what was live, flat to ~1.5 MB between runs, where its
    default heap growth varies by tens of MB."""
    weights, params = unrefined
    peaks = {}
    for frames in (5, 50):
        source = make_bag(tmp_path / f"in{frames}", large_pair, frames=frames)
        result = run_process([sys.executable, "-c", PEAK_MEMORY, str(source), str(tmp_path / f"out{frames}"),
                              "--weights", str(weights), "--params-file", str(params), "--device", "cpu",
                              "--no-progress", "--no-compile"], cwd=REPO, timeout=300,
                             env={**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"})
        assert result.returncode == 0, result.stderr
        assert f"processed: {frames}" in result.stdout
        peaks[frames] = int(result.stdout.strip().splitlines()[-1]) / 1024
    assert peaks[50] - peaks[5] < 4, f"peak memory grows with the bag: {peaks} MiB"


@pytest.fixture(scope="module")
def sample_reader(tmp_path_factory, pairs):
    path = make_bag(tmp_path_factory.mktemp("fuzz") / "bag", pairs, frames=1)
    with bag_reader(path) as reader:
        yield reader


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.one_of(st.binary(max_size=300), st.builds(lambda cut, junk: (cut, junk), st.integers(0, 400),
                                                              st.binary(max_size=16))),
       msgtype=st.sampled_from(["sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage",
                                "sensor_msgs/msg/CameraInfo"]))
def test_per_message_path_raises_only_typed_errors(sample_reader, weights, payload, msgtype):
    """A stored payload the replay meets, damaged at random (random bytes, or a real message cut
    short or with junk appended): it decodes to a message, or raises MessageDecodeError; a decoded
    image then converts or raises ImageConversionError. Nothing else escapes."""
    if isinstance(payload, tuple):
        cut, junk = payload
        connection = next(c for c in sample_reader.connections if c.msgtype == msgtype or msgtype.endswith("Image")
                          and c.msgtype == "sensor_msgs/msg/Image")
        _, _, raw = next(sample_reader.messages(connections=[connection]))
        payload, msgtype = bytes(raw)[:cut] + junk, connection.msgtype
    try:
        msg, _ = decode_message(sample_reader, payload, msgtype)
    except MessageDecodeError:
        return
    if msgtype != "sensor_msgs/msg/CameraInfo":
        try:
            decode_image(msg)
        except ImageConversionError:
            pass


def test_wrong_weights_and_bad_params(tmp_path, pairs, weights, capsys):
    source = make_bag(tmp_path / "in", pairs, frames=1)
    assert run_replay(source, tmp_path / "out", "--weights", tmp_path / "none.pt") == 2
    assert "checkpoint not found" in capsys.readouterr().err
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    k: 4\n    refinement_levels: 1\n")
    assert run_replay(source, tmp_path / "out", "--weights", weights, "--params-file", params) == 2
    assert "k=3 but k=4 was requested" in capsys.readouterr().err


def test_per_frame_problems_are_counted(tmp_path, weights, capsys):
    rng = np.random.default_rng(1)
    folder = tmp_path / "pairs"
    folder.mkdir()
    cv2.imwrite(str(folder / "a_left.png"), rng.integers(0, 256, (64, 96), dtype=np.uint8))
    cv2.imwrite(str(folder / "a_right.png"), rng.integers(0, 256, (64, 80), dtype=np.uint8))  # size mismatch
    source = write_bag(tmp_path / "in", [("a", folder / "a_left.png", folder / "a_right.png")], CALIBRATION, frames=2)
    assert run_replay(tmp_path / "in", tmp_path / "out", "--weights", weights) == 0
    out = capsys.readouterr().out
    assert "pairs found: 2, processed: 0, skipped: 2" in out and "size_mismatch" in out
    assert "frame time (network + confidence calibration; outputs not included): none (no frame processed)" \
        in out and "nan" not in out
    assert source == 2


def test_the_frame_time_keeps_the_first_frame_apart():
    """The first frame waits for the compilation: the median is over the others, the first shown beside it."""
    assert replay._frame_times([]) == "none (no frame processed)"
    assert replay._frame_times([30.0, 1.0, 3.0, 2.0]).startswith(
        "median 2000.0 ms over frames 2-4, the first 30000.0 ms")
    assert replay._frame_times([0.5]).startswith("500.0 ms (one frame, the first")


# The replay in a process of its own whose model is slow on purpose: after two frames it signals
# (a marker file) and then blocks until interrupted, so the test knows exactly what was processed.
HELD_REPLAY = """
import pathlib, sys, time
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.bag import replay
marker = pathlib.Path(sys.argv[1])
calls = []
original = StereoPredictor.predict_tensors  # the network's call, guided or not (input_scale 1 here)
def held(self, *args, **kwargs):
    calls.append(1)
    if len(calls) > 2:
        marker.write_text("two frames done")
        while True:
            time.sleep(0.05)
    return original(self, *args, **kwargs)
StereoPredictor.predict_tensors = held
sys.exit(replay.main(sys.argv[2:]))
"""


def test_interrupted_run_keeps_a_valid_partial_bag(tmp_path, pairs, weights):
    """SIGINT from outside while the third frame is in the model: exit 130, and a valid bag named
    OUTPUT.interrupted with exactly the two finished frames; nothing else is left behind."""
    source, output, marker = tmp_path / "in", tmp_path / "out", tmp_path / "marker"
    write_bag(source, pairs, CALIBRATION, frames=6)
    process = subprocess.Popen([sys.executable, "-c", HELD_REPLAY, str(marker), str(source), str(output),
                                "--weights", str(weights), "--device", "cpu", "--no-progress", "--no-compile"],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if not marker.exists():
            process.kill()  # never reached the third frame: its log says why
            pytest.fail(process.communicate(timeout=30)[0])
        process.send_signal(signal.SIGINT)
        log, _ = process.communicate(timeout=60)
    finally:
        process.kill()  # no-op once it has exited; a replay that hangs does not outlive the test
        process.wait()
    assert process.returncode == 130, log
    partial = tmp_path / "out.interrupted"
    assert "INTERRUPTED: partial output bag" in log and partial.is_dir()
    assert not output.exists() and not list(tmp_path.glob(".out.partial-*"))
    disparities = read_bag(partial)["/stereo/disparity"]
    assert [t for t, _, _ in disparities] == [START_NS, START_NS + 100_000_000]


def test_play_into_running_node_gives_one_disparity_per_pair(tmp_path, pairs, weights):
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from ros_helpers import Collector, Spinner, stamp_ns, wait_until

    from stereonet_ros.ros.node import StereoNetNode

    source = make_bag(tmp_path / "in", pairs, frames=6, compress="png", namespace="/play")
    context = Context()
    rclpy.init(context=context)
    node = StereoNetNode(context=context, parameter_overrides=[
        Parameter("k", value=3), Parameter("refinement_levels", value=3), Parameter("weights", value=str(weights)),
        Parameter("device", value="cpu"), Parameter("max_disparity", value=CONSTANT_D),
        Parameter("compile", value=False), Parameter("qos_reliability", value="reliable"),
        Parameter("guide", value="none")], namespace="/play")  # the constant network's answer, compared below
    peer = Node("play_peer", context=context)
    out = Collector(peer, prefix="/play/")
    spinner = Spinner(node, peer, context=context)
    try:
        assert wait_until(lambda: all(s.get_publisher_count() for s in out.subscriptions))
        # 1 s between pairs: the node must see every pair even on a loaded machine (a pair arriving
        # while the model is busy replaces the waiting one, by design). Reliable both ways, and the
        # player waits for every acknowledgement before it goes: no pair can be lost in transit.
        played = run_process([sys.executable, "-m", "stereonet_ros.ros.play", str(source), "--rate", "0.1",
                              "--reliable"], cwd=REPO, timeout=120)
        assert played.returncode == 0, played.stderr
        assert "published 24 messages" in played.stderr
        assert out.wait_for(6, timeout=30), (node.status(), [stamp_ns(m) for m in out.messages["disparity"]])
        time.sleep(0.5)
        stamps = [stamp_ns(m) for m in out.messages["disparity"]]
        assert stamps == [START_NS + int(i * 1e8) for i in range(6)]
        values = np.frombuffer(out.messages["disparity"][0].image.data, np.float32)
        np.testing.assert_allclose(values, CONSTANT_DISPARITY - (CX0 - CX1), atol=1e-3)
    finally:
        spinner.stop()
        node.stop()
        node.destroy_node()
        peer.destroy_node()
        rclpy.try_shutdown(context=context)


def test_make_sample_bag_command(tmp_path, capsys):
    from stereonet_ros.bag import sample_bag as make_sample_bag
    assert make_sample_bag.main([str(tmp_path / "bag"), "--frames", "2", "--compress", "jpeg"]) == 0
    bag = read_bag(tmp_path / "bag")
    assert len(bag["/stereo/left/image_rect/compressed"]) == 2 and len(bag["/stereo/right/camera_info"]) == 2
    info = bag["/stereo/right/camera_info"][0][1]
    assert info.p[3] == pytest.approx(-info.p[0] * 0.075)
    assert make_sample_bag.main([str(tmp_path / "bag"), "--frames", "2"]) == 2  # exists


def test_shipped_sample_bag_is_small_and_complete():
    from stereonet_ros.tools.demo import SAMPLE_BAG
    size = sum(p.stat().st_size for p in SAMPLE_BAG.iterdir())
    assert size < 3_000_000
    bag = read_bag(SAMPLE_BAG)
    assert len(bag["/stereo/left/image_rect/compressed"]) == 6 and len(bag["/stereo/left/camera_info"]) == 6
