"""stereonet_fleet on real Ray: a two-node cluster on loopback (two raylets, as two machines have),
a local Ray started by the command, real bags written by rosbags, the shipped checkpoint in fp32.

Every Ray process here is one this module started, stopped by its own shutdown in a finally;
never a host-wide `ray stop`."""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from bag_helpers import right_camera_late, write_empty_recording
from ray.cluster_utils import Cluster

from stereonet_ros.bag import replay
from stereonet_ros.bag.io import bag_reader
from stereonet_ros.bag.sample_bag import write_bag
from stereonet_ros.fleet import fleet
from stereonet_ros.pipeline.parameters import load_params_file

REPO = pathlib.Path(__file__).resolve().parents[2]
CALIBRATION = {"fx": 80.0, "fy": 80.0, "cx_left": 48.0, "cx_right": 45.0, "cy": 32.0, "baseline": 0.1}
# fp32 without compile: the outputs are then equal between runs (bf16 + compile differ by up to a few px)
EXACT_YAML = "/**:\n  ros__parameters:\n    precision: fp32\n    compile: false\n    device: cpu\n"
LOCAL_ONLY = {"RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": str(REPO)}  # workers import this checkout


@pytest.fixture(scope="module")
def params_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("params") / "exact.yaml"
    path.write_text(EXACT_YAML)
    return path


@pytest.fixture(scope="module")
def cluster():
    """A head node and a second node joining it, both on 127.0.0.1, one CPU each."""
    saved = {name: os.environ.get(name) for name in LOCAL_ONLY}
    os.environ.update(LOCAL_ONLY)  # the raylets and their workers inherit it
    ray_cluster = None
    try:
        ray_cluster = Cluster(initialize_head=True, head_node_args={
            "num_cpus": 1, "node_ip_address": "127.0.0.1", "include_dashboard": False})
        ray_cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
        ray_cluster.wait_for_nodes()
        yield ray_cluster
    finally:
        if ray_cluster is not None:
            ray_cluster.shutdown()
        for name, value in saved.items():
            os.environ.pop(name) if value is None else os.environ.__setitem__(name, value)


def fleet_command(*args):
    return [sys.executable, "-m", "stereonet_ros.fleet.fleet", *map(str, args), "--no-progress"]


def run_fleet(*args, timeout=300):
    done = subprocess.run(fleet_command(*args), cwd=REPO, env={**os.environ, **LOCAL_ONLY}, capture_output=True,
                          text=True, timeout=timeout)
    return done.returncode, done.stdout + done.stderr


def disparities(path):
    """Bag time -> disparity image (float32, px), read with rosbags."""
    out = {}
    with bag_reader(path) as reader:
        for connection, timestamp, raw in reader.messages():
            if connection.topic.endswith("/disparity"):
                image = reader.deserialize(raw, connection.msgtype).image
                out[timestamp] = np.frombuffer(bytes(image.data), np.float32).reshape(image.height, image.width)
    return out


def topics(path):
    with bag_reader(path) as reader:
        return sorted(c.topic for c in reader.connections)


def partials(folder):
    return sorted(str(p) for p in pathlib.Path(folder).rglob(".*partial-*"))


