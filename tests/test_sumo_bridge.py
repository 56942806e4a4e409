"""SumoPlant: the state measured from SUMO's vehicles and the command applied to them (2 x 2 regions)."""

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo")

from mfd_model.command import default_command  # noqa: E402
from mfd_model.demand import demand_series  # noqa: E402
from mfd_model.messages import dims_of, forecast_text, state_text  # noqa: E402
from mfd_model.runner import Decision, run  # noqa: E402
from mfd_msgs_py import decode_forecast, decode_state  # noqa: E402
from mfd_sim.sumo.bridge import SumoPlant  # noqa: E402
from mfd_sim.sumo.fleet import CHARGING, EXITED, NETWORK  # noqa: E402
from mfd_sim.sumo.scenario import GridLayout, build_scenario  # noqa: E402
from sumo_cases import small_net  # noqa: E402

LAYOUT = GridLayout(block=2, spacing_m=150.0)


def scenario(tmp_path, **kw):
    return build_scenario(small_net(**kw), "short", tmp_path, LAYOUT, seed=5)


def edge_index(net, a, b):
    return int(np.nonzero((net.edges[:, 0] == a) & (net.edges[:, 1] == b))[0][0])


def sumo_view(scn):
    """Vehicles per region on SUMO's streets, at its chargers and in its queues, read from SUMO itself."""
    R = scn.net.n_regions
    driving, on_streets = 0, {}
    for vid in libsumo.vehicle.getIDList():
        if libsumo.vehicle.isStoppedParking(vid):
            continue
        driving += 1
        road = libsumo.vehicle.getRoadID(vid)
        # on a junction a vehicle belongs to the street it came from: compared on streets only
        if road and not road.startswith(":"):
            on_streets[vid] = scn.edge_region[road]
    charging = np.array([libsumo.parkingarea.getVehicleCount(scn.charger_id(r)) for r in range(R)], dtype=float)
    queued = np.array([libsumo.parkingarea.getVehicleCount(scn.queue_id(r)) for r in range(R)], dtype=float)
    return driving, on_streets, charging, queued


def heading_to_chargers(plant, R):
    """EVs per station driving to the charger held for them."""
    heading = np.zeros(R)
    for v in plant.vehicles.values():
        if v.status == NETWORK and v.target == "charge":
            heading[v.station] += 1
    return heading


def test_every_vehicle_counted_once_and_where_sumo_has_it(tmp_path):
    scn = scenario(tmp_path)
    checked, seen_heading = [], []
    with SumoPlant(scn) as plant:

        def check(rec, _):
            st = plant.state
            total = st.buffer.sum() + st.n.sum() + st.queue.sum() + st.release.sum() + st.exited
            assert total == st.requested == sum(1 for tr in scn.trips if tr.step < st.step)
            driving, on_streets, charging, queued = sumo_view(scn)
            heading = heading_to_chargers(plant, scn.net.n_regions)
            assert driving == st.n.sum() + heading.sum() == plant.driving.sum()
            for vid, r in on_streets.items():
                assert plant.vehicles[vid].region == r
            # an EV driving to the charger held for it counts on that charger, as the model connects it at once
            assert np.array_equal(charging + heading, st.release.sum(axis=(1, 2, 3)))
            seen_heading.append(heading.sum())
            assert np.array_equal(queued, st.queue.sum(axis=(1, 2)))
            # what left each region during the step (the coordinator learns capacities from it): at least
            # the vehicles that crossed a boundary or arrived, the rest entered a station
            assert np.array_equal(st.outflow, plant.outflow[-1])
            assert st.outflow.sum() >= plant.transfers[-1].sum() + rec.exited
            checked.append(rec.step)

        trace = run(plant, None, on_step=check)
    assert len(checked) == len(trace.records) > 8 and max(seen_heading) > 0
    assert trace.final_state.exited == len(scn.trips)
    # the default command: every EV charges once, at its origin's station, for its group's time
    for tr in scn.trips:
        v = plant.vehicles[tr.vid]
        assert v.status == EXITED and v.regions[0] == scn.net.origins[tr.origin]
        if tr.group:
            assert v.charged_at == scn.net.origins[tr.origin]
            assert v.charge_end_s - v.charge_start_s >= scn.net.charging_steps[tr.group] * 60.0 - 1  # events: 1 s
    assert trace.metrics.conservation_max_rel_error == 0.0


