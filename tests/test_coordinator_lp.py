"""The coordinator's LP (docs/model.md §4): DPP form, hand-computed optima, all
solver routes, the independent evaluator (tests/lp_evaluator.py), the
strategies' restrictions in the plan, and plans turned into commands.

Units of the LP are vehicles and steps.  The hand-computed cases use the
paper's region (rho_c 30, rho_J 130, q_c 1800 veh/h: v_f 60 km/h, w 18 km/h;
B_max 2000 veh/h; alpha 0.25; L_r 1 km) and either
* T_s = 36 s = 0.01 h: a layer can send at most v_f*T_s/L = 0.6 of its vehicles
  in a step, the congested branch allows (q_c + w rho_c) T_s - w T_s/L n =
  23.4 - 0.18 n vehicles a step, B_max T_s = 20 vehicles; or
* T_s = 60 s: v_f*T_s/L = 1, a region can empty in one step; the congested
  branch allows 39 - 0.3 n, B_max T_s = 33.3 vehicles.
The objective counts the vehicles present after every step of the horizon
(buffers, network, queues, chargers), in vehicle-steps; `transfer_cost=0`
removes the tie-break term so the optimum is the hand-computed total time.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lp_evaluator import check_plan, next_hops
from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.plan import ZERO_FLOW, PlannedCommands
from mfd_coordinator.lp.problem import LPParameters, build_problem, unplanned_layers
from mfd_coordinator.lp.settings import CLEARANCE, STRATEGIES, ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolverSettings
from mfd_coordinator.lp.terminal import clearance_cuts
from mfd_model.command import outflow_share_sum, validate_command
from mfd_model.demand import demand_series
from mfd_model.laws import sending_flow, shortest_path_next_hop
from mfd_model.network import grid_network_dict, load_network, network_from_dict
from mfd_model.state import empty_state
from mfd_sim.plant import Plant
from netfactory import line_dict, net_dict, single_dict

ROUTES = ("highs", "highs-ipm", "clarabel", "clarabel-qdldl", "clarabel-faer")
G0 = [{"name": "g0", "charging_steps": 0, "share": 1.0}]
EV2 = [  # one EV group charging for tau = 2 steps
    {"name": "g0", "charging_steps": 0, "share": 0.5},
    {"name": "ev", "charging_steps": 2, "share": 0.5},
]


def plan_commands(*args, **kwargs):
    """Every command of a plan, built now."""
    return list(PlannedCommands.from_solution(*args, **kwargs))


def solve(net, state, H, forecast=None, route="highs", **problem_kw):
    """Build, solve once; returns (result, parameters, compiled problem)."""
    problem_kw.setdefault("transfer_cost", 0.0)
    cpb = build_problem(net, ProblemSettings(horizon=H, **problem_kw))
    lay = cpb.layout
    f = np.zeros((H, lay.O, lay.D, lay.G)) if forecast is None else forecast
    par = lp_parameters(net, lay, state, f, H)
    res = LPSolver(cpb, SolverSettings(route=route)).solve(par)
    return res, par, cpb


def state_with(net, n=None, buffer=None, queue=None, release=None):
    """A plant state holding these vehicles, with consistent counters (S^a, S^d, S^c)."""
    s = empty_state(net)
    for name, a in (("n", n), ("buffer", buffer), ("queue", queue), ("release", release)):
        if a is not None:
            getattr(s, name)[...] = a
    s.requested = s.vehicles_present()
    connected = s.release[:, :, 1:].sum()
    s.ev_requested = float(s.n[:, :, 1:].sum() + s.buffer[:, :, 1:].sum() + s.queue.sum() + connected)
    s.connected = float(connected)
    return s


def assert_evaluator_agrees(net, par, res, **kw):
    rep = check_plan(net, par, res.values, **kw)
    assert not rep.failures, str(rep)
    assert rep.objective == pytest.approx(res.objective, rel=1e-6, abs=1e-6)
    return rep


# ------------------------------------------------------------------ DPP and fixed matrix


@pytest.mark.parametrize("fulfilment", ["penalty", "hard"])
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_problem_is_dpp_and_only_b_changes(strategy, fulfilment):
    net = network_from_dict(grid_network_dict(2, 2, origins=[1, 4], destinations=[2, 3], base=line_dict(2)))
    H = 4
    cpb = build_problem(net, ProblemSettings(horizon=H, strategy=strategy, fulfilment=fulfilment))
    assert cpb.problem.is_dpp()
    assert all(c.is_dcp() for c in cpb.problem.constraints)
    lay = cpb.layout
    V = len(lay.ev_layers)
    rng = np.random.default_rng(3)

    def data_for(seed_scale):
        p = LPParameters(
            n0=rng.uniform(0, 10, lay.M) * seed_scale,
            buffer0=rng.uniform(0, 5, lay.O * lay.D * lay.G) * seed_scale,
            queue0=rng.uniform(0, 1, V) * seed_scale,
            chargers0=rng.uniform(0, 3, lay.R) * seed_scale,
            demand=rng.uniform(0, 4, (H, lay.O * lay.D * lay.G)) * seed_scale,
            release=rng.uniform(0, 1, (H, V)) * seed_scale,
            unfulfilled0=7.0 * seed_scale,
        )
        cpb.set_parameters(p)
        data, _, _ = cpb.problem.get_problem_data(cp.CLARABEL)
        return data

    d1, d2 = data_for(1.0), data_for(2.0)
    A1, A2 = d1["A"].tocsr(), d2["A"].tocsr()
    assert A1.shape == A2.shape
    assert (A1 != A2).nnz == 0  # the constraint matrix never changes ...
    np.testing.assert_array_equal(d1["c"], d2["c"])  # ... nor the cost
    assert not np.allclose(d1["b"], d2["b"])  # only the right-hand side does


# ------------------------------------------------------------------ hand-computed optima


@pytest.mark.parametrize("route", ROUTES)
def test_one_region_vehicles_exit_at_the_mfd_rate(route):
    # One region, origin and destination at once, T_s = 36 s, 10 vehicles, no demand.
    # rho = 10 <= rho_c: the free-flow bound 0.6 n binds (the congested one allows
    # 23.4 - 1.8 = 21.6).  Exiting as fast as possible is optimal (every vehicle
    # still present costs one vehicle-step), so n(k) = 10 * 0.4^(k+1) after step k:
    # J = 10 (0.4 + 0.16 + 0.064 + 0.0256 + 0.01024) = 6.5984 over H = 5, plus the
    # terminal cost of the 0.1024 left: they need 1/0.6 steps to exit at free flow,
    # so are counted 1/0.6 - 1 = 2/3 more times (0.4/0.6: the same geometric sum)
    # -> J = 6.5984 + 0.068267.
    net = network_from_dict(single_dict(groups=G0))
    s = state_with(net, n=np.full((1, 1, 1), 10.0))
    res, par, _ = solve(net, s, 5, route=route)
    assert res.ok, res.status
    assert res.objective == pytest.approx(6.5984 + 0.1024 * 2 / 3, rel=1e-6)
    np.testing.assert_allclose(res.values["exit"][:, 0], 10 * 0.6 * 0.4 ** np.arange(5), atol=1e-5)
    assert_evaluator_agrees(net, par, res)


def test_clearance_cuts_are_tangents_of_the_queue_bound():
    # capacity 30 a step, 30 served at once, at most 130: tangents at 30 + (30, 60, 120)
    slopes, intercepts = clearance_cuts(np.array([30.0]), np.array([30.0]), np.array([130.0]))
    np.testing.assert_allclose(slopes[:, 0], [1, 2, 4])
    np.testing.assert_allclose(intercepts[:, 0], [-30 - 900 / 60, -60 - 3600 / 60, -120 - 14400 / 60])
    N = np.linspace(0, 400, 801)
    bound = np.maximum(0, (slopes * N + intercepts).max(axis=0))
    exact = np.maximum(0, N - 30) ** 2 / 60
    assert np.all(bound <= exact + 1e-9)  # a lower bound everywhere,
    np.testing.assert_allclose(bound[np.isin(N, [60, 90, 150])], [15, 60, 240])  # touching at the tangents


@pytest.mark.parametrize("route", ["highs", "highs-ipm", "clarabel"])
def test_terminal_clearance_prices_a_congested_region_left_at_the_end(route):
    # One region, T_s = 36 s, 100 vehicles, H = 1. Congested: the MFD lets
    # (1800 + 18 * 30) * 0.01 - 0.18 * 100 = 5.4 exit, 94.6 are left: J = 94.6 and
    # the terminal cost 94.6 * 2/3 (free flow: 1/0.6 steps). The region sends at
    # most q_c L T_s = 18 a step, and 30 leave in the free-flow 5/3 steps: the other
    # 64.6 wait >= 64.6^2 / 36 = 115.9 vehicle-steps more; the tangent at 72 past
    # the 30 gives 72 * 64.6 / 18 - 72^2 / 36 = 114.4.
    net = network_from_dict(single_dict(groups=G0))
    s = state_with(net, n=np.full((1, 1, 1), 100.0))
    plain, _, _ = solve(net, s, 1, route=route, terminal_clearance=())
    res, _, _ = solve(net, s, 1, route=route, terminal_clearance=("regions", "buffers"))
    assert plain.ok and res.ok
    assert plain.objective == pytest.approx(94.6 * 5 / 3, rel=1e-6)
    assert res.objective == pytest.approx(94.6 * 5 / 3 + 114.4, rel=1e-6)


# not Clarabel: on this tiny, fully determined LP it reports dual infeasibility
# (a false certificate: HiGHS and SciPy find the optimum, and Clarabel does too with
# a held-release weight of 10 instead of 1e6)
@pytest.mark.parametrize("route", ["highs", "highs-ipm"])
def test_terminal_clearance_prices_evs_left_waiting_for_a_busy_charger(route):
    # One region with one charger, busy until its EV leaves in step 3; three EVs
    # (tau = 4) in the queue; H = 1. Nothing can move: J = 3 queued + 1 charging,
    # and the terminal cost of each queued EV, its charge and its free-flow exit:
    # 3 (4 + 5/3) = 17. A charger taken after step 0 is held >= 4 steps, so after
    # steps 1 .. 4 at most the chargers free then (0, 0, 1, 1) can have taken the
    # three: 3 + 3 + 2 + 2 = 10 vehicle-steps more.
    groups = [{"name": "g0", "charging_steps": 0, "share": 0.5}, {"name": "ev", "charging_steps": 4, "share": 0.5}]
    net = network_from_dict(single_dict(groups=groups, region={"chargers": 1.0}))
    s = state_with(net, queue=np.array([[[0.0, 3.0]]]))
    s.release[0, 0, 1, 3] = 1.0
    s.ev_requested += 1.0
    s.connected += 1.0
    plain, par, _ = solve(net, s, 1, route=route, terminal_clearance=())
    res, _, _ = solve(net, s, 1, route=route, terminal_clearance=("chargers",))
    np.testing.assert_allclose(par.on_charger_after, [[1.0], [1.0], [0.0], [0.0]])
    assert plain.ok and res.ok
    assert plain.objective == pytest.approx(4 + 17, rel=1e-6)
    assert res.objective == pytest.approx(4 + 17 + 10, rel=1e-6)


@pytest.mark.parametrize("route", ["highs", "highs-ipm"])
def test_the_charger_clearance_bound_keeps_queued_evs_at_their_own_station(route):
    # The case above on a line 1 - 2: region 1's one charger busy until step 3,
    # three EVs (tau = 4) queued at it, H = 1; region 2 has five free chargers.
    # The network's pool is never short (3 waiting + 1 busy < 6 chargers), but a
    # queued EV can use only its own station's: after steps 1 .. 4 the three wait
    # beside 0, 0, 1, 1 free chargers of region 1, 3 + 3 + 2 + 2 = 10 more.
    groups = [{"name": "g0", "charging_steps": 0, "share": 0.5}, {"name": "ev", "charging_steps": 4, "share": 0.5}]
    net = network_from_dict(line_dict(2, groups=groups, regions={1: {"chargers": 1.0}, 2: {"chargers": 5.0}}))
    s = state_with(net, queue=np.array([[[0.0, 3.0]], [[0.0, 0.0]]]))
    s.release[0, 0, 1, 3] = 1.0
    s.ev_requested += 1.0
    s.connected += 1.0
    plain, _, _ = solve(net, s, 1, route=route, terminal_clearance=())
    res, par, _ = solve(net, s, 1, route=route, terminal_clearance=("chargers",))
    assert plain.ok and res.ok
    assert res.objective - plain.objective == pytest.approx(10.0, rel=1e-6)
    assert_evaluator_agrees(net, par, res, transfer_cost=0.0, terminal_clearance=("chargers",))
    # under nc the origin is a pool of its own already: the same 10
    nc_plain, _, _ = solve(net, s, 1, route=route, terminal_clearance=(), strategy="nc")
    nc, _, _ = solve(net, s, 1, route=route, terminal_clearance=("chargers",), strategy="nc")
    assert nc.objective - nc_plain.objective == pytest.approx(10.0, rel=1e-6)


@pytest.mark.parametrize("route", ROUTES)
def test_one_region_entry_capacity_holds_demand_in_the_buffer(route):
    # Same region, empty, 30 vehicles request entry in step 0 only, H = 4.
    # Entry capacity B_max T_s = 20 (rho <= alpha rho_J = 32.5 throughout).
    # step 0: admit 20, nothing to exit yet (n(0) = 0 at the start): n 20, buffer 10 -> 30
    # step 1: admit 10, exit 0.6*20 = 12 (congested bound 23.4 - 3.6 = 19.8): n 18 -> 18
    # step 2: exit 10.8 -> n 7.2;  step 3: exit 4.32 -> n 2.88
    # J = 30 + 18 + 7.2 + 2.88 = 58.08, plus the terminal 2.88 * 2/3 = 1.92 -> 60.0
    net = network_from_dict(single_dict(groups=G0))
    f = np.zeros((4, 1, 1, 1))
    f[0] = 30.0
    res, par, _ = solve(net, empty_state(net), 4, forecast=f, route=route)
    assert res.ok, res.status
    assert res.objective == pytest.approx(60.0, rel=1e-6)
    np.testing.assert_allclose(res.values["admit"][:, 0], [20, 10, 0, 0], atol=1e-5)
    assert_evaluator_agrees(net, par, res)


@pytest.mark.parametrize("route", ROUTES)
def test_two_region_line_boundary_capacity_binds(route):
    # Line 1 - 2, origin 1, destination 2, B_max = 1000 veh/h -> 10 vehicles a step.
    # 30 vehicles in region 1 heading for 2, T_s = 36 s, H = 4.
    # Region 1 could send min(0.6 n1, 23.4 - 0.18 n1) = 18 at n1 = 30, but the
    # boundary takes 10 (region 2 stays below 32.5 veh/km).  Region 2 exits 0.6 n2.
    # step 0: x 10, exit 0            -> n = (20, 10)     sum 30
    # step 1: x min(12, 10) = 10, e 6 -> n = (10, 14)     sum 24
    # step 2: x 6, e 8.4              -> n = (4, 11.6)    sum 15.6
    # step 3: x 2.4, e 6.96           -> n = (1.6, 7.04)  sum 8.64
    # J = 78.24 (moving faster is impossible, exiting later never helps), plus the
    # terminal: 1.6 vehicles must cross 1 and 2 (2/0.6 steps), 7.04 cross 2 (1/0.6
    # steps), each counted that minus one more times: 1.6 * 7/3 + 7.04 * 2/3 = 8.4267.
    net = network_from_dict(line_dict(2, groups=G0, region={"b_max": 1000.0}))
    n = np.zeros((2, 1, 1))
    n[0, 0, 0] = 30.0
    res, par, _ = solve(net, state_with(net, n=n), 4, route=route)
    assert res.ok, res.status
    assert res.objective == pytest.approx(78.24 + 1.6 * 7 / 3 + 7.04 * 2 / 3, rel=1e-6)
    np.testing.assert_allclose(res.values["exit"][:, 0], [0, 6, 8.4, 6.96], atol=1e-5)
    np.testing.assert_allclose(res.values["transfer"][:3, 0], [10, 10, 6], atol=1e-5)  # edge 1->2
    assert_evaluator_agrees(net, par, res)


def ev_single():
    # One region, T_s = 60 s (a region can empty in one step), one EV group with
    # tau = 2, two chargers.  4 EVs with charging demand in the network.
    net = network_from_dict(single_dict(groups=EV2, sampling_time_s=60, region={"chargers": 2.0}))
    n = np.zeros((1, 1, 2))
    n[0, 0, 1] = 4.0
    return net, state_with(net, n=n)


# Hand computation for ev_single (both fulfilment modes):
# step 0: all 4 go to the station; 2 connect (C_bar = 2), 2 queue       -> present 4
# step 1: chargers full (nothing released before tau = 2 steps)         -> 4
# step 2: the first 2 are released (connected at step 0) and rejoin the
#         network as group 0; the 2 queued connect                      -> 4
# step 3: the 2 released exit; nobody is released (none connected at 1) -> 2
# step 4: the last 2 are released                                       -> 2
# step 5: they exit                                                     -> 0
# J(H = 6) = 4+4+4+2+2+0 = 16;  J(H = 3) = 12 (all 4 connected by step 2)
# plus the charging past the horizon: the 2 connected at step 2 charge through
# step 2 + tau = 4, one step past H = 3 each -> 14; and the terminal cost (a
# region is crossed in one step): the 2 released at step 2 exit during step 3,
# never counted again; the 2 on chargers until step 4 are counted once after
# their release -> J(H = 3) = 14 + 2 = 16.  With H = 6 nobody is left: 16.
# An EV may not exit before it has charged and the chargers bound the
# connections, so nothing does better.
@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("fulfilment", ["penalty", "hard"])
@pytest.mark.parametrize("H, expected", [(6, 16.0), (3, 16.0)])
def test_ev_must_charge_before_exit_charger_capacity_binds(route, fulfilment, H, expected):
    net, s = ev_single()
    res, par, _ = solve(net, s, H, route=route, fulfilment=fulfilment)
    assert res.ok, res.status
    assert res.objective == pytest.approx(expected, rel=1e-6)
    np.testing.assert_allclose(res.values["connect"][:3, 0], [2, 0, 2], atol=1e-5)
    np.testing.assert_allclose(res.values["chargers"][:, 0], [2, 2, 2, 2, 0, 0][:H], atol=1e-5)
    assert_evaluator_agrees(net, par, res, fulfilment=fulfilment)


@pytest.mark.parametrize("route", ROUTES)
def test_ev_short_horizon_penalty_and_hard_infeasible(route):
    # H = 2: only 2 of the 4 EVs can be connected (chargers full until step 2).
    # penalty: J = 4 + 4 vehicle-steps + weight * 2 unfulfilled = 8 + 10*2 = 28, plus
    # the terminal cost: the 2 connected (released at step 2 = H) are counted once
    # after release, the 2 queued for their whole charge and that step, 2 * (2 + 1):
    # J = 28 + 2 + 6 = 36;
    # hard: S^d(T) = S^c(T) cannot hold -> a failed status, never an exception.
    net, s = ev_single()
    res, par, _ = solve(net, s, 2, route=route, unfulfilled_weight=10.0)
    assert res.ok, res.status
    assert res.objective == pytest.approx(36.0, rel=1e-6)
    assert_evaluator_agrees(net, par, res, unfulfilled_weight=10.0)
    res, _, _ = solve(net, s, 2, route=route, fulfilment="hard")
    assert not res.ok and "infeasible" in res.status
    assert np.isnan(res.objective) and res.values == {}


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("fulfilment", ["penalty", "hard"])
def test_three_region_line_ev_charges_in_the_middle(route, fulfilment):
    # Line 1 - 2 - 3, origin 1, destination 3, T_s = 60 s; only region 2 has a
    # charger (C_bar = 1); tau = 2.  Two EVs in region 1 heading for 3.
    # step 0: both cross 1 -> 2                                   present 2
    # step 1: both enter the station of 2: one connects, one queues      2
    # step 2: charger busy                                               2
    # step 3: first released (rejoins as group 0 in 2), second connects  2
    # step 4: first crosses 2 -> 3                                       2
    # step 5: first exits; second released                               1
    # step 6: second crosses 2 -> 3                                      1
    # step 7: second exits                                               0
    # J(H = 8) = 2*5 + 1 + 1 = 12.  H = 5 (both connected by step 3): J = 10 in
    # the horizon, plus the terminal cost: the first is in 3 and exits in step 5 (0),
    # the second, released at step 5 = H, is counted in 2 and in 3: J = 10 + 2.
    regions = {1: {"chargers": 0.0}, 2: {"chargers": 1.0}, 3: {"chargers": 0.0}}
    net = network_from_dict(line_dict(3, groups=EV2, sampling_time_s=60, regions=regions))
    n = np.zeros((3, 1, 2))
    n[0, 0, 1] = 2.0
    s = state_with(net, n=n)
    for H, expected in ((8, 12.0), (5, 12.0)):
        res, par, _ = solve(net, s, H, route=route, fulfilment=fulfilment)
        assert res.ok, res.status
        assert res.objective == pytest.approx(expected, rel=1e-6)
        assert res.values["connect"].sum() == pytest.approx(2.0, abs=1e-5)
        assert_evaluator_agrees(net, par, res, fulfilment=fulfilment)
    res, _, _ = solve(net, s, 3, route=route, fulfilment="hard")  # the second cannot connect by step 2
    assert not res.ok


@pytest.mark.parametrize("route", ROUTES)
def test_release_into_a_full_region_is_held_on_the_charger(route):
    # One region, T_s = 60 s: 128 group-0 vehicles (jam is 130) and 3 EVs on
    # chargers due to leave in step 0.  The region can send only
    # 39 - 0.3*128 = 0.6 vehicles, so releasing all 3 would give 130.4 > rho_J L:
    # without the held-release slack the LP is infeasible (it was, from such
    # measured states in closed loop).  The plant keeps such EVs connected one
    # more step; the LP does the same at a cost of `held_release_weight` per step.
    # step 0: exit 0.6, release 2.6, hold 0.4 -> n 130, chargers 0.4
    # steps 1, 2: the region is at jam, Q = 0: nothing moves, the 0.4 stay held
    # J = 3*(130 + 0.4) + 1e6 * 3*0.4 = 391.2 + 1.2e6 (holding more only costs more);
    # the 130 group-0 vehicles are at their destination (terminal cost T - 1 = 0)
    net = network_from_dict(single_dict(groups=EV2, sampling_time_s=60))
    n = np.zeros((1, 1, 2))
    n[0, 0, 0] = 128.0
    release = np.zeros((1, 1, 2, 2))
    release[0, 0, 1, 0] = 3.0
    s = state_with(net, n=n, release=release)
    res, par, _ = solve(net, s, 3, route=route)
    assert res.ok, res.status
    assert res.objective == pytest.approx(391.2 + 1.2e6, rel=1e-6)
    np.testing.assert_allclose(res.values["held"][:, 0], 0.4, atol=1e-5)
    np.testing.assert_allclose(res.values["n"].sum(axis=1), 130.0, atol=1e-5)
    assert_evaluator_agrees(net, par, res)


def test_objective_includes_the_constant_penalty_of_known_unfulfilled_evs():
    # The penalty weight * (S^d(0) - S^c(0) + EV demand) is a constant of the solve
    # (parameters only).  Every route must report it: without it the objective of
    # ev_single with H = 6 and a weight of 6 would read 16 - 6*4 = -8.
    net, s = ev_single()
    objs = [solve(net, s, 6, route=r, unfulfilled_weight=6.0)[0].objective for r in ROUTES + ("cvxpy-clarabel",)]
    np.testing.assert_allclose(objs, 16.0, rtol=1e-6)


@pytest.mark.parametrize("route", ROUTES + ("cvxpy-clarabel", "cvxpy-highs"))
def test_networks_without_ev_groups_or_boundaries_solve_on_every_route(route):
    # zero-size variables (no EV layer, no edge) must not break the solver routes
    net = network_from_dict(single_dict(groups=G0))
    res, par, cpb = solve(net, state_with(net, n=np.full((1, 1, 1), 10.0)), 5, route=route)
    assert res.ok, res.status
    assert res.values["transfer"].shape == (5, 0) and res.values["queue"].shape == (5, 0)
    cmds = plan_commands(net, cpb.layout, res.values, par)
    for c in cmds:
        validate_command(net, c)


# ------------------------------------------------------------------ strategies agree without congestion


def uncongested_grid(groups=G0, **kw):
    """2x2 grid: origins 1 and 4, destinations 2 and 3, light traffic, T_s = 60 s."""
    base = net_dict([1], [], [1], [1], groups=groups, sampling_time_s=60, **kw)
    return network_from_dict(grid_network_dict(2, 2, origins=[1, 4], destinations=[2, 3], base=base))


def test_without_congestion_and_evs_all_strategies_have_the_same_optimum():
    net = uncongested_grid()
    H = 8
    n = np.zeros((4, 2, 1))
    n[:, :, 0] = [[3, 1], [0, 2], [4, 0], [2, 2]]  # densities far below rho_c
    f = np.full((H, 2, 2, 1), 1.5)
    s = state_with(net, n=n)
    objs = {}
    for strategy in STRATEGIES:
        res, par, _ = solve(net, s, H, forecast=f, strategy=strategy)
        assert res.ok, res.status
        assert_evaluator_agrees(net, par, res, strategy=strategy)
        objs[strategy] = res.objective
        if strategy == "wdm":
            assert res.values["buffer"].max() < 1e-6  # nobody is held: nothing limits entry
    assert max(objs.values()) - min(objs.values()) < 1e-6 * objs["proposed"], objs


# ------------------------------------------------------------------ evaluator on the default case


@pytest.fixture(scope="module")
def loaded_default():
    """The 16-region case after 20 plant steps of heavy demand under the default command."""
    net = load_network()
    sc = net.scenario("heavy")
    plant = Plant(net, sc)
    for _ in range(20):
        plant.step()
    s = plant.state
    assert s.n.sum() > 100 and s.release.sum() > 50  # vehicles travelling and charging
    return net, sc, s


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_default_case_plans_satisfy_every_constraint(loaded_default, strategy):
    net, sc, s = loaded_default
    H = 6
    f = demand_series(net, sc, s.step, H)
    res, par, cpb = solve(net, s, H, forecast=f, strategy=strategy, transfer_cost=1e-3)
    assert res.ok, res.status
    assert_evaluator_agrees(net, par, res, strategy=strategy, transfer_cost=1e-3)
    cmds = plan_commands(net, cpb.layout, res.values, par, admit_all=strategy == "wdm")
    assert len(cmds) == H
    for c in cmds:
        validate_command(net, c)
        assert all(np.isfinite(a).all() for a in c.arrays())
    if strategy == "sp":  # commands follow shortest paths too
        on_path = (next_hops(net)[net.edges[:, 0]] == net.edges[:, 1][:, None])[None, :, :, None]
        assert max(float(np.abs(c.route * ~on_path[0]).max()) for c in cmds) == 0.0
    if strategy == "nc":  # EVs never cross a boundary
        # (EVs the default command let travel sit outside the origins in this loaded
        # state: nc plans them no flow, so their zero-flow share is "charge here")
        assert max(float(c.route[:, :, 1:].max()) for c in cmds) == 0.0


def test_nc_sends_its_evs_outside_the_origins_to_the_station_where_they_are(loaded_default):
    """nc has no variable for an EV outside the origins: its commands give such layers the default command's
    shares (charge here), not the LP's zeros, which the plant would execute as a hold for good."""
    net, sc, loaded = loaded_default
    R, D, G = loaded.n.shape
    non_origin = ~np.isin(np.arange(R), net.origins)
    n = loaded.n.copy()
    n[np.nonzero(non_origin)[0][:3], 0, 1] += 5.0  # as a street path that dips into a neighbour leaves them
    s = state_with(net, n=n, buffer=loaded.buffer, queue=loaded.queue, release=loaded.release)
    s.step = loaded.step
    res, par, cpb = solve(net, s, 6, forecast=demand_series(net, sc, s.step, 6), strategy="nc", transfer_cost=1e-3)
    assert res.ok, res.status
    unplanned = unplanned_layers(net, cpb.layout, "nc").reshape(R, D, G)
    assert unplanned[non_origin, :, 1:].all() and unplanned.sum() == non_origin.sum() * D * (G - 1)
    for strategy in ("proposed", "wdm", "sp"):
        assert not unplanned_layers(net, cpb.layout, strategy).any()
    send = sending_flow(net, s.n)
    here = unplanned & (send > 1e-6)
    assert here.sum() == 3
    held = plan_commands(net, cpb.layout, res.values, par, steps=1)[0]
    assert held.charge[here].max() == 0.0  # what the LP alone says
    cmd = plan_commands(net, cpb.layout, res.values, par, steps=1, unplanned=unplanned.ravel())[0]
    assert (cmd.charge[here] == 1.0).all() and (cmd.connect[unplanned] == 1.0).all()
    assert (cmd.queue_release[unplanned] == 1.0).all()
    planned = ~unplanned
    assert np.array_equal(cmd.charge[planned], held.charge[planned]) and np.array_equal(cmd.route, held.route)
    plant = Plant(net, state=s)
    plant.step(cmd, demand=demand_series(net, sc, s.step, 1)[0])
    # nothing flows into those layers under nc (its EVs never cross): each lost its whole sending flow
    np.testing.assert_allclose(plant.state.n[unplanned], (s.n - send)[unplanned], atol=1e-9)


