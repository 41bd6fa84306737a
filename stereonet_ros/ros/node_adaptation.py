"""The node's side of online adaptation (`adapt: true`): start and stop the worker as the
parameters say, offer it frames, switch to the weights it hands back, report its state.

The learning runs in adaptation/worker.py's spawned worker (AdaptationSupervisor). The node holds
one NodeAdaptation and gives it narrow callables: what is served, how to serve another
predictor, how to warm one up, how to set its own parameters. No rclpy here: the node passes
its logger in.

Threads: parameter changes come on the caller's thread, poll() on the executor thread, offer()
on the inference thread; the switch to handed-back weights is decided on the executor thread and
runs on a thread of its own, which holds the node's model-switch lock from its start to its end,
so one switch (the model's or adaptation's) runs at a time. A stop bumps a generation under a
lock the switch's last steps share: a switch in flight lands before the stop or not at all. The
node's parameters are set through set_own_parameters, which sets them on the executor thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from stereonet_ros.adaptation.loop import TEACHER_DESCRIPTION
from stereonet_ros.adaptation.worker import AdaptationSupervisor, HandedBack, WorkerSettings
from stereonet_ros.core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.parameters import (
    MODEL_PARAMETERS,
    STOPS_ADAPTATION,
    adapt_output_path,
    predictor_from_params,
    unwritable_reason,
)

ADAPT_OFFER_PERIOD_S = 0.5  # at most two frames a second are considered for the adaptation's reservoir
THREAD_JOIN_S = 120.0  # at shutdown, a switch in flight may be compiling: wait for it, within reason


def adapted_predictor(params: dict[str, Any], *, node_name: str, logger) -> tuple[StereoPredictor | None, str]:
    """(the predictor of adapt_output, "") when that file exists and holds the variant asked for;
    (None, why it was refused) or (None, "") when there is none: the shipped weights serve."""
    path = adapt_output_path(params, node_name)
    if not path.is_file():
        return None, ""
    try:
        predictor = predictor_from_params({**params, "weights": str(path)})
    except (CheckpointError, ValueError) as error:
        refused = f"adapt_output {path} refused: {error}; serving the shipped weights"
        logger.error(refused)
        return None, refused
    adaptation = predictor.metadata.get("adaptation") or {}
    after = (adaptation.get("after") or {}).get("teacher_epe_px")
    logger.info(f"starting from this camera's adapted weights, adapt_output {path}"
                + (f" (held-back EPE vs teacher {after:.2f} px)" if isinstance(after, float) else ""))
    return predictor, ""


class NodeAdaptation:
    """Held by the node: the supervisor (None while off), the handed-back weights waiting for
    their switch, the switch itself and ~/status's adaptation block.

    params: the node's parameter dict (read, shared); served(): the predictor serving now;
    serve(predictor, source=...): swap it in between frames; warm_up(predictor): run it once at
    the camera's size; set_own_parameters(values): the node's own values, unchecked (set on the
    executor thread; a newer user value wins); switch_lock: the node's model-switch lock, held by
    the thread that switches; model_switch_busy(): a model switch is accepted and not done;
    health: the node's HealthMonitor; report_error(kind, message): counted and throttled."""

    def __init__(self, *, params: dict[str, Any], node_name: str, logger, health,
                 report_error: Callable[[str, str], None], served: Callable[[], StereoPredictor],
                 serve: Callable[..., None], warm_up: Callable[[StereoPredictor], None],
                 set_own_parameters: Callable[[dict[str, Any]], None], switch_lock: threading.Lock,
                 model_switch_busy: Callable[[], bool]) -> None:
        self._params, self._node_name, self._logger, self._health = params, node_name, logger, health
        self._report_error, self._served, self._serve, self._warm_up = report_error, served, serve, warm_up
        self._set_own_parameters, self._switch_lock = set_own_parameters, switch_lock
        self._model_switch_busy = model_switch_busy
        self._threads: list[threading.Thread] = []  # switches and stops in flight, joined by close()
        self.supervisor: AdaptationSupervisor | None = None
        self.output = adapt_output_path(params, node_name)
        self.error = ""  # why adaptation is off against the parameter's wish, for the status
        self._planned = ""  # decided in the parameter check, done once rclpy has stored the values
        self._pending: HandedBack | None = None  # handed back, not switched in yet
        self._generation, self._started_from = 0, ""
        self._switched_at, self._switches, self._last_switch = -math.inf, 0, None
        self._last_offer = -math.inf
        self._lock = threading.Lock()  # generation, write and swap against a stop
        self.switching = False  # a switch to adapted weights holds the model-switch lock
        self._ended: dict[str, Any] | None = None  # how the last run ended by itself (converged, budget)

    # ---- parameters ---------------------------------------------------------------------------
    def begin(self) -> None:
        """adapt: true at start: on, or off with an ERROR (diagnostics, log) naming the reason."""
        reason = unwritable_reason(self.output)
        if not reason:
            self._start()
            return
        self.error = f"adapt refused at start: {reason} (adapt_output); adaptation stays off"
        self._logger.error(self.error)
        self._health.error("adaptation_output", self.error)
        self._set_own_parameters({"adapt": False})

    def accept_change(self, changed: dict[str, Any], candidate: dict[str, Any], *, model_switch_busy: bool) -> str:
        """Adaptation's part of a parameter change, checked last (nothing refuses after it): why
        it is refused, or "" having noted what apply_change() does once the values are stored
        and passed a new input_scale on to the reservoir."""
        change = self._change(changed, candidate, model_switch_busy=model_switch_busy)
        if change.startswith("refused: "):
            return change.removeprefix("refused: ")
        self._planned = change
        if self.supervisor is not None and "input_scale" in changed:
            self.supervisor.input_scale = changed["input_scale"]
        return ""

    def _change(self, changed: dict[str, Any], candidate: dict[str, Any], *, model_switch_busy: bool) -> str:
        """What a change does to adaptation: "" nothing, "start", "stop: <why>", or "refused: <why>"
        (adapt asked for where adapt_output cannot be written, or while a model switch runs)."""
        params = self._params
        stopping = [name for name in STOPS_ADAPTATION if name in changed and changed[name] != params[name]]
        was_on, wanted = params["adapt"], candidate["adapt"]
        if was_on and not wanted:
            return "stop: adapt set to false"
        if was_on and stopping:
            return f"stop: {', '.join(stopping)} changed (adapted weights belong to a variant and its weights)"
        if wanted and not was_on:
            if any(candidate[name] != params[name] for name in MODEL_PARAMETERS):
                return "refused: set adapt on its own, once the model change is done"
            if model_switch_busy:
                return "refused: a model switch is in progress; set adapt again when it is done"
            reason = unwritable_reason(adapt_output_path(candidate, self._node_name))
            return f"refused: adapt cannot be switched on: {reason} (adapt_output)" if reason else "start"
        return ""

    def apply_change(self) -> None:
        """Post-set: start or stop as accept_change() decided; where adaptation ended up off while
        the parameter says on (stopped by another change, failed to start), set it to false."""
        change, self._planned = self._planned, ""
        try:
            if change == "start":
                self._start()
            elif change.startswith("stop: "):
                self._stop(change.removeprefix("stop: "))
        except Exception as error:  # e.g. the worker process cannot be spawned: adapt stays off, said why
            self.error = f"adaptation failed to start or stop: {type(error).__name__}: {error}"
            self._report_error("adaptation", self.error)
            self.supervisor = None
        if change and self._params["adapt"] and self.supervisor is None:
            # stopped by another change, or failed to start: the parameter says so too
            self._set_own_parameters({"adapt": False})

    # ---- the worker ---------------------------------------------------------------------------
    def _start(self) -> None:
        p = self._params
        self.output = adapt_output_path(p, self._node_name)
        self._started_from = self._served().metadata.get("path", "")
        deadline = time.time() + 60.0 * p["adapt_minutes"] if p["adapt_minutes"] else 0.0  # a fresh budget

        def worker_settings() -> WorkerSettings:  # a restarted worker starts from what is served then
            served = self._served()
            return WorkerSettings(weights=served.metadata["path"], max_disparity=served.config.max_disparity,
                                  device=str(served.device), precision=p["adapt_precision"],
                                  threads=p["adapt_threads"], evaluate_every=p["adapt_evaluate_every"],
                                  batch_size=p["adapt_batch_size"], patience=p["adapt_patience"], deadline=deadline)
        self.supervisor = AdaptationSupervisor(worker_settings, capacity=p["adapt_frames"],
                                               input_scale=p["input_scale"])
        self.supervisor.start()
        self._health.clear("adaptation")
        self._health.clear("adaptation_output")
        self.error, self._ended = "", None
        budget = f"{p['adapt_minutes']:g} min" if p["adapt_minutes"] else "until adapt is set to false"
        self._logger.info(f"adaptation on: collecting up to {p['adapt_frames']} frames, worker pid "
                          f"{self.supervisor.pid} ({p['adapt_threads']} thread(s), precision "
                          f"{p['adapt_precision']}, budget {budget}, ends after {p['adapt_patience']} evaluations "
                          f"without a gain); adapted weights go to {self.output}")

    def cores_held(self) -> int:
        """CPU threads the worker holds now, which inference leaves it when inference_threads is 0
        (none on CUDA, where the worker shares the GPU, and none once it has ended)."""
        supervisor = self.supervisor
        if supervisor is None or not supervisor.running or self._served().device.type != "cpu":
            return 0
        return self._params["adapt_threads"]

    def _stop(self, why: str) -> None:
        """Stop the worker (off the caller's thread: it may take a step's time) and drop what it
        offered; the weights being served stay."""
        supervisor = self._detach()
        self._drop_pending()
        self._health.clear("adaptation")
        if supervisor is not None:
            self._run(supervisor.stop, "stereonet_adapt_stop")
            self._logger.info(f"adaptation off ({why}); serving {self._served().metadata.get('path')}")

    def close(self) -> None:
        """The node stops: the worker ends (waited for) and its hand-off files go; a switch or a
        stop in flight is waited for."""
        supervisor = self._detach()
        if supervisor is not None:
            supervisor.stop()
        for thread in self._threads:
            thread.join(timeout=THREAD_JOIN_S)

    def _run(self, target: Callable[..., None], name: str, *args: Any) -> None:
        """``target`` on a thread of its own, remembered for close() (the ended ones forgotten)."""
        self._threads = [thread for thread in self._threads if thread.is_alive()]
        thread = threading.Thread(target=target, args=args, daemon=True, name=name)
        self._threads.append(thread)
        thread.start()

    def _detach(self) -> AdaptationSupervisor | None:
        """Take the supervisor away; a switch in flight lands before this or not at all."""
        with self._lock:
            supervisor, self.supervisor = self.supervisor, None
            self._generation += 1
        return supervisor

    def offer(self, prepared) -> None:
        """Inference thread, after publishing: while adapting, at most one frame per
        ADAPT_OFFER_PERIOD_S is considered for the reservoir (a thumbnail; the frame is resized
        and copied only when kept)."""
        supervisor = self.supervisor
        now = time.monotonic()
        if supervisor is None or now - self._last_offer < ADAPT_OFFER_PERIOD_S:
            return
        self._last_offer = now
        try:
            supervisor.offer(prepared.left, prepared.right, color_order=prepared.color_order)
        except Exception as error:  # adaptation must never cost a frame
            self._report_error("adaptation", f"a frame could not be kept for adaptation: "
                                             f"{type(error).__name__}: {error}")

    def poll(self) -> None:
        """Executor timer: the worker's news; a switch to better weights when one is due; the end
        of a worker that stopped by itself (its last weights switched in first)."""
        supervisor = self.supervisor
        if supervisor is None:
            return
        handed, died = supervisor.poll()
        if died:
            # The new worker starts from the weights being served: what the dead one offered and was
            # not switched in yet is judged against those, not against its own offer, so it goes.
            self._drop_pending()
            if supervisor.running:
                self._logger.warning(f"{died}; serving on with the last good weights")
                self._health.warn("adaptation", f"{died}; serving on with the last good weights")
            else:  # no restarts left: adaptation has failed, which is an error, not a passing state
                self._logger.error(f"{died}; serving on with the last good weights")
                self._health.error("adaptation", f"{died}; serving on with the last good weights")
        elif supervisor.running and supervisor.status()["state"] == "adapting":
            self._health.clear("adaptation")
        if handed:  # each is better than the one before on the held-back frames: the newest wins
            for superseded in handed[:-1]:
                superseded.path.unlink(missing_ok=True)
            self._drop_pending()
            self._pending = handed[-1]
        ended = supervisor.finished is not None and not supervisor.running
        due = ended or time.monotonic() - self._switched_at >= self._params["adapt_switch_period"]
        if self._pending is not None and due and not self.switching and not self._model_switch_busy():
            pending, self._pending = self._pending, None
            self.switching = True  # before the thread starts: a model change is refused from here on
            self._logger.info(f"switching to adapted weights from step {pending.report['steps']} (building the "
                              "predictor while the current one serves)")
            self._run(self._switch, "stereonet_adapt_switch", pending, self._generation)
        elif ended and self._pending is None and not self.switching:
            self._end(supervisor)

    def _end(self, supervisor: AdaptationSupervisor) -> None:
        """The worker ended by itself (converged, or its budget spent): adaptation goes off, the
        served weights stay, the status keeps how it ended, and adapt goes back to false (setting
        it again starts afresh from what is served, with a fresh budget)."""
        state, why = supervisor.finished
        status = supervisor.status()
        self._ended = {"state": state, "why": why, "steps": status.get("steps"),
                       "served_teacher_epe_px": status.get("served_teacher_epe_px"),
                       "start_teacher_epe_px": status.get("start_teacher_epe_px"),
                       "at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self._detach()
        self._run(supervisor.stop, "stereonet_adapt_stop")
        self._logger.info(f"adaptation finished ({state}: {why}); serving {self._served().metadata.get('path')}")
        self._set_own_parameters({"adapt": False})

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending.path.unlink(missing_ok=True)
        self._pending = None

    # ---- the switch ---------------------------------------------------------------------------
    def _switch(self, handed: HandedBack, generation: int) -> None:
        """Build a predictor with the worker's weights (compiled for the camera's size) while the
        old one serves, write them to adapt_output (atomically), then swap them in between frames.
        Holds the model-switch lock from start to end (poll() decided on the switch)."""
        with self._switch_lock:
            self._build_and_serve(handed, generation)

    def _build_and_serve(self, handed: HandedBack, generation: int) -> None:
        try:
            p, config = self._params, self._served().config
            model = load_checkpoint(handed.path, expected={"k": config.k, "refinement_levels": config.refinement_levels}
                                    ).build_model(max_disparity=p["max_disparity"])
            metadata = self._metadata(handed.report)
            predictor = StereoPredictor(model, device=p["device"], precision=p["precision"], compile_model=p["compile"],
                                        metadata={**metadata, "path": str(self.output)})
            self._warm_up(predictor)
            with self._lock:
                if generation != self._generation:  # adaptation was stopped meanwhile: serve what was asked
                    return
                save_checkpoint(self.output, model, metadata=metadata)
                self._serve(predictor, source="adapted online")
            self._note_switch(handed.report, metadata)
        except Exception as error:  # the old weights keep serving
            if generation == self._generation:  # else: stopped meanwhile, its files already gone
                self._report_error("adaptation_switch", f"switch to adapted weights failed, keeping "
                                   f"{self._served().metadata.get('path')}: {type(error).__name__}: {error}")
        finally:
            handed.path.unlink(missing_ok=True)
            self.switching = False

    def _note_switch(self, report: dict[str, Any], metadata: dict[str, Any]) -> None:
        self._switched_at, self._switches = time.monotonic(), self._switches + 1
        self._last_switch = {"time": metadata["adaptation"]["switched_at"], "step": report["steps"],
                             "held_back_before": report["held_back_before"]["teacher_epe_px"],
                             "held_back_after": report["held_back_after"]["teacher_epe_px"]}
        self._logger.info(
            f"switched to adapted weights (step {report['steps']}): held-back EPE vs teacher "
            f"{self._last_switch['held_back_before']:.3f} -> {self._last_switch['held_back_after']:.3f}"
            f" px on {report['frames_held_back']} frame(s); wrote {self.output}")

    def _metadata(self, report: dict[str, Any]) -> dict[str, Any]:
        """The served checkpoint's metadata with an ``adaptation`` block like stereonet_adapt's."""
        served_metadata = self._served().metadata
        served = {key: value for key, value in served_metadata.items()
                  if key not in ("metrics", "package_version", "path", "adaptation")}
        started = (served_metadata.get("adaptation") or {}).get("started_from") or self._started_from
        node = self._node_name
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

    # ---- reporting ----------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """``~/status``'s adaptation block: state (off, collecting, adapting, failed), frames kept,
        worker figures (held-back EPE vs the teacher at the start, served, now), switches."""
        supervisor = self.supervisor
        ended = self._ended if supervisor is None else None
        status = {"state": ended["state"] if ended else "off", **(ended or {}),
                  **(supervisor.status() if supervisor is not None else {})}
        if status["state"] == "stopped":
            status["state"] = "off"
        status.update({"enabled": self._params["adapt"], "output": str(adapt_output_path(
            self._params, self._node_name)), "switches": self._switches,
            "last_switch": self._last_switch, "error": self.error})
        return status

    def summary(self) -> str:
        """The status block in one line, for /diagnostics."""
        status = self.status()
        state = status["state"]
        if state == "off":
            return f"off ({status['error']})" if status["error"] else "off"
        if state == "failed":
            return f"failed: {status['failure']}"
        if state in ("converged", "budget"):
            return (f"{state}: {status.get('why') or status.get('ended')}; serving held-back EPE vs teacher "
                    f"{_px(status.get('served_teacher_epe_px'))} (start {_px(status.get('start_teacher_epe_px'))}) "
                    f"after {status.get('steps') or 0} steps; {status['switches']} switch(es)")
        if state == "collecting":
            return (f"collecting: {status['frames']} frames kept of {status['capacity']} ({status['held_back']} held "
                    f"back; {status['needed']} needed to start)")
        last = status["last_switch"]
        return (f"adapting: {status.get('steps', 0)} steps on {status['frames']} frames, held-back EPE vs teacher "
                f"{_px(status.get('start_teacher_epe_px'))} at the start, {_px(status.get('teacher_epe_px'))} now, "
                f"{_px(status.get('served_teacher_epe_px'))} served; {status['switches']} switch(es)"
                + (f", last {last['time']}" if last else ""))


def _px(value) -> str:
    return f"{value:.2f} px" if isinstance(value, float) else "-"
