"""Route "highs": warm dual simplex, and the interior point that seeds it when it stalls."""

import numpy as np
import pytest

from mfd_coordinator.problem import ProblemSettings, build_problem
from mfd_coordinator.solvers import LPSolver, SolverSettings
from mfd_coordinator.state_io import lp_parameters
from mfd_sim.model import demand_series
from mfd_sim.network import load_network
from mfd_sim.runner import run_plant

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
    # a cold start has no budget: nothing better to give way to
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


def test_the_warm_budget_counts_iterations_not_seconds(case):
    """The same sequence of solves takes the same way with any time limit the solves fit in."""
    cpb, values = case
    probe = LPSolver(cpb, SolverSettings(route="highs"))
    iterations = [probe.solve(v).iterations for v in values]
    limit = max(iterations[1:]) - 1  # the costliest warm start stalls, the others do not
    ways = []
    for time_limit in (30.0, 600.0):
        lp = LPSolver(cpb, SolverSettings(route="highs", warm_iteration_limit=limit, time_limit_s=time_limit))
        ways.append([lp.solve(v).method for v in values])
    assert ways[0] == ways[1]
    assert ways[0][0] == "cold simplex" and "interior point after warm stall" in ways[0]
    assert [w for w, it in zip(ways[0][1:], iterations[1:]) if it <= limit] == ["warm simplex"] * sum(
        it <= limit for it in iterations[1:]
    )


def test_a_negative_or_fractional_iteration_budget_is_refused():
    for bad in (-1, 2.5):
        with pytest.raises(ValueError, match="warm_iteration_limit"):
            SolverSettings(warm_iteration_limit=bad)
    with pytest.raises(ValueError, match="dual_edge_weight"):
        SolverSettings(dual_edge_weight="fastest")


@pytest.mark.parametrize("edge_weight", ["choose", "devex", "dantzig"])
def test_warm_and_cold_routes_agree_over_consecutive_states(case, edge_weight):
    cpb, values = case
    warm = LPSolver(cpb, SolverSettings(route="highs", dual_edge_weight=edge_weight))
    cold = LPSolver(cpb, SolverSettings(route="highs-ipm"))
    objs = [(warm.solve(v).objective, cold.solve(v).objective) for v in values]
    assert all(np.isfinite(a) and a == pytest.approx(b, rel=1e-6) for a, b in objs)
