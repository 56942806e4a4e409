"""The long-horizon guide (lp/guide.py): point-queue stages, its marginal values, and the terminal prices it gives.

Hand-computed objectives for a long stage as a point queue against the MFD
stage, the duals against finite differences of the optimum, the prices on a
saturated bottleneck against an uncongested line, the clock the guide is
re-solved on, and a closed-loop run with it.
"""

import dataclasses

import numpy as np
import pytest

from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.guide import LongHorizonGuide, guide_settings
from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.problem import TERMINAL_VALUES, build_problem
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolveResult
from mfd_experiments.closed_loop import run_closed_loop
from mfd_model.demand import demand_series
from mfd_model.network import network_from_dict
from mfd_model.runner import everyone_exited
from mfd_sim.plant import Plant
from netfactory import line_dict

EV5 = [{"name": "g0", "charging_steps": 0, "share": 0.9}, {"name": "ev5", "charging_steps": 5, "share": 0.1}]


def bottleneck(mean_veh_per_h):
    """Origin 1 -> 2 -> 3, T_s = 60 s (a region crossed in one step): region 2 passes 900 veh/h and has the chargers."""
    scenarios = {"s": {"ramp_up_end_min": 10, "plateau_end_min": 60, "end_min": 80, "mean_veh_per_h": mean_veh_per_h}}
    return network_from_dict(line_dict(3, groups=EV5, sampling_time_s=60, max_run_min=300, scenarios=scenarios,
                                       region={"chargers": 0.0, "queue": 0.0},
                                       regions={2: {"q_c": 900.0, "chargers": 60.0, "queue": 200.0}}))


def _start(net, steps):
    """LP parameter values over `steps` at the empty network with the scenario's demand ahead."""
    plant = Plant(net, net.scenario("s"))  # empty
    lay = build_problem(net, ProblemSettings(horizon=1)).layout
    return lp_parameters(net, lay, plant.state, demand_series(net, net.scenario("s"), 0, steps), steps)


def test_a_point_queue_stage_lets_vehicles_cross_several_regions_at_their_free_flow_cost():
    # the paper's regions on a line, T_s = 60 s: each crossed in one step at free flow
    net = network_from_dict(line_dict(3, groups=EV5, sampling_time_s=60))
    lay = build_problem(net, ProblemSettings(horizon=1)).layout
    n0 = np.zeros((lay.R, lay.D, lay.G))
    n0[0, 0, 0] = 10.0  # ten vehicles in region 1 for region 3, nothing else, no demand
    values = _start(net, 5)
    values.n0, values.demand, values.send0 = n0.reshape(-1), np.zeros_like(values.demand), None
    base = ProblemSettings(horizon=5, fine_steps=1, coarse_step=4, transfer_cost=0.0, terminal_clearance=())
    objective = {}
    for model in ("point-queue", "mfd"):
        res = LPSolver(build_problem(net, dataclasses.replace(base, coarse_model=model))).solve(values)
        assert res.ok
        objective[model] = res.objective
    # step 0 (one step): all ten cross into region 2, counted once each (10); the
    # 4-step stage as a point queue: they cross region 2 and region 3 and leave,
    # each crossing at its free-flow step (20): 30
    assert objective["point-queue"] == pytest.approx(30.0, abs=1e-6)
    # the same stage as the MFD moves them one region: all ten end it in region 3,
    # counted 4 times each (40), their destination reached (no terminal cost): 50
    assert objective["mfd"] == pytest.approx(50.0, abs=1e-6)


def test_the_duals_the_guide_reads_are_the_optimum_s_derivatives():
    net = bottleneck(1500)
    settings = guide_settings(ProblemSettings(guide_period=5, guide_horizon=60))
    cpb = build_problem(net, settings)
    lp = LPSolver(cpb)
    lp.keep_duals = True
    values = _start(net, settings.horizon)
    values.buffer0 = values.buffer0 + 5.0  # five vehicles waiting in every buffer layer
    res = lp.solve(values)
    assert res.ok
    dual = lp.equality_dual(res, cpb.balances["buffer"])
    assert dual.shape == (len(settings.stages), len(values.buffer0))
    for i in range(len(values.buffer0)):
        more = dataclasses.replace(values, buffer0=values.buffer0 + np.eye(len(values.buffer0))[i])
        again = lp.solve(more)
        assert again.ok
        # one vehicle more waiting at the start is one more on stage 0's right-hand side
        assert again.objective - res.objective == pytest.approx(dual[0, i], rel=1e-4, abs=1e-4)
    lp.keep_duals = False
    without = lp.solve(values)
    with pytest.raises(ValueError, match="keep_duals"):
        lp.equality_dual(without, cpb.balances["buffer"])