def test_default_case_interior_point_plan_and_hard_fulfilment(loaded_default):
    # an interior-point solution (not a vertex) passes the evaluator too; and the
    # hard version on a horizon long enough for every EV present to connect
    net, sc, s = loaded_default
    H = 4
    f = demand_series(net, sc, s.step, H)
    res, par, _ = solve(net, s, H, forecast=f, route="highs-ipm")
    assert res.ok, res.status
    assert_evaluator_agrees(net, par, res)
    small = state_with(net, n=s.n * 0.05)  # few EVs: chargers can take them all at once
    res, par, _ = solve(net, small, H, fulfilment="hard")
    assert res.ok, res.status
    assert_evaluator_agrees(net, par, res, fulfilment="hard")


def test_evaluator_catches_broken_plans(loaded_default):
    # the evaluator is only worth something if it fails on wrong plans
    net, sc, s = loaded_default
    H = 5
    res, par, _ = solve(net, s, H, forecast=demand_series(net, sc, s.step, H), strategy="proposed")
    assert not check_plan(net, par, res.values).failures
    bad = {k: v.copy() for k, v in res.values.items()}
    bad["exit"][0] += 5.0  # exits that the balance does not account for
    assert "vehicle balance" in check_plan(net, par, bad).failures
    bad = {k: v.copy() for k, v in res.values.items()}
    bad["connect"] = np.roll(bad["connect"], 1, axis=0)  # releases no longer tau steps after connection
    assert check_plan(net, par, bad).failures
    rep = check_plan(net, par, res.values, strategy="sp")  # an unrestricted plan breaks sp's rule
    assert "sp: flow off the shortest-path next hop" in rep.failures
    rep = check_plan(net, par, res.values, strategy="nc")
    assert set(rep.failures) & {"nc: EV transfers", "nc: charging outside origins"}


