"""Perimeter metering in SUMO: a gate at the end of each boundary street out of a metered region.

Mixed into `SumoPlant` (the rule: `bridge`); it works on the plant's book
(`vehicles`) and its gates (`_budget`, `_gate_carry`, `_gated`, `_gate_of`, set up
in `SumoPlant.__init__`).
"""

from __future__ import annotations

import numpy as np

from mfd_model.command import PlantCommand, outflow_share_sum
from mfd_model.laws import sending_flow
from mfd_sim.sumo.fleet import NETWORK, QUEUE_PARK_S


class PerimeterMetering:
    """How many vehicles each gate lets through in a step, and closing and opening the gates."""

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
