"""SumoPlant metering by signal timing: the greens of the boundary streets where they end (2 x 2 regions).

Region 1 (index 0) is an origin; its boundary streets end at junctions of regions 2 and
3.  `plant.transfers` counts a crossing when a vehicle reaches the street after the
junction, so a step may count up to one vehicle per lane that passed the stop line in
the step before (`in_junction`).
"""

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo")

from mfd_experiments.sumo_cli import build_parser  # noqa: E402
from mfd_model.command import default_command  # noqa: E402
from mfd_model.runner import Decision, run  # noqa: E402
from mfd_sim.sumo.bridge import SumoPlant  # noqa: E402
from mfd_sim.sumo.signals import METERED_PROGRAM, MIN_GREEN_S, SATURATION_VEH_H_LANE  # noqa: E402
from test_sumo_bridge import heading_to_chargers, scenario, sumo_view  # noqa: E402

RATE = SATURATION_VEH_H_LANE / 3600.0  # veh/s per lane
BUSY = dict(shares=(1.0, 0.0, 0.0), mean_veh_per_h=2400)  # queues at region 1's boundaries when metered


def out_of(net, r):
    return [e for e, (a, _) in enumerate(net.edges) if a == r]


def streets_of(scn, e):
    a, b = scn.net.edges[e]
    return scn.boundary_edges[(int(a), int(b))]


def in_junction(plant, streets):
    return sum(plant.signals.lanes(s) for s in streets)


def green_in_sumo(street):
    """Seconds of green a street's movements have in the programme SUMO runs, if it is the metered one."""
    tl = libsumo.trafficlight
    for tls in tl.getIDList():
        links = [i for i, conns in enumerate(tl.getControlledLinks(tls))
                 if any(libsumo.lane.getEdgeID(lane) == street for lane, _, _ in conns)]
        if links and tl.getProgram(tls) == METERED_PROGRAM:
            logic = next(lg for lg in tl.getAllProgramLogics(tls) if lg.programID == METERED_PROGRAM)
            return sum(p.duration for p in logic.phases if any(p.state[i] in "Gg" for i in links))
    return None


def signal_states():
    tl = libsumo.trafficlight
    return {t: (tl.getProgram(t), tl.getPhase(t), tl.getNextSwitch(t), tl.getRedYellowGreenState(t))
            for t in tl.getIDList()}


def test_a_bad_metering_names_the_field(tmp_path):
    scn = scenario(tmp_path)
    with pytest.raises(ValueError, match="metering: must be one of gates, signals, got 'lights'"):
        SumoPlant(scn, metering="lights")
    with SumoPlant(scn, metering="signals") as plant:  # the refused one started nothing
        plant.step(None)
    assert build_parser().parse_args(["--metering", "signals", "--out", "x"]).metering == "signals"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--metering", "lights", "--out", "x"])


def test_signals_pass_no_more_than_the_green_and_the_budget(tmp_path):
    scn = scenario(tmp_path, **BUSY)
    net = scn.net
    meter = default_command(net)
    meter.route[out_of(net, 0)] *= 0.8  # a fifth of region 1's sending flow held
    cut, held = 0, 0.0
    with SumoPlant(scn, metering="signals") as plant:
        for _ in range(10):
            held = max(held, plant.step(meter).metered)
            sig = plant.signals
            for e in out_of(net, 0):
                if not np.isfinite(sig.budget[e]):
                    continue
                streets = streets_of(scn, e)
                crossed, slack = plant.transfers[-1][e], in_junction(plant, streets)
                for s in streets:
                    shown = green_in_sumo(s)
                    assert shown is None or shown == sig.green_s[s]
                    cut += shown is not None
                # at the saturation flow over the green shown ...
                assert crossed <= sum(sig.green_s[s] * RATE * sig.lanes(s) for s in streets) + slack
                # ... which is the budget, or the minimum green where the budget is less
                least = sum(MIN_GREEN_S * RATE * sig.lanes(s) for s in streets)
                assert crossed <= max(sig.budget[e], least) + slack, (plant.state.step, e, crossed, sig.budget[e])
            assert not plant._gate_of  # never a gate
        assert held > 10 and cut > 10
        assert plant.counts["teleports"] == 0