def test_the_guide_prices_a_saturated_bottleneck_and_not_a_free_line():
    jammed, free = bottleneck(1500), bottleneck(300)  # twice and a third of region 2's capacity
    surcharge = {}
    for name, net in (("jammed", jammed), ("free", free)):
        guide = LongHorizonGuide(net, ProblemSettings(guide_period=5, guide_horizon=120))
        assert guide.due(0)
        assert guide.update(_start(net, guide.horizon), 0)
        prices = guide.terminal_values(0)
        ff = guide.cpb.free_flow_terminal
        surcharge[name] = {state: prices[f"terminal_{state}"] - ff[state] for state in ("n", "buffer", "queue")}
        for s in surcharge[name].values():
            assert (s >= 0).all()  # never below the free-flow lower bound
    # at twice its capacity region 2's queue lasts beyond the demand's 80 minutes: a
    # vehicle still waiting at the origin after the fine horizon costs far more than
    # its free-flow time; below capacity nothing waits
    assert surcharge["jammed"]["buffer"].min() > 30.0
    assert surcharge["free"]["buffer"].max() < 0.5 and surcharge["free"]["n"].max() < 0.5


def _charger_bottleneck(chargers):
    """The bottleneck below region 2's capacity with `chargers` there: an EV a minute, each for 5 minutes."""
    scenarios = {"s": {"ramp_up_end_min": 10, "plateau_end_min": 60, "end_min": 80, "mean_veh_per_h": 600}}
    return network_from_dict(line_dict(3, groups=EV5, sampling_time_s=60, max_run_min=300, scenarios=scenarios,
                                       region={"chargers": 0.0, "queue": 0.0},
                                       regions={2: {"q_c": 900.0, "chargers": chargers, "queue": 400.0}}))


def test_the_guide_s_charger_price_is_the_optimum_s_derivative_in_the_station_s_chargers():
    # 5 chargers would keep up with the EVs; 3 do not, so a charger more shortens the wait (no
    # clearance bound: it counts the chargers too, at the guide's end)
    fine = ProblemSettings(guide_period=5, guide_horizon=60, terminal_clearance=())
    optimum, price = {}, None
    for chargers in (3.0, 3.05):
        guide = LongHorizonGuide(_charger_bottleneck(chargers), fine)
        assert guide.update(_start(guide.cpb.net, guide.horizon), 0)
        optimum[chargers] = guide.last.objective
        if price is None:
            price = guide.charger_price
    w = np.asarray(guide.settings.stages, dtype=float)
    assert price.shape == (len(w), 3) and (price >= 0).all()
    # a charger more in every stage: the sum of its price over the stages' steps
    saved = (optimum[3.0] - optimum[3.05]) / 0.05
    assert saved > 10.0
    assert w @ price[:, 1] == pytest.approx(saved, rel=1e-3)
    free = LongHorizonGuide(_charger_bottleneck(20.0), fine)  # more than the EVs need: worth nothing
    assert free.update(_start(free.cpb.net, free.horizon), 0)
    assert free.charger_price[:, 1].max() < 1e-6


def test_a_connection_pays_the_charger_price_for_the_steps_it_holds_its_charger_past_the_fine_horizon():
    net = _charger_bottleneck(3.0)
    guide = LongHorizonGuide(net, ProblemSettings(horizon=10, guide_period=5, guide_horizon=40))
    assert guide.update(_start(net, guide.horizon), 0)
    # stages (1, 5, 5, ...) from step 0 span the times (0, 1], (1, 6], (6, 11], (11, 16], ...;
    # a price of k per step in stage k makes each step's share visible
    guide.charger_price = np.zeros_like(guide.charger_price)
    guide.charger_price[:, 1] = np.arange(len(guide.settings.stages), dtype=float)
    lay = guide.cpb.layout
    ev = int(np.nonzero(lay.ev_region_index == 1)[0][0])  # an EV layer of region 2 (5-step charges)
    holding = guide._charger_holding(3)  # the fine horizon counts up to time 13
    assert holding.shape == (10, len(lay.ev_layers))
    # connected at step 3 + j it holds its charger up to time 8 + j: past 13 only for j > 5
    expected = [0.0] * 6 + [3.0, 3.0 * 2, 3.0 * 3, 3.0 * 3 + 4.0]  # times 14, 15, 16 in stage 3, 17 in stage 4
    assert holding[:, ev].tolist() == pytest.approx(expected)
    assert holding[:, lay.ev_region_index != 1].max() == 0.0
    assert guide.terminal_values(3)["terminal_charger"].tolist() == holding.tolist()