def test_evaluator_shortest_paths_match_the_plant():
    # the evaluator's own breadth-first search and the plant's next hops agree
    for net in (load_network(), uncongested_grid(), network_from_dict(line_dict(3))):
        np.testing.assert_array_equal(next_hops(net), shortest_path_next_hop(net))


# ------------------------------------------------------------------ plans -> commands


@pytest.fixture(scope="module")
def congested_default():
    """The 16-region case after 45 steps of heavy demand without control: regions past rho_c."""
    net = load_network()
    sc = net.scenario("heavy")
    plant = Plant(net, sc)
    for _ in range(45):
        plant.step()
    s = plant.state
    assert (s.n.sum(axis=(1, 2)) / net.length_km > net.rho_c).sum() >= 2  # congested regions
    return net, sc, s


def _outflow(lay, values):
    return (values["transfer"] @ lay.edge_out.T + values["to_station"] @ lay.ev_to_layer.T
            + values["exit"] @ lay.exit_to_layer.T)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_the_plant_executes_the_first_planned_step(congested_default, strategy):
    # From the same state, the plant under the plan's first command reaches the
    # plan's first predicted state: per layer, buffers and queues, within 1e-6
    # relative, with congested regions and vehicles held by the command.
    net, sc, s = congested_default
    H = 6
    f = demand_series(net, sc, s.step, H)
    res, par, cpb = solve(net, s, H, forecast=f, strategy=strategy, transfer_cost=1e-3)
    assert res.ok, res.status
    lay = cpb.layout
    held = sending_flow(net, s.n).reshape(-1) - _outflow(lay, res.values)[0]
    assert held.sum() > 1.0  # the plan holds vehicles in their regions
    # (wdm's command admits all the origin can take, by docs/model.md's definition of the
    # strategy; here its plan's own admissions are applied, to compare like with like)
    cmd = plan_commands(net, lay, res.values, par, steps=1)[0]
    plant = Plant(net, state=s)
    rec = plant.step(cmd, demand=f[0])
    assert rec.metered == pytest.approx(held.sum(), rel=1e-6, abs=1e-6)
    scale = s.vehicles_present()
    got = plant.state
    np.testing.assert_allclose(got.n.reshape(-1), res.values["n"][0], rtol=1e-6, atol=1e-6 * scale)
    np.testing.assert_allclose(got.buffer.reshape(-1), res.values["buffer"][0], rtol=1e-6, atol=1e-6 * scale)
    np.testing.assert_allclose(got.queue.reshape(-1)[lay.ev_layers], res.values["queue"][0], rtol=1e-6,
                               atol=1e-6 * scale)


