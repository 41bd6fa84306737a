"""Parameter files onto a running node, as ROS tools load them over DDS: `ros2 param load` of the
shipped config/stereonet.yaml (rclpy's AsyncParameterClient.load_parameter_file, one
set_parameters request for the whole file), the same file with a fixed parameter changed, and
what `ros2 param dump` writes for the node, loaded back."""

from __future__ import annotations

import pathlib

import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import parameter_dict_from_yaml_file, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from ros_helpers import Spinner, wait_until

from stereonet_ros.ros.node import StereoNetNode

SHIPPED = pathlib.Path(__file__).resolve().parents[2] / "config" / "stereonet.yaml"


def shipped_values() -> dict:
    return yaml.safe_load(SHIPPED.read_text())["/**"]["ros__parameters"]


@pytest.fixture
def started_from_the_shipped_file():
    """(node, client): a node started with --params-file config/stereonet.yaml and nothing else
    (the shipped weights; no frame comes, so nothing compiles), a parameter client on a peer."""
    context = Context()
    rclpy.init(args=["test", "--ros-args", "--params-file", str(SHIPPED)], context=context)
    try:
        node = StereoNetNode(context=context)
        peer = Node("test_peer", context=context)
        spinner = Spinner(node, peer, context=context)
        try:
            client = AsyncParameterClient(peer, "/stereonet_node")
            assert client.wait_for_services(timeout_sec=20.0)
            yield node, client
        finally:
            spinner.stop()
            node.stop()
            node.destroy_node()
            peer.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def answer(future, timeout=30.0):
    assert wait_until(future.done, timeout=timeout), "no answer from the node's parameter service"
    return future.result()


def load(client, path, **kwargs) -> dict:
    """Parameter name -> its SetParametersResult, loading ``path`` as `ros2 param load` does."""
    names = list(parameter_dict_from_yaml_file(str(path), **kwargs))
    results = answer(client.load_parameter_file(str(path), **kwargs)).results
    assert len(results) == len(names)
    return dict(zip(names, results))


def test_the_shipped_file_loads_onto_a_node_started_from_it(started_from_the_shipped_file):
    """Every one of the file's parameters, fixed ones included, is set successfully, and nothing
    changes: no model switch, the same values."""
    node, client = started_from_the_shipped_file
    before = dict(node.params)
    results = load(client, SHIPPED, use_wildcard=True)  # ros2 param load reads the /** section so
    assert set(results) == set(shipped_values()) and len(results) >= 37
    assert {name: result.reason for name, result in results.items() if not result.successful} == {}
    assert node.params == before and node.switch.thread is None


def test_a_changed_fixed_parameter_fails_alone_in_one_line_saying_restart(started_from_the_shipped_file, tmp_path):
    """The shipped file with queue_size 5 -> 7 and device auto -> cpu: those two fail, each in one
    short line naming it and the restart; the file's other parameters are set."""
    node, client = started_from_the_shipped_file
    values = {**shipped_values(), "queue_size": 7, "device": "cpu"}
    changed = tmp_path / "changed.yaml"
    changed.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}))
    results = load(client, changed, use_wildcard=True)
    refused = {name: result.reason for name, result in results.items() if not result.successful}
    assert set(refused) == {"queue_size", "device"}, refused
    for name, reason in refused.items():
        assert f"'{name}'" in reason and "restart" in reason and "\n" not in reason and len(reason) <= 100, reason
        assert "input_scale" not in reason  # no list of the run-time parameters
    assert (node.params["queue_size"], node.params["device"]) == (5, "auto")
    assert node.get_parameter("queue_size").value == 5


def test_what_ros2_param_dump_writes_loads_back(started_from_the_shipped_file, tmp_path):
    """The node's parameters listed and read over DDS and written as `ros2 param dump` writes them
    (/stereonet_node: ros__parameters: ..., rclpy's own use_sim_time and read-only
    start_type_description_service included) load back with every result successful."""
    node, client = started_from_the_shipped_file
    names = list(answer(client.list_parameters()).result.names)
    values = answer(client.get_parameters(names)).values
    dumped = {name: parameter_value_to_python(value) for name, value in zip(names, values)}
    assert {"start_type_description_service", "use_sim_time", "k", "queue_size"} <= set(dumped)
    dump = tmp_path / "dump.yaml"
    dump.write_text(yaml.safe_dump({node.get_fully_qualified_name(): {"ros__parameters": dumped}}))
    results = load(client, dump)
    assert set(results) == set(names)
    assert {name: result.reason for name, result in results.items() if not result.successful} == {}


def test_a_changed_k_without_weights_for_it_fails_in_one_line_naming_k(started_from_the_shipped_file, tmp_path):
    """A changed k switches the model at run time (not a restart): the shipped file with k 3 -> 4 and
    refinement_levels 3 asks for weights that do not exist, so k fails in one line naming it and
    the model keeps serving; the file's other parameters are set."""
    node, client = started_from_the_shipped_file
    changed = tmp_path / "k4.yaml"
    changed.write_text(yaml.safe_dump({"/**": {"ros__parameters": {**shipped_values(), "k": 4}}}))
    results = load(client, changed, use_wildcard=True)
    refused = {name: result.reason for name, result in results.items() if not result.successful}
    assert set(refused) == {"k"}, refused
    assert "k=4" in refused["k"] and "\n" not in refused["k"] and len(refused["k"]) <= 300, refused["k"]
    assert node.params["k"] == 3 and node.switch.thread is None
