"""State and forecast messages in, command messages out, solving on a worker thread.

The ROS node only decodes and hands messages over; this object owns the
`Coordinator` and its thread, so a solve of several seconds never blocks the
executor (subscriptions keep being served, nothing queues up in DDS) and the
logic is testable without ROS.

Rules (each logged when it applies):

* the newest state wins: states that arrived while a solve was running are
  answered only by the newest one (in lock-step there is never more than one);
* a state whose step equals the last answered one is a repeat: the same
  command text is sent again; a step *below* it means the simulator restarted,
  so a fresh `Coordinator` is built (its warm start must not carry over);
* the forecast used for step k is the newest one covering k, sliced to start
  at k; if none covers k within ``forecast_wait_s``, the coordinator does not
  solve on a guess: it answers from its last good plan, or not at all;
* a state may arrive before the forecast published with it (another topic,
  so no order between them): while the newest covering forecast is shorter
  than the horizon, or a forecast came with the last state answered and none
  yet with this one, the worker waits up to ``forecast_wait_s`` for a newer
  one, so that the command does not depend on which message came first (and
  a recorded run replays exactly);
* an exception from the coordinator (it should return a fallback, not raise)
  is logged and answered like a missing forecast, from the last good plan.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable, Iterable

import numpy as np

from mfd_coordinator.coordinator import Coordinator, StepStatus
from mfd_model.command import PlantCommand
from mfd_model.messages import command_text, dims_of, state_from_msg
from mfd_model.network import Network
from mfd_model.state import PlantState
from mfd_msgs_py import Dims, decode_forecast, decode_state
from mfd_msgs_py.diagnostics import FALLBACK_STATUSES, SOLVE_TIME_WINDOW

FORECASTS_KEPT = 4  # forecasts are published every step; a few cover any reordering
NO_COMMAND = "no command sent"  # the last status /diagnostics reports for a state left unanswered

Log = Callable[[str, str], None]  # (level, text), level in debug/info/warning/error


def status_text(st: StepStatus | None) -> str:
    """The command message's ``status``: the solver status, or where the command came from."""
    if st is None:
        return "unknown"
    if st.source == "solve":
        return st.solver_status or "solved"
    if st.source == "plan":
        return "plan"  # a later step of the current plan (control_period > 1)
    return f"{st.source}: {st.solver_status}" if st.solver_status else st.source


def covering_forecast(forecasts: Iterable[tuple[int, np.ndarray]], step: int) -> np.ndarray | None:
    """Demand from `step` on, from the newest (start_step, demand) forecast that covers it."""
    covering = [(s, d) for s, d in forecasts if s <= step < s + d.shape[0]]
    if not covering:
        return None
    start, demand = max(covering, key=lambda sd: sd[0])
    return demand[step - start :]