def test_admission_zero_holds_every_vehicle_at_its_origin(tmp_path):
    scn = scenario(tmp_path)
    net = scn.net
    hold = default_command(net)
    hold.admission[:] = 0.0
    with SumoPlant(scn) as plant:
        for _ in range(4):
            rec = plant.step(hold)
            assert rec.admitted == 0 and len(libsumo.vehicle.getIDList()) == 0
            assert plant.state.buffer.sum() == plant.state.requested > 0
        waiting = plant.state.buffer.sum()
        half = default_command(net)
        half.admission[:] = 0.5
        plant.step(half)
        # half of each layer's waiting vehicles (fractions carried), plus what this step requested
        assert plant.state.buffer.sum() > 0.3 * waiting
        for _ in range(3):
            plant.step(None)
        assert plant.state.buffer.sum() == 0
        assert plant.state.n.sum() + plant.state.exited + plant.state.release.sum() > 0


def test_route_guidance_sends_vehicles_the_way_commanded(tmp_path):
    scn = scenario(tmp_path, shares=(1.0, 0.0, 0.0))  # no EVs: only routes matter
    net = scn.net
    # origin 1 -> destination 3 is one hop (1 -> 3); command the long way round: 1 -> 2 -> 4 -> 3
    d = 1  # destination region 3 (index 2)
    cmd = default_command(net)
    cmd.route[:, d, 0] = 0.0
    for a, b in [(0, 1), (1, 3), (3, 2)]:
        cmd.route[edge_index(net, a, b), d, 0] = 1.0
    with SumoPlant(scn) as plant:
        run(plant, lambda st: Decision(cmd))
    paths = [plant.vehicles[tr.vid].regions for tr in scn.trips if tr.origin == 0 and tr.dest == d]
    assert len(paths) > 5 and all(p == [0, 1, 3, 2] for p in paths)
    # the uncommanded layers keep their shortest paths: origin 4 -> destination 2 is 4 -> 2
    other = [plant.vehicles[tr.vid].regions for tr in scn.trips if tr.origin == 1 and tr.dest == 0]
    assert other and all(p == [3, 1] for p in other)


def test_evs_charge_at_the_station_the_command_names(tmp_path):
    scn = scenario(tmp_path, shares=(0.0, 0.5, 0.5))  # only EVs
    net = scn.net
    cmd = default_command(net)
    cmd.charge[:, :, 1:] = 0.0
    cmd.charge[1, :, 1:] = 1.0  # only region 2's station
    for o in net.origins:  # both origins neighbour region 2 (index 1)
        cmd.route[edge_index(net, o, 1), :, 1:] = 1.0
    with SumoPlant(scn) as plant:
        trace = run(plant, lambda st: Decision(cmd))
    assert trace.final_state.exited == len(scn.trips)
    for tr in scn.trips:
        v = plant.vehicles[tr.vid]
        assert v.charged_at == 1, (tr.vid, v.regions)
        assert v.charge_end_s - v.charge_start_s >= net.charging_steps[tr.group] * 60.0 - 1
    assert sum(r.connected for r in trace.records) == len(scn.trips)


def test_a_full_station_queues_evs_up_to_its_places(tmp_path):
    scn = scenario(tmp_path, chargers=2, queue=3, shares=(0.0, 0.5, 0.5))
    most_charging, most_queued = 0.0, 0.0
    with SumoPlant(scn) as plant:

        def check(rec, _):
            nonlocal most_charging, most_queued
            most_charging = max(most_charging, rec.charging.max())
            most_queued = max(most_queued, rec.queue.max())
            _, _, charging, queued = sumo_view(scn)
            assert (charging <= 2).all() and (queued <= 3).all()
            # the chargers the state shows free are the ones a queued EV can take: none is held for another
            free = [plant._free_chargers(r) for r in range(scn.net.n_regions)]
            assert free == list(2 - plant.state.release.sum(axis=(1, 2, 3)))

        trace = run(plant, None, max_steps=25, on_step=check)
    assert most_charging == 2 and most_queued == 3
    assert sum(r.turned_back for r in trace.records) > 0  # a full queue turns EVs back into the network
    st = trace.final_state
    assert st.buffer.sum() + st.n.sum() + st.queue.sum() + st.release.sum() + st.exited == st.requested


