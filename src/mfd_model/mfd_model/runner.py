"""The run loop: a plant stepped to the end of its run under a controller.

Every ROS-free run (the closed and the open loop, on the plant or on the LP's
own model, the benchmark, the fault runs) goes through `run`, so they share
one stopping rule and one record of what the controller decided.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from mfd_model.command import PlantCommand
from mfd_model.metrics import RunMetrics, summarise
from mfd_model.network import Network, Scenario
from mfd_model.state import PlantState, StepRecord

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


@dataclass
class Decision:
    """A controller's answer for one step."""

    command: PlantCommand | None = None  # None: the plant's default command (no control)
    report: Any = None  # the controller's account of the step, kept per step (the coordinator's StepStatus)


class Steppable(Protocol):
    """What `run` steps: the plant, or anything that advances a `PlantState` like it."""

    net: Network
    scenario: Scenario
    state: PlantState

    def step(self, command: PlantCommand | None = None) -> StepRecord: ...


Controller = Callable[[PlantState], Decision]


@dataclass
class RunTrace:
    """One run, step by step: the plant's records and the controller's reports."""

    net: Network
    records: list[StepRecord] = field(default_factory=list)
    reports: list = field(default_factory=list)
    final_state: PlantState | None = None

    @property
    def metrics(self) -> RunMetrics:
        return summarise(self.net, self.records)


def run(
    plant: Steppable,
    controller: Controller | None = None,
    max_steps: int | None = None,
    on_step: Callable[[StepRecord, Any], None] | None = None,
) -> RunTrace:
    """Ask `controller` for each step's command and step `plant`, until `run_is_over` or `max_steps`.

    No controller: the plant's default command every step.  `on_step(record,
    report)` is called after every step.
    """
    net = plant.net
    limit = net.max_steps if max_steps is None else max_steps
    trace = RunTrace(net)
    while plant.state.step < limit and not run_is_over(net, plant.scenario, plant.state):
        decision = controller(plant.state) if controller is not None else Decision()
        rec = plant.step(decision.command)
        trace.records.append(rec)
        trace.reports.append(decision.report)
        if on_step is not None:
            on_step(rec, decision.report)
    trace.final_state = plant.state
    return trace
