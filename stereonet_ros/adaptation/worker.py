"""Online adaptation inside the node (`adapt: true`): the camera's frames kept in a bounded
reservoir (reservoir.py), and a worker process that adapts on them with stereonet_adapt's loop
(loop.py).

ROS-free. The node offers its frames to an ``AdaptationSupervisor``, which keeps the reservoir,
runs the worker in a spawned process (never forked: the node's process has initialised rclpy and
DDS threads) and returns what the worker hands back; the node switches to those weights with its
run-time switch and writes them.

- Frames: as the network sees them (rectified, at input_scale), RGB uint8, spread over time and
  over views (reservoir.py's FrameReservoir); every ``hold_out_every``-th slot is held back, as
  stereonet_adapt holds back frames.
- The worker: the teacher's labels (SGBM's confident pixels, one label map per kept frame, dropped
  with it), Adaptation.train_step and evaluate, the non-finite guard. At every evaluation it
  compares the weights it trains with the weights being served, both on the current held-back
  frames; when they are better by MIN_SWITCH_GAIN or more, it hands them back and they become the
  served ones (a small gate: the served weights follow the trained ones closely). A non-finite
  evaluation sends the weights back to the served ones.
- It knows when to stop: after ``patience`` evaluations in a row none of which was MIN_GAIN
  better than the figure of the last such gain ("converged": small steps that add up to 2 % count,
  a slow drift below it does not), or at its wall-clock ``deadline`` ("budget"), it says so and
  ends; the served weights stay.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import functools
import multiprocessing
import os
import pathlib
import queue
import shutil
import signal
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import torch

from stereonet_ros.adaptation.loop import MIN_FRAMES, Adaptation, AdaptationSettings
from stereonet_ros.adaptation.reservoir import FrameReservoir, KeptFrame
from stereonet_ros.core.checkpoint import load_checkpoint, save_checkpoint
from stereonet_ros.core.matcher import MatcherSettings, confident_disparity
from stereonet_ros.core.predictor import native_bf16_cpu, resolve_device
from stereonet_ros.data.readers import BenchmarkDataset, SampleFile, StereoSample

MIN_GAIN = 0.02  # progress: an evaluation 2 % better than the last progress resets the patience
# Handed back when this much better on the held-back frames than the served weights: a larger gate
# left the served weights far behind the trained ones (the same section of docs/adaptation.md).
MIN_SWITCH_GAIN = 0.005
MIN_LABELLED_FRACTION = 0.02  # a frame the teacher labels less than this of is not kept (nothing to learn or measure)
WORKER_NICE = 10  # on a CPU, inference comes first
STATUS_PERIOD_S = 2.0
MAX_RESTARTS = 3
STOP_TIMEOUT_S = 10.0
HANDOFF_PREFIX = "stereonet_adapt_"  # the supervisor's folder: stereonet_adapt_<pid>_<random> in the temp folder


def training_precision(precision: str, device: torch.device) -> str:
    """The worker's precision: ``auto`` = bf16 on CPUs with native bf16, else fp32 (on CUDA too:
    independent of the inference precision, since fp16 autocast without a gradient scaler
    underflows; emulated bf16 is slower than fp32)."""
    if precision != "auto":
        return precision
    return "bf16" if device.type == "cpu" and native_bf16_cpu() else "fp32"


@dataclasses.dataclass(frozen=True)
class WorkerSettings:
    """What the worker process needs (picklable). weights: the served checkpoint it starts from;
    threads: torch CPU threads of the worker; precision: its training precision (auto, fp32, bf16);
    evaluate_every: steps between held-back evaluations (each may hand weights back); patience:
    evaluations in a row without a hand-back before it ends as converged (0 = never); deadline:
    time.time() at which it ends on its budget (0 = none); batch_size, crop, photometric_weight,
    average_teacher_decay: Adaptation's (AdaptationSettings)."""

    weights: str
    max_disparity: int
    device: str = "cpu"
    precision: str = "auto"
    threads: int = 1
    nice: int = WORKER_NICE
    evaluate_every: int = AdaptationSettings.evaluate_every
    handoff_dir: str = ""  # where handed-back weights are written (the supervisor's folder)
    crop: tuple[int, int] = AdaptationSettings.crop
    batch_size: int = AdaptationSettings.batch_size
    lr: float = AdaptationSettings.lr
    seed: int = 0
    patience: int = 0
    deadline: float = 0.0
    photometric_weight: float = AdaptationSettings.photometric_weight
    average_teacher_decay: float = AdaptationSettings.average_teacher_decay
    weight_average_decay: float = AdaptationSettings.weight_average_decay


