"""Perimeter metering in SUMO: how much may leave a metered region over each boundary in a step.

The budget is enforced by one of `METERING`: `gates` (the default), a gate at the end
of each boundary street out of a metered region that stops a vehicle when the budget
is used up; or `signals` (`signals.SignalTiming`), the greens of those streets at the
junctions they end at, shortened to the budget.

A gate stops only the vehicles sent over its boundary (`_Veh.sent_over`): the
budget is the command's flow over that boundary, and only they are in it.  A vehicle
whose street path to where it was sent (a boundary, a station, its destination street)
dips into a neighbour crosses that neighbour's boundary as the streets let it; gating
it there would hold it on a boundary the plan never sent it over, for as long as the
plan keeps that boundary shut (for good, when the plan gives it no flow at all).  So
the gates need no limit on how long they hold: a vehicle waits as long as the plan
keeps the boundary it was sent over shut, as in the model.

Mixed into `SumoPlant` (the rule: `bridge`); it works on the plant's book
(`vehicles`), its gates (`_budget`, `_gate_carry`, `_gated`, `_gate_of`) and its
signal timing (`signals`, None with gates), set up in `SumoPlant.__init__`.
"""

from __future__ import annotations

import numpy as np

from mfd_model.command import PlantCommand, outflow_share_sum
from mfd_model.laws import sending_flow
from mfd_sim.sumo.fleet import EXITED, NETWORK, QUEUE_PARK_S

METERING = ("gates", "signals")


class PerimeterMetering:
    """How many vehicles each boundary lets through in a step, and the gates or signals that hold the rest."""

    def _meter(self, cmd: PlantCommand) -> None:
        """At a step's start: the step's budgets, put into effect by the gates or by the signals."""
        budget = self._budgets(cmd)
        if self.signals is None:
            self._budget = budget
            self._gate_streets = {b: e for b, e in self._boundary_of.items() if np.isfinite(budget[e])}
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
                status = self.vehicles[vid].status
                if status == EXITED:
                    continue
                try:
                    if status == NETWORK and self.ts.vehicle.isStopped(vid):
                        self.ts.vehicle.resume(vid)
                        continue
                    # on its way to the gate, or parked at a station before it: the gate's stop alone goes (the
                    # first stop need not be the gate's: a teleport may have skipped it), never the station's
                    i = self._gate_stop(vid)
                    if i is not None:
                        self.ts.vehicle.replaceStop(vid, i, "")
                    elif status == NETWORK:
                        self.counts["gate_errors"] += 1
                except self.ts.TraCIException:
                    self.counts["gate_errors"] += 1

    def _close_gate(self, vid: str, road: str, e: int) -> None:
        lane = self.ts.vehicle.getLaneIndex(vid)
        try:
            self.ts.vehicle.setStop(vid, road, pos=self.scn.edge_length[road] - 1.0, laneIndex=lane,
                                    duration=QUEUE_PARK_S)
            i = self._gate_stop(vid)
            if i > 0:
                # too close to stop on this pass, SUMO put the gate on a later pass of the street, after the
                # vehicle's station: it would outlive the gate's book there and hold the vehicle for good
                self.ts.vehicle.replaceStop(vid, i, "")
                return
        except self.ts.TraCIException:  # too close to stop: it crosses, over the budget
            return
        self._gate_of[vid] = e
        self._gated[e].append(vid)

    def _passed_gate(self, vid: str) -> None:
        """`vid` is over its gate's boundary without the gate having let it through: off the gate's book."""
        self._gated[self._gate_of.pop(vid)].remove(vid)
        self.counts["gates_passed"] += 1

    def _gate_stop(self, vid: str) -> int | None:
        """The index of `vid`'s gate among its stops (the one stop with no stopping place), None if it has none."""
        return next((i for i, s in enumerate(self.ts.vehicle.getStops(vid)) if not s.stoppingPlaceID), None)
