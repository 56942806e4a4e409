"""The coordinator run on a plant from an empty network: rolling horizon (closed loop) and open loop.

Both go through `mfd_model.runner.run`, the one run loop, with the
coordinator as its controller; the plant defaults to the MFD plant of
`mfd_sim.plant`, and any plant of the same shape (`mfd_sim.world`'s uncertain
plant, SUMO's) can take its place.
"""

from __future__ import annotations

from mfd_coordinator.config import open_loop_config
from mfd_coordinator.coordinator import ClosedLoopResult, Coordinator, Observe, controller, result_of
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import SolverSettings
from mfd_model.network import Network, Scenario
from mfd_model.runner import Steppable, run
from mfd_sim.plant import Plant


def run_closed_loop(
    net: Network,
    scenario: Scenario,
    problem: ProblemSettings | None = None,
    solver: SolverSettings | None = None,
    control_period: int = 1,
    execution: str = "predicted",
    max_steps: int | None = None,
    on_step=None,
    coordinator: Coordinator | None = None,
    plant: Steppable | None = None,
    observe: Observe | None = None,
) -> ClosedLoopResult:
    """Rolling horizon on the plant: measure, solve every `control_period` steps, apply.

    From an empty network until every vehicle has exited (or `max_steps`);
    `on_step(record, status)` after every step.  `coordinator`, if given,
    replaces the one built from the settings; `plant` (default: `Plant(net,
    scenario)`, empty) and `observe` (see `controller`) put the coordinator
    in a world that is not its model (`mfd_sim.world`).
    """
    coord = coordinator or Coordinator(net, problem, solver, control_period, execution)
    plant = plant if plant is not None else Plant(net, scenario)
    return result_of(run(plant, controller(coord, scenario, observe), max_steps, on_step), coord)


def run_open_loop(
    net: Network,
    scenario: Scenario,
    strategy: str = "proposed",
    horizon: int | None = None,
    solver: SolverSettings | None = None,
    on_step=None,
    plant: Steppable | None = None,
    observe: Observe | None = None,
) -> ClosedLoopResult:
    """One solve over the whole run (demand known, hard EV fulfilment), its plan executed on the plant.

    `horizon` defaults to the run length `max_run_min`: every EV that
    requested entry must be connected by its end (eq. C_fulfillment).  After
    the plan ends the plant gets its default command.  `plant`, `observe`:
    as in `run_closed_loop`.
    """
    coord = open_loop_config(net, strategy, horizon, solver).coordinator(net)
    plant = plant if plant is not None else Plant(net, scenario)
    return result_of(run(plant, controller(coord, scenario, observe), None, on_step), coord)