def test_shares_are_planned_flows_over_the_sending_flow(congested_default):
    net, sc, s = congested_default
    H = 4
    res, par, cpb = solve(net, s, H, forecast=demand_series(net, sc, s.step, H), transfer_cost=1e-3)
    lay = cpb.layout
    cmd = plan_commands(net, lay, res.values, par, steps=1)[0]
    send = sending_flow(net, s.n).reshape(-1)
    x0 = np.maximum(res.values["transfer"][0], 0.0)
    np.testing.assert_allclose(cmd.route.reshape(-1) * send[lay.edge_layer_src], x0, atol=1e-6)
    ch0 = np.maximum(res.values["to_station"][0], 0.0)
    np.testing.assert_allclose(cmd.charge.reshape(-1)[lay.ev_layers] * send[lay.ev_layers], ch0, atol=1e-6)
    # a layer the plan does not move at all is held: no share falls back to the shortest path
    still = (send > 1e-3) & (_outflow(lay, res.values)[0] <= ZERO_FLOW)
    assert still.any()
    total = outflow_share_sum(net, cmd).reshape(-1)
    np.testing.assert_array_equal(total[still], 0.0)


def test_later_steps_take_shares_of_the_predicted_or_the_measured_state(congested_default):
    net, sc, s = congested_default
    H = 4
    res, par, cpb = solve(net, s, H, forecast=demand_series(net, sc, s.step, H), transfer_cost=1e-3)
    lay = cpb.layout
    # the shares' basis alone; the guard against a fuller region is tested apart
    predicted = PlannedCommands.from_solution(net, lay, res.values, par, execution="predicted", guard=False)
    measured = PlannedCommands.from_solution(net, lay, res.values, par, execution="measured", guard=False)
    # step 1 against the predicted state: planned flow / S at the predicted n(0)
    n_pred = res.values["n"][0].reshape(s.n.shape)
    send1 = sending_flow(net, n_pred).reshape(-1)
    x1 = np.maximum(res.values["transfer"][1], 0.0)
    ok = send1[lay.edge_layer_src] > 1e-3
    fits = x1 <= send1[lay.edge_layer_src] * (1 + 1e-9)  # not scaled down (plan within S)
    got = predicted.command(1, s).route.reshape(-1) * send1[lay.edge_layer_src]
    np.testing.assert_allclose(got[ok & fits], x1[ok & fits], atol=1e-6)
    # against a measured state with twice the vehicles: the same planned vehicles
    # (min(plan, what is there)), so half the share where the plan fits
    s2 = s.copy()
    s2.n = n_pred * 2.0
    send2 = sending_flow(net, s2.n).reshape(-1)
    got2 = measured.command(1, s2).route.reshape(-1) * send2[lay.edge_layer_src]
    fits2 = x1 <= send2[lay.edge_layer_src] * (1 + 1e-9)
    np.testing.assert_allclose(got2[ok & fits2], x1[ok & fits2], atol=1e-6)
    # step 0 is the same either way: the measured state is the plan's own
    for a, b in zip(predicted[0].arrays(), measured.command(0, s).arrays()):
        np.testing.assert_array_equal(a, b)


