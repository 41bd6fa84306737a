"""The node's model switch: a run-time change of the model parameters (k, refinement_levels,
max_disparity, weights, precision, compile) builds the new predictor on a thread of its own while
the old one serves, and swaps it in between two frames; if building fails, the old model stays
and the parameters go back. No rclpy here: the node passes narrow callables in.

One switch (this one's or online adaptation's, ros/node_adaptation.py) runs at a time: the thread
that switches holds ``lock`` from its start to its end; adaptation's switch takes the same lock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.parameters import predictor_from_params

JOIN_S = 120.0  # a switch in flight at shutdown may be compiling: wait for it, within reason


class ModelSwitch:
    """served(): the predictor serving now; weights_source(): where its weights came from (shipped,
    weights, adapt_output, adapted online); warm_up(predictor): run it once at the camera's size;
    serve(predictor, source=...): swap it in between frames; report_error(kind, message): counted
    and throttled; set_own_parameters(values): the node's own values (the revert), set on the
    executor thread; started(predictor): log lines once it serves."""

    def __init__(self, *, served: Callable[[], StereoPredictor], weights_source: Callable[[], str],
                 warm_up: Callable[[StereoPredictor], None], serve: Callable[..., None],
                 report_error: Callable[[str, str], None], set_own_parameters: Callable[[dict[str, Any]], None],
                 started: Callable[[StereoPredictor], None]) -> None:
        self._served, self._weights_source, self._warm_up, self._serve = served, weights_source, warm_up, serve
        self._report_error, self._set_own_parameters, self._started = report_error, set_own_parameters, started
        self.lock = threading.Lock()  # held by the thread that switches (this one's or adaptation's)
        self.thread: threading.Thread | None = None
        self._planned: tuple[dict[str, Any], dict[str, Any]] | None = None

    def busy(self) -> bool:
        """A model switch is accepted and not done yet (adaptation's switch says so itself)."""
        thread = self.thread
        return self._planned is not None or (thread is not None and thread.is_alive())

    def plan(self, previous: dict[str, Any], candidate: dict[str, Any]) -> None:
        """An accepted change (the on-set callback): ``previous``, the changed parameters' values
        before it, for a revert; ``candidate``, every parameter after it. Started by start_planned()
        once rclpy has stored the new values: a switch that fails at once must not revert them
        before they are stored, or the store would undo the revert."""
        self._planned = (previous, dict(candidate))

    def start_planned(self) -> None:
        """The post-set callback: the planned switch starts on its own thread."""
        if self._planned is None:
            return
        self.thread = threading.Thread(target=self._switch, args=self._planned, daemon=True,
                                       name="stereonet_model_switch")
        self.thread.start()  # alive from here on: busy() stays true
        self._planned = None

    def join(self) -> None:
        """At shutdown: wait for a switch in flight (within JOIN_S)."""
        if self.thread is not None:
            self.thread.join(timeout=JOIN_S)

    def _switch(self, previous: dict[str, Any], candidate: dict[str, Any]) -> None:
        with self.lock:
            self._build_and_serve(previous, candidate)

    def _build_and_serve(self, previous: dict[str, Any], candidate: dict[str, Any]) -> None:
        served, source = self._served(), self._weights_source()
        try:
            # Adapted weights of this variant keep serving through a change that leaves the variant
            # and the weights parameter alone (max_disparity, precision, compile).
            keep_adapted = (source in ("adapt_output", "adapted online") and not candidate["weights"]
                            and not {"k", "refinement_levels", "weights"} & set(previous))
            predictor = predictor_from_params({**candidate, "weights": served.metadata["path"]}
                                              if keep_adapted else candidate)
            self._warm_up(predictor)
            self._serve(predictor, source=source if keep_adapted else "weights" if candidate["weights"] else "shipped")
            self._started(predictor)
        except Exception as error:  # anything that stops the build leaves the old model in place
            self._report_error("model_switch", f"model switch to k={candidate['k']}, refinement_levels="
                               f"{candidate['refinement_levels']}, weights={candidate['weights']!r} failed, keeping "
                               f"{self._served().config.variant_name}: {type(error).__name__}: {error}")
            self._set_own_parameters(previous)
