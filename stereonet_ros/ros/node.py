"""`stereonet_node`: rectified stereo pair + CameraInfo in; disparity, depth and confidence out.

Thin rclpy wiring over the ROS-free pipeline: pipeline/messages.py (conversions), pipeline/sync.py
(pairing), pipeline/frame.py (one frame's work), pipeline/health.py (diagnostics), core/geometry.py
(calibration, depth, points) and core/predictor.py (the network); online adaptation's side is
ros/node_adaptation.py (the worker itself is adaptation/worker.py).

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
from operator import attrgetter
from typing import Any

import numpy as np
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterValueException, ParameterException, ParameterNotDeclaredException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_service import ParameterService
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import String
from stereo_msgs.msg import DisparityImage

from stereonet_ros.adaptation.worker import AdaptationSupervisor
from stereonet_ros.core.checkpoint import CheckpointError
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
    check_consistency,
    check_model_parameters,
    predictor_from_params,
)
from stereonet_ros.pipeline.rectify import RectificationCheck, Rectifier
from stereonet_ros.pipeline.resources import fastdds_profile
from stereonet_ros.pipeline.sync import SequenceGaps, StampGaps, StereoSynchronizer
from stereonet_ros.ros.node_adaptation import NodeAdaptation, adapted_predictor
from stereonet_ros.ros.qos import InputSubscription

ERROR_THROTTLE_S = 2.0
INFO_WAIT_S = 0.1
DIAGNOSTICS_PERIOD_S = 1.0  # diagnostic_updater's default rate
QOS_REFRESH_S = 0.5  # qos_reliability auto: how often the input topics' publishers are looked at
ADAPT_POLL_S = 0.5  # how often the adaptation worker's news are read
SWITCH_JOIN_S = 120.0  # a switch in flight at shutdown may be compiling: wait for it, within reason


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
            self._parameter_service = _GroupingParameterService(self)
        try:
            self.params = _declare_parameters(self)
        except (InvalidParameterValueException, ValueError) as error:
            raise StartupError(str(error)) from error
        self._own = _OwnParameters(self)
        self.threads = _InferenceThreads(self.params, logger=self.get_logger())
        self.predictor, self.weights_source, self.adapt_output_refused = _startup_predictor(
            self.params, node_name=self.get_fully_qualified_name(), logger=self.get_logger())
        self.pipeline = StereoPipeline(self.predictor, guide=self.params["guide"],
                                       input_bit_depth=self.params["input_bit_depth"])
        # One switch (the model's or adaptation's) builds and swaps at a time: each switch thread
        # holds this while it runs; whether one is in flight is read from the threads themselves.
        self._switching = threading.Lock()
        self._switch_thread: threading.Thread | None = None
        self._last_input = None  # (shape, dtype, colour order) of the last frame: a new model compiles for it
        self.get_logger().info(self.predictor.describe())
        self.speed = SpeedNote.of(self.predictor)
        self.get_logger().info(self.speed.start_message())
        self._create_pairing()
        self._mailbox = _Mailbox()
        self.stats = _Stats()
        self.health = HealthMonitor(window_s=self.params["status_period"])
        self._create_interfaces()
        self._pending_switch = None
        self.online = NodeAdaptation(
            params=self.params, node_name=self.get_fully_qualified_name(), logger=self.get_logger(),
            health=self.health, report_error=self._error, served=lambda: self.predictor, serve=self._serve,
            warm_up=self._warm_up, set_own_parameters=self._set_own_parameters, switch_lock=self._switching,
            model_switch_busy=self._model_switch_busy)
        if self.params["adapt"]:
            self.online.begin()
            self._own.apply_pending()  # a refusal at start: no executor spins the node yet
        self.add_pre_set_parameters_callback(_decimals_as_floats)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self._worker = threading.Thread(target=self._work, name="stereonet_inference", daemon=True)
        self._worker.start()
        self.create_timer(self.params["status_period"], self._report_status)
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self.create_timer(ADAPT_POLL_S, self.online.poll)
        # A pair waiting for its own CameraInfo gets at most ~INFO_WAIT_S before the latched one is used.
        self.create_timer(INFO_WAIT_S, self._flush_waiting_pair)
        self.get_logger().info(f"ready: waiting for {self._image_topics['left']} and {self._image_topics['right']}")

    @property
    def adaptation(self) -> AdaptationSupervisor | None:
        """The online adaptation's supervisor (its worker process), None while adaptation is off."""
        return self.online.supervisor

    def adaptation_status(self) -> dict[str, Any]:
        """``~/status``'s adaptation block (NodeAdaptation.status)."""
        return self.online.status()

    # ---- set-up -------------------------------------------------------------------------------
    def _create_pairing(self) -> None:
        slop_ns = int(self.params["slop"] * 1e9) if self.params["sync"] == "approximate" else 0
        self.sync = StereoSynchronizer(slop_ns=slop_ns, queue_size=self.params["queue_size"])
        self.stamp_gaps = {side: StampGaps() for side in ("left", "right")}
        self.sequence_gaps = {side: SequenceGaps() for side in ("left", "right")}
        self.missing = {side: 0 for side in ("left", "right")}
        self.rectifier = Rectifier() if self.params["rectify"] else None
        self.input_check = None if self.params["rectify"] else RectificationCheck()
        self._input_warned = False
        self._pair_waited = False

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
        self.outputs = _Outputs(self, params=self.params)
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

    # ---- parameters at run time ---------------------------------------------------------------
    def _on_set_parameters(self, parameters):
        """Checks synchronously what is cheap to check and refuses with the reason; a model change
        that passes is built off the callback while the old model keeps serving (_switch_model)."""
        if self._own.active():  # values the node sets itself (a revert, adapt off)
            return SetParametersResult(successful=True)
        try:
            changed = _validated_changes(parameters)
        except ValueError as error:
            return SetParametersResult(successful=False, reason=str(error))
        candidate = {**self.params, **changed}
        model_change = any(candidate[name] != self.params[name] for name in MODEL_PARAMETERS if name in changed)
        try:
            check_consistency(candidate)
            if model_change:
                if self._model_switch_busy() or self.online.switching:
                    what = "a switch to adapted weights" if self.online.switching else "a model switch"
                    raise ValueError(f"{what} is still in progress; set the parameters again when it is done")
                check_model_parameters(candidate)
        except (ValueError, CheckpointError) as error:
            return SetParametersResult(successful=False, reason=_with_advice(str(error), changed))
        refused = self.online.accept_change(changed, candidate, model_switch_busy=self._model_switch_busy())
        if refused:
            return SetParametersResult(successful=False, reason=refused)
        previous = {name: self.params[name] for name in changed}
        self.params.update(changed)
        self._own.user_set(changed)
        if model_change:
            # Started once rclpy has stored the new values (post-set callback): a switch that fails
            # at once must not revert them before they are stored, or the store would undo the revert.
            self._pending_switch = (previous, dict(candidate))
        return SetParametersResult(successful=True)

    def _model_switch_busy(self) -> bool:
        """A model switch is accepted and not done yet (adaptation's switch says so itself)."""
        thread = self._switch_thread
        return self._pending_switch is not None or (thread is not None and thread.is_alive())

    def _after_set_parameters(self, parameters) -> None:
        if self._own.active():  # the node's own values: nothing was left pending by them
            return
        self.online.apply_change()
        if self._pending_switch is not None:
            self._switch_thread = threading.Thread(target=self._switch_model, args=self._pending_switch, daemon=True,
                                                   name="stereonet_model_switch")
            self._switch_thread.start()  # alive from here on: _model_switch_busy() stays true
            self._pending_switch = None

    def _switch_model(self, previous: dict[str, Any], candidate: dict[str, Any]) -> None:
        """Build the new predictor (and compile it for the camera's last size) while the old one
        serves; swap it in between two frames. If building fails, the old model stays and the
        parameters go back to their old values. Holds the switch lock for the whole switch."""
        with self._switching:
            self._build_and_serve(previous, candidate)

    def _build_and_serve(self, previous: dict[str, Any], candidate: dict[str, Any]) -> None:
        try:
            keep_adapted = (self.weights_source in ("adapt_output", "adapted online") and not candidate["weights"]
                            and not {"k", "refinement_levels", "weights"} & set(previous))
            predictor = predictor_from_params({**candidate, "weights": self.predictor.metadata["path"]}
                                              if keep_adapted else candidate)
            self._warm_up(predictor)
            self._serve(predictor, source=self.weights_source if keep_adapted
                        else "weights" if candidate["weights"] else "shipped")
            self.get_logger().info(f"switched model: {predictor.describe()}")
            self.get_logger().info(self.speed.start_message())
        except Exception as error:  # anything that stops the build leaves the old model in place
            self._error("model_switch", f"model switch to k={candidate['k']}, refinement_levels="
                        f"{candidate['refinement_levels']}, weights={candidate['weights']!r} failed, keeping "
                        f"{self.predictor.config.variant_name}: {type(error).__name__}: {error}")
            self._set_own_parameters(previous)

    def _warm_up(self, predictor: StereoPredictor) -> None:
        """Run (and so compile) a new predictor once at the camera's last size, before it serves."""
        if self._last_input is not None:
            shape, dtype, order = self._last_input
            predictor.predict(np.zeros(shape, dtype), np.zeros(shape, dtype), color_order=order)

    def _serve(self, predictor: StereoPredictor, *, source: str) -> None:
        """Swap a built predictor in: the inference thread takes it up with its next frame."""
        self.predictor, self.pipeline = predictor, StereoPipeline(predictor, guide=self.params["guide"],
                                                                  input_bit_depth=self.params["input_bit_depth"])
        self.speed = SpeedNote.of(predictor)
        self.weights_source = source

    def _set_own_parameters(self, values: dict[str, Any]) -> None:
        """Set parameters to values the node chose (a revert, adapt off): on the executor thread,
        not checked again, no switch started; a value the user set since this call wins."""
        self._own.set(values)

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
        self.health.record("pair")
        if self._mailbox.put((frame, time.monotonic())):
            self.stats.dropped_stale += 1  # the model is slower than the camera: keep the newest
            self.health.record("dropped")

    # ---- worker thread: prepare, infer, publish -------------------------------------------------
    def _work(self) -> None:
        while (taken := self._mailbox.take()) is not None:
            frame, queued_at = taken
            try:
                self._process(frame, queued_at)
            except Exception as error:  # never let one frame kill the worker
                if not self.context.ok():  # SIGINT/SIGTERM shut the context down mid-frame: a clean stop
                    return
                self._error(f"unexpected:{type(error).__name__}", f"frame {frame.stamp_ns} failed: {error!r}",
                            frame_failed=True)

    def _process(self, frame, queued_at: float) -> None:
        started = time.perf_counter()
        if self.predictor.device.type == "cpu":
            self.threads.use(held_by_adaptation=self.online.cores_held())
        pipeline = self.pipeline  # one model for the whole frame, even if a switch lands meanwhile
        prepared = self._prepare(pipeline, frame)
        if prepared is None:
            return
        wanted = self.outputs.wanted(prepared)
        self.outputs.publish_rectified(frame.left_image.header, prepared)
        if not any(wanted.values()):
            self.stats.skipped_no_subscriber += 1
            self.health.record("unwatched")
            self.online.offer(prepared)
            return
        decode_s = time.perf_counter() - started
        self._note_input(prepared)
        inferred = self._infer(pipeline, frame, prepared)
        if inferred is None:
            return
        prediction, inference_s = inferred
        outputs = pipeline.outputs(prepared, prediction, depth=wanted["depth"], points=wanted["points"],
                                   min_depth=self.params["min_depth"], max_depth=self.params["max_depth"],
                                   confidence_threshold=self.params["confidence_threshold"],
                                   input_scale=self.params["input_scale"])
        header = frame.left_image.header
        self.outputs.publish(header, frame, prepared, outputs, wanted)
        self.health.published(_stamp_age_s(self, header.stamp))
        self.stats.record(decode=decode_s, inference=inference_s, frame=time.perf_counter() - started,
                          pipeline=time.monotonic() - queued_at, latency=_stamp_age_s(self, header.stamp),
                          **({"matcher": pipeline.matcher_seconds} if pipeline.guide != "none" else {}))
        first_frames = self.speed.record(inference_s)
        if first_frames:
            self.get_logger().info(first_frames)
        self.online.offer(prepared)  # after publishing: the frame's latency is not the adaptation's

    def _prepare(self, pipeline: StereoPipeline, frame):
        """Decode and check the pair; None when it is skipped (the error names the topic)."""
        try:
            prepared = pipeline.prepare(frame, rectifier=self.rectifier, check=self.input_check)
        except FrameSkipped as skipped:
            topics = [self._image_topics[skipped.side]] if skipped.side else list(self._image_topics.values())
            self._error(skipped.kind, f"{', '.join(topics)}: {skipped}", frame_failed=True)
            return None
        self._warn_if_not_rectified()
        # Disparity is still published without usable calibration; the status says why depth is not.
        self.stats.depth_missing = prepared.calibration_error or ""
        if prepared.calibration_error:
            self._error("camera_info", f"{self._info_topics}: {prepared.calibration_error}")
        return prepared

    def _infer(self, pipeline: StereoPipeline, frame, prepared):
        """(prediction, seconds) for the prepared pair; None when it is skipped (counted, logged).
        The guide is the one set now: a run-time change takes effect on the next frame."""
        pipeline.guide = self.params["guide"]
        try:
            (prediction,), inference_s = pipeline.infer([prepared], input_scale=self.params["input_scale"])
        except ValueError as error:
            self._error("bad_input", f"frame at stamp {frame.stamp_ns} ns skipped: {error}", frame_failed=True)
            return None
        except RuntimeError as error:  # CUDA out of memory and friends: skip this frame, keep going
            self._error("inference", f"frame at stamp {frame.stamp_ns} ns skipped, inference failed: {error}",
                        frame_failed=True)
            _release_cuda_memory()
            return None
        return prediction, inference_s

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

    # ---- reporting ----------------------------------------------------------------------------
    def _error(self, kind: str, message: str, *, frame_failed: bool = False) -> None:
        """Count every error; log each kind at most once per ERROR_THROTTLE_S. frame_failed: the
        error cost its pair (the diagnostics count it)."""
        if frame_failed:
            self.health.failed(kind, message)
        if self.stats.count_error(kind, message, throttle_s=ERROR_THROTTLE_S):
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
                "adapt_output_refused": self.adapt_output_refused, "adaptation": self.adaptation_status(),
                "inference_threads": self.threads.in_use if self.predictor.device.type == "cpu" else None,
                **self._guide_status()}

    def _guide_status(self) -> dict[str, Any]:
        """~/status's guide, hint_aware (the served checkpoint's refinements take the hints) and
        matcher_ms_median (the frames of the status window that ran the matcher; 0 without the guide)."""
        guide = self.params["guide"]
        with self.stats.lock:
            times = list(self.stats.timings["matcher"]) if guide != "none" else []
        return {"guide": guide, "hint_aware": self.predictor.hint_aware,
                "matcher_ms_median": statistics.median(times) * 1e3 if times else 0.0}

    def _publish_diagnostics(self) -> None:
        qos = {side: self.inputs[side].describe() for side in ("left", "right")}
        frames = str(self.stats.frames)  # first: the matcher's times below hold those frames' at least
        guide = self._guide_status()
        report = self.health.report({"variant": self.predictor.config.variant_name,
                                     "device": str(self.predictor.device), "precision": self.predictor.precision,
                                     **self.speed.values(), "frames published": frames,
                                     "weights": f"{self.predictor.metadata.get('path', '')} ({self.weights_source})",
                                     "adaptation": self.online.summary(),
                                     "unmatched images": str(self.sync.unmatched_images),
                                     "guide": guide["guide"], "hint aware": str(guide["hint_aware"]).lower(),
                                     "matcher median ms": f"{guide['matcher_ms_median']:.1f}",
                                     **{f"input QoS {side}": text for side, text in qos.items()}}, input_qos=qos)
        self.pub_diagnostics.publish(_diagnostics_msg(report, name=f"stereonet_node: {self.get_fully_qualified_name()}",
                                                      hardware_id=str(self.predictor.device),
                                                      stamp=self.get_clock().now().to_msg()))

    def _report_status(self) -> None:
        status = self.status()
        self.pub_status.publish(String(data=json.dumps(status)))
        if status["frames"]:
            self.get_logger().info(_status_line(status), throttle_duration_sec=max(self.params["status_period"], 1.0))

    def stop(self) -> None:
        """Before destroy_node(): the inference thread, a model switch in flight and the adaptation
        (its worker and its switch) end, waited for."""
        self._mailbox.close()
        self._worker.join(timeout=10.0)
        if self._switch_thread is not None:
            self._switch_thread.join(timeout=SWITCH_JOIN_S)
        self.online.close()