def test_commands_of_an_empty_network_hold_nothing_back_that_exists():
    net = load_network()
    res, par, cpb = solve(net, empty_state(net), 3)
    assert res.ok
    for c in plan_commands(net, cpb.layout, res.values, par):
        validate_command(net, c)
        np.testing.assert_array_equal(c.admission, 1.0)  # nothing waits: admit all
        np.testing.assert_array_equal(c.queue_release, 1.0)
    plant = Plant(net, state=empty_state(net))
    plant.step(plan_commands(net, cpb.layout, res.values, par)[0])
    assert plant.state.vehicles_present() == 0.0


@settings(max_examples=40, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    zero_frac=st.floats(0.0, 1.0),
    tiny=st.sampled_from([0.0, ZERO_FLOW / 2, ZERO_FLOW, 2 * ZERO_FLOW, 1e-3]),
)
def test_plan_commands_always_valid_for_any_nonnegative_plan(seed, zero_frac, tiny):
    # not only LP optima: any non-negative arrays (with exact zeros, values at the
    # zero-flow threshold, small negative solver dust) give valid commands
    net = uncongested_grid(groups=EV2)
    H = 3
    cpb = _grid_problem(net, H)
    lay = cpb.layout
    rng = np.random.default_rng(seed)
    values = {}
    for name, var in cpb.vars.items():
        a = rng.exponential(1.0, var.shape)
        a[rng.random(var.shape) < zero_frac] = 0.0
        a[rng.random(var.shape) < 0.2] = tiny
        a[rng.random(var.shape) < 0.05] = -1e-9
        values[name] = a
    forecast = rng.exponential(1.0, (H, lay.O, lay.D, lay.G)) * (rng.random() < 0.5)
    par = lp_parameters(net, lay, empty_state(net), forecast, H)
    for c in plan_commands(net, lay, values, par, admit_all=bool(seed % 2)):
        validate_command(net, c)
        assert all(np.isfinite(a).all() for a in c.arrays())


