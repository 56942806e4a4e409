"""Perimeter metering in SUMO: how much may leave a metered region over each boundary in a step.

The budget is enforced by one of `METERING`: `gates` (the default), a gate at the end
of each boundary street out of a metered region that stops a vehicle when the budget
is used up; or `signals` (`signals.SignalTiming`), the greens of those streets at the
junctions they end at, shortened to the budget.

Mixed into `SumoPlant` (the rule: `bridge`); it works on the plant's book
(`vehicles`), its gates (`_budget`, `_gate_carry`, `_gated`, `_gate_of`) and its
signal timing (`signals`, None with gates), set up in `SumoPlant.__init__`.
"""

from __future__ import annotations

import numpy as np

from mfd_model.command import PlantCommand, outflow_share_sum
from mfd_model.laws import sending_flow
from mfd_sim.sumo.fleet import NETWORK, QUEUE_PARK_S

METERING = ("gates", "signals")


class PerimeterMetering:
    """How many vehicles each boundary lets through in a step, and the gates or signals that hold the rest."""

    def _meter(self, cmd: PlantCommand) -> None:
        """At a step's start: the step's budgets, put into effect by the gates or by the signals."""
        budget = self._budgets(cmd)
        if self.signals is None:
            self._budget = budget
            self._open_gates()
        else:  # `_budget` stays unlimited: no vehicle is ever stopped by a gate
            self.signals.apply(budget)

    def _held(self) -> int:
        """Vehicles metering holds after a step: stopped at the gates, or standing at the metered streets' red."""
        return len(self._gate_of) if self.signals is None else self.signals.held()

    def _budgets(self, cmd: PlantCommand) -> np.ndarray:
        """(E,) vehicles that may cross each directed region edge this step; inf where nothing is metered.

        A command meters a layer by sending less than its whole sending flow (shares summing
        to less than 1). Over a boundary of a metered region it lets through what the plant
        would: the shares of the sending flow `S_rdl` at the measured state, the model's
        MFD being the network file's (calibrated) one.
        """
        net = self.net
        S = sending_flow(net, self.state.n)
        held = (outflow_share_sum(net, cmd) < 1.0 - 1e-6) & (S > 0)
        metered = held.any(axis=(1, 2))
        want = (cmd.route * S[net.edges[:, 0]]).sum(axis=(1, 2)) + self._gate_carry
        budget = np.floor(want + 1e-9)
        self._gate_carry = np.where(metered[net.edges[:, 0]], np.clip(want - budget, 0.0, 1.0), 0.0)
        return np.where(metered[net.edges[:, 0]], budget, np.inf)

    def _open_gates(self) -> None:
        """At a step's start: let through, front first, as many gated vehicles as each edge's new budget."""
        for e, queue in enumerate(self._gated):
            n = len(queue) if not np.isfinite(self._budget[e]) else int(min(len(queue), self._budget[e]))
            for _ in range(n):
                vid = queue.popleft()
                del self._gate_of[vid]
                if self.vehicles[vid].status != NETWORK:
                    continue
                try:
                    if self.ts.vehicle.isStopped(vid):
                        self.ts.vehicle.resume(vid)
                    else:  # still on its way to the gate
                        self.ts.vehicle.replaceStop(vid, 0, "")
                except self.ts.TraCIException:
                    self.counts["gate_errors"] += 1

    def _close_gate(self, vid: str, road: str, e: int) -> None:
        lane = self.ts.vehicle.getLaneIndex(vid)
        try:
            self.ts.vehicle.setStop(vid, road, pos=self.scn.edge_length[road] - 1.0, laneIndex=lane,
                                    duration=QUEUE_PARK_S)
        except self.ts.TraCIException:  # too close to stop: it crosses, over the budget
            return
        self._gate_of[vid] = e
        self._gated[e].append(vid)
