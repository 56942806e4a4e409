"""Route "highs": warm dual simplex, and the interior point that seeds it when it stalls."""

import numpy as np
import pytest

from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.problem import build_problem
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolverSettings
from mfd_model.demand import demand_series
from mfd_model.network import load_network
from mfd_sim.plant import run_plant

H = 5


@pytest.fixture(scope="module")
def case():
    net = load_network()
    sc = net.scenario("heavy")
    _, _, plant = run_plant(net, sc, max_steps=25)
    states = [plant.state.copy()]
    for _ in range(3):
        plant.step()
        states.append(plant.state.copy())
    cpb = build_problem(net, ProblemSettings(horizon=H))
    values = [lp_parameters(net, cpb.layout, st, demand_series(net, sc, st.step, H), H) for st in states]
    return cpb, values


def test_a_stalled_warm_start_is_finished_by_the_interior_point_whose_basis_seeds_the_next(case):
    cpb, values = case
    reference = LPSolver(cpb, SolverSettings(route="highs-ipm"))
    lp = LPSolver(cpb, SolverSettings(route="highs", warm_iteration_limit=0))  # every warm start stalls
    first = lp.solve(values[0])
    # the cold start has its own budget (cold_budget), which this small case stays within
    assert first.ok and first.method == "cold simplex" and first.status == "optimal"
    stalled = lp.solve(values[1])
    assert stalled.ok and stalled.method == "interior point after warm stall"
    assert stalled.objective == pytest.approx(reference.solve(values[1]).objective, rel=1e-6)
    assert lp._highs is not None and lp._highs.getInfo().basis_validity == 1  # crossover's basis kept
    lp.settings = SolverSettings(route="highs")
    for v in values[2:]:
        warm, cold = lp.solve(v), reference.solve(v)
        assert warm.ok and cold.ok and warm.method == "warm simplex"
        assert warm.objective == pytest.approx(cold.objective, rel=1e-6, abs=1e-6)
        # no interior point in the warm re-solve: it ran the dual simplex from the kept basis
        assert lp._highs.getInfo().ipm_iteration_count == 0
        for name in ("n", "admit", "connect"):
            assert np.all(warm.values[name] >= -1e-6)


def test_exactly_the_warm_starts_over_the_iteration_budget_give_way(case):
    cpb, values = case
    probe = LPSolver(cpb, SolverSettings(route="highs"))
    first_warm = [probe.solve(v) for v in values][1]
    assert first_warm.method == "warm simplex" and first_warm.iterations >= 2
    limit = first_warm.iterations - 1  # the first warm start (same basis as the probe's) stalls
    lp = LPSolver(cpb, SolverSettings(route="highs", warm_iteration_limit=limit))
    results = [lp.solve(v) for v in values]
    assert results[0].method == "cold simplex" and results[1].method == "interior point after warm stall"
    for r, v in zip(results, values):
        assert r.ok and r.objective == pytest.approx(probe.solve(v).objective, rel=1e-6, abs=1e-6)
    for r in results[1:]:
        # a stalled solve reports its warm iterations (the whole budget) plus the interior point's
        assert (r.method == "warm simplex") == (r.iterations <= limit), (r.method, r.iterations, limit)


def test_the_default_budget_grows_with_the_lp():
    from mfd_coordinator.lp.solvers import warm_budget

    auto = SolverSettings()
    # 0.175 iterations per variable, at least 5000: the default case at H = 20 has
    # 27,920 variables (4886 -> 5000), 144 regions at H = 20 have 517,600
    assert warm_budget(auto, 27_920) == 5000
    assert warm_budget(auto, 517_600) == 90_580
    assert warm_budget(SolverSettings(warm_iteration_limit=300), 517_600) == 300
    net = load_network()
    lp = LPSolver(build_problem(net, ProblemSettings(horizon=40)))
    assert lp.warm_iteration_limit == round(0.175 * lp.sizes()["variables"]) > 5000


