"""Run the plant to the end under a controller (a callable state -> command)."""

from __future__ import annotations

from typing import Callable

from .command import PlantCommand
from .metrics import RunMetrics, summarise
from .network import Network, Scenario
from .plant import Plant, PlantState, StepRecord

Controller = Callable[[PlantState], "PlantCommand | None"]

EXITED_RTOL = 1e-6  # vehicles left, relative to those that requested entry, counted as none


def everyone_exited(present: float, requested: float) -> bool:
    """No vehicle is left in the network, buffers, queues or chargers (to EXITED_RTOL of the demand)."""
    return present <= EXITED_RTOL * max(1.0, requested)


def run_is_over(net: Network, scenario: Scenario, state: PlantState) -> bool:
    """Demand has ended and every vehicle has exited (or the run hit max_run_min)."""
    if state.step >= net.max_steps:
        return True
    demand_over = state.step * net.sampling_time_s / 60.0 >= scenario.end_min
    return demand_over and everyone_exited(state.vehicles_present(), state.requested)


def run_plant(
    net: Network,
    scenario: Scenario,
    controller: Controller | None = None,
    max_steps: int | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
) -> tuple[list[StepRecord], RunMetrics, Plant]:
    """Step the plant until `run_is_over` (or `max_steps`), asking `controller` each step."""
    plant = Plant(net, scenario)
    records: list[StepRecord] = []
    limit = net.max_steps if max_steps is None else max_steps
    while plant.state.step < limit and not run_is_over(net, scenario, plant.state):
        cmd = controller(plant.state) if controller is not None else None
        rec = plant.step(cmd)
        records.append(rec)
        if on_step is not None:
            on_step(rec)
    return records, summarise(net, records), plant