def test_every_vehicle_counted_once_under_signal_metering(tmp_path):
    scn = scenario(tmp_path, mean_veh_per_h=1200)
    net = scn.net
    meter = default_command(net)
    meter.route[out_of(net, 0)] *= 0.5
    meter.route[out_of(net, 3)] *= 0.5
    checked, held = [], []
    with SumoPlant(scn, metering="signals") as plant:

        def agree(rec, _):
            st = plant.state
            assert st.buffer.sum() + st.n.sum() + st.queue.sum() + st.release.sum() + st.exited == st.requested
            driving, on_streets, charging, queued = sumo_view(scn)
            heading = heading_to_chargers(plant, net.n_regions)  # driving, counted on the charger held for it
            assert driving == st.n.sum() + heading.sum() == plant.driving.sum()  # at a red light: driving
            assert all(plant.vehicles[vid].region == r for vid, r in on_streets.items())
            assert np.array_equal(charging + heading, st.release.sum(axis=(1, 2, 3)))
            assert np.array_equal(queued, st.queue.sum(axis=(1, 2)))
            stopped = [v for v in libsumo.vehicle.getIDList()
                       if libsumo.vehicle.isStopped(v) and not libsumo.vehicle.isStoppedParking(v)]
            assert stopped == []  # none stopped by a gate
            checked.append(rec.step)
            held.append(rec.metered)

        trace = run(plant, lambda st: Decision(meter if st.step < 8 else None), on_step=agree)
    assert len(checked) == len(trace.records) > 8 and max(held) > 0
    assert trace.final_state.exited == len(scn.trips)
    assert trace.metrics.conservation_max_rel_error == 0.0


def test_a_fully_metered_origin_sends_only_its_minimum_green(tmp_path):
    scn = scenario(tmp_path, **BUSY)
    net = scn.net
    meter = default_command(net)
    out_of_1 = out_of(net, 0)
    meter.route[out_of_1] = 0.0  # region 1 sends nothing on: every share 0
    with SumoPlant(scn, metering="signals") as plant:
        sig = plant.signals
        for _ in range(6):
            plant.step(meter)
            for e in out_of_1:
                streets = streets_of(scn, e)
                if not np.isfinite(sig.budget[e]):  # nobody in region 1 yet: nothing to hold
                    continue
                assert all(sig.green_s[s] == MIN_GREEN_S for s in streets)
                # at most MIN_GREEN_S at the saturation flow, 5 vehicles a street (a standing queue
                # passes 4: its start-up), and the vehicles in the junction
                bound = sum(MIN_GREEN_S * RATE * sig.lanes(s) for s in streets) + in_junction(plant, streets)
                assert plant.transfers[-1][e] <= bound
        held = plant.state.n[0].sum()
        assert held > 40 and sum(t[out_of_1].sum() for t in plant.transfers) < held
        for _ in range(3):
            rec = plant.step(None)  # the default command: SUMO's default programmes again
        assert rec.metered == 0
        assert all(p == "0" for p, *_ in signal_states().values())
        assert sum(t[out_of_1].sum() for t in plant.transfers[-3:]) >= held - plant.state.n[0].sum() > 20


def test_the_default_command_runs_sumos_default_programmes(tmp_path):
    scn = scenario(tmp_path, **BUSY)
    net = scn.net
    meter = default_command(net)
    meter.route[out_of(net, 0)] *= 0.5
    plan = [None] * 3 + [meter] * 4 + [None] * 4
    runs = {}
    for metering in ("gates", "signals"):  # gates never touch SUMO's programmes
        with SumoPlant(scn, metering=metering) as plant:
            seen = []
            for cmd in plan:
                rec = plant.step(cmd)
                seen.append((signal_states(), plant.state.n.copy(), rec.exited))
            runs[metering] = seen
    gates, signals = runs["gates"], runs["signals"]
    for k in range(3):  # nothing metered yet: the same programmes, the same vehicles
        assert signals[k][0] == gates[k][0]
        assert np.array_equal(signals[k][1], gates[k][1]) and signals[k][2] == gates[k][2]
    assert any(p == METERED_PROGRAM for s in signals[3:7] for p, *_ in s[0].values())
    for k in range(7, len(plan)):  # restored: every junction in the phase the default has at that time
        assert signals[k][0] == gates[k][0]
