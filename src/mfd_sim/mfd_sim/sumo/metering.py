"""Perimeter metering in SUMO: how much may leave a metered region over each boundary in a step.

The budget is enforced by one of `METERING`: `gates` (the default), a gate at the end
of each boundary street out of a metered region that stops a vehicle when the budget
is used up; or `signals` (`signals.SignalTiming`), the greens of those streets at the
junctions they end at, shortened to the budget.

A boundary the command gives no flow (a budget of 0) for `GATE_HOLD_LIMIT_STEPS`
steps in a row lets every vehicle held at its gates through, and its next red starts,
as a signal's red ends within its cycle: a vehicle stopped at the end of a boundary
street has to cross it, and a command that keeps that boundary shut (nc's EVs outside
the origins have no flow anywhere; a vehicle's fastest way to its destination street
may dip into a neighbour) would otherwise hold it for good.  A boundary with a budget,
however small, is a queue that moves, and is held to it.  Such releases are counted
(`counts["gate_hold_limit"]`).

Mixed into `SumoPlant` (the rule: `bridge`); it works on the plant's book
(`vehicles`), its gates (`_budget`, `_gate_carry`, `_gated`, `_gate_of`, `_shut_since`,
`_let_through`) and its signal timing (`signals`, None with gates), set up in `SumoPlant.__init__`.
"""

from __future__ import annotations

import numpy as np

from mfd_model.command import PlantCommand, outflow_share_sum
from mfd_model.laws import sending_flow
from mfd_sim.sumo.fleet import EXITED, NETWORK, QUEUE_PARK_S

GATE_HOLD_LIMIT_STEPS = 10  # the longest red of a boundary given no flow (the station hold limit alike)

METERING = ("gates", "signals")


class PerimeterMetering:
    """How many vehicles each boundary lets through in a step, and the gates or signals that hold the rest."""

    def _meter(self, cmd: PlantCommand) -> None:
        """At a step's start: the step's budgets, put into effect by the gates or by the signals."""
        budget = self._budgets(cmd)
        if self.signals is None:
            self._budget = budget
            shut = budget == 0.0
            self._shut_since = np.where(shut, np.minimum(self._shut_since, self.state.step), np.inf)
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
        k = self.state.step
        # a vehicle the hold limit let through crosses over the budget: its street is not gated for it again
        self._let_through = {vid: road for vid, road in self._let_through.items() if self._street_of.get(vid) == road}
        for e, queue in enumerate(self._gated):
            shut_too_long = bool(queue) and k - self._shut_since[e] + 1 >= GATE_HOLD_LIMIT_STEPS
            if shut_too_long:  # its budget is 0: all go, and the next red starts
                self.counts["gate_hold_limit"] += len(queue)
                self._shut_since[e] = k + 1
                n = len(queue)
            else:
                n = len(queue) if not np.isfinite(self._budget[e]) else int(min(len(queue), self._budget[e]))
            for _ in range(n):
                vid = queue.popleft()
                del self._gate_of[vid]
                if shut_too_long:
                    self._let_through[vid] = self._street_of.get(vid, "")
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

    def _gate_stop(self, vid: str) -> int | None:
        """The index of `vid`'s gate among its stops (the one stop with no stopping place), None if it has none."""
        return next((i for i, s in enumerate(self.ts.vehicle.getStops(vid)) if not s.stoppingPlaceID), None)
