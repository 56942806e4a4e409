"""The rolling-horizon coordinator and the open-loop / closed-loop runs.

`Coordinator.command(state, forecast)` is what a control loop calls every
step.  Every `control_period` steps (or when it has no usable plan) it
re-solves the LP from the measured state and returns the plan's first
command; in between it returns the next command of the current plan.

Solver failure (infeasible, numerical trouble, time limit, a solver error) never
raises: the coordinator keeps the previous plan and returns its next step
("previous plan shifted one step") while that plan lasts, then the plant's
default command.  `Coordinator.last_status` tells the caller which happened.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.plan import EXECUTIONS, Plan, planned_commands
from mfd_coordinator.lp.problem import DEFAULT_HORIZON, ProblemSettings, build_problem
from mfd_coordinator.lp.solvers import LPSolver, SolverSettings
from mfd_sim.command import PlantCommand, default_command
from mfd_sim.metrics import RunMetrics, summarise
from mfd_sim.model import demand_series
from mfd_sim.network import Network, Scenario
from mfd_sim.plant import Plant, PlantState, StepRecord
from mfd_sim.runner import run_is_over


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


class Coordinator:
    def __init__(
        self,
        net: Network,
        strategy: str = "proposed",
        horizon: int = DEFAULT_HORIZON,
        control_period: int = 1,
        solver: SolverSettings | None = None,
        problem: ProblemSettings | None = None,
        execution: str = "predicted",
        fine_steps: int | None = None,
        coarse_step: int = 1,
    ):
        """`fine_steps`, `coarse_step`: the LP's stages (`ProblemSettings`), when `problem` is not given."""
        if control_period < 1:
            raise ValueError(f"control_period: must be a positive whole number of steps, got {control_period!r}")
        self.net = net
        self.settings = problem or ProblemSettings(
            horizon=horizon, strategy=strategy, fine_steps=fine_steps, coarse_step=coarse_step
        )
        if control_period > self.settings.plan_steps:
            raise ValueError(
                f"control_period: {control_period} steps, more than the plan's {self.settings.plan_steps} one-step "
                "stages (fine_steps): a held plan can only execute one-step stages"
            )
        self.control_period = control_period
        if execution not in EXECUTIONS:
            raise ValueError(f"execution: {execution!r} (one of {', '.join(EXECUTIONS)})")
        # the basis of a held plan's shares (plan.py): its predicted states or the measured ones
        self.execution = execution
        t = time.perf_counter()
        self.cpb = build_problem(net, self.settings)
        self.lp = LPSolver(self.cpb, solver)
        self.build_time_s = time.perf_counter() - t
        self.plan: Plan | None = None
        self._default = default_command(net)
        self._last_solve_step: int | None = None
        self.last_status: StepStatus | None = None

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    def solve(self, state: PlantState, forecast: np.ndarray) -> tuple[Plan | None, StepStatus]:
        """Solve from `state`; returns the new plan (None on failure) and the status."""
        values = lp_parameters(self.net, self.cpb.layout, state, forecast, self.horizon)
        res = self.lp.solve(values, self._time_limit(state.step))
        st = StepStatus(state.step, "solve", res.status, res.solve_time_s, res.setup_time_s, res.iterations,
                        res.objective, res.method)
        if not res.ok:
            return None, st
        # a plan has commands for its one-step stages; the longer ones only look ahead
        fine = self.settings.plan_steps
        flows = {name: a[:fine] for name, a in res.values.items()}
        try:
            cmds = planned_commands(
                self.net, self.cpb.layout, flows, values,
                admit_all=self.settings.strategy == "wdm", execution=self.execution,
            )
        except ValueError as err:  # a plan that cannot be turned into a valid command is a failure
            st.solver_status = f"bad plan: {err}"
            return None, st
        return Plan(state.step, cmds, res.objective, res.status, cmds.predicted, flows), st

    def _time_limit(self, step: int) -> float | None:
        """None (the solver's limit) while a plan covers `step`; else at least one sampling interval.

        With no plan to fall back on (the first solve, or every plan run out),
        a failed solve leaves only the uncontrolled default command, so the
        solve may take the whole interval the command is for.  On 144 regions
        the first, cold solve takes about 42 s, more than the default 30 s.
        """
        if self.plan is not None and self.plan.valid_until >= step:
            return None
        return max(self.lp.settings.time_limit_s, self.net.sampling_time_s)

    def command(self, state: PlantState, forecast: np.ndarray) -> PlantCommand:
        due = (
            self.plan is None
            or self._last_solve_step is None
            or state.step - self._last_solve_step >= self.control_period
        )
        # a plan's command is built only when it is applied (or fallen back on)
        held = None if due else self.plan.command_at(state.step, state)
        if held is not None:
            self.last_status = StepStatus(state.step, "plan", predicted=self.plan.predicted_at(state.step))
            return held
        plan, st = self.solve(state, forecast)
        self._last_solve_step = state.step
        if plan is not None:
            self.plan = plan
            st.predicted = plan.predicted_at(state.step)
            self.last_status = st
            return plan.commands[0]
        held = self.plan.command_at(state.step, state) if self.plan is not None else None
        st.source = "fallback-plan" if held is not None else "default"
        if held is not None:
            st.predicted = self.plan.predicted_at(state.step)
        self.last_status = st
        return held if held is not None else self._default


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