_PROBLEMS: dict = {}


def _grid_problem(net, H):
    key = (net.name, H)
    if key not in _PROBLEMS:
        _PROBLEMS[key] = build_problem(net, ProblemSettings(horizon=H))
    return _PROBLEMS[key]


# ------------------------------------------------------------------ random states (property)

_RANDOM_NETS = {
    "line3": lambda: network_from_dict(line_dict(3, groups=EV2, sampling_time_s=60, destinations=[1, 3],
                                                 region={"chargers": 4.0, "queue": 2.0})),
    "grid2": lambda: uncongested_grid(groups=EV2, region={"chargers": 3.0, "queue": 1.0}),
}
_RANDOM_CACHE: dict = {}


def _random_problem(name, strategy, H, clearance):
    key = (name, strategy, H, clearance)
    if key not in _RANDOM_CACHE:
        net = _RANDOM_NETS[name]()
        cpb = build_problem(net, ProblemSettings(horizon=H, strategy=strategy, terminal_clearance=clearance))
        _RANDOM_CACHE[key] = (net, cpb, LPSolver(cpb, SolverSettings()))
    return _RANDOM_CACHE[key]


@settings(max_examples=30, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(sorted(_RANDOM_NETS)),
    strategy=st.sampled_from(STRATEGIES),
    seed=st.integers(0, 2**31 - 1),
    fill=st.floats(0.0, 1.0),
    clearance=st.sampled_from([ProblemSettings.terminal_clearance, CLEARANCE]),
)
def test_random_plant_states_give_feasible_plans_that_pass_the_evaluator(name, strategy, seed, fill, clearance):
    # any state the plant can be in (up to jam density, full queues and chargers,
    # releases due) gives a feasible penalty LP whose plan passes the evaluator
    # and turns into valid commands
    H = 4
    net, cpb, lp = _random_problem(name, strategy, H, clearance)
    rng = np.random.default_rng(seed)
    s = empty_state(net)
    jam = net.rho_j * net.length_km
    n = rng.exponential(1.0, s.n.shape) * (rng.random(s.n.shape) < 0.7)
    s.n[...] = n / np.maximum(n.sum(axis=(1, 2), keepdims=True), 1e-12) * (fill * jam)[:, None, None]
    q = rng.exponential(1.0, s.queue.shape)
    q[:, :, 0] = 0.0
    s.queue[...] = q / q.sum(axis=(1, 2), keepdims=True) * (net.queue * rng.random(net.n_regions))[:, None, None]
    rel = rng.exponential(1.0, s.release.shape)
    rel[:, :, 0] = 0.0
    on_chargers = net.chargers * rng.random(net.n_regions)
    s.release[...] = rel / rel.sum(axis=(1, 2, 3), keepdims=True) * on_chargers[:, None, None, None]
    s.buffer[...] = rng.exponential(2.0, s.buffer.shape)
    s.requested = s.vehicles_present()
    s.ev_requested = float(s.n[:, :, 1:].sum() + s.buffer[:, :, 1:].sum() + s.queue.sum() + s.release.sum())
    s.connected = float(s.release.sum())
    forecast = rng.exponential(1.0, (H, len(net.origins), len(net.destinations), net.n_groups))
    par = lp_parameters(net, cpb.layout, s, forecast, H)
    res = lp.solve(par)
    assert res.ok, res.status
    rep = check_plan(net, par, res.values, strategy=strategy, transfer_cost=1e-3, terminal_clearance=clearance)
    assert not rep.failures, str(rep)
    assert rep.objective == pytest.approx(res.objective, rel=1e-6, abs=1e-6)
    for c in plan_commands(net, cpb.layout, res.values, par, admit_all=strategy == "wdm"):
        validate_command(net, c)


