"""The coordinator on the plant: open loop, rolling horizon, strategy restrictions
seen in the plant's state and commands, and the solver-failure fallback.

Small grids keep every run to a few seconds; T_s = 60 s, so v_f*T_s = L_r and a
free-flowing region passes its whole content on in one step.
"""

from __future__ import annotations

import numpy as np
import pytest

from lp_evaluator import check_plan, next_hops
from mfd_coordinator.coordinator import Coordinator, controller
from mfd_coordinator.lp.settings import STRATEGIES, ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver, SolveResult, SolverSettings
from mfd_experiments.closed_loop import run_closed_loop, run_open_loop
from mfd_model.command import default_command, validate_command
from mfd_model.demand import demand_series
from mfd_model.laws import entry_capacity
from mfd_model.network import grid_network_dict, load_network, network_from_dict
from mfd_model.runner import run
from mfd_sim.plant import Plant
from netfactory import net_dict

G0 = [{"name": "g0", "charging_steps": 0, "share": 1.0}]
EVS = [
    {"name": "g0", "charging_steps": 0, "share": 0.6},
    {"name": "ev3", "charging_steps": 3, "share": 0.2},
    {"name": "ev5", "charging_steps": 5, "share": 0.2},
]


def scenario(mean, end_min=10, name="s"):
    return {name: {"ramp_up_end_min": 2, "plateau_end_min": end_min - 2, "end_min": end_min, "mean_veh_per_h": mean}}


def grid2(groups=G0, mean=600.0, chargers=None, max_run_min=40):
    """2x2 grid (1 2 / 3 4): origins 1 and 4, destinations 2 and 3, 10 min of demand."""
    base = net_dict([1], [], [1], [1], groups=groups, sampling_time_s=60, scenarios=scenario(mean),
                    max_run_min=max_run_min)
    d = grid_network_dict(2, 2, origins=[1, 4], destinations=[2, 3], base=base)
    if chargers is not None:
        d["regions"] = [{"id": i, "chargers": float(c)} for i, c in zip((1, 2, 3, 4), chargers)]
    return network_from_dict(d)


def grid3(mean, groups=EVS, max_run_min=40):
    """3x3 grid: origins the corners 1 3 7 9, destinations the mid-edges 2 4 6 8."""
    base = net_dict([1], [], [1], [1], groups=groups, sampling_time_s=60, scenarios=scenario(mean),
                    max_run_min=max_run_min)
    return network_from_dict(grid_network_dict(3, 3, base=base))