def test_the_bridge_state_and_forecast_validate_against_the_schemas(tmp_path):
    scn = scenario(tmp_path)
    net = scn.net
    dims = dims_of(net)
    with SumoPlant(scn) as plant:
        for _ in range(5):
            plant.step(None)
        msg = decode_state(state_text(net, plant.state, dims), dims)
        assert msg.step == 5 and msg.sim_time_s == 300.0
        assert np.array_equal(np.array(msg.n), plant.state.n)
        assert np.array_equal(np.array(msg.release), plant.state.release)
        fc = decode_forecast(forecast_text(5, demand_series(net, scn.scenario, 5, 10), dims), dims)
        assert fc.start_step == 5
    states = [v.status for v in plant.vehicles.values()]
    assert NETWORK in states or CHARGING in states or EXITED in states


def test_one_simulation_at_a_time(tmp_path):
    scn = scenario(tmp_path)
    with SumoPlant(scn):
        with pytest.raises(RuntimeError, match="one simulation per process"):
            SumoPlant(scn)
    with SumoPlant(scn) as plant:  # closed: a new one starts
        plant.step(None)


def test_perimeter_metering_holds_vehicles_at_the_boundary_streets(tmp_path):
    scn = scenario(tmp_path, shares=(1.0, 0.0, 0.0))
    net = scn.net
    meter = default_command(net)
    out_of_1 = [e for e, (a, _) in enumerate(net.edges) if a == 0]
    meter.route[out_of_1] = 0.0  # region 1 sends nothing on: every share 0, all of its sending flow held
    with SumoPlant(scn) as plant:
        held = []
        for _ in range(6):
            rec = plant.step(meter)
            held.append(rec.metered)
            assert plant.transfers[-1][out_of_1].sum() == 0  # nobody crossed out of region 1
        waiting_in_1 = plant.state.n[0].sum()
        assert max(held) > 0 and waiting_in_1 >= held[-1] > 0
        gated = [vid for vid, v in plant.vehicles.items() if v.status == NETWORK and v.region == 0]
        assert any(libsumo.vehicle.isStopped(vid) for vid in gated)  # stopped at the end of a boundary street
        for _ in range(3):
            rec = plant.step(None)  # the default command meters nothing: the gates open
        assert rec.metered == 0
        assert sum(t[out_of_1].sum() for t in plant.transfers[-3:]) >= held[-1]


def test_a_shut_boundary_holds_the_vehicles_sent_over_it_for_as_long_as_it_stays_shut(tmp_path):
    """A region its command never lets send: its gates stop only vehicles sent over their own boundary, and hold
    them with no time limit (sp's plan keeps a boundary shut while the region ahead is full); the default command
    then lets everyone out."""
    scn = scenario(tmp_path, shares=(1.0, 0.0, 0.0))
    net = scn.net
    meter = default_command(net)
    out_of_1 = [e for e, (a, _) in enumerate(net.edges) if a == 0]
    meter.route[out_of_1] = 0.0  # region 1 sends nothing on
    gated_at, longest = {}, []
    with SumoPlant(scn) as plant:

        def check(rec, _):
            for vid, e in plant._gate_of.items():
                v = plant.vehicles[vid]
                assert v.target == "edge" and v.sent_over == e and e in out_of_1, (vid, v.target, v.sent_over, e)
                gated_at.setdefault(vid, rec.step)
            # none let through while the boundary is shut: a vehicle leaves its gate only as SUMO teleports it
            # out of the queue behind the gate
            passed = set(gated_at) - set(plant._gate_of)
            assert len(passed) == plant.counts["gates_passed"] <= plant.counts["teleports"]
            longest.append(max((rec.step - at for at in gated_at.values()), default=0))

        run(plant, lambda st: Decision(meter), max_steps=30, on_step=check)
        assert max(longest) >= 20 and len(gated_at) >= 5
        trace = run(plant, None)
    assert trace.final_state.exited == len(scn.trips)