def _declare_parameters(node: Node) -> dict[str, Any]:
    """Declare every parameter of the one table (pipeline/parameters.py) on ``node``; their values,
    checked. A start value (YAML, -p) written as an integer for a decimal is that number; any other
    type or range error is a ValueError naming the parameter, the value and the expected form."""
    given = _start_values(node)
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
        try:
            value = node.declare_parameter(spec.name, spec.default, descriptor).value
        except ParameterException:  # rclpy's type or range refusal: said in the table's own terms
            raise ValueError(f"parameter '{spec.name}' = {given.get(spec.name)!r} is invalid: expected "
                             f"{spec.expected_form}") from None
        values[spec.name] = spec.validate(value)
    check_consistency(values)
    return values


def _start_values(node: Node) -> dict[str, Any]:
    """The values given at start (parameter files, -p, parameter_overrides) by name, with an
    integer given for a decimal parameter turned into that float where declare_parameter reads it.

    rclpy keeps them in Node._parameter_overrides and has no public way to read or adjust them
    before declaring; declaring a DOUBLE with an INTEGER start value raises
    InvalidParameterTypeException, and `input_scale: 1` is how people write YAML."""
    overrides = node._parameter_overrides
    for spec in PARAMETERS:
        given = overrides.get(spec.name)
        if given is not None and type(spec.coerce(given.value)) is not type(given.value):
            overrides[spec.name] = Parameter(spec.name, value=spec.coerce(given.value))
    return {name: parameter.value for name, parameter in overrides.items()}