def test_the_rolling_lp_charges_a_connection_its_holding_price():
    # the price enters the fine LP's objective once per EV connected: a small one moves the
    # optimum by its size times the connections it prices (the plan stays at the same vertex)
    net = _charger_bottleneck(3.0)
    settings = ProblemSettings(horizon=10, guide_period=5, guide_horizon=40)
    lp = LPSolver(build_problem(net, settings))
    values = _start(net, settings.horizon)
    lay = build_problem(net, ProblemSettings(horizon=1)).layout
    values.queue0 = values.queue0 + 4.0 * (lay.ev_region_index == 1)  # EVs waiting at region 2's station
    base = lp.solve(values)
    assert base.ok
    conn = base.values["connect"]
    k, v = np.unravel_index(np.argmax(conn), conn.shape)
    assert conn[k, v] > 0.5
    price = np.zeros(conn.shape)
    price[k, v] = 1e-3
    priced = lp.solve(dataclasses.replace(values, terminal_charger=price))
    assert priced.ok
    assert priced.objective - base.objective == pytest.approx(1e-3 * conn[k, v], rel=1e-3)


def test_the_guide_is_re_solved_on_the_clock_and_refuses_stages_longer_than_a_charge():
    net = bottleneck(1500)
    guide = LongHorizonGuide(net, ProblemSettings(guide_period=5, guide_horizon=40))
    assert guide.settings.stages == (1,) + (5,) * 8
    assert guide.due(0) and guide.update(_start(net, guide.horizon), 0)
    # its stage ends are at steps 1, 6, 11, ...: re-solved after steps 4, 9, 14, ...
    assert [s for s in range(1, 16) if guide.due(s)] == [4, 9, 14]
    with pytest.raises(ValueError, match="shortest charge"):
        LongHorizonGuide(net, ProblemSettings(guide_period=6))
    with pytest.raises(ValueError, match="guide_period"):
        ProblemSettings(guide_period=5, terminal_cost=False)
    with pytest.raises(ValueError, match="guide_horizon"):
        ProblemSettings(guide_horizon=0)


def test_a_failed_guide_solve_is_tried_again_on_the_clock_and_the_fine_lp_keeps_free_flow_prices():
    net = bottleneck(1500)
    guide = LongHorizonGuide(net, ProblemSettings(guide_period=5, guide_horizon=40))
    solve = guide.lp.solve
    fails = iter([True, True, False])  # the first two solves fail, the third succeeds
    guide.lp.solve = lambda values: SolveResult("time limit", ok=False) if next(fails) else solve(values)
    assert guide.due(0) and not guide.update(_start(net, guide.horizon), 0)
    assert [s for s in range(1, 10) if guide.due(s)] == [4, 9]  # not at every step after the failure
    assert not guide.update(_start(net, guide.horizon), 4)
    ff = guide.cpb.free_flow_terminal
    assert {k: v.tolist() for k, v in guide.terminal_values(5).items()} == {
        name: ff[state].tolist() for name, state in TERMINAL_VALUES.items()}  # no prices yet: the free-flow bound
    assert guide.update(_start(net, guide.horizon), 9) and (guide.failures, guide.solves) == (2, 1)
    assert [s for s in range(10, 20) if guide.due(s)] == [14, 19]


def test_a_guided_rolling_horizon_serves_everyone_and_reports_the_guide_s_solves():
    net = bottleneck(1500)
    problem = ProblemSettings(horizon=10, guide_period=5, guide_horizon=60)
    coord = Coordinator(net, problem)
    assert coord.forecast_steps == coord.guide.horizon
    res = run_closed_loop(net, net.scenario("s"), coordinator=coord)
    m = res.metrics
    assert m.steps < net.max_steps and everyone_exited(res.final_state.vehicles_present(), m.vehicles_requested)
    assert m.conservation_max_rel_error < 1e-9
    guided = [st.step for st in res.statuses if st.guide_time_s > 0]
    assert guided[:4] == [0, 4, 9, 14]
    assert all(st.guide_status in ("", "optimal") for st in res.statuses)
    assert coord.guide.failures == 0 and coord.guide.solves == len(guided)
