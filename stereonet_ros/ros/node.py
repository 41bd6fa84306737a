"""`stereonet_node`: rectified stereo pair + CameraInfo in; disparity, depth and confidence out.

Thin rclpy wiring over the ROS-free pipeline: pipeline/messages.py (conversions), pipeline/sync.py
(pairing), pipeline/frame.py (one frame's work), pipeline/health.py (diagnostics), pipeline/serving.py
(mailbox, counters, inference threads), core/geometry.py (calibration, depth, points) and
core/predictor.py (the network). The node's parts, each a module beside this one: node_inputs.py
(subscriptions, pairing), node_outputs.py (publishers, messages), node_parameters.py (the parameter
table's ROS side), node_switch.py (the model switch), node_adaptation.py (online adaptation's side;
the worker itself is adaptation/worker.py) and node_status.py (~/status, /diagnostics).

Threads: the executor thread only pairs stamps (cheap, no conversion); a worker thread
takes the newest complete frame from a one-slot mailbox and runs the model, so a camera faster
than the model costs dropped (counted) frames, never a growing queue or growing latency.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from operator import attrgetter
from typing import Any

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from std_msgs.msg import String

from stereonet_ros.adaptation.worker import AdaptationSupervisor
from stereonet_ros.core.checkpoint import CheckpointError
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.frame import StereoPipeline
from stereonet_ros.pipeline.health import HealthMonitor, SpeedNote
from stereonet_ros.pipeline.parameters import (
    MODEL_PARAMETERS,
    PARAMETERS,
    check_consistency,
    check_model_parameters,
    predictor_from_params,
)
from stereonet_ros.pipeline.rectify import RectificationCheck, Rectifier
from stereonet_ros.pipeline.resources import fastdds_profile
from stereonet_ros.pipeline.serving import InferenceThreads, Mailbox, Stats
from stereonet_ros.ros import node_status
from stereonet_ros.ros.node_adaptation import NodeAdaptation, adapted_predictor
from stereonet_ros.ros.node_inputs import NodeInputs
from stereonet_ros.ros.node_outputs import Outputs, diagnostics_msg
from stereonet_ros.ros.node_parameters import (
    GroupingParameterService,
    OwnParameters,
    decimals_as_floats,
    declare_parameters,
    validated_changes,
    with_advice,
)
from stereonet_ros.ros.node_switch import ModelSwitch
from stereonet_ros.ros.node_worker import ERROR_THROTTLE_S, InferenceWorker

DIAGNOSTICS_PERIOD_S = 1.0  # diagnostic_updater's default rate
ADAPT_POLL_S = 0.5  # how often the adaptation worker's news are read


def build_parser() -> argparse.ArgumentParser:
    lines = [f"  {p.name} (default {p.default!r}): {p.description}" + (f" [{p.constraints}]" if p.constraints else "")
             for p in PARAMETERS]
    return argparse.ArgumentParser(
        prog="stereonet_node", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="StereoNet disparity/depth node.\n\n"
                    "  ros2 run stereonet_ros stereonet_node --ros-args --params-file config/stereonet.yaml\n\n"
                    "Subscribes left/image_rect, right/image_rect (sensor_msgs/Image), left/camera_info, "
                    "right/camera_info;\npublishes disparity (stereo_msgs/DisparityImage), depth/image, "
                    "depth/camera_info, confidence, points2 (with publish_points), ~/status.\n\n"
                    "Parameters (--ros-args -p name:=value):\n"
                    + "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Our own flags (--help) are what is left without the ROS arguments; --help exits here, before ROS starts.
    try:
        own_args = remove_ros_args(["stereonet_node", *argv])[1:]
    except RuntimeError as error:  # rcl's RCLInvalidROSArgsError: e.g. a --params-file that cannot be read
        print(f"stereonet_node: invalid ROS arguments: {error}", file=sys.stderr)
        return 2
    build_parser().parse_args(own_args)
    profile = _use_large_shm_profile()

    rclpy.init(args=["stereonet_node", *argv])
    if profile:
        get_logger("stereonet_node").info(f"Fast DDS profile: {profile}")
    node = None
    try:
        executor = SingleThreadedExecutor()  # first: it is what turns SIGINT/SIGTERM into a shutdown
        node = StereoNetNode()
        executor.add_node(node)
        executor.spin()
    except StartupError as error:
        print(f"stereonet_node: start-up failed: {error}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:  # rcl's errors once the context is gone
        if rclpy.ok():
            raise
        # SIGINT or SIGTERM shut the context down while the node was still starting: a clean stop.
    finally:
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _use_large_shm_profile() -> str:
    """Use the shipped Fast DDS profile (16 MiB shared-memory segment) unless one is set already.
    It is the publisher's segment that decides whether large best-effort samples arrive: measured
    with 3.7 MB (1280x720 32FC1) images at 5 Hz, 15 of 30 reached a default subscriber from a
    default publisher and 30 of 30 from a publisher with this profile. Returns the file in use."""
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return ""
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ:
        with contextlib.suppress(FileNotFoundError):  # not installed beside us: Fast DDS's defaults
            os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(fastdds_profile())
    return os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "")


class StartupError(RuntimeError):
    """A parameter or the weights made the node unable to start; the message says which."""


class StereoNetNode(Node):
    """The node: a frame's way is subscribe, pair (executor thread), prepare, infer, publish
    (inference thread), report (timers). Parameter changes switch the model at run time; online
    adaptation is the NodeAdaptation it holds (ros/node_adaptation.py). See config/stereonet.yaml."""

    # The output publishers under the names tests and tools wait on.
    pub_disparity = property(attrgetter("outputs.disparity"))
    pub_depth = property(attrgetter("outputs.depth"))
    pub_depth_info = property(attrgetter("outputs.depth_info"))
    pub_confidence = property(attrgetter("outputs.confidence"))
    pub_points = property(attrgetter("outputs.points"))

    def __init__(self, *, node_name: str = "stereonet_node", **kwargs: Any) -> None:
        services = kwargs.pop("start_parameter_services", True)
        super().__init__(node_name, start_parameter_services=False, **kwargs)
        if services:
            self._parameter_service = GroupingParameterService(self)
        try:
            self.params = declare_parameters(self)
        except (InvalidParameterValueException, ValueError) as error:
            raise StartupError(str(error)) from error
        self._own = OwnParameters(self)
        self.threads = InferenceThreads(self.params, logger=self.get_logger())
        self.predictor, self.weights_source, self.adapt_output_refused = _startup_predictor(
            self.params, node_name=self.get_fully_qualified_name(), logger=self.get_logger())
        self.pipeline = StereoPipeline.from_params(self.predictor, self.params)
        self.switch = ModelSwitch(served=lambda: self.predictor, weights_source=lambda: self.weights_source,
                                  warm_up=self._warm_up, serve=self._serve, report_error=self._error,
                                  set_own_parameters=self._set_own_parameters, started=self._switched)
        self._last_input = None  # (shape, dtype, colour order) of the last frame: a new model compiles for it
        self.get_logger().info(self.predictor.describe())
        self.speed = SpeedNote.of(self.predictor)
        self.get_logger().info(self.speed.start_message())
        self.rectifier = Rectifier() if self.params["rectify"] else None
        self.input_check = None if self.params["rectify"] else RectificationCheck()
        self._input_warned = False
        self.mailbox = Mailbox()
        self.stats = Stats()
        self.health = HealthMonitor(window_s=self.params["status_period"])
        self.input = NodeInputs(self, self.params, mailbox=self.mailbox, stats=self.stats, health=self.health,
                                report_error=self._error)
        self.outputs = Outputs(self, params=self.params)
        self.online = NodeAdaptation(
            params=self.params, node_name=self.get_fully_qualified_name(), logger=self.get_logger(),
            health=self.health, report_error=self._error, served=lambda: self.predictor, serve=self._serve,
            warm_up=self._warm_up, set_own_parameters=self._set_own_parameters, switch_lock=self.switch.lock,
            model_switch_busy=self.switch.busy)
        if self.params["adapt"]:
            self.online.begin()
            self._own.apply_pending()  # a refusal at start: no executor spins the node yet
        self.add_pre_set_parameters_callback(decimals_as_floats)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.worker = InferenceWorker(self, pipelined=self.predictor.device.type == "cuda")
        self.create_timer(self.params["status_period"], self._report_status)
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.create_timer(ADAPT_POLL_S, self.online.poll)
        self.get_logger().info(f"ready: waiting for {' and '.join(self.input.image_topics.values())}")

    @property
    def adaptation(self) -> AdaptationSupervisor | None:
        """The online adaptation's supervisor (its worker process), None while adaptation is off."""
        return self.online.supervisor

    def adaptation_status(self) -> dict[str, Any]:
        """``~/status``'s adaptation block (NodeAdaptation.status)."""
        return self.online.status()

    def input_qos(self) -> dict[str, str]:
        """Input topic -> the QoS its subscription uses now (see ros/qos.py)."""
        return self.input.qos()

    # ---- parameters at run time ---------------------------------------------------------------
    def _on_set_parameters(self, parameters):
        """Checks synchronously what is cheap to check and refuses with the reason; a model change
        that passes is built off the callback while the old model keeps serving (ros/node_switch.py)."""
        if self._own.active():  # values the node sets itself (a revert, adapt off)
            return SetParametersResult(successful=True)
        try:
            changed = validated_changes(parameters, self.params)
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        candidate = {**self.params, **changed}
        model_change = any(candidate[name] != self.params[name] for name in MODEL_PARAMETERS if name in changed)
        try:
            check_consistency(candidate)
            if model_change:
                if self.switch.busy() or self.online.switching:
                    what = "a switch to adapted weights" if self.online.switching else "a model switch"
                    raise ValueError(f"{what} is still in progress; set the parameters again when it is done")
                check_model_parameters(candidate)
        except (ValueError, CheckpointError) as error:
            return SetParametersResult(successful=False, reason=with_advice(str(error), changed))
        refused = self.online.accept_change(changed, candidate, model_switch_busy=self.switch.busy())
        if refused:
            return SetParametersResult(successful=False, reason=refused)
        previous = {name: self.params[name] for name in changed}
        self.params.update(changed)
        if "guide" in changed and changed["guide"] != previous["guide"]:
            self.stats.forget("matcher")  # the last guide's times: off now, or measured afresh
        self._own.user_set(changed)
        if model_change:
            self.switch.plan(previous, candidate)
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, parameters) -> None:
        if self._own.active():  # the node's own values: nothing was left pending by them
            return
        self.online.apply_change()
        self.switch.start_planned()

    def _switched(self, predictor: StereoPredictor) -> None:
        self.get_logger().info(f"switched model: {predictor.describe()}")
        self.get_logger().info(self.speed.start_message())

    def _warm_up(self, predictor: StereoPredictor) -> None:
        """Run (and so compile) a new predictor once at the camera's last size, before it serves,
        as it will serve: with the guide's hints and at input_scale."""
        if self._last_input is not None:
            shape, dtype, order = self._last_input
            StereoPipeline.from_params(predictor, self.params).warm_up(shape, dtype, order,
                                                                       input_scale=self.params["input_scale"])

    def _serve(self, predictor: StereoPredictor, *, source: str) -> None:
        """Swap a built predictor in: the inference thread takes it up with its next frame."""
        self.predictor, self.pipeline = predictor, StereoPipeline.from_params(predictor, self.params)
        self.speed = SpeedNote.of(predictor)
        self.weights_source = source

    def _set_own_parameters(self, values: dict[str, Any]) -> None:
        """Set parameters to values the node chose (a revert, adapt off): on the executor thread,
        not checked again, no switch started; a value the user set since this call wins."""
        self._own.set(values)

    # ---- reporting ----------------------------------------------------------------------------
    def _error(self, kind: str, message: str, *, frame_failed: bool = False) -> None:
        """Count every error; log each kind at most once per ERROR_THROTTLE_S. frame_failed: the
        error cost its pair (the diagnostics count it)."""
        if frame_failed:
            self.health.failed(kind, message)
        if self.stats.count_error(kind, message, throttle_s=ERROR_THROTTLE_S):
            self.get_logger().error(message)

    def status(self) -> dict[str, Any]:
        """The ~/status JSON (ros/node_status.py)."""
        return node_status.status(self)

    def _publish_diagnostics(self) -> None:
        qos = self.input.image_qos()
        report = self.health.report(node_status.diagnostics_values(self, qos), input_qos=qos)
        self.outputs.diagnostics.publish(diagnostics_msg(
            report, name=f"stereonet_node: {self.get_fully_qualified_name()}", hardware_id=str(self.predictor.device),
            stamp=self.get_clock().now().to_msg()))

    def _report_status(self) -> None:
        status = self.status()
        self.outputs.status.publish(String(data=json.dumps(status)))
        if status["frames"]:
            self.get_logger().info(node_status.status_line(status),
                                   throttle_duration_sec=max(self.params["status_period"], 1.0))

    def stop(self) -> None:
        """Before destroy_node(): the inference thread, a model switch in flight and the adaptation
        (its worker and its switch) end, waited for."""
        self.mailbox.close()
        self.worker.join(timeout=10.0)
        self.switch.join()
        self.online.close()


def _startup_predictor(p: dict[str, Any], *, node_name: str, logger) -> tuple[StereoPredictor, str, str]:
    """(predictor, weights_source, why adapt_output was refused or ""): the weights asked for; with
    none, this camera's adapt_output where it holds the variant asked for, else the shipped ones."""
    adapt_output_refused = ""
    if not p["weights"]:
        adapted, adapt_output_refused = adapted_predictor(p, node_name=node_name, logger=logger)
        if adapted is not None:
            return adapted, "adapt_output", ""
    try:
        return predictor_from_params(p), "weights" if p["weights"] else "shipped", adapt_output_refused
    except (CheckpointError, ValueError) as error:
        raise StartupError(f"{error} (parameters: k={p['k']}, refinement_levels={p['refinement_levels']}, "
                           f"weights={p['weights']!r})") from error


if __name__ == "__main__":
    sys.exit(main())