def _decimals_as_floats(parameters: list[Parameter]) -> list[Parameter]:
    """The pre-set callback: `ros2 param set /node input_scale 1` sends an INTEGER, which
    rclpy would refuse for a DOUBLE parameter before any callback sees it; set that number."""
    return [Parameter(p.name, value=SPECS[p.name].coerce(p.value)) if p.name in SPECS
            and p.type_ == Parameter.Type.INTEGER else p for p in parameters]


VARIANT_PARAMETERS = ("k", "refinement_levels", "weights")


def _with_advice(reason: str, changed: dict[str, Any]) -> str:
    """A refused model change that set part of a variant (k, refinement_levels, weights) says how
    to set it whole: ros2 param set and rqt send one parameter a request."""
    if not set(VARIANT_PARAMETERS) & set(changed) or set(VARIANT_PARAMETERS) <= set(changed):
        return reason
    return (f"{reason}. To change a variant and its weights, set {', '.join(VARIANT_PARAMETERS)} in one request: "
            "`ros2 param load <node> <file.yaml>` with all three (this node applies the model parameters of "
            "one request together), or the node's set_parameters_atomically service")


class _GroupingParameterService(ParameterService):
    """rclpy's parameter services, except that the model parameters of one set_parameters request
    are set together (one check, one switch), the others one at a time as rclpy does.

    `ros2 param load` sends a file's values in one set_parameters request, which rclpy applies one
    parameter at a time: k, refinement_levels and weights would each meet the other two's old
    values and be refused. Each parameter's result is the one of what it was set with."""

    def _set_parameters_callback(self, request, response):
        node = self._get_node()
        parameters = [Parameter.from_parameter_msg(message) for message in request.parameters]
        model = [parameter for parameter in parameters if parameter.name in MODEL_PARAMETERS]
        together = _set_atomically(node, model) if len(model) > 1 else None
        for parameter in parameters:
            grouped = together is not None and parameter.name in MODEL_PARAMETERS
            response.results.append(together if grouped else _set_atomically(node, [parameter]))
        return response