def make_fleet(root, pairs):
    """Two robots whose recordings share a name, a sqlite3 bag, a recording cut short (damaged), a
    bag with nothing readable in it, a recording stopped as soon as it started (named run.bag-like,
    as `ros2 bag record -o stopped.bag` names it) and one of two cameras that never pair."""
    write_bag(root / "robot1" / "2026-12-01" / "drive", pairs, CALIBRATION, frames=4)
    write_bag(root / "robot2" / "2026-12-01" / "drive", pairs, CALIBRATION, frames=5, storage="sqlite3")
    write_empty_recording(root / "robot1" / "stopped.bag", pairs, CALIBRATION)
    synced = root.parent / "synced"  # outside the fleet's folder: not one of its bags
    write_bag(synced, pairs, CALIBRATION, frames=3)
    right_camera_late(synced, root / "robot2" / "unsynced", 30_000_000)
    cut = root / "robot2" / "cut"
    write_bag(cut, pairs, CALIBRATION, frames=300)
    data = next(cut.glob("*.mcap"))
    data.write_bytes(data.read_bytes()[: int(data.stat().st_size * 0.6)])
    junk = root / "robot1" / "junk"
    junk.mkdir(parents=True)
    (junk / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 5\n")
    (junk / "junk_0.mcap").write_bytes(b"not an mcap file at all" * 100)
    return ["robot1/2026-12-01/drive", "robot1/junk", "robot1/stopped.bag", "robot2/2026-12-01/drive", "robot2/cut",
            "robot2/unsynced"]


def test_two_node_fleet_equals_the_replay_survives_damage_and_resumes(tmp_path, pairs, params_file, cluster):
    names = make_fleet(tmp_path / "fleet", pairs)
    output, report = tmp_path / "out", tmp_path / "report.json"
    code, log = run_fleet(tmp_path / "fleet", "--output", output, "--params-file", params_file,
                          "--address", cluster.address, "--json", report)
    assert code == 1, log  # the unreadable bag and the two without a pair failed; the others went on
    bags = {bag["name"]: bag for bag in json.loads(report.read_text())["bags"]}
    assert sorted(bags) == names
    assert [bags[name]["status"] for name in names] == ["done", "failed", "failed", "done", "damaged", "failed"], log
    assert "junk" in log and "failed" in log and "total: 6 bags" in log and "3 failed" in log
    assert_no_pair_reasons(bags, output)
    assert "nan" not in log.lower() and "nan" not in report.read_text().lower()

    # Each output equals stereonet_replay's for the same bag and YAML (the damaged one included).
    for name in ("robot1/2026-12-01/drive", "robot2/2026-12-01/drive", "robot2/cut"):
        reference = tmp_path / "reference" / name
        reference.parent.mkdir(parents=True, exist_ok=True)
        expected_code = 3 if name.endswith("cut") else 0
        assert replay.main([str(tmp_path / "fleet" / name), str(reference), "--params-file", str(params_file),
                            "--no-progress"]) == expected_code
        ours, theirs = disparities(output / name), disparities(reference)
        assert topics(output / name) == topics(reference)
        assert sorted(ours) == sorted(theirs) and len(ours) == bags[name]["frames"] > 0
        assert max(np.abs(ours[t] - theirs[t]).max() for t in ours) <= 1e-4
    assert len(disparities(output / "robot1/2026-12-01/drive")) == 4
    assert len(disparities(output / "robot2/2026-12-01/drive")) == 5
    assert 50 < bags["robot2/cut"]["frames"] < 300 and "damaged" in bags["robot2/cut"]["message"]
    assert not (output / "robot1/junk").exists() and "junk" in bags["robot1/junk"]["input"]
    assert bags["robot1/junk"]["message"]
    assert len({bag["node"] for bag in bags.values() if bag["node"]}) == 2, "both raylets ran bags"
    assert not partials(output) and not partials(tmp_path / "fleet")

    # A second run skips what is finished and unchanged; a changed input is redone.
    changed = next((tmp_path / "fleet" / "robot1/2026-12-01/drive").glob("*.mcap"))
    os.utime(changed, ns=(changed.stat().st_atime_ns, changed.stat().st_mtime_ns + 10**9))
    code, log = run_fleet(tmp_path / "fleet", "--output", output, "--params-file", params_file,
                          "--address", cluster.address, "--json", report)
    assert code == 1, log
    again = {bag["name"]: bag for bag in json.loads(report.read_text())["bags"]}
    assert {name: bag["resumed"] for name, bag in again.items()} == {
        "robot1/2026-12-01/drive": False, "robot1/junk": False, "robot1/stopped.bag": False,
        "robot2/2026-12-01/drive": True, "robot2/cut": True, "robot2/unsynced": False}
    assert again["robot2/cut"]["status"] == "damaged" and again["robot1/2026-12-01/drive"]["status"] == "done"
    assert "2 already done" in log
    assert_no_pair_reasons(again, output)


def assert_no_pair_reasons(bags, output):
    """The bags without a stereo pair are failed with the replay's reason (its exit-2 message:
    the topics, their counts, the options), have no output and no record of being finished."""
    stopped, unsynced = bags["robot1/stopped.bag"], bags["robot2/unsynced"]
    assert stopped["status"] == unsynced["status"] == "failed" and stopped["frames"] == unsynced["frames"] == 0
    assert stopped["message"].startswith("no stereo pair in ") and "hold no message" in stopped["message"]
    assert "/stereo/left/image_rect (0 messages), /stereo/right/image_rect (0 messages)" in stopped["message"]
    assert "never paired within the sync rule (exact stamps)" in unsynced["message"]
    assert "/stereo/left/image_rect (3 messages)" in unsynced["message"] and "slop" in unsynced["message"]
    for name in ("robot1/stopped.bag", "robot2/unsynced"):
        assert not (output / name).exists() and not (output / (name + fleet.RECORD_SUFFIX)).exists()


def test_a_worker_killed_inside_a_bag_is_retried_and_leaves_nothing_partial(tmp_path, pairs, params_file, cluster):
    """SIGKILL to the worker process while its bag's staging folder exists (it is named after the
    process): Ray retries the task, the output is complete, the dead worker's staging is gone."""
    source = tmp_path / "fleet" / "long"
    write_bag(source, pairs, CALIBRATION, frames=400)
    output, report = tmp_path / "out", tmp_path / "report.json"
    process = subprocess.Popen(fleet_command(tmp_path / "fleet", "--output", output, "--params-file", params_file,
                                             "--address", cluster.address, "--json", report),
                               cwd=REPO, env={**os.environ, **LOCAL_ONLY}, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    killed, deadline = None, time.monotonic() + 180
    try:
        while killed is None and process.poll() is None and time.monotonic() < deadline:
            for staging in output.glob(".long.partial-*"):
                killed = int(staging.name.rsplit("-", 1)[1])
                os.kill(killed, signal.SIGKILL)
                break
            time.sleep(0.02)
        log, _ = process.communicate(timeout=300)
    finally:
        process.kill()  # a no-op once it has exited
        process.wait()
    assert killed is not None, f"never saw the bag in progress: {log}"
    assert process.returncode == 0, log
    bag = json.loads(report.read_text())["bags"][0]
    assert bag["status"] == "done" and bag["pid"] != killed
    assert len(disparities(output / "long")) == bag["frames"] == 400
    assert not partials(output)


def test_local_ray_runs_a_folder_and_refuses_a_colliding_plan(tmp_path, pairs, params_file):
    """Without --address the command starts its own Ray on 127.0.0.1 and stops it."""
    for robot in ("a", "b"):
        write_bag(tmp_path / "fleet" / robot / "bag", pairs, CALIBRATION, frames=3)
    code, log = run_fleet(tmp_path / "fleet", "--output", tmp_path / "out", "--params-file", params_file,
                          "--json", tmp_path / "report.json", "--num-cpus", "2")
    assert code == 0, log
    bags = json.loads(tmp_path.joinpath("report.json").read_text())["bags"]
    assert [(bag["name"], bag["status"], bag["frames"]) for bag in bags] == [("a/bag", "done", 3), ("b/bag", "done", 3)]
    assert "on 1 node(s)" in log
    # Two INPUTs whose bags have the same relative path would write one output: refused, nothing run.
    code, log = run_fleet(tmp_path / "fleet" / "a", tmp_path / "fleet" / "b", "--output", tmp_path / "out2")
    assert code == 2 and "would both write" in log and not (tmp_path / "out2").exists()


def test_without_ray_it_says_how_to_install_it(tmp_path, pairs):
    write_bag(tmp_path / "bag", pairs, CALIBRATION, frames=1)
    code = ("import sys; sys.modules['ray'] = None; from stereonet_ros.fleet.fleet import main; "
            f"sys.exit(main([{str(tmp_path / 'bag')!r}, '--output', {str(tmp_path / 'out')!r}]))")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "pip install 'stereonet_ros[fleet]'" in done.stderr


def test_the_plan_finds_bags_as_rosbag2_lays_them_out(tmp_path, pairs):
    root = tmp_path / "fleet"
    write_bag(root / "r1" / "a", pairs, CALIBRATION, frames=1)
    write_bag(root / "r1" / "b", pairs, CALIBRATION, frames=1, storage="sqlite3")
    unfinished = root / "r2" / "killed_recorder"  # a recorder killed before writing metadata.yaml
    write_bag(unfinished, pairs, CALIBRATION, frames=1)
    (unfinished / "metadata.yaml").unlink()
    write_bag(root / "r2" / ".hidden" / "c", pairs, CALIBRATION, frames=1)
    (root / "r2" / "empty").mkdir()
    jobs = fleet.plan([root], tmp_path / "out")
    assert [job.name for job in jobs] == ["r1/a", "r1/b", "r2/killed_recorder"]
    assert [job.output for job in jobs] == [(tmp_path / "out" / name).resolve() for name in ("r1/a", "r1/b",
                                                                                           "r2/killed_recorder")]
    assert [job.name for job in fleet.plan([root / "r1" / "a"], tmp_path / "out")] == ["a"]
    with pytest.raises(fleet.FleetError, match="inside input"):
        fleet.plan([root], root / "r1" / "outputs")
    with pytest.raises(fleet.FleetError, match="no rosbag2 bag"):
        fleet.plan([root / "r2" / "empty"], tmp_path / "out")
    with pytest.raises(fleet.FleetError, match="does not exist"):
        fleet.plan([root / "nowhere"], tmp_path / "out")


def test_a_finished_record_is_honoured_only_for_the_same_input_and_settings(tmp_path, pairs):
    write_bag(tmp_path / "in" / "bag", pairs, CALIBRATION, frames=1)
    job = fleet.plan([tmp_path / "in"], tmp_path / "out")[0]
    params = load_params_file(None)
    settings = fleet.run_settings(params)
    job.output.mkdir(parents=True)
    (job.output / "metadata.yaml").write_text("finished")
    report = fleet.BagReport(name=job.name, input=str(job.input), output=str(job.output), status="done", frames=1)
    fleet._write_record(job, report, fleet.fingerprint(job, settings))
    assert fleet.finished_report(job, settings).resumed
    assert fleet.finished_report(job, fleet.run_settings({**params, "status_period": 1.0})) is not None  # node-only
    adapting = {**params, "adapt": True, "adapt_output": "/elsewhere/adapted.pt", "adapt_threads": 2}
    assert fleet.finished_report(job, fleet.run_settings(adapting)) is not None  # node-only too
    assert fleet.finished_report(job, fleet.run_settings({**params, "input_scale": 0.5})) is None
    assert fleet.finished_report(job, {**settings, "weights_sha256": "0" * 64}) is None
    data = next(job.input.glob("*.mcap"))
    data.write_bytes(data.read_bytes() + b"\0")
    assert fleet.finished_report(job, settings) is None
