"""`stereonet_node`: rectified stereo pair + CameraInfo in; disparity, depth and confidence out.

Thin rclpy wiring over the ROS-free pipeline: pipeline/messages.py (conversions), pipeline/sync.py
(pairing), pipeline/frame.py (one frame's work), pipeline/health.py (diagnostics), core/geometry.py
(calibration, depth, points) and core/predictor.py (the network).

Threads: the executor thread only pairs stamps (cheap, no conversion); a worker thread
takes the newest complete frame from a one-slot mailbox and runs the model, so a camera faster
than the model costs dropped (counted) frames, never a growing queue or growing latency.
"""

from __future__ import annotations

import argparse
import array
import contextlib
import json
import math
import os
import statistics
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import String
from stereo_msgs.msg import DisparityImage

from stereonet_ros.core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.frame import FrameSkipped, StereoPipeline
from stereonet_ros.pipeline.health import HealthMonitor, SpeedNote
from stereonet_ros.pipeline.messages import (
    POINT_FIELDS,
    POINTFIELD_FLOAT32,
    depth_image_fields,
    float_image_fields,
    image_fields,
    stamp_to_ns,
)
from stereonet_ros.pipeline.parameters import (
    MODEL_PARAMETERS,
    PARAMETERS,
    SPECS,
    STOPS_ADAPTATION,
    adapt_output_path,
    check_consistency,
    check_model_parameters,
    predictor_from_params,
    unwritable_reason,
)
from stereonet_ros.pipeline.rectify import RectificationCheck, Rectifier
from stereonet_ros.pipeline.resources import fastdds_profile
from stereonet_ros.pipeline.sync import SequenceGaps, StampGaps, StereoSynchronizer
from stereonet_ros.ros.qos import InputSubscription
from stereonet_ros.training.adapt import TEACHER_DESCRIPTION
from stereonet_ros.training.online import AdaptationSupervisor, HandedBack, WorkerSettings