class Recording(Coordinator):
    """A coordinator that remembers every state it was asked about, its answer,
    and every LP it solved (parameters, result)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.seen = []
        self.solves = []
        solve = self.lp.solve

        def capture(values, *args, **kwargs):
            res = solve(values, *args, **kwargs)
            self.solves.append((values, res))
            return res

        self.lp.solve = capture

    def step(self, state, forecast):
        decision = super().step(state, forecast)
        self.seen.append((state.copy(), decision.command, decision.report))
        return decision


def assert_clean(cmd, net):
    validate_command(net, cmd)
    for a in cmd.arrays():
        assert np.isfinite(a).all()


def same_command(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a.arrays(), b.arrays()))


# ------------------------------------------------------------------ open loop


@pytest.mark.parametrize("strategy", ["proposed", "wdm"])
def test_open_loop_uncongested_plan_is_reproduced_by_the_plant(strategy):
    # EVs must charge, and only region 4 has chargers: EVs from origin 1 cross two
    # boundaries to charge, then head for their destination.  Light demand (600
    # veh/h for 10 min, 100 vehicles), hard fulfilment, one solve over 40 steps.
    net = grid2(groups=EVS, chargers=(0, 0, 0, 30))
    res = run_open_loop(net, net.scenario("s"), strategy=strategy)
    st = res.statuses[0]
    assert st.source == "solve" and st.solver_status == "optimal"
    m = res.metrics
    assert m.max_density_veh_km < net.rho_c.min()  # uncongested
    # everybody charged and left (the interior point's plan, no crossover, to 1e-6 vehicles)
    assert m.vehicles_exited == pytest.approx(m.vehicles_requested, abs=1e-6)
    lp_total_veh_h = st.objective * net.ts_h  # vehicle-steps (+ the tiny transfer cost) -> veh*h
    assert m.total_time_spent_veh_h == pytest.approx(lp_total_veh_h, rel=0.01)


@pytest.mark.parametrize("strategy", ["nc", "sp"])
def test_open_loop_infeasible_hard_problem_runs_on_the_default_command(strategy):
    # nc: EVs from origin 1 would have to charge there (no charger); sp: the
    # shortest paths never pass region 4.  Hard fulfilment is infeasible: the run
    # falls back to the plant's default command and does not raise.
    net = grid2(groups=EVS, chargers=(0, 0, 0, 30))
    res = run_open_loop(net, net.scenario("s"), strategy=strategy)
    st = res.statuses[0]
    assert st.source == "default" and "infeasible" in st.solver_status
    assert len(res.records) > 0 and np.isfinite(res.metrics.total_time_spent_veh_h)


def test_an_open_loop_coordinator_solves_once_then_runs_on_the_default_command():
    # control_period=None: one solve, its 4 planned steps, then the plant's
    # default command ("after-plan") without another solve; the default is
    # what the plant applies when given None, so the steps after the plan
    # equal an uncontrolled continuation from the same state.
    net = grid2(mean=600.0)
    sc = net.scenario("s")
    solvers = []

    def make_solver(cpb, settings):
        solvers.append(LPSolver(cpb, settings))
        return solvers[-1]

    coord = Coordinator(net, ProblemSettings(horizon=4), control_period=None, make_solver=make_solver)
    calls = []
    real = solvers[0].solve
    solvers[0].solve = lambda *a, **k: calls.append(1) or real(*a, **k)
    decide = controller(coord, sc)
    decisions = []
    trace = run(Plant(net, sc), lambda state: decisions.append(decide(state)) or decisions[-1], max_steps=8)
    assert [s.source for s in trace.reports] == ["solve"] + ["plan"] * 3 + ["after-plan"] * 4
    assert len(calls) == 1
    default = default_command(net)
    for d in decisions[4:]:
        assert all(np.array_equal(a, b) for a, b in zip(d.command.arrays(), default.arrays()))


# ------------------------------------------------------------------ all strategies agree without congestion


def test_closed_loop_without_congestion_or_evs_all_strategies_take_the_same_time():
    # No EV group (nc has nothing to restrict), free flow everywhere (shortest paths
    # are optimal, so sp loses nothing; nothing is worth holding, so wdm = proposed).
    net = grid2(mean=600.0)
    totals = {}
    for strategy in STRATEGIES:
        res = run_closed_loop(net, net.scenario("s"), ProblemSettings(horizon=6, strategy=strategy))
        assert {s.source for s in res.statuses} <= {"solve"}
        assert res.metrics.vehicles_exited == pytest.approx(res.metrics.vehicles_requested, rel=1e-9)
        assert res.metrics.max_density_veh_km < net.rho_c.min()
        totals[strategy] = res.metrics.total_time_spent_veh_h
    ref = totals["proposed"]
    assert all(t == pytest.approx(ref, rel=1e-6) for t in totals.values()), totals


# ------------------------------------------------------------------ strategy restrictions in closed loop


@pytest.fixture(scope="module")
def busy_grid():
    """3x3 grid with more demand than the origins can take (entry capacity binds)."""
    return grid3(mean=10000.0)


def run_recorded(net, strategy, steps, horizon=6):
    coord = Recording(net, ProblemSettings(horizon=horizon, strategy=strategy))
    res = run_closed_loop(net, net.scenario("s"), max_steps=steps, coordinator=coord)
    # the solver never failed: the LP is feasible from every measured state
    assert {s.source for s in res.statuses} == {"solve"}, [s.solver_status for s in res.statuses]
    for _, cmd, _ in coord.seen:
        assert_clean(cmd, net)
    # every plan of the run passes the independent evaluator
    assert len(coord.solves) == len(res.records)
    for k, (par, sol) in enumerate(coord.solves):
        rep = check_plan(net, par, sol.values, strategy=strategy, transfer_cost=coord.settings.transfer_cost)
        assert not rep.failures, f"step {k}:\n{rep}"
        assert rep.objective == pytest.approx(sol.objective, rel=1e-6)
    states = [s for s, _, _ in coord.seen] + [res.final_state]
    return coord, res, states


def test_nc_evs_never_leave_their_origin(busy_grid):
    net = busy_grid
    _, res, states = run_recorded(net, "nc", steps=15)
    outside = np.setdiff1d(np.arange(net.n_regions), net.origins)
    assert max(s.n[net.origins][:, :, 1:].sum() for s in states) > 1.0  # EVs did enter
    for s in states:
        assert s.n[outside][:, :, 1:].max() == 0.0  # no EV with demand outside its origin
        assert s.queue[outside].max() == 0.0 and s.release[outside].max() == 0.0  # nor charging there
    assert res.records[-1].on_chargers > 0


def test_sp_commands_route_only_on_shortest_path_next_hops(busy_grid):
    net = busy_grid
    coord, _, _ = run_recorded(net, "sp", steps=12)
    hop = next_hops(net)
    off = hop[net.edges[:, 0]] != net.edges[:, 1][:, None]  # (E, D) edges off the shortest path
    moved = 0.0
    for _, cmd, _ in coord.seen:
        assert np.abs(cmd.route[off]).max() <= 1e-12
        moved += cmd.route[~off].sum()
    assert moved > 0  # vehicles were routed (on the path)


def test_wdm_buffers_stay_empty_while_the_origin_can_receive(busy_grid):
    net = busy_grid
    sc = net.scenario("s")
    coord, res, states = run_recorded(net, "wdm", steps=12)
    held_some = False
    for k, ((s, cmd, _), rec) in enumerate(zip(coord.seen, res.records)):
        assert np.array_equal(cmd.admission, np.ones_like(cmd.admission))  # admit all, always
        after = states[k + 1]
        demand = demand_series(net, sc, s.step, 1)[0]
        admitted = (s.buffer + demand - after.buffer).sum(axis=(1, 2))  # per origin
        assert admitted.sum() == pytest.approx(rec.admitted, rel=1e-9, abs=1e-9)
        cap = entry_capacity(net, s.n.sum(axis=(1, 2)) / net.length_km) * net.ts_h
        room = net.rho_j[net.origins] * net.length_km[net.origins] - after.n[net.origins].sum(axis=(1, 2))
        buffered = after.buffer.sum(axis=(1, 2))
        for i in range(len(net.origins)):
            if buffered[i] > 1e-9:
                held_some = True
                # someone waits only if the origin took all it could: entry capacity or no room left
                assert admitted[i] >= cap[i] * (1 - 1e-9) or room[i] <= 1e-6, (k, i, admitted[i], cap[i], room[i])
    assert held_some  # the demand exceeds the entry capacity, so the rule was exercised


# ------------------------------------------------------------------ solver failure -> fallback


def drive(net, coord, steps, scenario_name="s"):
    """Run the plant for `steps` under `coord`; returns [(status, command, plan at the time)]."""
    sc = net.scenario(scenario_name)
    plant = Plant(net, sc)
    out = []
    for _ in range(steps):
        before = coord.plan
        decision = coord.step(plant.state, demand_series(net, sc, plant.state.step, coord.horizon))
        cmd = decision.command
        assert_clean(cmd, net)
        out.append((decision.report, cmd, before))
        plant.step(cmd)
    return out


def failing_from(fail_steps, status="time limit reached"):
    real = LPSolver.solve

    calls = [0]

    def solve(self, values, *args, **kwargs):
        k = calls[0]
        calls[0] += 1
        if k in fail_steps:
            return SolveResult(status=status, ok=False)
        return real(self, values, *args, **kwargs)

    return solve


def test_failed_solves_use_the_previous_plan_then_the_default_command(monkeypatch):
    net = grid2(groups=EVS, mean=3000.0)
    H = 3
    monkeypatch.setattr(LPSolver, "solve", failing_from({1, 2, 3, 4}))
    coord = Coordinator(net, ProblemSettings(horizon=H))
    log = drive(net, coord, 7)
    sources = [st.source for st, _, _ in log]
    assert sources == ["solve", "fallback-plan", "fallback-plan", "default", "default", "solve", "solve"]
    first_plan = log[1][2]
    assert first_plan.start_step == 0 and len(first_plan.commands) == H
    # the previous plan shifted one step while it lasts ...
    assert same_command(log[1][1], first_plan.commands[1])
    assert same_command(log[2][1], first_plan.commands[2])
    # ... then the default command
    d = default_command(net)
    assert same_command(log[3][1], d) and same_command(log[4][1], d)
    assert all(st.solver_status == "time limit reached" for st, _, _ in log[1:5])
    assert log[6][2].start_step == 5 and coord.plan.start_step == 6  # recovered, re-solving every step


def test_real_time_limit_triggers_the_fallback_while_a_plan_lasts():
    # a genuine time-out: the first solve has time, then the limit drops to 1 us.
    # Once the plan has run out (step 6), the solve has nothing to fall back on
    # and gets a whole sampling interval: it succeeds, and the next falls back again
    net = load_network()
    sc = net.scenario("heavy")
    coord = Coordinator(net, ProblemSettings(horizon=6))
    plant = Plant(net, sc)
    statuses = []
    for k in range(8):
        if k == 1:
            coord.lp.settings = SolverSettings(time_limit_s=1e-6)
        decision = coord.step(plant.state, demand_series(net, sc, plant.state.step, 6))
        cmd = decision.command
        assert_clean(cmd, net)
        statuses.append(decision.report)
        plant.step(cmd)
    assert [s.source for s in statuses] == ["solve"] + ["fallback-plan"] * 5 + ["solve", "fallback-plan"]
    assert all("time limit" in s.solver_status for i, s in enumerate(statuses) if i not in (0, 6))
    assert coord.plan.start_step == 6 and statuses[6].solver_status == "optimal"


@pytest.mark.parametrize("route", ["highs", "clarabel"])
def test_a_solve_with_no_plan_to_fall_back_on_gets_a_sampling_interval(route):
    # a 1 us limit from the start: the first solve still has T_s (nothing to fall
    # back on but the uncontrolled default), the next ones time out onto its plan
    net = grid2(groups=EVS, mean=3000.0)
    res = run_closed_loop(net, net.scenario("s"), ProblemSettings(horizon=6), max_steps=4,
                          solver=SolverSettings(route=route, time_limit_s=1e-6))
    assert [s.source for s in res.statuses] == ["solve"] + ["fallback-plan"] * 3
    assert all("time" in s.solver_status for s in res.statuses[1:])  # "time limit reached", "maxtime"
    assert np.isfinite(res.metrics.total_time_spent_veh_h)


def test_solver_exception_and_nan_solution_never_reach_the_plant(monkeypatch):
    net = grid2(groups=EVS, mean=3000.0)
    coord = Coordinator(net, ProblemSettings(horizon=4))
    real, real_highs = LPSolver.solve, LPSolver._solve_highs
    calls = [0]

    def broken_highs(self, *args, **kwargs):
        raise RuntimeError("HiGHS failed")

    def flaky(self, values, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 2:  # an exception inside the solver call
            monkeypatch.setattr(LPSolver, "_solve_highs", broken_highs)
            try:
                return real(self, values, *args, **kwargs)
            finally:
                monkeypatch.setattr(LPSolver, "_solve_highs", real_highs)
        res = real(self, values, *args, **kwargs)
        if calls[0] == 3 and res.ok:  # "optimal" but NaN in the values
            res.values = {k: np.full_like(v, np.nan) for k, v in res.values.items()}
        return res

    monkeypatch.setattr(LPSolver, "solve", flaky)
    log = drive(net, coord, 5)
    assert [st.source for st, _, _ in log] == ["solve", "fallback-plan", "fallback-plan", "solve", "solve"]
    assert log[1][0].solver_status == "error: RuntimeError: HiGHS failed"
    assert log[2][0].solver_status.startswith("bad plan")


def test_a_programming_error_in_a_solve_is_raised_not_fallen_back_on(monkeypatch):
    # a TypeError in our own code is a bug to see, not a solver status to fall back on
    net = grid2(groups=EVS, mean=3000.0)
    coord = Coordinator(net, ProblemSettings(horizon=4))

    def typo(self, *args, **kwargs):
        return None + 1

    monkeypatch.setattr(LPSolver, "_solve_highs", typo)
    plant = Plant(net, net.scenario("s"))
    with pytest.raises(TypeError):
        coord.step(plant.state, demand_series(net, net.scenario("s"), 0, 4))


def test_infeasible_hard_problem_in_closed_loop_falls_back_to_default():
    # hard fulfilment on a horizon too short: EVs requesting entry in the horizon's
    # last step cannot reach a charger within it, so every solve is infeasible
    net = grid2(groups=EVS, mean=3000.0)
    coord = Coordinator(net, ProblemSettings(horizon=2, fulfilment="hard"))
    log = drive(net, coord, 4)
    assert [st.source for st, _, _ in log] == ["default"] * 4
    assert all("infeasible" in st.solver_status for st, _, _ in log)
    assert all(same_command(cmd, default_command(net)) for _, cmd, _ in log)


def test_control_period_holds_the_plan_between_solves():
    net = grid2(groups=EVS, mean=3000.0)
    coord = Coordinator(net, ProblemSettings(horizon=5), control_period=3)
    log = drive(net, coord, 7)
    assert [st.source for st, _, _ in log] == ["solve", "plan", "plan", "solve", "plan", "plan", "solve"]
    plan0 = log[1][2]
    assert same_command(log[1][1], plan0.commands[1]) and same_command(log[2][1], plan0.commands[2])


def test_default_case_closed_loop_every_strategy_few_steps():
    # the library call on the default case: every strategy, a short horizon, a few steps
    net = load_network()
    for strategy in STRATEGIES:
        res = run_closed_loop(net, net.scenario("heavy"), ProblemSettings(horizon=5, strategy=strategy), max_steps=4)
        assert [s.source for s in res.statuses] == ["solve"] * 4
        assert res.metrics.conservation_max_rel_error < 1e-9


def test_a_plan_builds_only_the_commands_that_are_used():
    net = grid2(groups=EVS, mean=3000.0)
    coord = Coordinator(net, ProblemSettings(horizon=6), control_period=2)
    log = drive(net, coord, 4)
    assert [st.source for st, _, _ in log] == ["solve", "plan", "solve", "plan"]
    built = sorted(coord.plan.commands._cache)
    assert len(coord.plan.commands) == 6 and built == [0, 1]
    # a later step asked for (the fallback path) is built then, and equals the eager build
    later = coord.plan.command_at(coord.plan.start_step + 4)
    assert later is not None and sorted(coord.plan.commands._cache) == [0, 1, 4]
    validate_command(net, later)


def test_a_planned_step_that_cannot_be_made_valid_is_no_command(monkeypatch):
    net = grid2(groups=EVS, mean=3000.0)
    coord = Coordinator(net, ProblemSettings(horizon=4))
    drive(net, coord, 1)
    plan = coord.plan

    def refuse(_net, _cmd):
        raise ValueError("route: shares do not sum to 1")

    monkeypatch.setattr("mfd_coordinator.lp.plan.validate_command", refuse)
    assert plan.command_at(plan.start_step + 2) is None  # the caller falls back
    assert plan.command_at(plan.start_step) is not None  # built before, kept


def test_no_ev_waits_in_a_queue_while_a_charger_of_its_region_is_free():
    # Charges of 10 and 25 steps and a horizon of 12: a connection made now or a
    # few steps later used to cost the same inside the horizon, and a rolling
    # horizon kept postponing it (EVs queued for tens of steps next to free
    # chargers, and with metering a planned zero holds them). The terminal
    # cost-to-go makes postponing strictly worse.
    groups = [{"name": "g0", "charging_steps": 0, "share": 0.6},
              {"name": "ev10", "charging_steps": 10, "share": 0.2},
              {"name": "ev25", "charging_steps": 25, "share": 0.2}]
    base = net_dict([1], [], [1], [1], groups=groups, sampling_time_s=60, scenarios=scenario(600.0, end_min=20),
                    max_run_min=120, region={"chargers": 10.0, "queue": 5.0})
    net = network_from_dict(grid_network_dict(2, 2, origins=[1, 4], destinations=[2, 3], base=base))
    res = run_closed_loop(net, net.scenario("s"), ProblemSettings(horizon=12))
    assert res.metrics.vehicles_exited == pytest.approx(res.metrics.vehicles_requested, rel=1e-9)
    assert max(r.in_queues for r in res.records) > 0.5  # the stations do queue
    for rec in res.records:
        idle_while_queued = np.minimum(rec.queue, net.chargers - rec.charging)
        assert idle_while_queued.max() <= 1e-6, (rec.step, rec.queue, rec.charging)
    assert res.metrics.max_wait_beside_free_chargers_steps == 0


def test_a_held_plan_executes_its_later_steps_against_the_predicted_state():
    # With M = 3 the second and third planned steps are applied as shares of the
    # sending flow at the state the plan predicted; without congestion the plant
    # then follows the plan exactly (tracking error ~0).
    from mfd_coordinator.coordinator import tracking_errors

    net = grid2(groups=EVS, mean=600.0, chargers=(5, 5, 5, 5))
    res = run_closed_loop(net, net.scenario("s"), ProblemSettings(horizon=6), control_period=3)
    err = tracking_errors(net, res.records, res.statuses)
    assert [s.source for s in res.statuses[:6]] == ["solve", "plan", "plan"] * 2
    assert np.isfinite(err).all() and err.max() <= 1e-6 * res.metrics.vehicles_requested


def test_runs_on_the_lp_model_follow_the_plans_own_prediction():
    # Rolling horizon on the LP's own model (each step's state is the plan's
    # prediction) and the open-loop plan's own trajectory: vehicles are conserved
    # and, without congestion, the plant (which executes the first planned step
    # exactly) gives the same run as the model.
    from mfd_experiments.lp_model import run_on_lp_model, run_open_loop_on_lp_model

    net = grid2(groups=EVS, mean=900.0, chargers=(5, 5, 5, 5))
    sc = net.scenario("s")
    model = run_on_lp_model(net, sc, ProblemSettings(horizon=6))
    plant = run_closed_loop(net, sc, ProblemSettings(horizon=6))
    for res in (model, plant):
        assert res.metrics.conservation_max_rel_error <= 1e-9
        assert res.metrics.vehicles_exited == pytest.approx(res.metrics.vehicles_requested, rel=1e-9)
    assert model.metrics.avg_total_min == pytest.approx(plant.metrics.avg_total_min, rel=1e-3)
    # the open-loop plan's own trajectory: one solve, then only the plan's states
    opened = run_open_loop_on_lp_model(net, sc, "proposed", horizon=30)
    assert [s.source for s in opened.statuses] == ["solve"] + ["plan"] * (len(opened.statuses) - 1)
    assert opened.metrics.conservation_max_rel_error <= 1e-9
    assert opened.metrics.vehicles_exited == pytest.approx(opened.metrics.vehicles_requested, rel=1e-6)
    assert opened.metrics.steps <= 30  # the plan (hard fulfilment) empties the network within its horizon