def _an_ev_on_its_way_to_charge(plant):
    """Step the default command until an EV drives, on a street, to its origin's station, with vehicles in that
    region's network (the EV itself counts on its charger): a command can meter the region; its id."""
    while True:
        plant.step(None)
        for vid, v in plant.vehicles.items():
            road = libsumo.vehicle.getRoadID(vid) if v.status == NETWORK else ""
            if v.target == "charge" and road and not road.startswith(":") and plant.state.n[v.station].sum() > 0:
                return vid


def _out_and_back(plant, vid):
    """Route `vid` out of its station's region over a boundary street and back to the station, then over the same
    street again to its destination (as a way to a station can leave its region and return); the street."""
    scn, v = plant.scn, plant.vehicles[vid]
    here, station = libsumo.vehicle.getRoadID(vid), scn.station_edge[v.station]
    b = next(b for (a, _), streets in scn.boundary_edges.items() if a == v.station for b in streets
             if station not in plant._path(here, b).edges)
    way = [plant._path(here, b), plant._path(b, station), plant._path(station, b), plant._path(b, v.trip.to_edge)]
    libsumo.vehicle.setRoute(vid, list(way[0].edges) + [e for p in way[1:] for e in p.edges[1:]])
    return b


def _closing(net, r):
    """The default command with region r sending nothing on: every boundary street out of r gated."""
    cmd = default_command(net)
    cmd.route[[e for e, (a, _) in enumerate(net.edges) if a == r]] = 0.0
    cmd.charge[r] = 0.0
    return cmd


def test_a_gate_on_a_later_pass_of_its_street_never_strands_an_ev(tmp_path):
    # rush, seed 0: an EV's way to its station left the region over a boundary street and came back over it; let
    # through a gate, it stood past the gate's place when the gate closed again, and SUMO put the new gate on the
    # street's later pass, after the station; the next opening took away the first stop, the station's, and the EV
    # passed its station and stood at the stale gate for good (a stop: never teleported), never charged
    scn = scenario(tmp_path, shares=(0.0, 0.5, 0.5))
    with SumoPlant(scn) as plant:
        vid = _an_ev_on_its_way_to_charge(plant)
        v, r = plant.vehicles[vid], plant.vehicles[vid].station
        b = _out_and_back(plant, vid)
        libsumo.vehicle.moveTo(vid, f"{b}_0", scn.edge_length[b] - 0.5)  # past where a gate stops
        libsumo.vehicle.setSpeed(vid, 0.0)
        plant.step(_closing(scn.net, r))
        libsumo.vehicle.setSpeed(vid, -1)
        trace = run(plant, None)
    assert v.charged_at == r and v.status == EXITED, (v.status, v.regions)
    assert trace.final_state.exited == len(scn.trips) and plant.counts["ev_exited_uncharged"] == 0


def test_an_ev_whose_way_to_its_station_dips_into_a_neighbour_is_not_gated(tmp_path):
    """A gate stops only the vehicles sent over its boundary: an EV whose way to its own region's station leaves the
    region over a shut boundary street and comes back crosses it, and charges there."""
    scn = scenario(tmp_path, shares=(0.0, 0.5, 0.5))
    with SumoPlant(scn) as plant:
        vid = _an_ev_on_its_way_to_charge(plant)
        v, r = plant.vehicles[vid], plant.vehicles[vid].station
        b = _out_and_back(plant, vid)
        shut, first = _closing(scn.net, r), len(v.regions)
        for _ in range(15):
            plant.step(shut)
            assert vid not in plant._gate_of and plant._budget[plant._boundary_of[b]] == 0.0
            if v.charged_at == r:
                break
        assert v.charged_at == r, (v.status, v.regions)
        assert v.regions[-1] == r and any(x != r for x in v.regions[first:])  # out over b and back
        trace = run(plant, None)
    assert trace.final_state.exited == len(scn.trips) and plant.counts["ev_exited_uncharged"] == 0


