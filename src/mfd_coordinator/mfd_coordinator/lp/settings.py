"""The LP's settings (`ProblemSettings`): horizon, stages, strategy, and the terms and weights of the objective.

With the choices they are made from (`STRATEGIES`, `CLEARANCE`) and the horizon every
entry point defaults to (`DEFAULT_HORIZON`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfd_coordinator.lp.stages import stage_lengths
from mfd_model.network import Network

CLEARANCE = ("regions", "buffers", "chargers")  # ProblemSettings.terminal_clearance
STRATEGIES = ("proposed", "wdm", "nc", "sp")
# The rolling horizon every entry point defaults to (mfd-experiment, the
# coordinator node, mfd-suite, make run), chosen by measurement: the longer
# horizons miss the solve-time targets (docs/performance.md, Horizon and quality).
DEFAULT_HORIZON = 20


@dataclass(frozen=True)
class ProblemSettings:
    horizon: int = DEFAULT_HORIZON  # steps the prediction covers
    strategy: str = "proposed"
    # stages: the first `fine_steps` one step long (None: all of them), the rest
    # `coarse_step` steps long (`stage_lengths`)
    fine_steps: int | None = None
    coarse_step: int = 1
    # How a stage longer than one step moves vehicles: "mfd", as a step does (at
    # most one region a stage, outflows bounded at the stage's start state), or
    # "point-queue": no free-flow bound, so a vehicle may cross several regions in
    # one stage, each region passing at most its capacity q_c L T_s a step (and
    # the MFD's congested branch, the receiving and entry capacities as before),
    # each crossing priced at its free-flow time.  Where a region is crossed in
    # less than a stage, "mfd" holds every vehicle a whole stage in it (so its
    # accumulation, and its congestion, grow with the stage); "point-queue"
    # counts only what capacity holds back (the long-horizon guide's stages).
    coarse_model: str = "mfd"
    # The long-horizon guide (lp/guide.py): every `guide_period` steps a coarse LP
    # of `guide_period`-step stages over `guide_horizon` steps is solved, and its
    # marginal values price what is left at this LP's horizon end (docs/model.md
    # §8.4).  0: no guide, the free-flow cost-to-go alone.
    guide_period: int = 0
    guide_horizon: int = 120
    # "penalty": rolling horizon, unfulfilled charging at the horizon's end costs
    # `unfulfilled_weight` vehicle-steps each; "hard": S^d(T) - S^c(T) = 0 (open loop).
    fulfilment: str = "penalty"
    unfulfilled_weight: float | None = None  # default: see `weight`
    # wdm: a buffered vehicle costs this many times a vehicle in the network
    wdm_buffer_weight: float = 1000.0
    # A transfer costs this many vehicle-steps: breaks the many exact ties between
    # equally fast routes (degenerate LPs stall the simplex method) and rules out
    # pointless back-and-forth moves. Small against the one vehicle-step that a
    # step in the network costs.
    transfer_cost: float = 1e-3
    # A queued EV costs this many vehicle-steps per step on top of the one a step
    # in the system costs: where a saturated bottleneck makes connecting now or
    # later cost the same, the EV connects as soon as a charger is free.
    queue_cost: float = 0.0
    # An EV due to leave its charger whose region has no room stays connected one
    # more step (the plant's rule, docs/model.md §6 / plant step 5a). In the LP
    # such a held release costs this many vehicle-steps per step: a last resort
    # that keeps the problem feasible from any measured state (a region near jam
    # density with known releases due would otherwise make it infeasible).
    held_release_weight: float = 1e6
    # Terminal cost-to-go (docs/model.md §4): every vehicle left at the horizon's
    # end costs a lower bound of its remaining time (charge still to do, free-flow
    # travel to its destination), so postponing anything past the horizon is
    # strictly worse than doing it now. Off only to measure what it does.
    terminal_cost: bool = True
    # On top of the terminal cost, what the vehicles left at the horizon's end lose
    # to capacity (lower bounds; `build_problem`), any of:
    # "regions": a region sends at most q_c L T_s a step, so the m-th of its N
    #   vehicles leaves no earlier than m / capacity steps on (`clearance_cuts`);
    # "buffers": the same for an origin's buffer at its entry capacity b_max T_s;
    # "chargers": a charger taken after the horizon is held for the shortest
    #   charge, so EVs still waiting beyond the chargers free then wait on.
    # Default "chargers" alone, by measurement: it lets H = 20 see that short
    # charges first free chargers sooner; "regions" and "buffers" made sp and
    # light nc worse (docs/performance.md, Horizon and quality).
    terminal_clearance: tuple[str, ...] = ("chargers",)

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy: unknown strategy {self.strategy!r} (one of {', '.join(STRATEGIES)})")
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"horizon: must be a positive whole number of steps, got {self.horizon!r}")
        if self.fulfilment not in ("penalty", "hard"):
            raise ValueError(f"fulfilment: 'penalty' or 'hard', got {self.fulfilment!r}")
        if self.fine_steps is not None and (not isinstance(self.fine_steps, (int, np.integer)) or self.fine_steps < 1):
            raise ValueError(f"fine_steps: must be a positive whole number of steps or None, got {self.fine_steps!r}")
        if self.coarse_model not in ("mfd", "point-queue"):
            raise ValueError(f"coarse_model: 'mfd' or 'point-queue', got {self.coarse_model!r}")
        for name, least in (("guide_period", 0), ("guide_horizon", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                raise ValueError(f"{name}: must be a whole number of steps >= {least}, got {value!r}")
        if self.guide_period and not self.terminal_cost:
            raise ValueError("guide_period: the guide prices the terminal cost-to-go, which terminal_cost=False "
                             "turns off")
        if not self.queue_cost >= 0:
            raise ValueError(f"queue_cost: must be >= 0, got {self.queue_cost!r}")
        if not isinstance(self.coarse_step, (int, np.integer)) or self.coarse_step < 1:
            raise ValueError(f"coarse_step: must be a positive whole number of steps, got {self.coarse_step!r}")
        if isinstance(self.terminal_clearance, str) or not set(self.terminal_clearance) <= set(CLEARANCE):
            raise ValueError(
                f"terminal_clearance: a selection of {', '.join(CLEARANCE)}, got {self.terminal_clearance!r}")
        object.__setattr__(self, "terminal_clearance", tuple(c for c in CLEARANCE if c in self.terminal_clearance))

    @property
    def stages(self) -> tuple[int, ...]:
        """Length in steps of each stage of the LP (they sum to `horizon`)."""
        return stage_lengths(self.horizon, self.fine_steps, self.coarse_step)

    @property
    def plan_steps(self) -> int:
        """The leading one-step stages: the steps a plan has commands for."""
        st = self.stages
        return next((i for i, d in enumerate(st) if d != 1), len(st))

    def weight(self, net: Network) -> float:
        """Cost of an EV unfulfilled at the horizon's end, on top of the terminal cost.

        With the terminal cost-to-go (the default) an unconnected EV already
        costs its whole charge and its travel, so connecting it inside the
        horizon always pays; a further price per EV would reward the *number*
        of connections inside the horizon, that is short charges over long
        ones, and a long-charge EV then waits next to a free charger (measured,
        docs/model.md §8.5). So the default is 0. Without the terminal cost: the
        horizon plus the longest charge, more than any connection can cost.
        """
        if self.unfulfilled_weight is not None:
            return float(self.unfulfilled_weight)
        if self.terminal_cost:
            return 0.0
        return float(self.horizon + net.charging_steps.max())