def test_a_later_step_gives_a_layers_excess_to_its_regions_other_layers():
    # Line 1 - 2, destination 2, T_s = 36 s. At the predicted start of step 1,
    # region 1 holds 30 group-0 vehicles and 70 EVs (rho 100: Q = 1800 - 18*70 =
    # 540 veh/h -> 5.4 vehicles, S = 1.62 and 3.78). The plan sends 3.24 group-0
    # vehicles (twice their share) and 1 EV over 1 -> 2. The plant can send only
    # 1.62 of group 0; the other 1.62 go to the EVs, which can still send 2.78
    # more: 2.62 EVs cross, the region's 4.24 planned vehicles are kept.
    from mfd_coordinator.lp.index_map import build_index_map
    net = network_from_dict(line_dict(2, groups=EV2, region={"chargers": 0.0}))
    lay = build_index_map(net)
    e12 = int(np.nonzero((net.edges[:, 0] == 0) & (net.edges[:, 1] == 1))[0][0])
    transfer = np.zeros((2, lay.E, lay.D, lay.G))
    transfer[1, e12, 0] = [3.24, 1.0]
    zeros = lambda *shape: np.zeros((2, *shape))  # noqa: E731
    flows = {"transfer": transfer.reshape(2, -1), "to_station": zeros(len(lay.ev_layers)), "exit": zeros(lay.D),
             "connect": zeros(len(lay.ev_layers)), "admit": zeros(lay.O * lay.D * lay.G)}
    n = np.zeros((2, lay.R, lay.D, lay.G))
    n[:, 0, 0] = [30.0, 70.0]
    basis = {"n": n, "buffer": zeros(lay.O * lay.D * lay.G), "queue": zeros(len(lay.ev_layers)),
             "demand": zeros(lay.O * lay.D * lay.G)}
    cmd = PlannedCommands(net, lay, flows, basis, "predicted", admit_all=False).command(1)
    send = sending_flow(net, n[1])
    np.testing.assert_allclose(send[0, 0], [1.62, 3.78])
    np.testing.assert_allclose(cmd.route[e12, 0] * send[0, 0], [1.62, 2.62], rtol=1e-12)