def test_an_ev_that_lost_its_station_stop_draws_again_in_the_next_region(tmp_path):
    scn = scenario(tmp_path, shares=(0.0, 0.5, 0.5))
    with SumoPlant(scn) as plant:
        vid = _an_ev_on_its_way_to_charge(plant)
        v, r = plant.vehicles[vid], plant.vehicles[vid].station
        libsumo.vehicle.replaceStop(vid, 0, "")  # its station's stop gone, whatever took it
        trace = run(plant, None)
        assert plant._chargers_held.sum() == plant._queue_held.sum() == 0  # the charger held for it freed
    assert v.charged_at not in (-1, r), (v.status, v.regions)  # not at r: it passed r's station
    assert plant.counts["stops_lost"] == 1 and plant.counts["ev_exited_uncharged"] == 0
    assert trace.final_state.exited == len(scn.trips)


def _a_vehicle_sent_past_its_goal(plant, cmd):
    """Step `cmd` until a vehicle sent to a neighbour has route streets beyond that region; the vehicle and the
    first such street."""
    scn = plant.scn
    for _ in range(30):
        plant.step(cmd)
        for vid, v in plant.vehicles.items():
            road = libsumo.vehicle.getRoadID(vid) if v.status == NETWORK else ""
            if v.target != "edge" or not road or road.startswith(":"):
                continue
            route = libsumo.vehicle.getRoute(vid)
            regions = [scn.edge_region.get(e) for e in route]
            in_goal = [i for i, r in enumerate(regions) if r == v.goal]
            beyond = [i for i in range(in_goal[-1] + 1, len(route)) if regions[i] != v.goal] if in_goal else []
            if beyond and route.index(road) < in_goal[0]:
                return vid, route[beyond[0]]
    raise AssertionError("no vehicle was sent through a region on its way")


def test_a_teleport_past_the_region_a_vehicle_was_sent_to_makes_it_draw_again(tmp_path):
    scn = scenario(tmp_path, shares=(1.0, 0.0, 0.0))
    net = scn.net
    cmd = default_command(net)  # origin 1 -> destination 3 the long way round, 1 -> 2 -> 4 -> 3, as above
    cmd.route[:, 1, 0] = 0.0
    for a, b in [(0, 1), (1, 3), (3, 2)]:
        cmd.route[edge_index(net, a, b), 1, 0] = 1.0
    with SumoPlant(scn) as plant:
        vid, street = _a_vehicle_sent_past_its_goal(plant, cmd)
        v = plant.vehicles[vid]
        plant._after_teleport(vid, v)  # a teleport that lands before the goal region keeps the way there
        assert v.target == "edge" and not v.decide
        # SUMO's teleport moves a vehicle on along its route: here past the whole region it was sent to
        libsumo.vehicle.moveTo(vid, f"{street}_0", 0.0)
        plant._after_teleport(vid, v)
        assert v.target == "" and v.decide and plant.counts["goals_skipped_by_teleport"] == 1
        trace = run(plant, lambda st: Decision(cmd))
    assert trace.final_state.exited == len(scn.trips)


def test_each_queued_ev_counts_its_own_wait_beside_free_chargers(tmp_path):
    """A command that queues its origin's EVs and never releases them while chargers are free: every queued EV
    waits each step beside them, so the longest EV's wait is the station's run (`mfd_model.metrics`), until the
    default command connects them."""
    from mfd_model.metrics import longest_wait_beside_free_chargers

    scn = scenario(tmp_path, shares=(0.0, 0.5, 0.5))
    net = scn.net
    hold = default_command(net)
    hold.connect[net.origins] = 0.0  # arrivals queue though a charger is free
    hold.queue_release[net.origins] = 0.0
    with SumoPlant(scn) as plant:
        records = [plant.step(hold) for _ in range(6)]
        queue = np.array([r.queue for r in records])
        assert queue[-1].sum() > 0 and np.all(np.diff(queue.sum(axis=1)) >= 0)  # nobody left a queue
        station = longest_wait_beside_free_chargers(queue, [r.charging for r in records], net.chargers)
        assert plant.longest_ev_wait_steps == station >= 4
        trace = run(plant, None)
    assert plant.longest_ev_wait_steps == station  # the default command connects at once
    assert trace.final_state.exited == len(scn.trips)
