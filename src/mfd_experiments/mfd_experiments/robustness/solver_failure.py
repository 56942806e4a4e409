"""The ``solver-failure`` fault, without ROS: the closed loop with a coordinator whose solver fails.

The fault is not about ROS, so the coordinator and the plant run in this
process; the coordinator gets a failing solver (`FailingSolver`).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter

import numpy as np

from mfd_coordinator.coordinator import Coordinator, controller
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolveResult
from mfd_experiments.robustness.network import Setup
from mfd_experiments.robustness.report import RunReport, finish_report
from mfd_model.command import default_command
from mfd_model.runner import run
from mfd_sim.plant import Plant

FAILURE_MODES = ("time-limit", "infeasible", "exception")


class FailingSolver:
    """`LPSolver`'s interface; its solves number `fail` (0-based, one per step at M = 1) fail as `mode` says.

    * ``time-limit``: a real HiGHS time limit (a cold start with a 1 ns limit:
      a warm re-solve that needs no iteration would finish within any limit);
    * ``infeasible``: real infeasible data (a million EVs on every charger);
    * ``exception``: the solver raises, reported as `LPSolver` reports it.
    """

    def __init__(self, inner: LPSolver, fail: set, mode: str):
        if mode not in FAILURE_MODES:
            raise ValueError(f"mode: one of {', '.join(FAILURE_MODES)}")
        self.inner, self.fail, self.mode = inner, fail, mode
        self.calls = self.failed = 0

    def __getattr__(self, name):  # sizes, settings, ...: the real solver's
        return getattr(self.inner, name)

    def solve(self, values, time_limit_s=None) -> SolveResult:
        call, self.calls = self.calls, self.calls + 1
        if call not in self.fail:
            return self.inner.solve(values, time_limit_s)
        self.failed += 1
        if self.mode == "time-limit":
            self.inner.forget_warm_start()
            return self.inner.solve(values, time_limit_s=1e-9)
        if self.mode == "infeasible":
            return self.inner.solve(dataclasses.replace(values, chargers0=np.full_like(values.chargers0, 1e6)),
                                    time_limit_s)
        return SolveResult.from_error(RuntimeError("injected solver failure"), 0.0)


def run_solver_failure(setup: Setup, mode: str, start: int | None = None, count: int | None = None) -> RunReport:
    """The closed loop (no ROS) with the LP failing for `count` consecutive steps from `start`.

    Documented fallback (coordinator.py, docs/ros.md): the previous plan shifted
    one step while it lasts ("fallback-plan"), then the plant's default command.
    """
    t0 = time.monotonic()
    net, H = setup.net, setup.horizon
    start = start if start is not None else max(2, setup.baseline.metrics.steps // 4)
    count = count if count is not None else H + 2  # longer than a plan: both fallbacks show
    rep = RunReport(f"solver-failure ({mode})", None, {"failed_solves": 0})
    records = []
    failing = []

    def make_solver(cpb, settings):
        failing.append(FailingSolver(LPSolver(cpb, settings), set(range(start, start + count)), mode))
        return failing[-1]

    try:
        coord = Coordinator(net, ProblemSettings(horizon=H), make_solver=make_solver)
        decide = controller(coord, net.scenario())
        default = default_command(net)
        bad = []

        def checked(state):
            k = state.step
            plan_before = coord.plan
            decision = decide(state)
            st = decision.report
            rep.per_step.append([k, st.source, None])
            if start <= k < start + count:
                held = plan_before.command_at(k) if plan_before is not None else None
                want_source, want_cmd = ("fallback-plan", held) if held is not None else ("default", default)
                same = all(np.array_equal(a, b) for a, b in zip(decision.command.arrays(), want_cmd.arrays()))
                reason_ok = (mode != "infeasible" or "infeasible" in st.solver_status) and (
                    mode != "time-limit" or "time limit" in st.solver_status) and (
                    mode != "exception" or "injected" in st.solver_status)
                if st.source != want_source or not same or not reason_ok:
                    bad.append((k, st.source, st.solver_status, want_source))
            elif st.source != "solve" or st.solver_status != "optimal":
                bad.append((k, st.source, st.solver_status, "solve"))
            return decision

        trace = run(Plant(net, net.scenario()), checked)
        records = trace.records
        rep.completed = True
        failed = failing[0].failed
        rep.faults["failed_solves"] = failed
        rep.sources = dict(Counter(st.source for st in trace.reports))
        rep.fallback_as_documented = not bad and failed == count
        rep.fallback_detail = (
            f"steps {start}..{start + count - 1} failed: previous plan shifted one step for "
            f"{rep.sources.get('fallback-plan', 0)} steps, "
            f"then the default command for {rep.sources.get('default', 0)}; "
            "solves optimal again after" if not bad else f"differs: {bad[:3]}")
    except Exception as err:  # noqa: BLE001
        rep.crashes.append(f"{type(err).__name__}: {err}")
    return finish_report(rep, net, records, setup.baseline, t0)
