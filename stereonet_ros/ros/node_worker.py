"""The node's inference thread: each pair taken from the mailbox is prepared (decoded, checked),
inferred (the network, with the guide) and published, then offered to the online adaptation.

Within a frame the guide's matcher already runs on its own thread beside the network (core/guide.py).
On a CUDA device frames also pipeline (issue 49): a second thread takes each pair, prepares it and
starts its matcher, and hands it to the inference thread through a one-slot handoff (newest wins,
as the mailbox), so while the GPU runs frame N the CPU decodes and matches frame N+1 (which a
hint-aware network must wait for), and the frame rate is set by the slower stage, not their sum.
A frame's latency is then up to one frame more. On a CPU the stages would share the same cores:
frames stay serial there.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import torch

from stereonet_ros.pipeline.frame import FrameSkipped, PreparedFrame, StereoPipeline
from stereonet_ros.pipeline.messages import stamp_to_ns
from stereonet_ros.pipeline.serving import Mailbox

ERROR_THROTTLE_S = 2.0  # s: each kind of error is logged at most once this often (the node's too)


@dataclasses.dataclass
class Begun:
    """A frame prepared for inference. started: perf_counter() when taken; decode_s: its prepare
    time; wanted: the outputs someone subscribes to; matched: its matcher jobs when started early."""

    frame: object
    queued_at: float
    started: float
    pipeline: StereoPipeline
    prepared: PreparedFrame
    wanted: dict
    decode_s: float
    matched: list | None = None


class InferenceWorker:
    """The inference thread of a StereoNetNode (ros/node.py), started at once, and with
    ``pipelined`` the preparing thread before it (module docstring); join() after the node's
    mailbox is closed."""

    def __init__(self, node, *, pipelined: bool) -> None:
        self.node, self.pipelined = node, pipelined
        self._input_warned = False
        self._handoff = Mailbox() if pipelined else None
        self._threads = [threading.Thread(target=self._serve, name="stereonet_inference", daemon=True)]
        if pipelined:
            self._threads.append(threading.Thread(target=self._prepare_ahead, name="stereonet_prepare", daemon=True))
        for thread in self._threads:
            thread.start()

    def join(self, timeout: float) -> None:
        for thread in reversed(self._threads):  # the preparing thread closes the handoff as it ends
            thread.join(timeout=timeout)

    def _serve(self) -> None:
        """The inference thread: each frame's network and outputs (serially: its preparation too)."""
        source = self._handoff if self.pipelined else self.node.mailbox
        while (taken := source.take()) is not None:
            begun = taken if self.pipelined else self._safely(taken[0], self._begin, *taken)
            if begun is not None:
                self._safely(begun.frame, self._finish, begun)
            if not self.node.context.ok():  # SIGINT/SIGTERM shut the context down mid-frame: a clean stop
                return

    def _prepare_ahead(self) -> None:
        """The preparing thread (pipelined): each pair prepared, its matcher started, handed on."""
        try:
            while (taken := self.node.mailbox.take()) is not None and self.node.context.ok():
                begun = self._safely(taken[0], self._begin, *taken, match=True)
                replaced = self._handoff.replace(begun) if begun is not None else None
                if replaced is not None:  # a newer frame replaced the prepared one: its matcher is not wanted
                    self.node.stats.dropped_stale += 1
                    for job in replaced.matched or ():
                        job.cancel()
        finally:
            self._handoff.close()

    def _safely(self, frame, work, *args, **kwargs):
        """work(*args, **kwargs), or None when it raised: never let one frame kill the thread."""
        try:
            return work(*args, **kwargs)
        except Exception as error:
            if self.node.context.ok():  # else a shutdown mid-frame: nothing to report
                self.node._error(f"unexpected:{type(error).__name__}", f"frame {frame.stamp_ns} failed: {error!r}",
                                 frame_failed=True)
            return None

    def _begin(self, frame, queued_at: float, *, match: bool = False) -> Begun | None:
        """Prepare a taken pair (and with ``match`` start its matcher); None when it is skipped or
        nobody listens (counted)."""
        node = self.node
        started = time.perf_counter()
        if node.predictor.device.type == "cpu":
            node.threads.use(held_by_adaptation=node.online.cores_held())
        pipeline = node.pipeline  # one model for the whole frame, even if a switch lands meanwhile
        prepared = self._prepare(pipeline, frame)
        if prepared is None:
            return None
        wanted = node.outputs.wanted(prepared)
        node.outputs.publish_rectified(frame.left_image.header, prepared)
        if not any(wanted.values()):
            node.stats.skipped_no_subscriber += 1
            node.health.record("unwatched")
            node.online.offer(prepared)
            return None
        decode_s = time.perf_counter() - started
        self._note_input(prepared)
        matched = None
        if match:
            self._guide_as_set(pipeline)
            matched = pipeline.match([prepared], input_scale=node.params["input_scale"])
        return Begun(frame, queued_at, started, pipeline, prepared, wanted, decode_s, matched)

    def _finish(self, begun: Begun) -> None:
        """Infer, publish and report a prepared frame."""
        node, prepared, pipeline, params = self.node, begun.prepared, begun.pipeline, self.node.params
        inferred = self._infer(pipeline, begun.frame, prepared, matched=begun.matched)
        if inferred is None:
            return
        prediction, inference_s = inferred
        outputs = pipeline.outputs(prepared, prediction, depth=begun.wanted["depth"], points=begun.wanted["points"],
                                   min_depth=params["min_depth"], max_depth=params["max_depth"],
                                   confidence_threshold=params["confidence_threshold"],
                                   input_scale=params["input_scale"])
        header = begun.frame.left_image.header
        node.outputs.publish(header, prepared, outputs, begun.wanted)
        node.health.published(_stamp_age_s(node, header.stamp))
        node.stats.record(decode=begun.decode_s, inference=inference_s, frame=time.perf_counter() - begun.started,
                          pipeline=time.monotonic() - begun.queued_at, latency=_stamp_age_s(node, header.stamp),
                          **({"matcher": pipeline.matcher_seconds} if pipeline.guide != "none" else {}))
        first_frames = node.speed.record(inference_s)
        if first_frames:
            node.get_logger().info(first_frames)
        node.online.offer(prepared)  # after publishing: the frame's latency is not the adaptation's

    def _prepare(self, pipeline: StereoPipeline, frame):
        """Decode and check the pair; None when it is skipped (the error names the topic)."""
        node = self.node
        try:
            prepared = pipeline.prepare(frame, rectifier=node.rectifier, check=node.input_check)
        except FrameSkipped as skipped:
            topics = [node.input.image_topics[skipped.side]] if skipped.side else list(node.input.image_topics.values())
            node._error(skipped.kind, f"{', '.join(topics)}: {skipped}", frame_failed=True)
            return None
        self._warn_if_not_rectified()
        # Disparity is still published without usable calibration; the status says why depth is not.
        node.stats.depth_missing = prepared.calibration_error or ""
        if prepared.calibration_error:
            node._error("camera_info", f"{node.input.info_topics}: {prepared.calibration_error}")
        return prepared

    def _infer(self, pipeline: StereoPipeline, frame, prepared, *, matched: list | None = None):
        """(prediction, seconds) for the prepared pair; None when it is skipped (counted, logged).
        The guide is the one set now: a run-time change takes effect on the next frame. A failed
        matcher leaves the frame to the network alone, counted and warned about once a period."""
        node = self.node
        self._guide_as_set(pipeline)
        failures = pipeline.matcher_failures
        try:
            (prediction,), inference_s = pipeline.infer([prepared], input_scale=node.params["input_scale"],
                                                        matched=matched)
        except ValueError as error:
            node._error("bad_input", f"frame at stamp {frame.stamp_ns} ns skipped: {error}", frame_failed=True)
            return None
        except RuntimeError as error:  # CUDA out of memory and friends: skip this frame, keep going
            node._error("inference", f"frame at stamp {frame.stamp_ns} ns skipped, inference failed: {error}",
                        frame_failed=True)
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            return None
        if pipeline.matcher_failures > failures:  # the frame was served, by the network alone
            node.stats.matcher_failures += 1
            message = (f"frame at stamp {frame.stamp_ns} ns: the guide's matcher failed "
                       f"({pipeline.last_matcher_failure}); served the network's answer alone")
            if node.stats.count_error("matcher", message, throttle_s=ERROR_THROTTLE_S):
                node.get_logger().warning(message)
        return prediction, inference_s

    def _guide_as_set(self, pipeline: StereoPipeline) -> None:
        """The guide and matcher scale set now: a run-time change takes effect on the next frame."""
        pipeline.guide, pipeline.matcher_scale = self.node.params["guide"], self.node.params["matcher_scale"]

    def _warn_if_not_rectified(self) -> None:
        """Once: the images called rectified do not look rectified (pipeline/rectify.py's check)."""
        node = self.node
        if self._input_warned or node.input_check is None or not node.input_check.not_rectified:
            return
        self._input_warned = True
        message = node.input_check.message(f"If {node.input.image_topics['left']} carries raw camera images, start "
                                           "the node with rectify: true (it subscribes to left/image_raw and "
                                           "right/image_raw and rectifies them with their camera_info).")
        node.stats.input_warning = message
        node.health.warn("input_not_rectified", message)
        node.get_logger().warning(message)

    def _note_input(self, prepared) -> None:
        """Remember the input's size (a new model compiles for it: node._last_input) and say when
        it changes: the network is served at the new size (compiled anew where compiled), without
        a restart."""
        node = self.node
        current = (prepared.left.shape, prepared.left.dtype, prepared.color_order)
        if node._last_input is not None and current[0][:2] != node._last_input[0][:2]:
            (old_h, old_w), (new_h, new_w) = node._last_input[0][:2], current[0][:2]
            node.stats.size_changes += 1
            node.get_logger().info(f"input size changed from {old_w}x{old_h} to {new_w}x{new_h}"
                                   + (" (compiling for it; this frame waits)" if node.params["compile"] else ""))
        node.stats.input_size = f"{current[0][1]}x{current[0][0]}"
        node._last_input = current


def _stamp_age_s(node, stamp) -> float:
    """Camera stamp to now, on the node's clock (sim time aware)."""
    return (node.get_clock().now().nanoseconds - stamp_to_ns(stamp)) * 1e-9