# A worker that ends by itself says why in its exit code too: its last message may not leave a
# process that exits without waiting for its queue (cancel_join_thread).
ENDED_EXIT_CODES = {"converged": 3, "budget": 4}


def worker_main(settings: WorkerSettings, inbox, outbox) -> None:
    """The worker process's entry point: adapt until told to stop, the node is gone, or it ends by
    itself (exit code ENDED_EXIT_CODES[state])."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in the node's terminal is the node's to handle
    outbox.cancel_join_thread()  # never wait at exit for a node that no longer reads
    try:
        device = resolve_device(settings.device)
        os.nice(settings.nice)  # the teacher (SGBM) and the data run on the CPU whatever the device
        torch.set_num_threads(settings.threads)
        torch.set_num_interop_threads(1)
        cv2.setNumThreads(settings.threads)
        ended = OnlineWorker(settings, inbox, outbox, device=device).run()
    except BaseException as error:
        outbox.put(("failed", f"{type(error).__name__}: {error}"))
        raise SystemExit(1) from None
    if ended:
        time.sleep(0.5)  # give the queue's feeder thread the "finished" message
        raise SystemExit(ENDED_EXIT_CODES[ended])


class Progress:
    """The stop rule's count: ``without_gain``, evaluations in a row none of which was MIN_GAIN
    better (held-back EPE, px) than ``reference``, the figure of the last one that was (the served
    weights' figure on the current held-back frames at first)."""

    def __init__(self) -> None:
        self.without_gain = 0
        self.reference: float | None = None

    def update(self, epe: float, *, served: float) -> None:
        if self.reference is None:
            self.reference = served
        if epe <= (1.0 - MIN_GAIN) * self.reference:
            self.without_gain, self.reference = 0, epe
        else:
            self.without_gain += 1


class OnlineWorker:
    """The worker's loop (module docstring); messages in: ("frame", slot, held, left, right),
    ("stop",); out: ("status", dict), ("weights", path, report dict), ("failed", reason). Weights
    go through a checkpoint in ``settings.handoff_dir`` (the checkpoint writer's, atomic): every
    message out stays far below a pipe's atomic write, so a worker killed mid-message never leaves
    the node a torn one."""

    def __init__(self, settings: WorkerSettings, inbox, outbox, *, device: torch.device) -> None:
        self.settings, self.inbox, self.outbox, self.device = settings, inbox, outbox, device
        self.parent = os.getppid()
        checkpoint = load_checkpoint(settings.weights)
        model = checkpoint.build_model(max_disparity=settings.max_disparity)
        self.precision = training_precision(settings.precision, device)
        self.teacher = MatcherSettings(max_disparity=settings.max_disparity)
        self.adaptation = Adaptation(model, None, AdaptationSettings(
            crop=settings.crop, batch_size=settings.batch_size, lr=settings.lr, evaluate_every=settings.evaluate_every,
            seed=settings.seed, precision=self.precision, teacher=self.teacher,
            photometric_weight=settings.photometric_weight,
            average_teacher_decay=settings.average_teacher_decay,
            weight_average_decay=settings.weight_average_decay), device=device)
        self.served_state = _cpu_copy(model.state_dict())
        self.start_state = self.served_state
        self.frames: dict[int, tuple[bool, StereoSample]] = {}
        self.frames_changed = False
        self.unlabelled = 0  # frames skipped: the teacher kept too few of their pixels
        self.figures: dict[str, dict | None] = {"start": None, "served": None, "now": None}
        self.handed_back, self.started = 0, time.monotonic()
        self.adapting_since: float | None = None  # the first step's time: rates are over the adapting time
        self.progress = Progress()
        self.step_seconds: collections.deque = collections.deque(maxlen=50)
        self._last_status = 0.0

    def run(self) -> str | None:
        """Adapt until told to stop (None) or until it ends by itself ("converged" or "budget")."""
        while self._receive(block=not self._enough()):
            ended = self._ended()
            if ended:
                self.outbox.put(("finished", *ended, self._report()))
                return ended[0]
            if not self._enough():
                self._status("waiting")
                continue
            if self.frames_changed and not self.adaptation.held:  # the first frames: later ones at evaluations
                self._use_frames()
            started = time.perf_counter()
            if self.adapting_since is None:
                self.adapting_since = time.monotonic()
            self.adaptation.train_step()
            self.step_seconds.append(time.perf_counter() - started)
            if self._evaluation_due():
                if self.frames_changed:
                    self._use_frames()
                self._evaluate()
            self._status("adapting")
        return None

    def _ended(self) -> tuple[str, str] | None:
        """("budget" | "converged", why) once the worker should end, else None."""
        settings = self.settings
        if settings.deadline and time.time() >= settings.deadline:
            return "budget", "its time budget (adapt_minutes) is spent"
        if settings.patience and self.progress.without_gain >= settings.patience:
            return "converged", (f"{self.progress.without_gain} evaluations in a row found nothing {MIN_GAIN:.0%} "
                                 "better than the last gain of that size on the held-back frames")
        return None

    def _enough(self) -> bool:
        held = sum(is_held for is_held, _ in self.frames.values())
        return held >= 1 and len(self.frames) - held >= MIN_FRAMES - 1

    def _evaluation_due(self) -> bool:
        return self.adaptation.step > 0 and self.adaptation.step % self.settings.evaluate_every == 0

    def _receive(self, *, block: bool) -> bool:
        """Take every waiting message (waiting up to 1 s for one when ``block``); False: stop."""
        while True:
            if os.getppid() != self.parent:  # the node is gone: nobody serves what this would learn
                return False
            try:
                message = self.inbox.get(timeout=1.0) if block else self.inbox.get_nowait()
            except queue.Empty:
                return True
            block = False
            if message[0] == "stop":
                return False
            _, slot, held, left, right = message
            labels = confident_disparity(left, right, self.teacher)
            self.frames.pop(slot, None)
            if np.isfinite(labels).mean() < MIN_LABELLED_FRACTION:
                self.unlabelled += 1
            else:
                self.frames[slot] = (held, StereoSample(name=f"slot_{slot}", left=left, right=right, disparity=labels))
            self.frames_changed = True

    def _use_frames(self) -> None:
        """Rebuild the training and held-back sets from the kept frames; measure the start and the
        served weights on the new held-back frames (the comparison is always on the same frames)."""
        def files(held: bool) -> list[SampleFile]:
            return [SampleFile(sample.name, functools.partial(copy.copy, sample))
                    for slot, (is_held, sample) in sorted(self.frames.items()) if is_held == held]
        held_set = BenchmarkDataset(files(True))
        size = next(iter(self.frames.values()))[1].left.shape[:2]
        self.adaptation.use_frames(BenchmarkDataset(files(False), cache=True),
                                   [held_set[index] for index in range(len(held_set))], size=size)
        self.frames_changed = False
        self.progress.reference = None  # figures on other frames do not compare
        current = _cpu_copy(self.adaptation.model.state_dict())
        for name, state in (("start", self.start_state), ("served", self.served_state)):
            self.adaptation.model.load_state_dict(state)
            self.figures[name] = self.adaptation.evaluate(self.adaptation.model)
        self.adaptation.model.load_state_dict(current)
        if self.figures["now"] is None:
            self.figures["now"] = self.figures["served"]

    def _evaluate(self) -> None:
        figures = self.adaptation.evaluate()
        self.figures["now"] = figures
        epe, served = figures["teacher_epe_px"], self.figures["served"]["teacher_epe_px"]
        if not np.isfinite(epe) or not self.adaptation.trained_weights_finite():  # diverged: back to the served
            self.progress.without_gain += 1
            self.adaptation.restore(self.served_state)
            return
        self.progress.update(epe, served=served)
        if epe <= (1.0 - MIN_SWITCH_GAIN) * served:
            self._hand_back(figures)

    def _hand_back(self, figures: dict[str, float]) -> None:
        """Write the trained weights for the node to switch to; they become the served ones."""
        self.handed_back += 1
        report = {**self._report(), "held_back_before": self.figures["served"], "held_back_after": figures}
        folder = pathlib.Path(self.settings.handoff_dir or tempfile.gettempdir())
        path = save_checkpoint(folder / f"handed_{os.getpid()}_{self.handed_back}.pt", self.adaptation.candidate)
        self.outbox.put(("weights", str(path), report))
        self.served_state, self.figures["served"] = _cpu_copy(self.adaptation.candidate.state_dict()), figures
        self._last_status = 0.0  # say so at once

    def _report(self) -> dict[str, Any]:
        held = sum(is_held for is_held, _ in self.frames.values())
        epe = {name: (figures or {}).get("teacher_epe_px") for name, figures in self.figures.items()}
        return {"steps": self.adaptation.step, "frames_adapted_on": len(self.frames) - held, "frames_held_back": held,
                "frames_unlabelled": self.unlabelled, "skipped_steps": self.adaptation.skipped_steps,
                "restores": self.adaptation.restores, "handed_back": self.handed_back,
                "minutes": round((time.monotonic() - self.started) / 60, 2), "device": str(self.device),
                "precision": self.precision, "threads": self.settings.threads, "crop": self.adaptation.crop,
                "batch_size": self.adaptation.settings.batch_size,
                "step_ms_median": round(statistics.median(self.step_seconds) * 1e3, 1) if self.step_seconds else None,
                **self._rates(), "evaluations_without_gain": self.progress.without_gain,
                "start_teacher_epe_px": epe["start"], "served_teacher_epe_px": epe["served"],
                "teacher_epe_px": epe["now"]}

    def _rates(self) -> dict[str, float | None]:
        """Steps a minute and training pixels a second since the first step (evaluations included)."""
        if self.adapting_since is None:
            return {"steps_per_minute": None, "kpixels_per_second": None}
        seconds = max(time.monotonic() - self.adapting_since, 1e-6)
        return {"steps_per_minute": round(self.adaptation.step * 60 / seconds, 2),
                "kpixels_per_second": round(self.adaptation.pixels / seconds / 1e3, 2)}

    def _status(self, state: str) -> None:
        now = time.monotonic()
        if now - self._last_status >= STATUS_PERIOD_S:
            self._last_status = now
            self.outbox.put(("status", {"worker": state, **self._report()}))


def _cpu_copy(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: tensor.detach().to("cpu", copy=True) for name, tensor in state.items()}


def remove_orphaned_handoff_dirs(root: pathlib.Path) -> list[pathlib.Path]:
    """Removes the hand-off folders (``stereonet_adapt_<pid>_*`` in ``root``) whose creating process
    is gone, as a SIGKILLed node leaves them; returns those removed. A folder whose pid is alive, or
    belongs to another user's process (no permission to signal it), is kept."""
    removed = []
    for folder in root.glob(f"{HANDOFF_PREFIX}*_*"):
        pid = folder.name[len(HANDOFF_PREFIX):].split("_", 1)[0]
        if not folder.is_dir() or not pid.isdigit() or _process_alive(int(pid)):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


@dataclasses.dataclass
class HandedBack:
    """Weights the worker found better than the served ones: path (a checkpoint, for
    load_checkpoint), report (its figures)."""

    path: pathlib.Path
    report: dict[str, Any]


class AdaptationSupervisor:
    """The node's side: the reservoir, the worker process and its restarts, and the state a status shows.

    settings_for(): the WorkerSettings of a worker started now (the served weights' path changes
    with every switch). poll() returns what the worker handed back since the last call; call it
    from one thread. Nothing here blocks for long except stop() (up to STOP_TIMEOUT_S): the
    worker's messages are small and whole (weights go through files in ``handoff_dir``, removed
    by stop())."""

    def __init__(self, settings_for: Callable[[], WorkerSettings], *, capacity: int, input_scale: float = 1.0,
                 max_restarts: int = MAX_RESTARTS) -> None:
        self.settings_for, self.max_restarts = settings_for, max_restarts
        self.reservoir = FrameReservoir(capacity)
        self.input_scale = input_scale
        self.context = multiprocessing.get_context("spawn")
        self.process = None
        self.inbox = self.outbox = None
        self.restarts, self.failure, self.worker_state = 0, "", {}
        self.finished: tuple[str, str] | None = None  # ("converged" | "budget", why): the worker ended by itself
        root = pathlib.Path(tempfile.gettempdir())
        remove_orphaned_handoff_dirs(root)
        # The creator's pid in the name: a node killed before stop() leaves a folder the next one removes.
        self.handoff_dir = pathlib.Path(tempfile.mkdtemp(prefix=f"{HANDOFF_PREFIX}{os.getpid()}_", dir=root))
        # offer() runs on the node's inference thread, poll() and status() on its executor thread
        self.lock = threading.RLock()

    # --- the worker process ---
    def start(self) -> None:
        with self.lock:
            self._start()

    def _start(self) -> None:
        self.inbox, self.outbox = self.context.Queue(), self.context.Queue()
        for handle in (self.inbox, self.outbox):
            handle.cancel_join_thread()  # a dead worker must never make the node hang at exit
        settings = dataclasses.replace(self.settings_for(), handoff_dir=str(self.handoff_dir))
        self.process = self.context.Process(target=worker_main, args=(settings, self.inbox, self.outbox),
                                            name="stereonet_adapt_worker", daemon=True)
        self.process.start()
        for frame in self.reservoir.frames.values():
            self._send(frame)

    def stop(self) -> None:
        """Stop the worker (it is killed if it has not ended within STOP_TIMEOUT_S), close its
        queues and remove the handed-back files."""
        with self.lock:
            process, self.process = self.process, None
        if process is not None and process.is_alive():
            self.inbox.put(("stop",))
            process.join(STOP_TIMEOUT_S)
            if process.is_alive():
                process.kill()
                process.join(STOP_TIMEOUT_S)
        self._close_queues()
        shutil.rmtree(self.handoff_dir, ignore_errors=True)

    def _close_queues(self) -> None:
        for handle in (self.inbox, self.outbox):
            if handle is not None:
                handle.close()
        self.inbox = self.outbox = None

    @property
    def running(self) -> bool:
        return self.process is not None

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    def poll(self) -> tuple[list[HandedBack], str]:
        """(weights handed back since the last call, oldest first; a message when the worker died
        since the last call, else ""). A dead worker is restarted up to max_restarts times."""
        with self.lock:
            return self._poll()

    def _poll(self) -> tuple[list[HandedBack], str]:
        handed: list[HandedBack] = []
        if self.process is None:
            return handed, ""
        while True:
            try:
                message = self.outbox.get_nowait()
            except queue.Empty:
                break
            except Exception as error:  # a worker killed mid-message leaves a torn pickle
                self.failure = f"unreadable message from the worker ({type(error).__name__}: {error})"
                break
            if message[0] == "status":
                self.worker_state = message[1]
            elif message[0] == "weights":
                handed.append(HandedBack(path=pathlib.Path(message[1]), report=message[2]))
                self.worker_state = {**self.worker_state, **{key: value for key, value in message[2].items()
                                                             if not key.startswith("held_back_")}}
            elif message[0] == "failed":
                self.failure = message[1]
            elif message[0] == "finished":
                self.finished = (message[1], message[2])
                self.worker_state = {**self.worker_state, **message[3], "worker": message[1]}
        if self.process.exitcode is None:
            return handed, ""
        ended = {code: state for state, code in ENDED_EXIT_CODES.items()}.get(self.process.exitcode)
        if ended is not None:  # ended by itself: nothing to restart
            self.finished = self.finished or (ended, f"the worker ended: {ended}")
            self.process = None
            self._close_queues()
            return handed, ""
        code = self.process.exitcode
        how = (f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}")
        reason = f"the adaptation worker (pid {self.process.pid}) ended: {how}" + (
            f" ({self.failure})" if self.failure else "")
        self.process = None
        self._close_queues()
        if self.restarts < self.max_restarts:
            self.restarts += 1
            self.failure, self.worker_state = "", {}
            self._start()
            return handed, f"{reason}; restarted ({self.restarts} of {self.max_restarts})"
        self.failure = reason
        return handed, f"{reason}; not restarted ({self.max_restarts} restarts used): adaptation stopped"

    # --- frames ---
    def offer(self, left: np.ndarray, right: np.ndarray, *, color_order: str) -> bool:
        """Consider a decoded pair for the reservoir; True when it was kept (and sent to the worker)."""
        with self.lock:
            kept = self.reservoir.offer(left, right, color_order=color_order, input_scale=self.input_scale)
            if kept is not None and self.process is not None:
                self._send(kept)
            return kept is not None

    def _send(self, frame: KeptFrame) -> None:
        self.inbox.put(("frame", frame.slot, frame.held, frame.left, frame.right))

    def status(self) -> dict[str, Any]:
        """The state in words (collecting, adapting, failed) with the reservoir's and worker's figures."""
        with self.lock:
            return self._status()

    def _status(self) -> dict[str, Any]:
        worker = dict(self.worker_state)
        frames = len(self.reservoir.frames)
        if self.finished is not None:
            state = self.finished[0]
        elif self.process is None:
            state = "failed" if self.failure else "stopped"
        elif worker.get("worker") == "adapting":
            state = "adapting"
        else:
            state = "collecting"
        return {"state": state, "frames": frames, "capacity": self.reservoir.capacity,
                "ended": self.finished[1] if self.finished else "",
                "held_back": self.reservoir.held_count, "needed": MIN_FRAMES, "offered": self.reservoir.offered,
                "too_alike": self.reservoir.too_alike, "restarts": self.restarts, "failure": self.failure,
                "handoff_files": sum(1 for _ in self.handoff_dir.glob("*")) if self.handoff_dir.is_dir() else 0,
                "worker_pid": self.pid, **{key: value for key, value in worker.items() if key != "worker"}}
