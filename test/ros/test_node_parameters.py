"""Parameters as ROS users write and send them, and the node's threads around them: integers for
decimals (YAML and `ros2 param set`), a variant and its weights in one `ros2 param load` request
over DDS, the model-switch lock, the node's own values set on the executor."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import rclpy
from rcl_interfaces.msg import ParameterType
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from ros_helpers import (
    CONSTANT_D,
    CONSTANT_DISPARITY,
    CX_LEFT,
    CX_RIGHT,
    Rig,
    wait_until,
    write_constant_checkpoint,
)

import stereonet_ros.ros.node_switch as node_switch
from stereonet_ros.ros.node import StereoNetNode

K4_DISPARITY = 24.0  # K = 4's constant network (ros_helpers.write_constant_checkpoint) answers 24 px


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("weights") / "constant_k3_single.pt")


@pytest.fixture
def rig(context, checkpoint):
    made = Rig(context, checkpoint)
    try:
        yield made
    finally:
        made.close()


def disparity_of(rig, index) -> np.ndarray:
    return np.frombuffer(rig.out.messages["disparity"][index].image.data, np.float32)


def call(client: AsyncParameterClient, future, timeout=20.0):
    """The service's answer (the rig's executor spins the client's node)."""
    assert wait_until(future.done, timeout=timeout), "no answer from the node's parameter service"
    return future.result()


def test_integers_for_decimals_are_taken_from_a_yaml_and_at_run_time_over_dds(tmp_path, checkpoint):
    """`input_scale: 1` and `adapt_minutes: 2` in a parameter file (as people write them) start the
    node, which then serves; `ros2 param set ... input_scale 1` (an INTEGER over the service) is set
    as 1.0, and a string for a decimal is still refused by type."""
    params = tmp_path / "ints.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    k: 3\n    refinement_levels: 1\n    weights: {checkpoint}\n"
                      f"    max_disparity: {CONSTANT_D}\n    device: cpu\n    compile: false\n"
                      "    qos_reliability: reliable\n    input_scale: 1\n    adapt_minutes: 2\n    slop: 0\n")
    context = Context()
    rclpy.init(args=["test", "--ros-args", "--params-file", str(params)], context=context)
    rig = None
    try:
        rig = Rig(context, checkpoint)  # Rig's own overrides leave input_scale, adapt_minutes, slop to the file
        assert (rig.node.params["input_scale"], rig.node.params["adapt_minutes"]) == (1.0, 2.0)
        assert rig.node.get_parameter("adapt_minutes").type_ == Parameter.Type.DOUBLE
        rig.send(10_000_000_000)
        assert rig.out.wait_for(1)
        client = AsyncParameterClient(rig.peer, "/stereonet_node")
        assert client.wait_for_services(timeout_sec=20.0)
        result = call(client, client.set_parameters([Parameter("input_scale", value=1)])).results[0]
        assert result.successful, result.reason
        got = call(client, client.get_parameters(["input_scale"])).values[0]
        assert (got.type, got.double_value) == (ParameterType.PARAMETER_DOUBLE, 1.0)
        result = call(client, client.set_parameters([Parameter("input_scale", value="half")])).results[0]
        assert not result.successful and rig.node.params["input_scale"] == 1.0
    finally:
        if rig is not None:
            rig.close()
        rclpy.try_shutdown(context=context)


def test_a_variant_and_its_weights_in_one_param_load_request_switch_together(rig, tmp_path):
    """`ros2 param load` sends the file's values in one set_parameters request, which rclpy sets one
    parameter at a time: k=4 alone would meet the k=3 checkpoint and be refused. The node sets that
    request's model parameters together: every result is successful and K = 4 answers. k alone (as
    `ros2 param set` and rqt send it) is refused, saying what to run instead."""
    rig.send(20_000_000_000)
    assert rig.out.wait_for(1)
    k4 = write_constant_checkpoint(tmp_path / "constant_k4_single.pt", k=4, levels=1)
    client = AsyncParameterClient(rig.peer, "/stereonet_node")
    assert client.wait_for_services(timeout_sec=20.0)
    lone = call(client, client.set_parameters([Parameter("k", value=4)])).results[0]
    assert not lone.successful and "k=3 but k=4 was requested" in lone.reason
    assert "ros2 param load" in lone.reason and "set_parameters_atomically" in lone.reason
    # The file's order as a YAML lists it, the weights first and a parameter of no model between.
    results = call(client, client.set_parameters([
        Parameter("weights", value=str(k4)), Parameter("max_depth", value=5), Parameter("k", value=4),
        Parameter("refinement_levels", value=1)])).results
    assert [r.successful for r in results] == [True] * 4, [r.reason for r in results]
    assert rig.node.params["max_depth"] == 5.0
    assert wait_until(lambda: rig.node.predictor.config.k == 4, timeout=30)
    rig.send(20_100_000_000)
    assert rig.out.wait_for(2)
    np.testing.assert_allclose(disparity_of(rig, 1), K4_DISPARITY - (CX_LEFT - CX_RIGHT), atol=1e-3)


def gate_the_build(monkeypatch):
    """predictor_from_params made to wait for the returned event: a model switch stays in flight."""
    gate, building = threading.Event(), threading.Event()
    real = node_switch.predictor_from_params

    def slow(params):
        building.set()
        assert gate.wait(timeout=60), "the test never opened the gate"
        return real(params)
    monkeypatch.setattr(node_switch, "predictor_from_params", slow)
    return gate, building


