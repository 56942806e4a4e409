"""`SumoPlant`: SUMO stepped one sampling interval at a time, measured and commanded like the plant.

It has the plant's shape (`net`, `scenario`, `state`, `step(command) -> StepRecord`), so
`mfd_model.runner.run` and the coordinator drive it unchanged.  No ROS.

Every vehicle that requested entry is in exactly one place, kept in the bridge's own book
(`fleet`) and checked against SUMO every step:

* **buffer** (`PlantState.buffer`): requested, not admitted yet, or admitted and waiting
  for SUMO to find room to insert it (its insertion backlog);
* **network** (`n`): driving; its region is the region of the last street it was on
  (streets belong to the region they start from, junctions are passed in that street's
  region), its group its charging demand (0 once it has charged);
* **queue** (`queue`): parked in the queue area of a station;
* **charging** (`release`): parked at a station's chargers, in the slot of the step its
  parking ends; or driving to the charger held for it, in the slot of a full charge from
  now: the model connects an EV at once, and a charger held is one a queued EV cannot
  take, so the state's free chargers are the station's;
* **exited**: arrived at its destination street.

The command, step by step (`PlantCommand`'s shares):

* admission: of the vehicles waiting at an origin for (d, l), `admission` x waiting are
  handed to SUMO this step (fractions carried to the next step); the rest stay in the
  buffer, which is insertion held at the origin;
* route guidance, charging and exit (`guidance`): when a vehicle enters a region (or
  departs, or leaves a charger) it draws where it leaves the region for, with
  probabilities in proportion to the command's shares of its layer: a neighbour j (then
  it is routed, fastest path, to the boundary street into j that is quickest for its
  trip), the station of this region (EVs with demand), or its destination street (group 0
  in its destination region);
* charging stations (`stations`): an EV sent to a station gets a charger held for it if
  one is free (and it draws "connect" by the `connect` share), else a place in the queue
  if there is one; else it is turned back and draws again among the neighbours.  Queued
  EVs take the chargers that free up, as many per step as the `queue_release` shares
  allow;
* perimeter metering (`metering`): where a command holds part of a region's sending flow
  (a layer's shares sum to less than 1), every boundary street out of that region has a
  gate at its end that lets through, per step, the command's route shares of the sending
  flow at the measured state (`sending_flow` of the network file's MFD); a vehicle
  arriving at a closed gate stops there (a red light) and keeps counting in its region;
  at the next step the gates let the held vehicles through, front first, as far as the
  new budget goes.  A gate stops only the vehicles sent over its boundary, not one whose
  street path elsewhere dips into the neighbour (`metering`).  With
  `metering="signals"` (`signals`) there are no gates: the
  junctions where those streets end shorten the streets' greens to the same budget, and
  a vehicle waits at their red light.  The draw of where a vehicle goes uses the shares
  renormalised.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from mfd_model.command import PlantCommand, clamped_command, default_command, validate_command
from mfd_model.state import InvariantViolation, PlantState, StepRecord, empty_state, state_fields
from mfd_sim.sumo.fleet import CHARGING, EXITED, NETWORK, PENDING, QUEUE, _Veh
from mfd_sim.sumo.guidance import RouteGuidance
from mfd_sim.sumo.metering import METERING, PerimeterMetering
from mfd_sim.sumo.scenario import CAR_TYPE, EV_TYPE, SumoScenario, Trip, sumo_binary
from mfd_sim.sumo.signals import SignalTiming
from mfd_sim.sumo.stations import ChargingStations

_VEHICLES = 0x12  # traci.constants.LAST_STEP_VEHICLE_ID_LIST

_open = [False]  # libsumo runs one simulation per process


class SumoPlant(RouteGuidance, ChargingStations, PerimeterMetering):
    """A SUMO run of `scn` (libsumo, in this process; one at a time).  Close it, or use `with`."""

    def __init__(self, scn: SumoScenario, *, seed: int | None = None, teleport_s: float = 300.0,
                 extra_args: tuple[str, ...] = (), metering: str = "gates"):
        import libsumo

        if _open[0]:
            raise RuntimeError("SumoPlant: libsumo runs one simulation per process; close the other one first")
        if not teleport_s > 0 and teleport_s != -1:
            raise ValueError(f"teleport_s: must be positive or -1 (never), got {teleport_s!r}")
        if metering not in METERING:
            raise ValueError(f"metering: must be one of {', '.join(METERING)}, got {metering!r}")
        self.metering = metering
        self.ts = libsumo
        self.scn = scn
        self.net = scn.net
        self.scenario = scn.scenario
        net = self.net
        self.state = empty_state(net)
        self._seed = scn.seed if seed is None else seed
        self._rng = np.random.default_rng(self._seed)
        self._default = default_command(net)
        self._cmd = self._default
        self._ts = float(net.sampling_time_s)
        O, D, G, R = len(net.origins), len(net.destinations), net.n_groups, net.n_regions
        self._buffers = [[[deque() for _ in range(G)] for _ in range(D)] for _ in range(O)]
        self._carry = np.zeros((O, D, G))
        self._by_step: dict[int, list[Trip]] = {}
        for tr in scn.trips:
            self._by_step.setdefault(tr.step, []).append(tr)
        self.vehicles: dict[str, _Veh] = {}
        self._edges_from = [np.nonzero(net.edges[:, 0] == r)[0] for r in range(R)]
        self._chargers_held = np.zeros(R, dtype=int)  # chargers held for EVs on their way
        self._queue_held = np.zeros(R, dtype=int)
        self._on_chargers: list[set] = [set() for _ in range(R)]
        self._queued: list[deque] = [deque() for _ in range(R)]
        self._release_budget = np.zeros(R)
        self._ev_waits: dict[str, int] = {}  # queued EVs beside a free charger: steps in a row so far
        self.longest_ev_wait_steps = 0
        self._leaving: set[str] = set()  # EVs whose charge is over, still in their parking place
        self._live: set[str] = set()  # pending, network, queue, charging
        self._paths: dict = {}
        self._teleporting: set[str] = set()  # driving, but off SUMO's streets while SUMO moves them out of a jam
        self._edge_of = {(int(a), int(b)): e for e, (a, b) in enumerate(net.edges)}
        self._boundary_of = {b: self._edge_of[rj] for rj, streets in scn.boundary_edges.items() for b in streets}
        self._budget = np.full(len(net.edges), np.inf)
        self._gate_carry = np.zeros(len(net.edges))
        self._gated: list[deque] = [deque() for _ in range(len(net.edges))]  # vehicles held at each edge's gates
        self._gate_of: dict[str, int] = {}
        self._gate_streets: dict[str, int] = {}  # boundary streets whose region edge has a budget this step
        self._shares_of: dict = {}  # this step's draw per (region, destination, group)
        self._ways: dict = {}  # street paths per (street, streets to go over, destination street)
        # per step, for the calibration: vehicles leaving each region (over a boundary, to a
        # station, at their destination), crossing each directed region edge, and the street
        # distance driven inside each region by vehicles that have left it; and after each step the
        # vehicles driving in each region, those on their way to a charger held for them included
        # (the state counts these on the charger)
        self.driving = np.zeros(R)
        self.outflow: list[np.ndarray] = []
        self.transfers: list[np.ndarray] = []
        self.region_km = np.zeros(R)
        self.region_visits = np.zeros(R)
        self.counts = {"ev_exited_uncharged": 0, "route_errors": 0, "deferred": 0, "stops_skipped_by_teleport": 0,
                       "teleports": 0, "gate_errors": 0, "stops_lost": 0, "goals_skipped_by_teleport": 0,
                       "gates_passed": 0}
        cmd = [str(sumo_binary("sumo")), "-n", str(scn.net_file), "-a", str(scn.additional_file),
               "--step-length", "1", "--begin", "0", "--seed", str(self._seed), "--no-step-log", "true",
               "--no-warnings", "true", "--time-to-teleport", str(teleport_s), *extra_args]
        libsumo.start(cmd)
        _open[0] = True
        # who is on each street, every second: one list a street costs less than a record a vehicle, and
        # most vehicles, most seconds, stay on their street (parked ones are on none)
        for street in scn.edge_region:
            libsumo.edge.subscribe(street, (_VEHICLES,))
        self._on: dict[str, tuple] = {}  # the vehicles on each street, the second before
        self._street_of: dict[str, str] = {}  # the street each vehicle is on, if any (not a junction)
        self._odometers: set[str] = set()  # driving on their destination street, or teleported: may arrive
        self.signals = (SignalTiming(libsumo, self._boundary_of, len(net.edges), self._ts)
                         if metering == "signals" else None)

    # -- life cycle ---------------------------------------------------------

    def close(self) -> None:
        if _open[0]:
            self.ts.close()
            _open[0] = False

    def __enter__(self) -> "SumoPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def default(self) -> PlantCommand:
        return self._default

    @property
    def sim_time_s(self) -> float:
        return float(self.ts.simulation.getTime())

    # -- one step -----------------------------------------------------------

    def step(self, command: PlantCommand | None = None) -> StepRecord:
        net, s = self.net, self.state
        k = s.step
        cmd = self._default
        if command is not None:
            validate_command(net, command)
            cmd = clamped_command(net, command)
        self._cmd = cmd
        self._shares_of = {}
        tally = dict(demand=0, admitted=0, exited=0, transferred=0, connected=0, released=0, turned_back=0)
        self._tally = tally
        self._exits = np.zeros(len(net.destinations))
        self._out = np.zeros(net.n_regions)
        self._cross = np.zeros(len(net.edges))

        for tr in self._by_step.get(k, ()):
            self.vehicles[tr.vid] = _Veh(tr, tr.group)
            self._buffers[tr.origin][tr.dest][tr.group].append(tr)
            tally["demand"] += 1
        self._admit(cmd, k)
        self._meter(cmd)
        for r in range(net.n_regions):
            self._release_budget[r] = sum(
                cmd.queue_release[r, self.vehicles[v].trip.dest, self.vehicles[v].group] for v in self._queued[r])
        end = (k + 1) * self._ts
        while self.sim_time_s < end - 1e-9:
            # before the second, so that a release takes effect in it and the step ends with
            # SUMO and the book agreeing on who is parked
            self._release_queues()
            self.ts.simulationStep()
            self._events()
        self.outflow.append(self._out)
        self.transfers.append(self._cross)
        self.state = self._measure(k + 1, tally)
        self.state.outflow = self._out.copy()
        self._count_ev_waits()
        rel_err = self._check()
        return StepRecord(
            step=k,
            demand=float(tally["demand"]),
            admitted=float(tally["admitted"]),
            exited=float(tally["exited"]),
            transferred=float(tally["transferred"]),
            connected=float(tally["connected"]),
            released=float(tally["released"]),
            turned_back=float(tally["turned_back"]),
            held_release=0.0,
            boundary_limited=0,
            metered=float(self._held()),
            **state_fields(net, self.state),
            conservation_rel_error=rel_err,
            exits_by_destination=self._exits.copy(),
        )

    def _admit(self, cmd: PlantCommand, k: int) -> None:
        now = self.sim_time_s
        for o, per_d in enumerate(self._buffers):
            for d, per_g in enumerate(per_d):
                for g, buf in enumerate(per_g):
                    if not buf:
                        self._carry[o, d, g] = 0.0
                        continue
                    want = cmd.admission[o, d, g] * len(buf) + self._carry[o, d, g]
                    n = min(len(buf), int(math.floor(want + 1e-9)))
                    self._carry[o, d, g] = min(max(want - n, 0.0), 1.0)
                    for _ in range(n):
                        self._insert(buf.popleft(), now)

    def _insert(self, tr: Trip, now: float) -> None:
        ts = self.ts
        route = self._path(tr.from_edge, tr.to_edge)
        rid = f"r_{tr.vid}"
        ts.route.add(rid, list(route.edges))
        ts.vehicle.add(tr.vid, rid, typeID=EV_TYPE if tr.group else CAR_TYPE, depart=f"{max(tr.depart_s, now):.2f}",
                       departLane="best", departSpeed="max")
        v = self.vehicles[tr.vid]
        v.status = PENDING
        self._live.add(tr.vid)

    # -- what happened during a simulation second ----------------------------

    def _events(self) -> None:
        ts, tally = self.ts, self._tally
        # besides the vehicles that moved onto a street: those whose state changed, as some are on a
        # street already (an EV leaving its charger)
        touched = list(ts.simulation.getDepartedIDList())
        for vid in touched:
            v = self.vehicles[vid]
            if v.status != PENDING:  # back on the street after waiting to leave a parking place
                continue
            v.status, v.edge = NETWORK, v.trip.from_edge
            v.region = self.scn.edge_region[v.edge]
            v.regions.append(v.region)
            v.decide, v.admitted_s = True, self.sim_time_s
            tally["admitted"] += 1
        starting = ts.simulation.getStartingTeleportIDList()
        self._teleporting.update(starting)
        self._odometers.update(starting)
        self.counts["teleports"] += len(starting)
        for vid in ts.simulation.getEndingTeleportIDList():
            self._teleporting.discard(vid)
            self._after_teleport(vid, self.vehicles[vid])
            touched.append(vid)
        for vid in ts.simulation.getArrivedIDList():
            self._teleporting.discard(vid)
            self._odometers.discard(vid)
            self._street_of.pop(vid, None)
            v = self.vehicles[vid]
            if v.group:
                self.counts["ev_exited_uncharged"] += 1
            if v.target == "charge" and v.station >= 0:  # arrived without reaching its charger
                self._chargers_held[v.station] -= 1
            elif v.target == "queue" and v.station >= 0:
                self._queue_held[v.station] -= 1
            self._left(vid, v, arrived=True)
            v.status, v.exited_s = EXITED, self.sim_time_s
            self._live.discard(vid)
            tally["exited"] += 1
            self._exits[v.trip.dest] += 1
        for vid in ts.simulation.getParkingStartingVehiclesIDList():
            self._parked(self.vehicles[vid])
        for vid in ts.simulation.getParkingEndingVehiclesIDList():
            if self.vehicles[vid].status == CHARGING:
                self._leaving.add(vid)
        # SUMO reports the end of parking when the stop is over, but the EV keeps its place
        # until it finds a gap to leave by: it is on the charger until then
        for vid in [vid for vid in self._leaving if not ts.vehicle.isStoppedParking(vid)]:
            self._leaving.discard(vid)
            v = self.vehicles[vid]
            self._on_chargers[v.station].discard(vid)
            v.status, v.group, v.target, v.decide = NETWORK, 0, "", True
            v.charge_end_s = self.sim_time_s
            tally["released"] += 1
            touched.append(vid)
        vehicles, gates, street_of = self.vehicles, self._gate_streets, self._street_of
        # what is left to do is for those and the vehicles on a gated street: the others keep their street,
        # their way and their gate
        touched += self._moved_onto_streets()
        for street in gates:
            touched.extend(self._on[street])
        for vid in sorted(set(touched)):  # SUMO's order of vehicles, as each decision draws in turn
            v = vehicles[vid]
            road = street_of.get(vid)
            if v.status != NETWORK or road is None:
                continue
            if road != v.edge:
                self._entered(vid, v, road)
            if v.decide and road != v.wait_edge:
                self._decide(vid, v)
            e = gates.get(road)
            if e is not None and e == v.sent_over and self._cross[e] >= self._budget[e] and vid not in self._gate_of:
                self._close_gate(vid, road, e)
        for vid in self._odometers:
            if vehicles[vid].status == NETWORK:
                vehicles[vid].last_odo = ts.vehicle.getDistance(vid)

    def _moved_onto_streets(self) -> list[str]:
        """The vehicles on a street they were not on the second before; `_street_of` brought up to date."""
        vehicles, street_of, odometers, teleporting = self.vehicles, self._street_of, self._odometers, self._teleporting
        moved = []
        on = {street: res[_VEHICLES] for street, res in self.ts.edge.getAllSubscriptionResults().items()}
        for street, now in on.items():
            before = self._on.get(street, ())
            if now == before:
                continue
            for vid in set(before).difference(now):
                if street_of.get(vid) == street:  # onto a junction, a parking place, a teleport or its arrival
                    del street_of[vid]
                    if vid not in teleporting:
                        odometers.discard(vid)
            for vid in set(now).difference(before):
                street_of[vid] = street
                moved.append(vid)
                # a vehicle arrives at the end of its destination street: its odometer the second before is its
                # distance driven (`_left`), read while it may arrive
                if street == vehicles[vid].trip.to_edge:
                    odometers.add(vid)
                elif vid not in teleporting:
                    odometers.discard(vid)
        self._on = on
        return moved

    def _entered(self, vid: str, v: _Veh, road: str) -> None:
        """`v` drives onto street `road`: perhaps into another region."""
        v.edge = road
        r = self.scn.edge_region[road]
        if r == v.region:
            return
        self._left(vid, v)
        if vid in self._gate_of:  # it did not stop at its gate (a teleport, or too late to brake): it crossed
            self._passed_gate(vid)
        e = self._edge_of.get((v.region, r))
        if e is not None:  # else a teleport jumped over a region
            self._cross[e] += 1
        v.region = r
        v.regions.append(r)
        self._tally["transferred"] += 1
        # a vehicle keeps its way until it reaches the region it was sent to: the
        # street path to a boundary or a station may cross a corner of another one,
        # and deciding again there would send it back and forth
        if v.target == "" or (v.target == "edge" and r == v.goal):
            v.decide = True
        elif v.target in ("charge", "queue") and not self._has_station_stop(vid):
            # on its way to a station without a stop there, it would never draw again
            self._station_lost(v)
            self.counts["stops_lost"] += 1

    def _left(self, vid: str, v: _Veh, arrived: bool = False) -> None:
        """`v` leaves its region (over a boundary, into a station, at its destination): count it and its distance."""
        # an arrived vehicle is gone from SUMO: its odometer as of the second before
        odo = v.last_odo if arrived else self.ts.vehicle.getDistance(vid)
        self._out[v.region] += 1
        self.region_km[v.region] += (odo - v.odo) / 1000.0
        self.region_visits[v.region] += 1
        v.odo = odo

    # -- the measured state ---------------------------------------------------

    def _measure(self, step: int, tally: dict) -> PlantState:
        net, old = self.net, self.state
        new = empty_state(net)
        new.step = step
        S = new.release.shape[-1]
        heading = np.zeros(net.n_regions)
        for o, per_d in enumerate(self._buffers):
            for d, per_g in enumerate(per_d):
                for g, buf in enumerate(per_g):
                    new.buffer[o, d, g] = len(buf)
        for vid in self._live:
            v = self.vehicles[vid]
            tr = v.trip
            if v.status == PENDING:
                new.buffer[tr.origin, tr.dest, tr.group] += 1
            elif v.status == NETWORK and v.target == "charge":
                new.release[v.station, tr.dest, v.group, min(int(net.charging_steps[v.group]), S - 1)] += 1
                heading[v.region] += 1
            elif v.status == NETWORK:
                new.n[v.region, tr.dest, v.group] += 1
            elif v.status == QUEUE:
                new.queue[v.station, tr.dest, v.group] += 1
            elif v.status == CHARGING:
                slot = int(math.floor(v.release_s / self._ts + 1e-9)) - step
                new.release[v.station, tr.dest, v.group, min(max(slot, 0), S - 1)] += 1
        new.requested = old.requested + tally["demand"]
        new.exited = old.exited + tally["exited"]
        new.ev_requested = old.ev_requested + sum(1 for tr in self._by_step.get(step - 1, ()) if tr.group)
        new.connected = old.connected
        self.driving = new.n.sum(axis=(1, 2)) + heading
        return new

    def _check(self) -> float:
        """Every vehicle counted once: requested = buffers + network + queues + chargers + exited."""
        st = self.state
        present = st.vehicles_present() + st.exited
        if abs(present - st.requested) > 0.5:
            raise InvariantViolation(f"step {st.step - 1}: vehicles not conserved: requested {st.requested:g}, "
                                     f"present + exited {present:g}")
        bridge = {vid for vid in self._live if self.vehicles[vid].status != PENDING}
        on_streets = set(self.ts.vehicle.getIDList())
        if on_streets - bridge:
            raise InvariantViolation(f"step {st.step - 1}: SUMO has vehicles the bridge does not count in the "
                                     f"network, queues or chargers: {sorted(on_streets - bridge)[:5]}")
        for vid in bridge - on_streets - self._teleporting:
            # a vehicle leaving a parking place onto a full street is off the streets until a
            # gap opens; it has left the station, so the bridge counts it in the network
            if self.vehicles[vid].status != NETWORK or self.ts.vehicle.getRoadID(vid) != "":
                raise InvariantViolation(f"step {st.step - 1}: vehicle {vid} ({self.vehicles[vid].status}) is "
                                         "not in SUMO's network")
        return abs(present - st.requested) / max(1.0, st.requested)