ERROR_THROTTLE_S = 2.0
INFO_WAIT_S = 0.1
DIAGNOSTICS_PERIOD_S = 1.0  # diagnostic_updater's default rate
QOS_REFRESH_S = 0.5  # qos_reliability auto: how often the input topics' publishers are looked at
ADAPT_POLL_S = 0.5  # how often the adaptation worker's news are read
ADAPT_OFFER_PERIOD_S = 0.5  # at most two frames a second are considered for the adaptation's reservoir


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
    """The node. See the module docstring and config/stereonet.yaml."""

    def __init__(self, *, node_name: str = "stereonet_node", **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        try:
            self.params = self._declare_parameters()
        except (InvalidParameterValueException, ValueError) as error:
            raise StartupError(str(error)) from error
        if self.params["inference_threads"]:
            torch.set_num_threads(self.params["inference_threads"])
        self.predictor = self._load_predictor()
        self.pipeline = StereoPipeline(self.predictor)
        self._switching = threading.Lock()
        self._own_change = threading.local()  # .active: this thread sets values the node decided itself
        self._last_input = None  # (shape, dtype, colour order) of the last frame: a new model compiles for it
        self.get_logger().info(self.predictor.describe())
        self.speed = SpeedNote.of(self.predictor)
        self.get_logger().info(self.speed.start_message())

        slop_ns = int(self.params["slop"] * 1e9) if self.params["sync"] == "approximate" else 0
        self.sync = StereoSynchronizer(slop_ns=slop_ns, queue_size=self.params["queue_size"])
        self.stamp_gaps = {side: StampGaps() for side in ("left", "right")}
        self.sequence_gaps = {side: SequenceGaps() for side in ("left", "right")}
        self.missing = {side: 0 for side in ("left", "right")}
        self.rectifier = Rectifier() if self.params["rectify"] else None
        self.input_check = None if self.params["rectify"] else RectificationCheck()
        self._input_warned = False

        self._mailbox_lock = threading.Condition()
        self._mailbox = None
        self._running = True
        self._last_error: dict[str, float] = {}
        self._pair_waited = False
        self.stats = _Stats()
        self.health = HealthMonitor(window_s=self.params["status_period"])
        self._create_interfaces()
        self._pending_switch, self._pending_adapt = None, ""
        self.adaptation: AdaptationSupervisor | None = None
        self.adapt_output = adapt_output_path(self.params, self.get_fully_qualified_name())
        self._adapt_pending, self._adapt_generation, self._adapt_started_from = None, 0, ""
        self._adapt_switched_at, self._adapt_switches, self._adapt_last_switch = -math.inf, 0, None
        self._adapt_error, self._last_offer = "", -math.inf
        self._adapt_lock, self._adapted_switching = threading.Lock(), False
        if self.params["adapt"]:
            self._adapt_at_start()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self._worker = threading.Thread(target=self._work, name="stereonet_inference", daemon=True)
        self._worker.start()
        self.create_timer(self.params["status_period"], self._report_status)
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.create_timer(ADAPT_POLL_S, self._poll_adaptation)
        # A pair waiting for its own CameraInfo gets at most ~INFO_WAIT_S before the latched one is used.
        self.create_timer(INFO_WAIT_S, self._flush_waiting_pair)
        self.get_logger().info(f"ready: waiting for {self._image_topics['left']} and {self._image_topics['right']}")

    # ---- set-up -------------------------------------------------------------------------------
    def _adapt_at_start(self) -> None:
        """adapt: true at start: on, or off with an ERROR (diagnostics, log) naming the reason."""
        reason = unwritable_reason(self.adapt_output)
        if not reason:
            self._start_adaptation()
            return
        self._adapt_error = f"adapt refused at start: {reason} (adapt_output); adaptation stays off"
        self.get_logger().error(self._adapt_error)
        self.health.error("adaptation_output", self._adapt_error)
        self._set_own_parameters({"adapt": False})

    def _declare_parameters(self) -> dict[str, Any]:
        values = {}
        for spec in PARAMETERS:
            descriptor = ParameterDescriptor(description=spec.description, additional_constraints=spec.constraints,
                                             read_only=False)
            if spec.integer_range:
                descriptor.integer_range = [IntegerRange(from_value=spec.integer_range[0],
                                                         to_value=spec.integer_range[1], step=1)]
            if spec.float_range:
                descriptor.floating_point_range = [FloatingPointRange(from_value=spec.float_range[0],
                                                                      to_value=spec.float_range[1], step=0.0)]
            # ROS enforces types and ranges on declaration; validate() adds choices and devices.
            values[spec.name] = spec.validate(self.declare_parameter(spec.name, spec.default, descriptor).value)
        check_consistency(values)
        return values

    def _load_predictor(self):
        p = self.params
        self.weights_source = "weights" if p["weights"] else "shipped"
        self.adapt_output_refused = ""
        if not p["weights"]:
            adapted = self._adapted_predictor()
            if adapted is not None:
                return adapted
        try:
            return predictor_from_params(p)
        except (CheckpointError, ValueError) as error:
            raise StartupError(f"{error} (parameters: k={p['k']}, refinement_levels={p['refinement_levels']}, "
                               f"weights={p['weights']!r})") from error

    def _adapted_predictor(self):
        """The predictor of adapt_output when that file exists and holds the variant asked for;
        None otherwise (a refused file is logged with the reason; the shipped weights serve)."""
        path = adapt_output_path(self.params, self.get_fully_qualified_name())
        if not path.is_file():
            return None
        try:
            predictor = predictor_from_params({**self.params, "weights": str(path)})
        except (CheckpointError, ValueError) as error:
            self.adapt_output_refused = f"adapt_output {path} refused: {error}; serving the shipped weights"
            self.get_logger().error(self.adapt_output_refused)
            return None
        self.weights_source = "adapt_output"
        adaptation = predictor.metadata.get("adaptation") or {}
        after = (adaptation.get("after") or {}).get("teacher_epe_px")
        self.get_logger().info(f"starting from this camera's adapted weights, adapt_output {path}"
                               + (f" (held-back EPE vs teacher {after:.2f} px)" if isinstance(after, float) else ""))
        return predictor

    def _create_interfaces(self) -> None:
        reliability = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT,
                       "auto": None}[self.params["qos_reliability"]]
        compressed = self.params["image_transport"] == "compressed"
        # image_transport's naming: the compressed stream of image_rect is image_rect/compressed.
        suffix = "/compressed" if compressed else ""
        image = "image_raw" if self.params["rectify"] else "image_rect"
        self._image_topics = {side: self.resolve_topic_name(f"{side}/{image}{suffix}") for side in ("left", "right")}
        self._info_topics = ", ".join(self.resolve_topic_name(f"{side}/camera_info") for side in ("left", "right"))
        self.inputs: dict[str, InputSubscription] = {}
        for side in ("left", "right"):
            for key, kind, topic, callback in ((side, CompressedImage if compressed else Image,
                                                f"{side}/{image}{suffix}", self._image_callback(side)),
                                               (f"{side}/camera_info", CameraInfo, f"{side}/camera_info",
                                                self._info_callback(side))):
                self.inputs[key] = InputSubscription(self, kind, topic, callback, depth=self.params["qos_depth"],
                                                     reliability=reliability, on_change=self._qos_chosen)
        if reliability is None:
            self.create_timer(QOS_REFRESH_S, self._refresh_input_qos)
        # Outputs are reliable: a reliable publisher serves reliable and best-effort subscribers.
        qos_out = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.params["qos_depth"],
                             reliability=ReliabilityPolicy.RELIABLE)
        self.pub_disparity = self.create_publisher(DisparityImage, "disparity", qos_out)
        self.pub_depth = self.create_publisher(Image, "depth/image", qos_out)
        self.pub_depth_info = self.create_publisher(CameraInfo, "depth/camera_info", qos_out)
        self.pub_confidence = self.create_publisher(Image, "confidence", qos_out)
        self.pub_points = self.create_publisher(PointCloud2, "points2", qos_out)
        # With rectify, the rectified views for viewers to overlay (image_proc's names).
        self.pub_rectified = ({side: self.create_publisher(Image, f"{side}/image_rect", qos_out)
                               for side in ("left", "right")} if self.params["rectify"] else {})
        self.pub_status = self.create_publisher(String, "~/status", 10)
        # Absolute, as diagnostic_updater publishes: aggregators and rqt_robot_monitor listen there.
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def _qos_chosen(self, topic: str, text: str) -> None:
        self.get_logger().info(f"{topic}: {text}")

    def _refresh_input_qos(self) -> None:
        for subscription in self.inputs.values():
            subscription.refresh()

    def input_qos(self) -> dict[str, str]:
        """Input topic -> the QoS its subscription uses now (see ros/qos.py)."""
        return {subscription.resolved_topic: subscription.describe() for subscription in self.inputs.values()}

    def _on_set_parameters(self, parameters):
        """Checks synchronously what is cheap to check and refuses with the reason; a model change
        that passes is built off the callback while the old model keeps serving (_switch_model)."""
        if getattr(self._own_change, "active", False):  # values the node sets itself (a revert, adapt off)
            return SetParametersResult(successful=True)
        changed = {}
        for parameter in parameters:
            spec = SPECS.get(parameter.name)
            if spec is None:
                continue
            if not spec.runtime_changeable:
                # Device, sync, QoS and transport are fixed for the node's life (they shape its topics
                # and threads): restart the node to change them.
                return SetParametersResult(successful=False, reason=(
                    f"'{parameter.name}' cannot be changed at run time; restart the node with the new value "
                    f"(runtime-changeable: {', '.join(s.name for s in PARAMETERS if s.runtime_changeable)})"))
            try:
                changed[parameter.name] = spec.validate(parameter.value)
            except ValueError as error:
                return SetParametersResult(successful=False, reason=str(error))
        candidate = {**self.params, **changed}
        model_change = any(candidate[name] != self.params[name] for name in MODEL_PARAMETERS if name in changed)
        try:
            check_consistency(candidate)
            if model_change:
                if self._switching.locked():
                    what = "a switch to adapted weights" if self._adapted_switching else "a model switch"
                    raise ValueError(f"{what} is still in progress; set the parameters again when it is done")
                check_model_parameters(candidate)
        except (ValueError, CheckpointError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        adapt_change = self._adapt_change(changed, candidate)
        if adapt_change.startswith("refused: "):
            return SetParametersResult(successful=False, reason=adapt_change.removeprefix("refused: "))
        previous = {name: self.params[name] for name in changed}
        self.params.update(changed)
        self._pending_adapt = adapt_change
        if self.adaptation is not None and "input_scale" in changed:
            self.adaptation.input_scale = changed["input_scale"]
        if model_change:
            self._switching.acquire()
            # Started once rclpy has stored the new values (post-set callback): a switch that fails
            # at once must not revert them before they are stored, or the store would undo the revert.
            self._pending_switch = (previous, dict(candidate))
        return SetParametersResult(successful=True)

    def _adapt_change(self, changed: dict[str, Any], candidate: dict[str, Any]) -> str:
        """What a parameter change does to online adaptation: "" nothing, "start", "stop: <why>",
        or "refused: <why>" (adapt asked for where adapt_output cannot be written)."""
        stopping = [name for name in STOPS_ADAPTATION if name in changed and changed[name] != self.params[name]]
        was_on, wanted = self.params["adapt"], candidate["adapt"]
        if was_on and not wanted:
            return "stop: adapt set to false"
        if was_on and stopping:
            return f"stop: {', '.join(stopping)} changed (adapted weights belong to a variant and its weights)"
        if wanted and not was_on:
            if any(candidate[name] != self.params[name] for name in MODEL_PARAMETERS):
                return "refused: set adapt on its own, once the model change is done"
            if self._switching.locked() or self._pending_switch is not None:
                return "refused: a model switch is in progress; set adapt again when it is done"
            reason = unwritable_reason(adapt_output_path(candidate, self.get_fully_qualified_name()))
            return f"refused: adapt cannot be switched on: {reason} (adapt_output)" if reason else "start"
        return ""

    def _after_set_parameters(self, parameters) -> None:
        if getattr(self._own_change, "active", False):  # the node's own values: nothing was left pending by them
            return
        adapt_change, self._pending_adapt = self._pending_adapt, ""
        try:
            if adapt_change == "start":
                self._start_adaptation()
            elif adapt_change.startswith("stop: "):
                self._stop_adaptation(adapt_change.removeprefix("stop: "))
        except Exception as error:  # e.g. the worker process cannot be spawned: adapt stays off, said why
            self._adapt_error = f"adaptation failed to start or stop: {type(error).__name__}: {error}"
            self._error("adaptation", self._adapt_error)
            self.adaptation = None
        if adapt_change and self.params["adapt"] and self.adaptation is None:
            # stopped by another change, or failed to start: the parameter says so too
            threading.Thread(target=self._set_own_parameters, args=({"adapt": False},), daemon=True,
                             name="stereonet_adapt_off").start()
        pending, self._pending_switch = self._pending_switch, None
        if pending is not None:
            threading.Thread(target=self._switch_model, args=pending, daemon=True,
                             name="stereonet_model_switch").start()

    def _switch_model(self, previous: dict[str, Any], candidate: dict[str, Any]) -> None:
        """Build the new predictor (and compile it for the camera's last size) while the old one
        serves; swap it in between two frames. If building fails, the old model stays and the
        parameters go back to their old values."""
        try:
            keep_adapted = (self.weights_source in ("adapt_output", "adapted online") and not candidate["weights"]
                            and not {"k", "refinement_levels", "weights"} & set(previous))
            predictor = predictor_from_params({**candidate, "weights": self.predictor.metadata["path"]}
                                              if keep_adapted else candidate)
            self._warm_up(predictor)
            self.predictor, self.pipeline = predictor, StereoPipeline(predictor)
            if not keep_adapted:
                self.weights_source = "weights" if candidate["weights"] else "shipped"
            self.get_logger().info(f"switched model: {predictor.describe()}")
            self.speed = SpeedNote.of(predictor)
            self.get_logger().info(self.speed.start_message())
        except Exception as error:  # anything that stops the build leaves the old model in place
            self._error("model_switch", f"model switch to k={candidate['k']}, refinement_levels="
                        f"{candidate['refinement_levels']}, weights={candidate['weights']!r} failed, keeping "
                        f"{self.predictor.config.variant_name}: {type(error).__name__}: {error}")
            self._set_own_parameters(previous)
        finally:
            self._switching.release()

    def _set_own_parameters(self, values: dict[str, Any]) -> None:
        """Set parameters to values the node chose (not checked again, no switch started)."""
        self.params.update(values)
        self._own_change.active = True
        try:
            self.set_parameters([Parameter(name, value=value) for name, value in values.items()])
        finally:
            self._own_change.active = False

    # ---- online adaptation (training/online.py does the work) ------------------------------------
    def _start_adaptation(self) -> None:
        p = self.params
        self.adapt_output = adapt_output_path(p, self.get_fully_qualified_name())
        self._adapt_started_from = self.predictor.metadata.get("path", "")

        def worker_settings() -> WorkerSettings:  # a restarted worker starts from what is served then
            served = self.predictor
            return WorkerSettings(weights=served.metadata["path"], max_disparity=served.config.max_disparity,
                                  device=str(served.device), precision=p["adapt_precision"],
                                  threads=p["adapt_threads"], evaluate_every=p["adapt_evaluate_every"])
        self.adaptation = AdaptationSupervisor(worker_settings, capacity=p["adapt_frames"],
                                               input_scale=p["input_scale"])
        self.adaptation.start()
        self.health.clear("adaptation")
        self.health.clear("adaptation_output")
        self._adapt_error = ""
        self.get_logger().info(f"adaptation on: collecting up to {p['adapt_frames']} frames, worker pid "
                               f"{self.adaptation.pid} ({p['adapt_threads']} thread(s), precision "
                               f"{p['adapt_precision']}); adapted weights go to {self.adapt_output}")
        if self.predictor.device.type == "cpu" and not p["inference_threads"]:
            self.get_logger().info(
                f"inference uses every core (inference_threads: 0, {torch.get_num_threads()} threads); the worker runs "
                "at a lower priority on what inference leaves: where the model is busier than the camera allows, "
                "set inference_threads to leave it a core (e.g. inference_threads: 1, adapt_threads: 1 on 2 cores)")

    def _stop_adaptation(self, why: str) -> None:
        """Stop the worker (off the caller's thread: it may take a step's time) and drop what it
        offered; the weights being served stay."""
        supervisor = self._detach_adaptation()
        self._drop_pending()
        self.health.clear("adaptation")
        if supervisor is not None:
            threading.Thread(target=supervisor.stop, daemon=True, name="stereonet_adapt_stop").start()
            self.get_logger().info(f"adaptation off ({why}); serving {self.predictor.metadata.get('path')}")

    def _detach_adaptation(self) -> AdaptationSupervisor | None:
        """Take the supervisor away; a switch in flight lands before this or not at all."""
        with self._adapt_lock:
            supervisor, self.adaptation = self.adaptation, None
            self._adapt_generation += 1
        return supervisor

    def _poll_adaptation(self) -> None:
        """Executor timer: the worker's news; a switch to better weights when one is due."""
        supervisor = self.adaptation
        if supervisor is None:
            return
        handed, died = supervisor.poll()
        if died:
            # The new worker starts from the weights being served: what the dead one offered and was
            # not switched in yet is judged against those, not against its own offer, so it goes.
            self._drop_pending()
            self.get_logger().warning(f"{died}; serving on with the last good weights")
            self.health.warn("adaptation", f"{died}; serving on with the last good weights")
        elif supervisor.running and supervisor.status()["state"] == "adapting":
            self.health.clear("adaptation")
        if handed:  # each is better than the one before on the held-back frames: the newest wins
            for superseded in handed[:-1]:
                superseded.path.unlink(missing_ok=True)
            self._drop_pending()
            self._adapt_pending = handed[-1]
        due = time.monotonic() - self._adapt_switched_at >= self.params["adapt_switch_period"]
        if self._adapt_pending is not None and due and self._switching.acquire(blocking=False):
            pending, self._adapt_pending = self._adapt_pending, None
            self._adapted_switching = True
            threading.Thread(target=self._switch_to_adapted, args=(pending, self._adapt_generation), daemon=True,
                             name="stereonet_adapt_switch").start()

    def _drop_pending(self) -> None:
        if self._adapt_pending is not None:
            self._adapt_pending.path.unlink(missing_ok=True)
        self._adapt_pending = None

    def _switch_to_adapted(self, handed: HandedBack, generation: int) -> None:
        """Build a predictor with the worker's weights (compiled for the camera's size) while the
        old one serves, write them to adapt_output (atomically), then swap them in between frames.
        Holds self._switching (acquired by the caller)."""
        try:
            p, config = self.params, self.predictor.config
            model = load_checkpoint(handed.path, expected={"k": config.k, "refinement_levels": config.refinement_levels}
                                    ).build_model(max_disparity=p["max_disparity"])
            metadata = self._adapted_metadata(handed.report)
            predictor = StereoPredictor(model, device=p["device"], precision=p["precision"], compile_model=p["compile"],
                                        metadata={**metadata, "path": str(self.adapt_output)})
            self._warm_up(predictor)
            with self._adapt_lock:
                if generation != self._adapt_generation:  # adaptation was stopped meanwhile: serve what was asked
                    return
                save_checkpoint(self.adapt_output, model, metadata=metadata)
                self.predictor, self.pipeline = predictor, StereoPipeline(predictor)
            self.speed = SpeedNote.of(predictor)
            self.weights_source = "adapted online"
            self._adapt_switched_at, self._adapt_switches = time.monotonic(), self._adapt_switches + 1
            self._adapt_last_switch = {"time": metadata["adaptation"]["switched_at"],
                                       "step": handed.report["steps"],
                                       "held_back_before": handed.report["held_back_before"]["teacher_epe_px"],
                                       "held_back_after": handed.report["held_back_after"]["teacher_epe_px"]}
            self.get_logger().info(
                f"switched to adapted weights (step {handed.report['steps']}): held-back EPE vs teacher "
                f"{self._adapt_last_switch['held_back_before']:.3f} -> {self._adapt_last_switch['held_back_after']:.3f}"
                f" px on {handed.report['frames_held_back']} frame(s); wrote {self.adapt_output}")
        except Exception as error:  # the old weights keep serving
            if generation == self._adapt_generation:  # else: stopped meanwhile, its files already gone
                self._error("adaptation_switch", f"switch to adapted weights failed, keeping "
                            f"{self.predictor.metadata.get('path')}: {type(error).__name__}: {error}")
        finally:
            handed.path.unlink(missing_ok=True)
            self._adapted_switching = False
            self._switching.release()

    def _warm_up(self, predictor: StereoPredictor) -> None:
        """Run (and so compile) a new predictor once at the camera's last size, before it serves."""
        if self._last_input is not None:
            shape, dtype, order = self._last_input
            predictor.predict(np.zeros(shape, dtype), np.zeros(shape, dtype), color_order=order)

    def _adapted_metadata(self, report: dict[str, Any]) -> dict[str, Any]:
        """The served checkpoint's metadata with an ``adaptation`` block like stereonet_adapt's."""
        served = {key: value for key, value in self.predictor.metadata.items()
                  if key not in ("metrics", "package_version", "path", "adaptation")}
        started = (self.predictor.metadata.get("adaptation") or {}).get("started_from") or self._adapt_started_from
        node = self.get_fully_qualified_name()
        data = str(served.get("data", "")).split("; adapted online")[0]
        return {**served, "data": f"{data}; adapted online by {node} (no ground truth)".lstrip("; "),
                "adaptation": {
                    "online": True, "node": node, "started_from": started, "steps": report["steps"],
                    "frames_adapted_on": report["frames_adapted_on"], "frames_held_back": report["frames_held_back"],
                    "minutes": report["minutes"], "device": report["device"], "precision": report["precision"],
                    "skipped_steps": report["skipped_steps"], "restores": report["restores"],
                    "before": report["held_back_before"], "after": report["held_back_after"],
                    "start_teacher_epe_px": report["start_teacher_epe_px"],
                    "teacher": TEACHER_DESCRIPTION,
                    "switched_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}}

    def adaptation_status(self) -> dict[str, Any]:
        """``~/status``'s adaptation block: state (off, collecting, adapting, failed), frames kept,
        worker figures (held-back EPE vs the teacher at the start, served, now), switches."""
        supervisor = self.adaptation
        status = {"state": "off", **(supervisor.status() if supervisor is not None else {})}
        if status["state"] == "stopped":
            status["state"] = "off"
        status.update({"enabled": self.params["adapt"], "output": str(adapt_output_path(
            self.params, self.get_fully_qualified_name())), "switches": self._adapt_switches,
            "last_switch": self._adapt_last_switch, "error": self._adapt_error})
        return status

    def _adaptation_summary(self, status: dict[str, Any]) -> str:
        state = status["state"]
        if state == "off":
            return f"off ({status['error']})" if status["error"] else "off"
        if state == "failed":
            return f"failed: {status['failure']}"
        if state == "collecting":
            return (f"collecting: {status['frames']} frames kept of {status['capacity']} ({status['held_back']} held "
                    f"back; {status['needed']} needed to start)")
        last = status["last_switch"]
        return (f"adapting: {status.get('steps', 0)} steps on {status['frames']} frames, held-back EPE vs teacher "
                f"{_px(status.get('start_teacher_epe_px'))} at the start, {_px(status.get('teacher_epe_px'))} now, "
                f"{_px(status.get('served_teacher_epe_px'))} served; {status['switches']} switch(es)"
                + (f", last {last['time']}" if last else ""))

    # ---- executor thread: pairing only ---------------------------------------------------------
    def _image_callback(self, side: str):
        def callback(msg, info) -> None:
            stamp = stamp_to_ns(msg.header.stamp)
            self.stats.received[side] += 1
            missing = self._missing_before(side, stamp, info)
            self.missing[side] += missing
            self.health.received(side, missing_before=missing)
            unmatched = dict(self.sync.unmatched)
            frame = self.sync.add_image(side, stamp, msg)
            for other, count in self.sync.unmatched.items():
                if count > unmatched[other]:
                    self.health.unpaired(other, count - unmatched[other])
            self._offer(frame)
        return callback

    def _missing_before(self, side: str, stamp: int, info: dict) -> int:
        """Images of ``side`` lost just before this one: from the publisher's sequence numbers where
        the topic has one publisher (exact), else from gaps in the stamps (needs a few frames)."""
        by_stamp = self.stamp_gaps[side].observe(stamp)
        sequence = info.get("publication_sequence_number")
        if sequence is None or self.count_publishers(self._image_topics[side]) != 1:
            return by_stamp
        return self.sequence_gaps[side].observe(sequence)

    def _info_callback(self, side: str):
        def callback(msg) -> None:
            self._offer(self.sync.add_info(side, stamp_to_ns(msg.header.stamp), msg))
        return callback

    def _flush_waiting_pair(self) -> None:
        # Timers and callbacks share the executor thread, so this flag needs no lock.
        if not self.sync.waiting_for_info:
            self._pair_waited = False
        elif not self._pair_waited:
            self._pair_waited = True  # flush on the next tick: it will have waited >= INFO_WAIT_S
        else:
            self._pair_waited = False
            self._offer(self.sync.flush_waiting())

    def _offer(self, frame) -> None:
        if frame is None:
            if self.sync.waiting_for_info and self.sync.missing_info_sides():
                self._error("missing_camera_info", "image pair received but no CameraInfo yet on "
                            + ", ".join(f"{side}/camera_info" for side in self.sync.missing_info_sides())
                            + "; waiting (depth needs the calibration)")
            return
        with self._mailbox_lock:
            self.health.record("pair")
            if self._mailbox is not None:
                self.stats.dropped_stale += 1  # the model is slower than the camera: keep the newest
                self.health.record("dropped")
            self._mailbox = (frame, time.monotonic())
            self._mailbox_lock.notify()

    # ---- worker thread: the model and publishing --------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._mailbox_lock:
                while self._mailbox is None and self._running:
                    self._mailbox_lock.wait(timeout=0.5)
                if not self._running:
                    return
                frame, queued_at = self._mailbox
                self._mailbox = None
            try:
                self._process(frame, queued_at)
            except Exception as error:  # never let one frame kill the worker
                if not self.context.ok():  # SIGINT/SIGTERM shut the context down mid-frame: a clean stop
                    return
                self._error(f"unexpected:{type(error).__name__}", f"frame {frame.stamp_ns} failed: {error!r}",
                            frame_failed=True)

    def _process(self, frame, queued_at: float) -> None:
        started = time.perf_counter()
        pipeline = self.pipeline  # one model for the whole frame, even if a switch lands meanwhile
        try:
            prepared = pipeline.prepare(frame, rectifier=self.rectifier, check=self.input_check)
        except FrameSkipped as skipped:
            topics = [self._image_topics[skipped.side]] if skipped.side else list(self._image_topics.values())
            self._error(skipped.kind, f"{', '.join(topics)}: {skipped}", frame_failed=True)
            return
        self._warn_if_not_rectified()
        # Disparity is still published without usable calibration; the status says why depth is not.
        self.stats.depth_missing = prepared.calibration_error or ""
        if prepared.calibration_error:
            self._error("camera_info", f"{self._info_topics}: {prepared.calibration_error}")
        wanted = self._wanted_outputs(prepared)
        self._publish_rectified(frame.left_image.header, prepared)
        if not any(wanted.values()):
            self.stats.skipped_no_subscriber += 1
            self.health.record("unwatched")
            self._offer_to_adaptation(prepared)
            return
        decode_s = time.perf_counter() - started
        self._note_input(prepared)
        try:
            (prediction,), inference_s = pipeline.infer([prepared], input_scale=self.params["input_scale"])
        except ValueError as error:
            self._error("bad_input", f"frame at stamp {frame.stamp_ns} ns skipped: {error}", frame_failed=True)
            return
        except RuntimeError as error:  # CUDA out of memory and friends: skip this frame, keep going
            self._error("inference", f"frame at stamp {frame.stamp_ns} ns skipped, inference failed: {error}",
                        frame_failed=True)
            _release_cuda_memory()
            return
        outputs = pipeline.outputs(prepared, prediction, depth=wanted["depth"], points=wanted["points"],
                                        min_depth=self.params["min_depth"], max_depth=self.params["max_depth"],
                                        confidence_threshold=self.params["confidence_threshold"],
                                        input_scale=self.params["input_scale"])
        header = frame.left_image.header
        self._publish(header, frame, prepared, outputs, wanted)
        self.health.published(_stamp_age_s(self, header.stamp))
        self.stats.record(decode=decode_s, inference=inference_s, frame=time.perf_counter() - started,
                          pipeline=time.monotonic() - queued_at, latency=_stamp_age_s(self, header.stamp))
        first_frames = self.speed.record(inference_s)
        if first_frames:
            self.get_logger().info(first_frames)
        self._offer_to_adaptation(prepared)  # after publishing: the frame's latency is not the adaptation's

    def _offer_to_adaptation(self, prepared) -> None:
        """While adapting, at most one frame per ADAPT_OFFER_PERIOD_S is considered for the
        reservoir (a thumbnail; the frame is resized and copied only when kept)."""
        supervisor = self.adaptation
        now = time.monotonic()
        if supervisor is None or now - self._last_offer < ADAPT_OFFER_PERIOD_S:
            return
        self._last_offer = now
        try:
            supervisor.offer(prepared.left, prepared.right, color_order=prepared.color_order)
        except Exception as error:  # adaptation must never cost a frame
            self._error("adaptation", f"a frame could not be kept for adaptation: {type(error).__name__}: {error}")

    def _warn_if_not_rectified(self) -> None:
        """Once: the images called rectified do not look rectified (pipeline/rectify.py's check)."""
        if self._input_warned or self.input_check is None or not self.input_check.not_rectified:
            return
        self._input_warned = True
        message = self.input_check.message(f"If {self._image_topics['left']} carries raw camera images, start the "
                                           "node with rectify: true (it subscribes to left/image_raw and "
                                           "right/image_raw and rectifies them with their camera_info).")
        self.stats.input_warning = message
        self.health.warn("input_not_rectified", message)
        self.get_logger().warning(message)

    def _publish_rectified(self, header, prepared) -> None:
        if not (self.pub_rectified and self.params["publish_rectified"]):
            return
        for side, view in (("left", prepared.left), ("right", prepared.right)):
            if self.pub_rectified[side].get_subscription_count():
                fields = image_fields(view, prepared.color_order)
                self.pub_rectified[side].publish(_image_from_fields(header, fields))

    def _note_input(self, prepared) -> None:
        """Remember the input's size (a new model compiles for it) and say when it changes: the
        network is served at the new size (compiled anew where compiled), without a restart."""
        current = (prepared.left.shape, prepared.left.dtype, prepared.color_order)
        if self._last_input is not None and current[0][:2] != self._last_input[0][:2]:
            (old_h, old_w), (new_h, new_w) = self._last_input[0][:2], current[0][:2]
            self.stats.size_changes += 1
            self.get_logger().info(f"input size changed from {old_w}x{old_h} to {new_w}x{new_h}"
                                   + (" (compiling for it; this frame waits)" if self.params["compile"] else ""))
        self.stats.input_size = f"{current[0][1]}x{current[0][0]}"
        self._last_input = current

    def _wanted_outputs(self, prepared) -> dict[str, bool]:
        """Which outputs to compute: switched on, and somebody subscribes (depth and points also
        need usable calibration)."""
        calibrated = prepared.geometry is not None
        return {
            "disparity": self.params["publish_disparity"] and self.pub_disparity.get_subscription_count() > 0,
            "depth": (self.params["publish_depth"] and calibrated
                      and (self.pub_depth.get_subscription_count() > 0
                           or self.pub_depth_info.get_subscription_count() > 0)),
            "confidence": self.params["publish_confidence"] and self.pub_confidence.get_subscription_count() > 0,
            "points": self.params["publish_points"] and calibrated and self.pub_points.get_subscription_count() > 0,
        }

    def _publish(self, header, frame, prepared, outputs, wanted: dict[str, bool]) -> None:
        if wanted["disparity"]:
            self.pub_disparity.publish(_disparity_msg(header, outputs.disparity))
        if wanted["depth"]:
            self.pub_depth.publish(_image_from_fields(header, depth_image_fields(outputs.depth,
                                                                                 self.params["depth_encoding"])))
            info = _copy_camera_info(frame.left_info)
            if prepared.rectified_infos is not None:  # rectified here: the depth is in P's frame, undistorted
                rectified = prepared.rectified_infos[0]
                info.d, info.k, info.r = [], list(rectified.k), list(rectified.r)
            info.header = header
            self.pub_depth_info.publish(info)
        if wanted["confidence"]:
            self.pub_confidence.publish(_image_msg(header, outputs.confidence))
        if wanted["points"] and outputs.points is not None:
            self.pub_points.publish(_points_msg(header, outputs.points))

    # ---- reporting ----------------------------------------------------------------------------
    def _error(self, kind: str, message: str, *, frame_failed: bool = False) -> None:
        """Count every error; log each kind at most once per ERROR_THROTTLE_S. frame_failed: the
        error cost its pair (the diagnostics count it)."""
        self.stats.errors[kind] = self.stats.errors.get(kind, 0) + 1
        self.stats.last_errors[kind] = message
        if frame_failed:
            self.health.failed(kind, message)
        now = time.monotonic()
        if now - self._last_error.get(kind, -1e9) >= ERROR_THROTTLE_S:
            self._last_error[kind] = now
            self.get_logger().error(message)

    def status(self) -> dict[str, Any]:
        """The ~/status JSON. unmatched: images dropped without a partner, per side; missing: images
        that never arrived, per side (the publisher's sequence numbers, or gaps in the stamps);
        input_qos: each input's subscription."""
        return {**self.stats.summary(), "unmatched_images": self.sync.unmatched_images,
                "unmatched": dict(self.sync.unmatched),
                "missing": dict(self.missing),
                "input_qos": self.input_qos(),
                "variant": self.predictor.config.variant_name, "device": str(self.predictor.device),
                "precision": self.predictor.precision, "precision_reason": self.speed.reason,
                "speed_advice": self.speed.advice, "first_frames_inference_ms": self.speed.first_frames_ms,
                "weights": self.predictor.metadata.get("path", ""), "weights_source": self.weights_source,
                "adapt_output_refused": self.adapt_output_refused, "adaptation": self.adaptation_status()}

    def _publish_diagnostics(self) -> None:
        qos = {side: self.inputs[side].describe() for side in ("left", "right")}
        report = self.health.report({"variant": self.predictor.config.variant_name,
                                     "device": str(self.predictor.device), "precision": self.predictor.precision,
                                     **self.speed.values(), "frames published": str(self.stats.frames),
                                     "weights": f"{self.predictor.metadata.get('path', '')} ({self.weights_source})",
                                     "adaptation": self._adaptation_summary(self.adaptation_status()),
                                     "unmatched images": str(self.sync.unmatched_images),
                                     **{f"input QoS {side}": text for side, text in qos.items()}}, input_qos=qos)
        status = DiagnosticStatus(level=bytes([report.level]), message=report.message,
                                  name=f"stereonet_node: {self.get_fully_qualified_name()}",
                                  hardware_id=str(self.predictor.device),
                                  values=[KeyValue(key=key, value=value) for key, value in report.values.items()])
        array_msg = DiagnosticArray(status=[status])
        array_msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diagnostics.publish(array_msg)

    def _report_status(self) -> None:
        status = self.status()
        self.pub_status.publish(String(data=json.dumps(status)))
        if status["frames"]:
            self.get_logger().info(
                f"{status['fps']:.1f} fps, median: decode+checks {status['decode_ms_median']:.0f} ms, inference "
                f"{status['inference_ms_median']:.0f} ms, frame {status['frame_ms_median']:.0f} ms, pair-to-publish "
                f"{status['pipeline_ms_median']:.0f} ms, stamp-to-publish {status['latency_ms_median']:.0f} ms; "
                f"dropped {status['dropped_stale']} stale / "
                f"{status['unmatched_images']} unmatched, errors {status['errors'] or 'none'}",
                throttle_duration_sec=max(self.params["status_period"], 1.0))

    def stop(self) -> None:
        with self._mailbox_lock:
            self._running = False
            self._mailbox_lock.notify_all()
        self._worker.join(timeout=10.0)
        supervisor = self._detach_adaptation()
        if supervisor is not None:
            supervisor.stop()


# What each timer measures (node status keys are <name>_ms_median):
TIMINGS = {
    "decode": "image conversion and the size, encoding and CameraInfo checks",
    "inference": "the network alone (normalisation, padding, forward pass, copy back)",
    "frame": "the worker's whole frame: decode, inference, outputs and publishing",
    "pipeline": "pair complete -> published, waiting in the mailbox included",
    "latency": "camera stamp -> published (meaningful when camera and node clocks agree)",
}


class _Stats:
    """Counters and recent timings, shared by the worker (writes) and the status timer (reads)."""

    def __init__(self, window: int = 100) -> None:
        self.lock = threading.Lock()
        self.frames = 0
        self.dropped_stale = 0
        self.skipped_no_subscriber = 0
        self.size_changes = 0
        self.input_size = ""
        self.depth_missing = ""  # why the last frame had no depth (unusable CameraInfo), or empty
        self.input_warning = ""  # the input does not look rectified (said once), or empty
        self.errors: dict[str, int] = {}
        self.last_errors: dict[str, str] = {}  # kind -> the latest message, for the status
        self.received = {"left": 0, "right": 0}
        self.timings = {name: deque(maxlen=window) for name in TIMINGS}
        self.done_at: deque = deque(maxlen=window)

    def record(self, **seconds: float) -> None:
        """One published frame's timings, in seconds, named as in TIMINGS."""
        with self.lock:
            self.frames += 1
            for name, value in seconds.items():
                self.timings[name].append(value)
            self.done_at.append(time.monotonic())

    def summary(self) -> dict[str, Any]:
        with self.lock:
            span = self.done_at[-1] - self.done_at[0] if len(self.done_at) > 1 else 0.0
            return {
                "frames": self.frames,
                "fps": (len(self.done_at) - 1) / span if span > 0 else 0.0,
                **{f"{name}_ms_median": statistics.median(values) * 1e3 if values else 0.0
                   for name, values in self.timings.items()},
                "dropped_stale": self.dropped_stale,
                "input_size": self.input_size,
                "size_changes": self.size_changes,
                "depth_missing": self.depth_missing,
                "input_warning": self.input_warning,
                "skipped_no_subscriber": self.skipped_no_subscriber,
                "received": dict(self.received),
                "errors": dict(self.errors),
                "last_errors": dict(self.last_errors),
            }


def _px(value) -> str:
    return f"{value:.2f} px" if isinstance(value, float) else "-"


def _stamp_age_s(node, stamp) -> float:
    """Camera stamp to now, on the node's clock (sim time aware)."""
    return (node.get_clock().now().nanoseconds - stamp_to_ns(stamp)) * 1e-9


def _image_from_fields(header, fields):
    msg = Image(height=fields.height, width=fields.width, encoding=fields.encoding,
                is_bigendian=fields.is_bigendian, step=fields.step)
    msg.header = header
    msg.data = array.array("B", fields.data)  # array.array skips rclpy's per-element check
    return msg


def _disparity_msg(header, fields):
    msg = DisparityImage()
    msg.header = header
    msg.image = _image_from_fields(header, fields.image)
    msg.f, msg.t = float(fields.f), float(fields.t)
    x, y, width, height = fields.valid_window
    msg.valid_window = RegionOfInterest(x_offset=x, y_offset=y, width=width, height=height, do_rectify=False)
    msg.min_disparity, msg.max_disparity = fields.min_disparity, fields.max_disparity
    msg.delta_d = fields.delta_d
    return msg


def _points_msg(header, fields):
    msg = PointCloud2(height=fields.height, width=fields.width, is_bigendian=fields.is_bigendian,
                      point_step=fields.point_step, row_step=fields.row_step, is_dense=fields.is_dense,
                      fields=[PointField(name=name, offset=offset, datatype=POINTFIELD_FLOAT32, count=1)
                              for name, offset in POINT_FIELDS])
    msg.header = header
    msg.data = array.array("B", fields.data)
    return msg


def _image_msg(header, array_2d):
    return _image_from_fields(header, float_image_fields(array_2d))


def _copy_camera_info(info):
    copy = CameraInfo()
    for field in CameraInfo.get_fields_and_field_types():
        setattr(copy, field, getattr(info, field))
    return copy


def _release_cuda_memory() -> None:
    import torch
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


if __name__ == "__main__":
    sys.exit(main())
