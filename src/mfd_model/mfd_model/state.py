"""What a network is in at a step and what happened during one: the types the plant, the coordinator
and the messages share.

`PlantState` is also what a measurement is; `StepRecord` is one step's account of vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mfd_model.laws import region_density
from mfd_model.network import Network


class InvariantViolation(RuntimeError):
    """The plant found a state that breaks the model's physics."""


@dataclass
class PlantState:
    """Everything the plant (and the coordinator) needs to continue from step k."""

    step: int
    n: np.ndarray  # (R, D, G) vehicles in the network
    buffer: np.ndarray  # (O, D, G) vehicles waiting before entry
    queue: np.ndarray  # (R, D, G) EVs queued at stations (group 0 always 0)
    release: np.ndarray  # (R, D, G, S) connected EVs leaving the charger during step k+s
    requested: float = 0.0  # cumulative vehicles that requested entry (S^a)
    exited: float = 0.0  # cumulative vehicles that reached their destination (S^b)
    ev_requested: float = 0.0  # cumulative EVs with charging demand (S^d)
    connected: float = 0.0  # cumulative EV connections to a charger (S^c)
    # (R,) vehicles that left each region during step k-1 (over a boundary, to a station, at their
    # destination), as the plant measured them; None: not measured (a coordinator then keeps its
    # model's capacities, `mfd_coordinator.capacity`)
    outflow: np.ndarray | None = None

    def copy(self) -> "PlantState":
        return PlantState(
            self.step,
            self.n.copy(),
            self.buffer.copy(),
            self.queue.copy(),
            self.release.copy(),
            self.requested,
            self.exited,
            self.ev_requested,
            self.connected,
            None if self.outflow is None else self.outflow.copy(),
        )

    @property
    def charging(self) -> np.ndarray:
        """(R, D, G) EVs on a charger."""
        return self.release.sum(axis=-1)

    def vehicles_present(self) -> float:
        return float(self.n.sum() + self.buffer.sum() + self.queue.sum() + self.release.sum())


def empty_state(net: Network) -> PlantState:
    R, D, G, O = net.n_regions, len(net.destinations), net.n_groups, len(net.origins)
    S = max(1, int(net.charging_steps.max()))
    return PlantState(
        step=0,
        n=np.zeros((R, D, G)),
        buffer=np.zeros((O, D, G)),
        queue=np.zeros((R, D, G)),
        release=np.zeros((R, D, G, S)),
    )


@dataclass
class StepRecord:
    """What happened during one step (vehicles, not rates)."""

    step: int
    demand: float
    admitted: float
    exited: float
    transferred: float
    connected: float
    released: float
    turned_back: float
    held_release: float
    boundary_limited: int  # number of edges scaled down by B_rj
    metered: float  # vehicles the command held in their region (sending flow not sent)
    density: np.ndarray  # (R,) veh/km after the step
    queue: np.ndarray  # (R,) queued EVs after the step
    charging: np.ndarray  # (R,) EVs on chargers after the step
    in_network: float
    in_buffers: float
    in_queues: float
    on_chargers: float
    conservation_rel_error: float
    exits_by_destination: np.ndarray = field(default_factory=lambda: np.zeros(0))


# what two runs must agree on step by step to be the same trajectory
RECORD_TOTALS = ("demand", "admitted", "exited", "transferred", "connected", "released", "in_network",
                 "in_buffers", "in_queues", "on_chargers")
RECORD_REGIONAL = ("density", "queue", "charging")


def record_difference(a: StepRecord, b: StepRecord, atol: float = 1e-9) -> str | None:
    """The first field in which two step records differ by more than `atol`, as text; None if they agree."""
    if a.step != b.step:
        return f"step {a.step} != {b.step}"
    for name in RECORD_TOTALS:
        if not abs(getattr(a, name) - getattr(b, name)) <= atol:
            return f"step {a.step} {name}: {getattr(a, name)!r} != {getattr(b, name)!r}"
    for name in RECORD_REGIONAL:
        if not np.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol):
            return f"step {a.step} {name}: {getattr(a, name)!r} != {getattr(b, name)!r}"
    return None


def trajectory_difference(got: list[StepRecord], want: list[StepRecord], atol: float = 1e-9) -> str | None:
    """Where two runs' records first differ (length, or a field beyond `atol`); None if they are the same."""
    if len(got) != len(want):
        return f"{len(got)} steps != {len(want)}"
    return next((d for d in (record_difference(a, b, atol) for a, b in zip(got, want)) if d is not None), None)


def state_fields(net: Network, state: PlantState) -> dict:
    """The fields of a step's record that describe the state after the step."""
    return dict(
        density=region_density(net, state.n),
        queue=state.queue.sum(axis=(1, 2)),
        charging=state.release.sum(axis=(1, 2, 3)),
        in_network=float(state.n.sum()),
        in_buffers=float(state.buffer.sum()),
        in_queues=float(state.queue.sum()),
        on_chargers=float(state.release.sum()),
    )
