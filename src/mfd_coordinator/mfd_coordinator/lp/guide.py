"""The long-horizon guide: a coarse LP whose marginal values price what the rolling LP leaves at its horizon's end.

A short horizon values a vehicle left at its end at a free-flow lower bound
(`terminal.terminal_costs`), which misses the capacity that vehicle will still
use (docs/model.md §4).  The guide is the same program (strategy, network,
demand) over `guide_horizon` steps: one step, then stages of `guide_period`
steps as point queues (`ProblemSettings.coarse_model`), re-solved from the
measured state every `guide_period` steps.  Its stage ends fall on the clock,
so consecutive solves share their structure and warm starts stay good.

The dual of a state's balance in stage k is what one more vehicle of that
layer at the end of stage k costs the guide from then on, that stage's own
count included; less that count it is the vehicle's cost-to-go.  The rolling
LP's terminal value of a layer is its free-flow bound plus what the guide's
cost-to-go exceeds the guide's own free-flow cost by (the capacity price),
interpolated between the stage ends around the fine horizon's end.

A vehicle's value does not see the charger an EV connected inside the fine
horizon still holds after it.  Without a price on that, an EV waiting at the
horizon's end costs the same whatever its charge, and the rolling LP loses the
order that serves short charges first (heavy / nc: at step 100, 678 EVs of
20-minute charges held at the origins against 487 of 40-minute ones, 138
against 780 without the guide).  The dual of a station's charger bound at the
end of guide stage k is what one charger more there would save
(`charger_price`, per step of the stage), and a connection pays it for each
step past the fine horizon that it holds its charger.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mfd_coordinator.lp.problem import TERMINAL_VALUES, CoordinatorProblem, LPParameters, build_problem
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolverSettings
from mfd_coordinator.lp.stages import stage_starts
from mfd_coordinator.lp.terminal import shortest_charge
from mfd_model.network import Network


def guide_settings(fine: ProblemSettings) -> ProblemSettings:
    """The guide's LP: the fine LP's strategy and terms, one step, then point-queue stages of `guide_period` steps."""
    K = fine.guide_period
    stages = max(1, int(np.ceil((fine.guide_horizon - 1) / K)))
    return dataclasses.replace(fine, horizon=1 + K * stages, fine_steps=1, coarse_step=K,
                               coarse_model="point-queue", guide_period=0)


class LongHorizonGuide:
    """The guide of one rolling LP: `update` when `due`, then `terminal_values` for each fine solve."""

    def __init__(self, net: Network, fine: ProblemSettings, solver: SolverSettings | None = None):
        if fine.guide_period < 1:
            raise ValueError("guide_period: the guide needs stages of at least one step")
        S = shortest_charge(net)
        if S and fine.guide_period > S:
            # a charge shorter than a stage would start and end inside it, and the
            # chargers, counted at the stages' ends, would never see it
            raise ValueError(f"guide_period: {fine.guide_period} steps, longer than the shortest charge ({S} steps)")
        self.fine = fine
        self.settings = guide_settings(fine)
        self.cpb: CoordinatorProblem = build_problem(net, self.settings)
        lay = self.cpb.layout
        rr, dd, _ = np.unravel_index(lay.ev_layers, (lay.R, lay.D, lay.G))
        self._released_layer = np.ravel_multi_index((rr, dd, np.zeros_like(rr)), (lay.R, lay.D, lay.G))
        # what the guide's point queues charge a vehicle in an empty network: the
        # free-flow bounds, but a group-0 vehicle in a region still pays its crossing
        # there (the rolling LP counts that step at its horizon's last step)
        ff = self.cpb.free_flow_terminal
        g0 = np.unravel_index(np.arange(lay.M), (lay.R, lay.D, lay.G))[2] == 0
        self._uncongested = {"n": ff["n"] + g0, "buffer": ff["buffer"], "queue": ff["queue"],
                             "released_late": ff["released_late"]}
        self.lp = LPSolver(self.cpb, solver)
        self.lp.keep_duals = True
        self.solved_at: int | None = None
        self.tried_at: int | None = None  # the last step a solve was attempted at, solved or not
        self._values: dict[str, np.ndarray] | None = None  # name -> (stages, size): cost-to-go after each stage end
        self.charger_price: np.ndarray | None = None  # (stages, R): a station's charger in each stage, per step
        self.solves = 0
        self.failures = 0
        self.last = None  # the last solve's `SolveResult`

    @property
    def period(self) -> int:
        return self.fine.guide_period

    @property
    def horizon(self) -> int:
        """Steps of demand forecast the guide needs from its solve on."""
        return self.settings.horizon

    def due(self, step: int) -> bool:
        """Re-solve at this step: the first time, and every `period` steps with its stage ends on the clock.

        A failed solve is tried again on the clock too, not at the next step: a guide that
        fails at the time limit would otherwise take that long at every step.
        """
        return self.tried_at is None or (step + 1) % self.period == 0 and step != self.tried_at

    def update(self, values: LPParameters, step: int) -> bool:
        """Solve the guide at `values` (over its horizon) at `step`; False (the last prices kept) if it fails."""
        self.last = res = self.lp.solve(values)
        self.tried_at = step
        if not res.ok:
            self.failures += 1
            return False
        self.solves += 1
        self.solved_at = step
        counts = np.asarray(self.settings.stages, dtype=float)[:, None]
        # one vehicle more on the right-hand side of stage k's balance is one more at
        # its end: the dual is its cost from then on, the stage's own count included
        values = {state: self.lp.equality_dual(res, self.cpb.balances[state]) - counts
                  for state in ("n", "buffer", "queue")}
        # an EV released at the horizon's end is a group-0 vehicle of its station's
        # region from then on, counted from its release on (one count more)
        values["released_late"] = values["n"][:, self._released_layer] + 1.0
        self._values = {name: values[state] for name, state in TERMINAL_VALUES.items()}
        # what a charger more at each stage's end would save (the dual of `chargers <= its number`),
        # per step of the stage, so that a charger held for part of a stage pays that part
        self.charger_price = np.maximum(-self.lp.bound_dual(res, "chargers"), 0.0) / counts
        return True

    def terminal_values(self, step: int) -> dict[str, np.ndarray]:
        """The fine LP's terminal values for a solve at `step` (its horizon ends after step + H - 1)."""
        ff = self.cpb.free_flow_terminal
        if self._values is None:
            return {name: ff[state] for name, state in TERMINAL_VALUES.items()}
        ends = self.solved_at + np.cumsum(self.settings.stages)  # step after each stage's end
        at = step + self.fine.horizon
        out = {}
        for name, state in TERMINAL_VALUES.items():
            table = self._values[name]
            k = int(np.clip(np.searchsorted(ends, at), 1, len(ends) - 1))
            w = float(np.clip((at - ends[k - 1]) / (ends[k] - ends[k - 1]), 0.0, 1.0))
            value = (1 - w) * table[k - 1] + w * table[k]
            # the free-flow bound plus what the guide's capacities add to it
            out[name] = ff[state] + np.maximum(value - self._uncongested[state], 0.0)
        out["terminal_charger"] = self._charger_holding(step)
        return out

    def _charger_holding(self, step: int) -> np.ndarray:
        """(K, V) what a connection in each fine stage pays for the charger it holds past the fine horizon."""
        lay = self.cpb.layout
        taus = self.cpb.net.charging_steps[lay.ev_group].astype(float)
        # counted after step x at "time" x + 1: the fine LP counts its chargers up to time step + H,
        # an EV connected at step c holds its charger up to time c + tau, a guide stage k of w_k
        # steps spans the times (end_k - w_k, end_k]
        since = float(step + self.fine.horizon)
        until = step + stage_starts(self.fine.stages)[:, None] + taus[None, :]  # (K, V)
        w = np.asarray(self.settings.stages, dtype=float)
        ends = self.solved_at + np.cumsum(w)
        held = np.clip(np.minimum(until[:, :, None], ends) - np.maximum(since, ends - w), 0.0, None)  # (K, V, stages)
        return np.einsum("kvs,sv->kv", held, self.charger_price[:, lay.ev_region_index])