def test_exactly_the_cold_starts_over_their_budget_give_way_and_seed_the_warm_start(case):
    cpb, values = case
    probe = LPSolver(cpb, SolverSettings(route="highs")).solve(values[0])
    assert probe.method == "cold simplex" and probe.iterations >= 2
    # HiGHS stops when the count reaches the limit, so a solve of N iterations needs a limit of N + 1
    within = LPSolver(cpb, SolverSettings(route="highs", cold_iteration_limit=probe.iterations + 1)).solve(values[0])
    assert within.method == "cold simplex" and within.iterations == probe.iterations
    lp = LPSolver(cpb, SolverSettings(route="highs", cold_iteration_limit=probe.iterations - 1))
    stalled = lp.solve(values[0])
    assert stalled.ok and stalled.method == "interior point after cold stall"
    assert stalled.objective == pytest.approx(probe.objective, rel=1e-6, abs=1e-6)
    assert stalled.iterations > probe.iterations - 1  # the simplex's whole budget plus the interior point's
    nxt = lp.solve(values[1])  # crossover's basis seeds the warm start
    assert nxt.ok and nxt.method == "warm simplex"
    lp.forget_warm_start()  # no basis again: the cold start and its budget again
    assert lp.solve(values[2]).method in ("cold simplex", "interior point after cold stall")


def test_the_cold_budget_lets_an_empty_network_run_through_and_stops_a_loaded_one():
    from mfd_coordinator.lp.solvers import cold_budget

    auto = SolverSettings()
    # one iteration per variable, at least 5000: from the empty network the cold
    # dual simplex took 12,567 (16 regions, H = 20) and 212,762 (144 regions)
    # iterations, from the loaded one at step 30 77,704 (16 regions)
    assert cold_budget(auto, 27_920) == 27_920
    assert cold_budget(auto, 517_600) == 517_600
    assert cold_budget(auto, 1000) == 5000
    assert cold_budget(SolverSettings(cold_iteration_limit=7), 517_600) == 7


def test_a_negative_or_fractional_iteration_budget_is_refused():
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="warm_iteration_limit"):
            SolverSettings(warm_iteration_limit=bad)
        with pytest.raises(ValueError, match="cold_iteration_limit"):
            SolverSettings(cold_iteration_limit=bad)
    with pytest.raises(ValueError, match="dual_edge_weight"):
        SolverSettings(dual_edge_weight="fastest")
    with pytest.raises(ValueError, match="crossover"):
        SolverSettings(crossover="maybe")


def test_the_interior_point_without_crossover_finds_the_same_optimum(case):
    cpb, values = case
    plain = LPSolver(cpb, SolverSettings(route="highs-ipm", crossover="off"))
    crossed = LPSolver(cpb, SolverSettings(route="highs-ipm", crossover="on"))
    for v in values:
        a, b = plain.solve(v), crossed.solve(v)
        assert a.ok and b.ok and a.method == "interior point"
        assert a.objective == pytest.approx(b.objective, rel=1e-6)
        # crossover's vertex puts the non-basic variables exactly on their bounds;
        # the interior point's solution only comes close to them
        exact = [sum(int(np.count_nonzero(x == 0)) for x in r.values.values()) for r in (a, b)]
        assert exact[0] < exact[1], exact


@pytest.mark.parametrize("edge_weight", ["choose", "devex", "dantzig"])
def test_warm_and_cold_routes_agree_over_consecutive_states(case, edge_weight):
    cpb, values = case
    warm = LPSolver(cpb, SolverSettings(route="highs", dual_edge_weight=edge_weight))
    cold = LPSolver(cpb, SolverSettings(route="highs-ipm"))
    objs = [(warm.solve(v).objective, cold.solve(v).objective) for v in values]
    assert all(np.isfinite(a) and a == pytest.approx(b, rel=1e-6) for a, b in objs)


def test_a_warm_start_that_stops_without_an_optimum_is_finished_by_the_interior_point(case):
    """Not only a stall: a simplex that comes back without an optimum (HiGHS said "unknown" on jammed SUMO
    states) gives way to the interior point in the time left, not to the previous plan."""
    cpb, values = case
    reference = LPSolver(cpb, SolverSettings(route="highs-ipm"))
    lp = LPSolver(cpb, SolverSettings(route="highs"))
    assert lp.solve(values[0]).ok
    # the kept instance's dual simplex stops at an objective bound below the optimum: a genuine
    # HiGHS stop that is neither an optimum, nor the iteration budget, nor the time limit
    optimum = reference.solve(values[1]).objective
    lp._highs.setOptionValue("objective_bound", optimum - 1e6)
    res = lp.solve(values[1])
    assert res.ok and res.method == "interior point after warm failure", (res.method, res.status)
    assert res.objective == pytest.approx(optimum, rel=1e-6)
    # the interior point's basis seeds the next warm start, on a fresh instance without the bound
    nxt = lp.solve(values[2])
    assert nxt.ok and nxt.method == "warm simplex"