def _held_line_plan(admit_all: bool):
    """Line 1 - 2 (origin 1, destination 2), one group, T_s = 36 s: free flow sends 0.6 of a region a step.

    The plan predicts 10 vehicles in each region at the start of step 1 and 5
    in the buffer; at step 1 it sends region 1's 6 over 1 -> 2, exits region
    2's 6 and admits the 5: after it, 9 in region 1 and 10 in region 2.
    """
    from mfd_coordinator.lp.index_map import build_index_map
    net = network_from_dict(line_dict(2, groups=G0))
    lay = build_index_map(net)
    e12 = int(np.nonzero((net.edges[:, 0] == 0) & (net.edges[:, 1] == 1))[0][0])
    zeros = lambda *shape: np.zeros((2, *shape))  # noqa: E731
    transfer = np.zeros((2, lay.E, lay.D, lay.G))
    transfer[1, e12] = 6.0
    flows = {"transfer": transfer.reshape(2, -1), "to_station": zeros(len(lay.ev_layers)),
             "exit": np.array([[0.0], [6.0]]), "connect": zeros(len(lay.ev_layers)), "admit": np.array([[0.0], [5.0]])}
    basis = {"n": np.full((2, lay.R, lay.D, lay.G), 10.0), "buffer": np.array([[0.0], [5.0]]),
             "queue": zeros(len(lay.ev_layers)), "demand": zeros(lay.O * lay.D * lay.G)}
    after = np.array([[10.0, 10.0], [9.0, 10.0]])
    return net, e12, PlannedCommands(net, lay, flows, basis, "predicted", admit_all, after)


def test_a_held_step_cuts_the_inflow_into_a_region_fuller_than_planned():
    # Measured at step 1: region 2 holds 20, not 10. It exits 0.6 * 20 = 12; of
    # region 1's 6 planned crossings only 10 - (20 - 12) = 2 keep it at the
    # plan's 10, so the route share is 1/3. Region 1 keeps the other 4: it is
    # not cut itself (its admissions still fit its own prediction).
    net, e12, cmds = _held_line_plan(admit_all=False)
    state = empty_state(net)
    state.step = 1
    state.n[:, 0, 0] = [10.0, 20.0]
    state.buffer[0, 0, 0] = 5.0
    state.requested = 35.0
    np.testing.assert_allclose(cmds.command(1).route[e12, 0, 0], 1.0)
    cmd = cmds.command(1, state)
    np.testing.assert_allclose(cmd.route[e12, 0, 0], 1.0 / 3.0, rtol=1e-12)
    np.testing.assert_allclose(cmd.admission[0, 0, 0], 1.0)
    rec = Plant(net, None, state).step(cmd)
    np.testing.assert_allclose(rec.density * net.length_km, [10.0 - 2.0 + 5.0, 10.0], rtol=1e-12)


def test_a_held_step_cuts_admissions_unless_the_strategy_admits_all():
    # Measured at step 1: as predicted, but 50 vehicles wait, not 5. The plan's
    # admission share (5 of 5) would admit all 50 and leave 10 - 6 + 50 = 54 in
    # region 1 against the plan's 9: cut to 5 of 50. Without demand management
    # (wdm) the origin still admits everything.
    for admit_all, share in ((False, 0.1), (True, 1.0)):
        net, e12, cmds = _held_line_plan(admit_all)
        state = empty_state(net)
        state.step = 1
        state.n[:, 0, 0] = [10.0, 10.0]
        state.buffer[0, 0, 0] = 50.0
        cmd = cmds.command(1, state)
        np.testing.assert_allclose(cmd.admission[0, 0, 0], share, rtol=1e-12)
        np.testing.assert_allclose(cmd.route[e12, 0, 0], 1.0)


def test_terminal_clearance_is_a_selection_of_named_parts():
    assert ProblemSettings(terminal_clearance=("chargers", "regions")).terminal_clearance == ("regions", "chargers")
    assert ProblemSettings(terminal_clearance=[]).terminal_clearance == ()
    for bad in ("chargers", ("queues",)):  # a bare string is not a selection
        with pytest.raises(ValueError, match="terminal_clearance"):
            ProblemSettings(terminal_clearance=bad)
