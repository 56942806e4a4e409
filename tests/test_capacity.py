"""Capacities learned online (docs/model.md §8.10): the estimate on hand-computed steps, the LP's lowered branch,
the plants' measured outflows, and a coordinator on its own model, which has nothing to learn.

The hand-computed cases use the paper's region (rho_c 30, rho_J 130, q_c 1800 veh/h: v_f 60 km/h, w 18 km/h;
L_r 1 km) at T_s = 36 s = 0.01 h: 50 vehicles (1.67 rho_c) send (1800 - 18 * 20) * 0.01 = 14.4 a step.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mfd_coordinator.capacity import capacity_drop_update, checked_gain
from mfd_coordinator.config import CoordinatorConfig
from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.problem import build_problem
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver
from mfd_model.command import default_command
from mfd_model.laws import commanded_flows, sending_flow
from mfd_model.network import load_network, network_from_dict
from mfd_model.state import empty_state
from mfd_sim.plant import Plant, run_plant
from netfactory import line_dict

G0 = [{"name": "g0", "charging_steps": 0, "share": 1.0}]


@pytest.fixture
def line():
    return network_from_dict(line_dict(2, groups=G0))


def loaded(net, n1=50.0, n2=0.0):
    n = np.zeros((2, 1, 1))
    n[0, 0, 0], n[1, 0, 0] = n1, n2
    return n


def test_a_region_that_sent_all_it_could_and_let_out_less_lowers_its_capacity(line):
    cmd = default_command(line)  # region 1 sends everything towards 2
    n = loaded(line)
    crossing, out = commanded_flows(line, sending_flow(line, n), cmd)
    assert out == pytest.approx([14.4, 0.0]) and crossing == pytest.approx([14.4, 0.0])
    # 10.4 left instead of 14.4: a shortfall of 4, half of it learned at gain 0.5
    drop = capacity_drop_update(line, np.zeros(2), n, cmd, np.array([10.4, 0.0]), 0.5)
    assert drop == pytest.approx([2.0, 0.0])
    # the same shortfall again: 2 + 0.5 * (4 - 2)
    drop = capacity_drop_update(line, drop, n, cmd, np.array([10.4, 0.0]), 0.5)
    assert drop == pytest.approx([3.0, 0.0])
    # it sends more than estimated (13.4 of 14.4): the estimate falls, 3 + 0.5 * (1 - 3)
    drop = capacity_drop_update(line, drop, n, cmd, np.array([13.4, 0.0]), 0.5)
    assert drop == pytest.approx([2.0, 0.0])
    # more than asked (a microscopic plant's vehicles need not follow the shares): a shortfall of 0
    assert capacity_drop_update(line, drop, n, cmd, np.array([15.0, 0.0]), 0.5) == pytest.approx([1.0, 0.0])
    # never more than the region's top outflow, q_c T_s = 18 a step
    assert capacity_drop_update(line, np.array([17.0, 0.0]), n, cmd, np.zeros(2), 1.0)[0] == pytest.approx(14.4)
    assert capacity_drop_update(line, np.array([30.0, 0.0]), n, cmd, np.zeros(2), 0.0)[0] == pytest.approx(18.0)


def test_a_metered_or_uncongested_region_teaches_nothing_and_an_uncongested_one_forgets(line):
    cmd = default_command(line)
    metered = cmd.copy()
    metered.route[:] *= 0.5  # the command holds half: the outflow is the command's choice
    n = loaded(line)
    drop = np.array([3.0, 3.0])
    assert capacity_drop_update(line, drop, n, metered, np.array([5.0, 0.0]), 0.5)[0] == pytest.approx(3.0)
    # region 2 holds no vehicle (free flow): its estimate fades, 3 * (1 - 0.5)
    assert capacity_drop_update(line, drop, n, cmd, np.array([14.4, 0.0]), 0.5)[1] == pytest.approx(1.5)
    # region 1 at 25 vehicles (below rho_c 30) sending 0.6 * 25 = 15 but letting out 5: free flow, it fades too
    assert capacity_drop_update(line, drop, loaded(line, 25.0), cmd, np.array([5.0, 0.0]), 0.5)[0] == pytest.approx(1.5)
    # gain 0: the estimate never moves
    assert capacity_drop_update(line, drop, n, cmd, np.zeros(2), 0.0) == pytest.approx(drop)


def test_the_gain_is_a_share_and_a_bad_one_is_named():
    assert checked_gain(0) == 0.0 and checked_gain(1) == 1.0
    for bad in (-0.1, 1.5, True, "0.2", float("nan")):
        with pytest.raises(ValueError, match="capacity_gain"):
            checked_gain(bad)
    with pytest.raises(ValueError, match="capacity_gain"):
        CoordinatorConfig(capacity_gain=2.0)
    assert CoordinatorConfig.from_dict({"capacity_gain": 0.25}).capacity_gain == 0.25


def test_the_lp_lowers_the_congested_branch_after_the_first_stage_only(line):
    """50 vehicles in region 1 for region 2, which exits them at free flow: the LP sends all it can every stage.

    Stage 0: 14.4 (the sending flow, with or without the drop). Stage 1, from 35.6 vehicles: the congested
    branch allows 23.4 - 0.18 * 35.6 = 16.992, and 4 less, 12.992, with a drop of 4.
    """
    H = 3
    cpb = build_problem(line, ProblemSettings(horizon=H, transfer_cost=0.0))
    state = empty_state(line)
    state.n[:] = loaded(line)
    values = lp_parameters(line, cpb.layout, state, np.zeros((H, 1, 1, 1)), H)
    plain = LPSolver(cpb).solve(values)
    lowered = LPSolver(cpb).solve(dataclasses.replace(values, capacity_drop=np.array([4.0, 0.0])))
    assert plain.ok and lowered.ok
    assert plain.values["transfer"][:2, 0] == pytest.approx([14.4, 16.992], abs=1e-6)
    assert lowered.values["transfer"][:2, 0] == pytest.approx([14.4, 12.992], abs=1e-6)


def test_the_mfd_plant_measures_what_left_each_region():
    """Its outflow is its transfers, exits and station entries (the EVs connected at once or queued)."""
    net = load_network()
    _, _, plant = run_plant(net, net.scenario("heavy"), max_steps=40)
    before = plant.state.copy()
    p = Plant(net, state=before.copy())
    rec = p.step(default_command(net))
    out = p.state.outflow
    assert out.shape == (net.n_regions,) and np.all(out >= 0) and out.sum() > 10
    # station entries = connected now (from arrivals and from the queue) + the queue's growth
    entries = rec.connected + p.state.queue.sum() - before.queue.sum()
    assert out.sum() == pytest.approx(rec.transferred + rec.exited + entries, rel=1e-9)
    copied = p.state.copy()
    assert copied.outflow is not p.state.outflow and np.array_equal(copied.outflow, out)


def test_a_coordinator_on_its_own_model_learns_no_drop_and_runs_as_without():
    """On the MFD plant every region lets out what its command asks: the estimate stays 0 and the run is the same."""
    from mfd_coordinator.coordinator import controller
    from mfd_model.runner import run

    net = load_network()
    sc = net.scenario("heavy")
    runs = {}
    for gain in (0.0, 0.5):
        coord = CoordinatorConfig(capacity_gain=gain).replace(horizon=10).coordinator(net)
        trace = run(Plant(net, sc), controller(coord, sc), 60)
        runs[gain] = (trace, coord)
    (plain, _), (learning, coord) = runs[0.0], runs[0.5]
    # past critical density, where a shortfall would be learned (135 region-steps there sent all they could)
    assert max(float(np.max(r.density / net.rho_c)) for r in learning.records) > 1.0
    assert np.all(coord.capacity_drop == 0.0)
    assert [r.step for r in trace_reports(learning)] == [r.step for r in trace_reports(plain)]
    assert [r.capacity_drop is not None for r in trace_reports(learning)] == [True] * 60
    a = np.array([r.in_network for r in plain.records])
    b = np.array([r.in_network for r in learning.records])
    assert np.array_equal(a, b)


def trace_reports(trace):
    return [r for r in trace.reports if r.source == "solve"]