def run_closed_loop(
    net: Network,
    scenario: Scenario,
    strategy: str = "proposed",
    horizon: int = DEFAULT_HORIZON,
    control_period: int = 1,
    solver: SolverSettings | None = None,
    max_steps: int | None = None,
    on_step=None,
    coordinator: Coordinator | None = None,
    execution: str = "predicted",
    fine_steps: int | None = None,
    coarse_step: int = 1,
) -> ClosedLoopResult:
    """Rolling horizon on the plant: measure, solve every `control_period` steps, apply.

    `execution`: the basis of a held plan's shares (`plan.py`), its predicted
    states or the measured ones. `fine_steps`, `coarse_step`: the LP's stages.
    """
    coord = coordinator or Coordinator(net, strategy, horizon, control_period, solver, execution=execution,
                                       fine_steps=fine_steps, coarse_step=coarse_step)
    return control_loop(net, scenario, coord, net.max_steps if max_steps is None else max_steps, on_step)


def control_loop(net: Network, scenario: Scenario, coord: Coordinator, limit: int, on_step=None,
                 advance=None) -> ClosedLoopResult:
    """Measure, ask `coord` for a command, advance, until the run is over or `limit` steps.

    `advance(plant, command, coord) -> StepRecord` moves the state on; by
    default the plant applies the command (`lp_model` advances on the LP's
    own prediction instead).
    """
    plant = Plant(net, scenario)
    records, statuses = [], []
    while plant.state.step < limit and not run_is_over(net, scenario, plant.state):
        forecast = demand_series(net, scenario, plant.state.step, coord.horizon)
        cmd = coord.command(plant.state, forecast)
        rec = plant.step(cmd) if advance is None else advance(plant, cmd, coord)
        records.append(rec)
        statuses.append(coord.last_status)
        if on_step is not None:
            on_step(rec, coord.last_status)
    return ClosedLoopResult(
        records, summarise(net, records), statuses, plant.state, coord.build_time_s, _solve_times(statuses)
    )


def run_open_loop(
    net: Network,
    scenario: Scenario,
    strategy: str = "proposed",
    horizon: int | None = None,
    solver: SolverSettings | None = None,
    fulfilment: str = "hard",
    on_step=None,
) -> ClosedLoopResult:
    """One solve over the whole run (demand known), its plan executed on the plant.

    `horizon` defaults to the run length `max_run_min`; with `fulfilment="hard"`
    every EV that requested entry must be connected by the end (eq. C_fulfillment).
    After the plan ends the plant gets its default command.  `on_step(record,
    status)`, if given, is called after every plant step; `status` is the
    solve's status on the first step and None after it.
    """
    H = horizon or net.max_steps
    problem = ProblemSettings(horizon=H, strategy=strategy, fulfilment=fulfilment)
    coord = Coordinator(net, solver=solver, problem=problem)
    coord.control_period = H + 1
    plant = Plant(net, scenario)
    forecast = demand_series(net, scenario, 0, H)
    plan, st = coord.solve(plant.state, forecast)
    statuses = []
    records = []
    while plant.state.step < net.max_steps and not run_is_over(net, scenario, plant.state):
        k = plant.state.step
        cmd = plan.command_at(k, plant.state) if plan is not None else None
        records.append(plant.step(cmd))
        # the one solve's status first, then one per executed step of its plan
        statuses.append(st if k == 0 else StepStatus(k, "plan" if cmd is not None else "after-plan"))
        statuses[-1].predicted = plan.predicted_at(k) if plan is not None else None
        if on_step is not None:
            on_step(records[-1], st if len(records) == 1 else None)
    if not statuses:
        statuses = [st]
    if plan is None:
        statuses[0].source = "default"
    return ClosedLoopResult(
        records, summarise(net, records), statuses, plant.state, coord.build_time_s, _solve_times(statuses)
    )