def _set_atomically(node: Node, parameters: list[Parameter]) -> SetParametersResult:
    try:
        return node.set_parameters_atomically(parameters)
    except ParameterNotDeclaredException as error:  # as rclpy's own service answers
        return SetParametersResult(successful=False, reason=str(error))


class _OwnParameters:
    """Parameter values the node decides itself (a failed switch's revert, adaptation off), set on
    the executor thread (a guard condition wakes it) whichever thread decided them; a value the
    user set after the decision wins over it (counted per name)."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self._lock = threading.Lock()
        self._user_sets: dict[str, int] = {}  # name -> times the user set it
        self._pending: list[tuple[dict[str, Any], dict[str, int]]] = []
        self._local = threading.local()  # .active: this thread is setting the node's own values
        self._guard = node.create_guard_condition(self.apply_pending)

    def active(self) -> bool:
        return getattr(self._local, "active", False)

    def user_set(self, changed: dict[str, Any]) -> None:
        with self._lock:
            for name in changed:
                self._user_sets[name] = self._user_sets.get(name, 0) + 1

    def set(self, values: dict[str, Any]) -> None:
        """Any thread: ``values`` are set on the executor thread soon."""
        with self._lock:
            self._pending.append((dict(values), {name: self._user_sets.get(name, 0) for name in values}))
        self._guard.trigger()

    def apply_pending(self) -> None:
        """The guard condition's callback, on the executor thread (or in the node's constructor)."""
        with self._lock:
            pending, self._pending = self._pending, []
            values = {name: value for batch, seen in pending for name, value in batch.items()
                      if self._user_sets.get(name, 0) == seen[name]}
        if not values:
            return
        self._node.params.update(values)
        self._local.active = True
        try:
            self._node.set_parameters([Parameter(name, value=value) for name, value in values.items()])
        finally:
            self._local.active = False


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


def _validated_changes(parameters) -> dict[str, Any]:
    """Name -> checked value for the node's parameters among ``parameters``; ValueError names the
    first one refused (a value out of its choices, or one fixed for the node's life)."""
    changed = {}
    for parameter in parameters:
        spec = SPECS.get(parameter.name)
        if spec is None:
            continue
        if not spec.runtime_changeable:
            # Device, sync, QoS and transport are fixed for the node's life (they shape its topics
            # and threads): restart the node to change them.
            raise ValueError(
                f"'{parameter.name}' cannot be changed at run time; restart the node with the new value "
                f"(runtime-changeable: {', '.join(s.name for s in PARAMETERS if s.runtime_changeable)})")
        changed[parameter.name] = spec.validate(parameter.value)
    return changed


def _status_line(status: dict[str, Any]) -> str:
    """The status timer's log line."""
    guide = status.get("guide", "none")
    guided = f", guide {guide} (matcher {status.get('matcher_ms_median', 0.0):.0f} ms)" if guide != "none" else ""
    return (f"{status['fps']:.1f} fps, median: decode+checks {status['decode_ms_median']:.0f} ms, inference "
            f"{status['inference_ms_median']:.0f} ms{guided}, frame {status['frame_ms_median']:.0f} ms, "
            f"pair-to-publish {status['pipeline_ms_median']:.0f} ms, stamp-to-publish "
            f"{status['latency_ms_median']:.0f} ms; dropped {status['dropped_stale']} stale / "
            f"{status['unmatched_images']} unmatched, errors {status['errors'] or 'none'}")


def _diagnostics_msg(report, *, name: str, hardware_id: str, stamp) -> DiagnosticArray:
    status = DiagnosticStatus(level=bytes([report.level]), message=report.message, name=name, hardware_id=hardware_id,
                              values=[KeyValue(key=key, value=value) for key, value in report.values.items()])
    array_msg = DiagnosticArray(status=[status])
    array_msg.header.stamp = stamp
    return array_msg


class _Mailbox:
    """One slot between the executor thread (put) and the inference thread (take): a new pair
    replaces the one waiting, so a camera faster than the model costs dropped frames, never a
    growing queue or growing latency."""

    def __init__(self) -> None:
        self._ready = threading.Condition()
        self._item = None
        self._open = True

    def put(self, item) -> bool:
        """Leave ``item`` for the taker; True when it replaced one not taken yet."""
        with self._ready:
            replaced = self._item is not None
            self._item = item
            self._ready.notify()
        return replaced

    def take(self):
        """The item left, once there is one; None once closed."""
        with self._ready:
            while self._item is None and self._open:
                self._ready.wait(timeout=0.5)
            if not self._open:
                return None
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake the taker: take() returns None from now on."""
        with self._ready:
            self._open = False
            self._ready.notify_all()


class _Outputs:
    """The output publishers and what one frame publishes on them. Reliable: a reliable publisher
    serves reliable and best-effort subscribers."""

    def __init__(self, node: Node, *, params: dict[str, Any]) -> None:
        self._params = params  # the node's, read per frame: publish_* and depth_encoding change at run time
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=params["qos_depth"],
                         reliability=ReliabilityPolicy.RELIABLE)
        self.disparity = node.create_publisher(DisparityImage, "disparity", qos)
        self.depth = node.create_publisher(Image, "depth/image", qos)
        self.depth_info = node.create_publisher(CameraInfo, "depth/camera_info", qos)
        self.confidence = node.create_publisher(Image, "confidence", qos)
        self.points = node.create_publisher(PointCloud2, "points2", qos)
        # With rectify, the rectified views for viewers to overlay (image_proc's names).
        self.rectified = ({side: node.create_publisher(Image, f"{side}/image_rect", qos)
                           for side in ("left", "right")} if params["rectify"] else {})

    def wanted(self, prepared) -> dict[str, bool]:
        """Which outputs to compute: switched on, and somebody subscribes (depth and points also
        need usable calibration)."""
        p, calibrated = self._params, prepared.geometry is not None
        return {
            "disparity": p["publish_disparity"] and self.disparity.get_subscription_count() > 0,
            "depth": (p["publish_depth"] and calibrated
                      and (self.depth.get_subscription_count() > 0 or self.depth_info.get_subscription_count() > 0)),
            "confidence": p["publish_confidence"] and self.confidence.get_subscription_count() > 0,
            "points": p["publish_points"] and calibrated and self.points.get_subscription_count() > 0,
        }

    def publish_rectified(self, header, prepared) -> None:
        if not (self.rectified and self._params["publish_rectified"]):
            return
        for side, view in (("left", prepared.left), ("right", prepared.right)):
            if self.rectified[side].get_subscription_count():
                fields = image_fields(view, prepared.color_order)
                self.rectified[side].publish(_image_from_fields(header, fields))

    def publish(self, header, frame, prepared, outputs, wanted: dict[str, bool]) -> None:
        if wanted["disparity"]:
            self.disparity.publish(_disparity_msg(header, outputs.disparity))
        if wanted["depth"]:
            self.depth.publish(_image_from_fields(header, depth_image_fields(outputs.depth,
                                                                             self._params["depth_encoding"])))
            info = _copy_camera_info(frame.left_info)
            if prepared.rectified_infos is not None:  # rectified here: the depth is in P's frame, undistorted
                rectified = prepared.rectified_infos[0]
                info.d, info.k, info.r = [], list(rectified.k), list(rectified.r)
            info.header = header
            self.depth_info.publish(info)
        if wanted["confidence"]:
            self.confidence.publish(_image_msg(header, outputs.confidence))
        if wanted["points"] and outputs.points is not None:
            self.points.publish(_points_msg(header, outputs.points))


# What each timer measures (node status keys are <name>_ms_median):
TIMINGS = {
    "decode": "image conversion and the size, encoding and CameraInfo checks",
    "inference": "the network alone (normalisation, padding, forward pass, copy back); with the guide, "
                 "waiting for the matcher too",
    "matcher": "the guide's classical matcher (SGBM + left-right check), frames that ran it only: beside the "
               "network (an unguided checkpoint) or before its refinements (a hint-aware one)",
    "frame": "the worker's whole frame: decode, inference, outputs and publishing",
    "pipeline": "pair complete -> published, waiting in the mailbox included",
    "latency": "camera stamp -> published (meaningful when camera and node clocks agree)",
}


class _InferenceThreads:
    """inference_threads: when set, the threads inference runs on; 0: every core, less those the
    online adaptation's worker holds while it runs (every core again once it ends or stops)."""

    def __init__(self, params: dict[str, Any], *, logger) -> None:
        self._params, self._logger = params, logger
        self.cores = torch.get_num_threads()  # torch's default before any change: one per core
        if params["inference_threads"]:
            torch.set_num_threads(params["inference_threads"])
        self.in_use = params["inference_threads"] or self.cores  # what the last frame ran on

    def wanted(self, held_by_adaptation: int) -> int:
        return self._params["inference_threads"] or max(1, self.cores - held_by_adaptation)

    def use(self, *, held_by_adaptation: int) -> None:
        """On the inference thread, between frames: torch's thread count is the calling thread's."""
        wanted = self.in_use = self.wanted(held_by_adaptation)
        if torch.get_num_threads() != wanted:
            torch.set_num_threads(wanted)
            left = self.cores - wanted if not self._params["inference_threads"] else 0
            self._logger.info(f"inference on {wanted} of {self.cores} CPU thread(s)"
                              + (f" ({left} left to the adaptation worker)" if left > 0 else ""))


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
        self._logged_at: dict[str, float] = {}  # kind -> when it was last logged (throttle)
        self.received = {"left": 0, "right": 0}
        self.timings = {name: deque(maxlen=window) for name in TIMINGS}
        self.done_at: deque = deque(maxlen=window)

    def count_error(self, kind: str, message: str, *, throttle_s: float) -> bool:
        """Count an error of ``kind`` (any thread); True when it is to be logged: the first of its
        kind in ``throttle_s`` seconds."""
        now = time.monotonic()
        with self.lock:
            self.errors[kind] = self.errors.get(kind, 0) + 1
            self.last_errors[kind] = message
            if now - self._logged_at.get(kind, -math.inf) < throttle_s:
                return False
            self._logged_at[kind] = now
            return True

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
