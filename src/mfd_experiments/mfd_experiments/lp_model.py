"""The coordinator's own prediction: runs on the LP's model instead of the plant.

The paper describes no simulator apart from its optimiser, so its figures are
most likely the optimiser's own trajectory. To show which differences between
such figures and ours come from the plant, a run can step on the LP's model:
each step's state is the one the plan in force predicted for it (its flows
below the MFD, its per-layer bounds), not the plant's.

* `run_on_lp_model(..., control_period=M)`: a rolling horizon on the LP's
  model; every M steps the coordinator re-solves from the predicted state.
* `run_open_loop_on_lp_model`: the open-loop plan's own trajectory (one solve
  over the whole run, hard EV fulfilment), step by step.

The records are built like the plant's (`StepRecord`), so `summarise` gives
the same metrics. A step without a plan (a failed solve with nothing to fall
back on) is left to the plant under its default command.
"""

from __future__ import annotations

import numpy as np

from mfd_coordinator.config import open_loop_config
from mfd_coordinator.coordinator import ClosedLoopResult, Coordinator, controller, result_of
from mfd_coordinator.lp.plan import Plan
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import SolverSettings
from mfd_model.command import PlantCommand
from mfd_model.laws import sending_flow
from mfd_model.network import Network, Scenario
from mfd_model.runner import run
from mfd_model.state import PlantState, StepRecord, state_fields
from mfd_sim.plant import Plant


def predicted_step(net: Network, plan: Plan, state: PlantState, demand: np.ndarray) -> tuple[PlantState, StepRecord]:
    """The state after `state.step` as the plan predicts it, and the step's record."""
    v = {k: np.maximum(a[state.step - plan.start_step], 0.0) for k, a in plan.values.items()}
    lay = plan.commands.layout
    R, D, G = lay.R, lay.D, lay.G
    ev = np.zeros(lay.M)

    def per_layer(flat_ev):  # (V,) EV layers -> (R, D, G)
        a = ev.copy()
        a[lay.ev_layers] = flat_ev
        return a.reshape(R, D, G)

    conn, held = per_layer(v["connect"]), per_layer(v["held"])
    release = np.zeros_like(state.release)
    release[..., :-1] = state.release[..., 1:]
    release[..., 0] += held
    for g in range(1, G):
        release[:, :, g, net.charging_steps[g] - 1] += conn[:, :, g]
    n = v["n"].reshape(R, D, G)
    new = PlantState(
        step=state.step + 1,
        n=n,
        buffer=v["buffer"].reshape(state.buffer.shape),
        queue=per_layer(v["queue"]),
        release=release,
        requested=state.requested + float(demand.sum()),
        exited=state.exited + float(v["exit"].sum()),
        ev_requested=state.ev_requested + float(demand[:, :, 1:].sum()),
        connected=state.connected + float(conn.sum()),
    )
    out = (v["transfer"] @ lay.edge_out.T + v["to_station"] @ lay.ev_to_layer.T + v["exit"] @ lay.exit_to_layer.T)
    new.outflow = out @ lay.layer_region.T
    present = new.vehicles_present() + new.exited
    rec = StepRecord(
        step=state.step,
        demand=float(demand.sum()),
        admitted=float(v["admit"].sum()),
        exited=float(v["exit"].sum()),
        transferred=float(v["transfer"].sum()),
        connected=float(conn.sum()),
        released=float(state.release[..., 0].sum() - held.sum()),
        turned_back=0.0,
        held_release=float(held.sum()),
        boundary_limited=0,
        metered=float(max(sending_flow(net, state.n).sum() - out.sum(), 0.0)),
        **state_fields(net, new),
        conservation_rel_error=abs(present - new.requested) / max(1.0, new.requested),
        exits_by_destination=v["exit"].copy(),
    )
    return new, rec


class LPModelPlant:
    """Steps on the LP's own model: each step's state is the one the coordinator's plan in force predicted.

    A step without a plan (a failed solve with nothing to fall back on, or an
    ended open-loop plan) is left to the plant under the command it is given.
    """

    def __init__(self, net: Network, scenario: Scenario, coord: Coordinator):
        self.net, self.scenario, self.coord = net, scenario, coord
        self._plant = Plant(net, scenario)

    @property
    def state(self) -> PlantState:
        return self._plant.state

    def step(self, command: PlantCommand | None = None) -> StepRecord:
        k, plan = self.state.step, self.coord.plan
        if plan is None or plan.command_at(k) is None:
            return self._plant.step(command)
        self._plant.state, rec = predicted_step(self.net, plan, self.state, self._plant.demand(k))
        return rec


def run_coordinator_on_lp_model(net: Network, scenario: Scenario, coord: Coordinator, max_steps=None,
                                on_step=None) -> ClosedLoopResult:
    """`coord` run on the LP's own model: each step's state is the prediction of the plan in force."""
    return result_of(run(LPModelPlant(net, scenario, coord), controller(coord, scenario), max_steps, on_step), coord)


def run_on_lp_model(
    net: Network,
    scenario: Scenario,
    problem: ProblemSettings | None = None,
    solver: SolverSettings | None = None,
    control_period: int = 1,
    max_steps: int | None = None,
    on_step=None,
) -> ClosedLoopResult:
    """Rolling horizon on the LP's own model: each step's state is the plan's prediction."""
    coord = Coordinator(net, problem, solver, control_period)
    return run_coordinator_on_lp_model(net, scenario, coord, max_steps, on_step)


def run_open_loop_on_lp_model(
    net: Network,
    scenario: Scenario,
    strategy: str = "proposed",
    horizon: int | None = None,
    solver: SolverSettings | None = None,
    on_step=None,
) -> ClosedLoopResult:
    """The open-loop plan's own trajectory (one solve, demand known, hard fulfilment), to the plan's end."""
    coord = open_loop_config(net, strategy, horizon, solver).coordinator(net)
    return run_coordinator_on_lp_model(net, scenario, coord, min(coord.horizon, net.max_steps), on_step)