def test_the_switch_lock_is_held_by_the_switching_thread_and_free_after(rig, tmp_path, monkeypatch):
    """The model-switch lock is taken and released by the thread that switches, a second model
    change during the switch is refused, and after it the lock is free and the new model serves.

    The node's plain Lock cannot say who holds it, so the test gives the switch an RLock, which
    can: its owner is in its repr, and a release by any other thread raises. Before b91c9a1 the
    parameter callback took the lock, on the caller's thread, and the switching thread released it.
    """
    owner_checked = threading.RLock()
    monkeypatch.setattr(rig.node.switch, "lock", owner_checked)  # adaptation's copy unused here: adapt is off
    gate, building = gate_the_build(monkeypatch)
    k4 = write_constant_checkpoint(tmp_path / "constant_k4_single.pt", k=4, levels=1)
    result = rig.node.set_parameters_atomically([Parameter("k", value=4), Parameter("weights", value=str(k4))])
    assert result.successful, result.reason
    assert building.wait(timeout=30)
    switching = rig.node.switch.thread
    assert switching is not None and switching.name == "stereonet_model_switch" and switching.is_alive()
    assert f"owner={switching.ident} " in repr(owner_checked), f"not held by the switching thread: {owner_checked!r}"
    with pytest.raises(RuntimeError):  # and not by this one, whose set_parameters call ran the callbacks
        owner_checked.release()
    busy = rig.node.set_parameters([Parameter("max_disparity", value=CONSTANT_D + 1)])[0]
    assert not busy.successful and "still in progress" in busy.reason
    gate.set()
    assert wait_until(lambda: rig.node.predictor.config.k == 4 and not rig.node.switch.busy(), timeout=30)
    assert owner_checked.acquire(blocking=False), f"the lock was left held: {owner_checked!r}"
    owner_checked.release()
    assert rig.node.status()["errors"] == {}


def test_stop_waits_for_a_switch_in_flight(rig, tmp_path, monkeypatch):
    """stop() (before destroy_node) joins a model switch in flight: no switch thread outlives it."""
    gate, building = gate_the_build(monkeypatch)
    k4 = write_constant_checkpoint(tmp_path / "constant_k4_single.pt", k=4, levels=1)
    assert rig.node.set_parameters_atomically([Parameter("k", value=4), Parameter("weights", value=str(k4))]).successful
    assert building.wait(timeout=30)
    threading.Timer(1.0, gate.set).start()  # the switch ends a second into stop()
    rig.node.stop()
    assert not any(thread.name == "stereonet_model_switch" and thread.is_alive() for thread in threading.enumerate())
    assert rig.node.predictor.config.k == 4


@pytest.fixture
def bare_node(context, checkpoint):
    """A node on a single-threaded executor that the test spins itself, on its own thread."""
    node = StereoNetNode(context=context, parameter_overrides=[
        Parameter(name, value=value) for name, value in {
            "k": 3, "refinement_levels": 1, "max_disparity": CONSTANT_D, "weights": str(checkpoint),
            "device": "cpu", "compile": False, "qos_reliability": "reliable"}.items()])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        node.stop()
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()


def spin_until(executor, predicate, timeout=10.0):
    """Spin ``executor`` on a thread named the_executor until ``predicate()`` holds."""
    def spin():
        assert wait_until(lambda: executor.spin_once(timeout_sec=0.05) or predicate(), timeout=timeout)
    thread = threading.Thread(target=spin, name="the_executor")
    thread.start()
    thread.join()
    assert predicate()


def test_the_nodes_own_values_are_set_on_the_executor_and_a_newer_user_value_wins(bare_node):
    """A value the node decides itself (a revert, adaptation off) is set when the executor next
    spins, on its thread, whatever thread decided it; when the user sets the same parameter in
    between, the user's value stays (the deferred adapt: false against a newer adapt: true)."""
    node, executor = bare_node
    seen_on = []
    node.add_post_set_parameters_callback(lambda parameters: seen_on.append(
        (threading.current_thread().name, {p.name: p.value for p in parameters})))
    decided = threading.Thread(target=node._set_own_parameters, args=({"max_depth": 4.0},), name="decider")
    decided.start()
    decided.join()
    assert node.get_parameter("max_depth").value == 0.0  # not set on the deciding thread
    spin_until(executor, lambda: node.get_parameter("max_depth").value == 4.0)
    assert node.params["max_depth"] == 4.0
    assert seen_on == [("the_executor", {"max_depth": 4.0})]

    node._set_own_parameters({"adapt": False, "max_depth": 6.0})  # decided first ...
    assert node.set_parameters([Parameter("adapt", value=True)])[0].successful  # ... the user's is newer
    spin_until(executor, lambda: node.get_parameter("max_depth").value == 6.0)
    assert node.get_parameter("adapt").value is True and node.params["adapt"] is True
    assert node.adaptation is not None  # adaptation runs, as the user asked
    assert node.get_parameter("max_depth").value == 6.0  # the rest of the decision still lands


def test_a_refused_part_of_a_variant_leaves_the_model_serving(rig):
    """The refused part of a variant changes nothing: parameters and the served model stay."""
    refused = rig.node.set_parameters([Parameter("refinement_levels", value=3)])[0]
    assert not refused.successful and "ros2 param load" in refused.reason
    assert rig.node.get_parameter("refinement_levels").value == 1
    rig.send(30_000_000_000)
    assert rig.out.wait_for(1)
    np.testing.assert_allclose(disparity_of(rig, 0), CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT), atol=1e-3)
