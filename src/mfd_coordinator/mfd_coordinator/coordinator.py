"""The rolling-horizon coordinator and the open-loop / closed-loop runs.

`Coordinator.step(state, forecast)` is what a control loop calls every
step.  Every `control_period` steps (or when it has no usable plan) it
re-solves the LP from the measured state and returns the plan's first
command; in between it returns the next command of the current plan.

Solver failure (infeasible, numerical trouble, time limit, a solver error) never
raises: the coordinator keeps the previous plan and returns its next step
("previous plan shifted one step") while that plan lasts, then the plant's
default command.  The `StepStatus` returned with each command tells the
caller which happened.

`controller` makes a coordinator the controller of `mfd_model.runner.run`,
the one run loop; the runs on a plant are in `mfd_experiments.closed_loop`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mfd_coordinator.capacity import capacity_drop_update, checked_gain
from mfd_coordinator.lp.guide import LongHorizonGuide
from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.plan import EXECUTIONS, Plan, PlannedCommands
from mfd_coordinator.lp.problem import CoordinatorProblem, build_problem, unplanned_layers
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolverSettings
from mfd_model.command import connecting_at, default_command
from mfd_model.demand import demand_series
from mfd_model.metrics import RunMetrics, stations_idle
from mfd_model.network import Network, Scenario
from mfd_model.runner import Decision, RunTrace
from mfd_model.state import PlantState, StepRecord

# The most consecutive steps a station keeps EVs queued beside free chargers of its
# own: the LP may use a station as an internal buffer (the paper's remark), but its
# free-flow cost-to-go also postpones connections only because the horizon ends, for
# 100 steps and more (docs/model.md §8.5); the bound the product promises.
STATION_HOLD_LIMIT = 10


def checked_hold_limit(limit):
    """`limit` if it is a whole number of steps >= 0 or None; else ValueError naming it."""
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 0):
        raise ValueError(f"station_hold_limit: a whole number of steps >= 0 or None, got {limit!r}")
    return limit


@dataclass
class StepStatus:
    step: int
    source: str  # "solve", "plan" (held plan), "fallback-plan", "default"
    solver_status: str = ""
    solve_time_s: float = 0.0
    setup_time_s: float = 0.0
    iterations: int = 0
    objective: float = float("nan")
    method: str = ""  # how the solver found it (`SolveResult.method`)
    # (R,) vehicles per region the plan in force predicts after this step; None without a plan
    predicted: np.ndarray | None = None
    # the long-horizon guide re-solved before this step's solve: its solver's time, s (0: not this step)
    guide_time_s: float = 0.0
    guide_status: str = ""
    # (R,) vehicles per step the LP's congested branches were lowered by for this step's solve
    # (`capacity`); None: capacity adaptation off
    capacity_drop: np.ndarray | None = None


class Coordinator:
    """The rolling-horizon (or open-loop) coordinator of one network.

    `problem` fixes the LP (horizon, strategy, stages, fulfilment), `solver`
    how it is solved.  `control_period` M: re-solve every M steps and execute
    the plan in between; None: open loop, one solve at the first step, its
    plan executed to its end, then the plant's default command.  `execution`:
    the basis of a held plan's shares (`lp/plan.py`), its predicted states or
    the measured ones.  `make_solver(problem, solver)` builds what solves
    the LP: `LPSolver`, or anything with its `solve` (fault injection passes
    a failing one).  `station_hold_limit`: the most consecutive steps a
    station keeps EVs queued beside free chargers of its own before the
    command connects as many as they take (None: no limit; docs/model.md
    §8.5).  `capacity_gain`: the rate at which each region's congested capacity
    follows the measured outflows (`capacity`; 0: off, the network file's MFDs).
    `step(state, forecast)` is what a control loop calls every step.
    """

    def __init__(
        self,
        net: Network,
        problem: ProblemSettings | None = None,
        solver: SolverSettings | None = None,
        control_period: int | None = 1,
        execution: str = "predicted",
        make_solver: Callable[[CoordinatorProblem, SolverSettings | None], LPSolver] = LPSolver,
        station_hold_limit: int | None = STATION_HOLD_LIMIT,
        capacity_gain: float = 0.0,
    ):
        self.net = net
        self.settings = problem or ProblemSettings()
        if control_period is not None:
            if control_period < 1:
                raise ValueError(f"control_period: must be a positive whole number of steps, got {control_period!r}")
            if control_period > self.settings.plan_steps:
                raise ValueError(
                    f"control_period: {control_period} steps, more than the plan's {self.settings.plan_steps} "
                    "one-step stages (fine_steps): a held plan can only execute one-step stages"
                )
        self.control_period = control_period
        if execution not in EXECUTIONS:
            raise ValueError(f"execution: {execution!r} (one of {', '.join(EXECUTIONS)})")
        self.execution = execution
        self.station_hold_limit = checked_hold_limit(station_hold_limit)
        t = time.perf_counter()
        self.cpb = build_problem(net, self.settings)
        self._unplanned = unplanned_layers(net, self.cpb.layout, self.settings.strategy)
        self.lp = make_solver(self.cpb, solver)
        # the guide's solves have no plan to fall back on but its last prices: the
        # fine LP's settings, with the clock as in an offline run only a guard
        self.guide = (LongHorizonGuide(net, self.settings, self.lp.settings)
                      if self.settings.guide_period else None)
        self.build_time_s = time.perf_counter() - t
        self.plan: Plan | None = None
        self._default = default_command(net)
        self._last_solve_step: int | None = None
        # consecutive measured states in which each station held EVs beside a free charger
        self._idle_run = np.zeros(net.n_regions, dtype=int)
        self._connect_now = np.zeros(net.n_regions, dtype=bool)
        self.capacity_gain = checked_gain(capacity_gain)
        self.capacity_drop = np.zeros(net.n_regions)
        # the state a command was applied at and the command, for the next measured outflow
        self._applied: tuple[int, np.ndarray, object] | None = None

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    @property
    def forecast_steps(self) -> int:
        """Steps of demand forecast a solve uses: the horizon, or the guide's if longer."""
        return max(self.horizon, self.guide.horizon) if self.guide is not None else self.horizon

    def _guide(self, state: PlantState, forecast: np.ndarray, values) -> tuple[float, str]:
        """Re-solve the guide when due and price `values`' terminal state by it; (its solve time, status)."""
        spent, status = 0.0, ""
        if self.guide.due(state.step):
            self.guide.update(lp_parameters(self.net, self.guide.cpb.layout, state, forecast, self.guide.horizon),
                              state.step)
            spent, status = self.guide.last.solve_time_s + self.guide.last.setup_time_s, self.guide.last.status
        for name, value in self.guide.terminal_values(state.step).items():
            setattr(values, name, value)
        return spent, status

    def solve(self, state: PlantState, forecast: np.ndarray) -> tuple[Plan | None, StepStatus]:
        """Solve from `state`; returns the new plan (None on failure) and the status."""
        values = lp_parameters(self.net, self.cpb.layout, state, forecast, self.horizon)
        if self.capacity_gain > 0:
            values.capacity_drop = self.capacity_drop.copy()
        guided = self._guide(state, forecast, values) if self.guide is not None else (0.0, "")
        res = self.lp.solve(values, self._time_limit(state.step))
        st = StepStatus(state.step, "solve", res.status, res.solve_time_s, res.setup_time_s, res.iterations,
                        res.objective, res.method, guide_time_s=guided[0], guide_status=guided[1],
                        capacity_drop=values.capacity_drop)
        if not res.ok:
            return None, st
        # a plan has commands for its one-step stages; the longer ones only look ahead
        fine = self.settings.plan_steps
        flows = {name: a[:fine] for name, a in res.values.items()}
        try:
            cmds = PlannedCommands.from_solution(
                self.net, self.cpb.layout, flows, values,
                admit_all=self.settings.strategy == "wdm", execution=self.execution, unplanned=self._unplanned,
            )
        except ValueError as err:  # a plan that cannot be turned into a valid command is a failure
            st.solver_status = f"bad plan: {err}"
            return None, st
        return Plan(state.step, cmds, res.objective, res.status, cmds.predicted, flows), st

    def _time_limit(self, step: int) -> float | None:
        """None (the solver's limit) while a plan covers `step`; else at least one sampling interval.

        With no plan to fall back on (the first solve, or every plan run out),
        a failed solve leaves only the uncontrolled default command, so the
        solve may take the whole interval the command is for: a cold first
        solve on a large network takes longer than the default limit
        (docs/performance.md, Solver budgets).  An offline run's solves stop
        at their iteration budgets, the clock only guards: always None.
        """
        settings = self.lp.settings
        if settings.guard_time_limit_s is not None or (self.plan is not None and self.plan.valid_until >= step):
            return None
        return max(settings.time_limit_s, self.net.sampling_time_s)

    def _due(self, step: int) -> bool:
        if self._last_solve_step is None:
            return True
        if self.control_period is None:  # open loop: one solve
            return False
        return self.plan is None or step - self._last_solve_step >= self.control_period

    def _held(self, state: PlantState, source: str) -> Decision | None:
        """The plan in force's command for this step, reported as `source`; None if it has none."""
        held = self.plan.command_at(state.step, state) if self.plan is not None else None
        if held is None:
            return None
        return Decision(held, StepStatus(state.step, source, predicted=self.plan.predicted_at(state.step)))

    def _count_station_holds(self, state: PlantState) -> None:
        """Count each station's run of states with EVs queued beside a free charger; mark those at the limit."""
        limit = self.station_hold_limit
        if limit is None:
            return
        idle = stations_idle(state.queue.sum(axis=(1, 2)), state.release.sum(axis=(1, 2, 3)), self.net.chargers)
        self._idle_run = np.where(idle, self._idle_run + 1, 0)
        self._connect_now = self._idle_run >= limit  # all of them at 0

    def step(self, state: PlantState, forecast: np.ndarray) -> Decision:
        """This step's command and its `StepStatus` (a new plan's first step, a held plan's, a fallback).

        `forecast`: the demand from `state.step` over the horizon
        (`mfd_model.demand.demand_series`).  Solver failure never raises: the
        previous plan's next step while it lasts ("fallback-plan"), then the
        default command ("default").  A station that has held EVs beside free
        chargers for `station_hold_limit` steps connects as many as they take,
        whatever the command's source.
        """
        self._count_station_holds(state)
        self._learn_capacity(state)
        decision = self._decide(state, forecast)
        decision.command = connecting_at(decision.command, self._connect_now)
        if self.capacity_gain > 0:
            self._applied = (state.step, state.n.copy(), decision.command)
        return decision

    def _learn_capacity(self, state: PlantState) -> None:
        """Update `capacity_drop` from the outflows measured during the step before `state`, if that step's
        command is this coordinator's (a state without outflows, or after a gap, teaches nothing)."""
        applied, self._applied = self._applied, None
        if applied is None or state.outflow is None or state.step != applied[0] + 1:
            return
        _, n_rdl, cmd = applied
        self.capacity_drop = capacity_drop_update(self.net, self.capacity_drop, n_rdl, cmd, state.outflow,
                                                  self.capacity_gain)

    def _decide(self, state: PlantState, forecast: np.ndarray) -> Decision:
        if not self._due(state.step):
            held = self._held(state, "plan")
            if held is not None:
                return held
            if self.control_period is None:  # the open-loop plan has ended
                return Decision(self._default, StepStatus(state.step, "after-plan"))
        plan, st = self.solve(state, forecast)
        self._last_solve_step = state.step
        if plan is not None:
            self.plan = plan
            st.predicted = plan.predicted_at(state.step)
            return Decision(plan.commands[0], st)
        held = self._held(state, "fallback-plan")
        if held is not None:
            st.source, st.predicted = "fallback-plan", held.report.predicted
            held.report = st  # the failed solve's status, so the reason stays visible
            return held
        st.source = "default"
        return Decision(self._default, st)


Observe = Callable[[PlantState, np.ndarray], tuple[PlantState, np.ndarray]]


def controller(coord: Coordinator, scenario: Scenario, observe: Observe | None = None):
    """`coord` as `mfd_model.runner.run`'s controller, forecasting the scenario's demand profile.

    `observe(state, forecast) -> (state, forecast)`: what the coordinator is
    given instead of the plant's state and the exact profile (measurement
    noise, forecast error: `mfd_sim.world.Observation`); None: those.
    """

    def decide(state: PlantState) -> Decision:
        forecast = demand_series(coord.net, scenario, state.step, coord.forecast_steps)
        if observe is not None:
            state, forecast = observe(state, forecast)
        return coord.step(state, forecast)

    return decide


@dataclass
class ClosedLoopResult:
    records: list[StepRecord]
    metrics: RunMetrics
    statuses: list[StepStatus]
    final_state: PlantState
    build_time_s: float = 0.0
    solve_times: np.ndarray = field(default_factory=lambda: np.zeros(0))


def tracking_errors(net: Network, records: list[StepRecord], statuses: list) -> np.ndarray:
    """(steps,) for every executed step, max over regions of |vehicles after it - predicted|.

    The prediction is the plan in force's (the one whose command was applied);
    NaN where the step ran on no plan (the default command, or no status).
    """
    out = np.full(len(records), np.nan)
    for i, (rec, st) in enumerate(zip(records, statuses)):
        pred = getattr(st, "predicted", None)
        if pred is not None:
            out[i] = float(np.max(np.abs(rec.density * net.length_km - pred)))
    return out


def _solve_times(statuses):
    return np.array([s.solve_time_s + s.setup_time_s for s in statuses if s.source not in ("plan", "after-plan")])


def result_of(trace: RunTrace, coord: Coordinator) -> ClosedLoopResult:
    """A coordinated run's trace with its metrics and solve times."""
    return ClosedLoopResult(trace.records, trace.metrics, trace.reports, trace.final_state, coord.build_time_s,
                            _solve_times(trace.reports))


# An open-loop plan is one large solve with no sampling interval to meet and no
# re-solve to warm-start: HiGHS's interior point without crossover, far faster
# there than the dual simplex (docs/performance.md, Solver budgets).
OPEN_LOOP_SOLVER = SolverSettings(route="highs-ipm", crossover="off", time_limit_s=4 * 3600.0)
