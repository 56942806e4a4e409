"""Charging stations in SUMO: chargers and queue places held, taken and freed.

Mixed into `SumoPlant` (the rule: `bridge`); it works on the plant's book
(`vehicles`) and its stations (`_chargers_held`, `_queue_held`, `_on_chargers`,
`_queued`, `_release_budget`, `_ev_waits`, set up in `SumoPlant.__init__`).

The longest an EV waits beside free chargers is counted per EV
(`longest_ev_wait_steps`): the station's count (`mfd_model.metrics`) sees a run of
steps where, each step, another EV arrives after the step's release, one that was
sent to the queue minutes before while the station was full.
"""

from __future__ import annotations

from mfd_sim.sumo.fleet import CHARGING, NETWORK, QUEUE, QUEUE_PARK_S, _Veh


class ChargingStations:
    """An EV sent to a station, parked there, released from its queue, or freed of a stop a teleport skipped."""

    def _after_teleport(self, vid: str, v: _Veh) -> None:
        """A teleport (SUMO's way out of a jam) moves a vehicle on along its route, past what it jumps over.

        A station stop jumped over frees what was held there.  A region it was
        sent to and jumped over would never be entered, so the vehicle would
        never draw again (and an EV never charge): it draws again where it lands.
        """
        if v.target in ("charge", "queue") and not self._has_station_stop(vid):
            self._station_lost(v)
            self.counts["stops_skipped_by_teleport"] += 1
        elif v.target == "edge" and v.goal not in self._regions_ahead(vid):
            v.target, v.decide, v.wait_edge, v.sent_over = "", True, "", -1
            self.counts["goals_skipped_by_teleport"] += 1

    def _regions_ahead(self, vid: str) -> set[int]:
        """The regions of the streets left on `vid`'s route, the one it is on included."""
        route = self.ts.vehicle.getRoute(vid)
        at = max(self.ts.vehicle.getRouteIndex(vid), 0)
        return {self.scn.edge_region[e] for e in route[at:] if e in self.scn.edge_region}

    def _has_station_stop(self, vid: str) -> bool:
        return any(s.stoppingPlaceID for s in self.ts.vehicle.getStops(vid))

    def _station_lost(self, v: _Veh) -> None:
        """`v` will not stop at the station it was sent to: free its place there; it draws again where it is."""
        held = self._chargers_held if v.target == "charge" else self._queue_held
        held[v.station] -= 1
        v.target, v.station, v.decide, v.wait_edge = "", -1, True, ""

    def _parked(self, v: _Veh) -> None:
        r = v.station
        if v.status == NETWORK and not v.queued_s:  # from the queue it moves along the station's street
            self._left(v.trip.vid, v)
        if v.target == "charge":
            self._chargers_held[r] -= 1
            self._on_chargers[r].add(v.trip.vid)
            v.status, v.charged_at, v.charge_start_s = CHARGING, r, self.sim_time_s
            v.release_s = self.sim_time_s + self.net.charging_steps[v.group] * self._ts
            self._tally["connected"] += 1
            self.state.connected += 1
        elif v.target == "queue":
            self._queue_held[r] -= 1
            self._queued[r].append(v.trip.vid)
            v.status, v.queued_s = QUEUE, self.sim_time_s

    def _release_queues(self) -> None:
        for r, q in enumerate(self._queued):
            while q and self._free_chargers(r) > 0 and self._release_budget[r] >= 1.0 - 1e-9:
                vid = q.popleft()
                v = self.vehicles[vid]
                self._release_budget[r] -= 1.0
                self.ts.vehicle.setParkingAreaStop(vid, self.scn.charger_id(r),
                                                   duration=self.net.charging_steps[v.group] * self._ts)
                self.ts.vehicle.resume(vid)
                v.status, v.target = NETWORK, "charge"
                self._chargers_held[r] += 1

    def _count_ev_waits(self) -> None:
        """After a step: each queued EV's run of step ends in its queue beside a free charger of its station."""
        waits = {}
        for r, q in enumerate(self._queued):
            if q and self._free_chargers(r) > 0:
                for vid in q:
                    waits[vid] = self._ev_waits.get(vid, 0) + 1
        self._ev_waits = waits
        self.longest_ev_wait_steps = max(self.longest_ev_wait_steps, max(waits.values(), default=0))

    def _free_chargers(self, r: int) -> int:
        return int(round(self.net.chargers[r])) - len(self._on_chargers[r]) - int(self._chargers_held[r])

    def _to_station(self, vid: str, v: _Veh) -> bool:
        """Send an EV to its region's station: a charger held for it, else a queue place; False if neither."""
        r, d, g = v.region, v.trip.dest, v.group
        station_edge = self.scn.station_edge[r]
        if self._free_chargers(r) > 0 and self._rng.random() < self._cmd.connect[r, d, g]:
            target, place, duration = "charge", self.scn.charger_id(r), self.net.charging_steps[g] * self._ts
        elif len(self._queued[r]) + self._queue_held[r] < int(round(self.net.queue[r])):
            target, place, duration = "queue", self.scn.queue_id(r), QUEUE_PARK_S
        else:
            return False
        if not self._route(vid, v, [station_edge], target):
            return False
        try:
            self.ts.vehicle.setParkingAreaStop(vid, place, duration=duration)
        except self.ts.TraCIException:  # too close to stop: it is turned back
            v.target = ""
            return False
        v.target, v.station = target, r
        if target == "charge":
            self._chargers_held[r] += 1
        else:
            self._queue_held[r] += 1
        return True