class CommandWorker:
    def __init__(
        self,
        net: Network,
        make_coordinator: Callable[[], Coordinator],
        publish: Callable[[str], None],
        log: Log,
        hold_steps: int = 5,
        forecast_wait_s: float = 2.0,
    ):
        if hold_steps < 1:
            raise ValueError(f"hold_steps: need at least 1, got {hold_steps}")
        if not forecast_wait_s >= 0:
            raise ValueError(f"forecast_wait_s: must be >= 0, got {forecast_wait_s}")
        self.net = net
        self.dims: Dims = dims_of(net)
        self._make = make_coordinator
        self.coord = make_coordinator()
        self.publish = publish
        self.log = log
        self.hold_steps = hold_steps
        self.forecast_wait_s = forecast_wait_s
        self._cv = threading.Condition()
        self._pending: tuple[PlantState, float] | None = None
        self._forecasts: deque = deque(maxlen=FORECASTS_KEPT)  # (start_step, demand)
        self._stop = False
        self._thread: threading.Thread | None = None
        self._last: tuple[int, str] | None = None  # (step, command text) of the last answer
        self._short_forecast_warned = False
        self.answered = 0
        self.skipped = 0
        self.forecast_waits = 0  # states that waited for a newer forecast than one covering them
        self._waited_for: PlantState | None = None
        # what /diagnostics reports; written on the solve thread, read by `diagnostics()` on the executor's
        self._stats = threading.Lock()
        self.solve_times: deque = deque(maxlen=SOLVE_TIME_WINDOW)
        self.last_solve_time_s: float | None = None
        self.last_status = ""
        self.fallbacks_in_a_row = 0
        self.no_command = False
        self.last_step: int | None = None  # of the last state answered (or left unanswered)

    # -- inputs (any thread; raise MessageError for invalid messages) --------------
    def submit_state(self, text: str) -> PlantState:
        state = state_from_msg(decode_state(text, self.dims))
        with self._cv:
            if self._pending is not None:
                self.skipped += 1
                self.log("debug", f"state of step {self._pending[0].step} superseded by step {state.step}")
            self._pending = (state, time.monotonic())
            self._cv.notify_all()
        return state

    def submit_forecast(self, text: str) -> int:
        msg = decode_forecast(text, self.dims)
        with self._cv:
            self._forecasts.append((msg.start_step, msg.demand))
            self._cv.notify_all()
        return msg.start_step

    def _forecast_for(self, step: int) -> np.ndarray | None:
        return covering_forecast(self._forecasts, step)

    def _newer_forecast_due(self, step: int, forecast: np.ndarray) -> bool:
        """Whether a forecast starting at `step` is likely on its way (the rule in the module's docstring)."""
        starts = {s for s, _ in self._forecasts}
        if step in starts:
            return False
        came_with_last = self._last is not None and self._last[0] == step - 1 and step - 1 in starts
        return forecast.shape[0] < self.coord.horizon or came_with_last

    # -- answering ------------------------------------------------------------------
    def respond(self, state: PlantState, forecast: np.ndarray | None) -> str | None:
        """The command text for `state`, or None when there is nothing sound to send."""
        k = state.step
        if self._last is not None and k == self._last[0]:
            return self._last[1]
        if self._last is not None and k < self._last[0]:
            self.log("info", f"state step went back from {self._last[0]} to {k}: simulator restarted, "
                     "fresh coordinator")
            self.coord = self._make()
        if forecast is not None and forecast.shape[0] < self.coord.horizon and not self._short_forecast_warned:
            self._short_forecast_warned = True
            self.log("warning", f"forecast covers {forecast.shape[0]} steps < horizon {self.coord.horizon}: "
                     "padded with zero demand")
        cmd, status, objective, solve_time, solved = None, "", None, 0.0, False
        if forecast is not None:
            try:
                decision = self.coord.step(state, forecast)
                cmd, st = decision.command, decision.report
                status, objective, solve_time = status_text(st), st.objective, st.solve_time_s + st.setup_time_s
                solved = st.source in ("solve", "fallback-plan", "default")  # an LP solve ran (failed or not)
                if st.source in ("fallback-plan", "default"):
                    self.log("warning", f"step {k}: solve failed ({st.solver_status}), sending {st.source}")
            except Exception as err:  # never let one bad solve end the node
                self.log("error", f"step {k}: coordinator failed: {err!r}")
        else:
            self.log("warning", f"step {k}: no forecast covers this step")
        if cmd is None:
            cmd = self._held_plan_command(state)
            if cmd is None:
                self.log("warning", f"step {k}: no plan to fall back on, no command sent")
                self._note(k, solved, solve_time, NO_COMMAND)
                return None
            status = "held-plan: no fresh solve"
        text = self._encode(cmd, k, status, objective, solve_time)
        self._last = (k, text)
        self.answered += 1
        self._note(k, solved, solve_time, status)
        return text

    def _note(self, k: int, solved: bool, solve_time: float, status: str) -> None:
        with self._stats:
            self.last_step = k
            if solved:
                self.last_solve_time_s = solve_time
                self.solve_times.append(solve_time)
            self.last_status = status
            self.no_command = status == NO_COMMAND
            if self.no_command or status.split(":")[0] in FALLBACK_STATUSES:
                self.fallbacks_in_a_row += 1
            elif status != "plan":  # a scheduled step of the plan (control_period > 1) neither breaks nor extends a run
                self.fallbacks_in_a_row = 0

    @property
    def last_answered_step(self) -> int:
        """The step of the last answer (-1 before the first); read on the solve thread right after `respond`."""
        return self._last[0] if self._last is not None else -1

    def diagnostics(self) -> dict:
        """This worker's counters for `mfd_msgs_py.diagnostics.coordinator_status`."""
        with self._stats:
            plan, k = self.coord.plan, self.last_step
            return {
                "sampling_time_s": self.net.sampling_time_s,
                "solve_times": list(self.solve_times),
                "last_solve_time_s": self.last_solve_time_s,
                "last_status": self.last_status,
                "no_command": self.no_command,
                "fallbacks_in_a_row": self.fallbacks_in_a_row,
                "plan_age_steps": k - plan.start_step if plan is not None and k is not None else -1,
                "steps_answered": self.answered,
                "states_skipped": self.skipped,
            }

    def _held_plan_command(self, state: PlantState) -> PlantCommand | None:
        plan = self.coord.plan
        return plan.command_at(state.step, state) if plan is not None else None

    def _encode(self, cmd: PlantCommand, k: int, status: str, objective, solve_time: float) -> str:
        return command_text(
            cmd,
            self.dims,
            valid_from_step=k,
            valid_until_step=k + self.hold_steps - 1,
            strategy=self.coord.settings.strategy,
            horizon=self.coord.horizon,
            status=status,
            objective=objective,
            solve_time_s=solve_time,
        )

    # -- the worker thread ----------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="coordinator-solve", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)  # a solve in progress may outlast this; the thread is a daemon

    def _next_job(self):
        """Block until a state is due (with its forecast, or the wait for one is over)."""
        with self._cv:
            while True:
                while not self._stop and self._pending is None:
                    self._cv.wait()
                if self._stop:
                    return None
                state, arrived = self._pending
                forecast = self._forecast_for(state.step)
                left = arrived + self.forecast_wait_s - time.monotonic()
                if left > 0 and (forecast is None or self._newer_forecast_due(state.step, forecast)):
                    if forecast is not None and self._waited_for is not state:
                        self._waited_for = state
                        self.forecast_waits += 1
                    self._cv.wait(left)  # a forecast, a newer state or stop wakes us
                    continue
                self._pending = None
                return state, forecast

    def _run(self) -> None:
        while (job := self._next_job()) is not None:
            text = self.respond(*job)
            if text is not None:
                try:
                    self.publish(text)
                except Exception as err:  # e.g. the context is shutting down
                    self.log("error", f"publish failed: {err!r}")
