"""Faults in closed loop on a small network (`mfd_experiments.robustness`, the `mfd-robustness` command).

A 3 x 3 grid near its capacity (3300 veh/h for 20 minutes: the coordinator
clears it in 33 steps of 60 s, the plant's default command alone gridlocks
it), horizon 5.  Each fault scenario must complete with every vehicle out,
conserve vehicles at every step, fall back exactly as documented, and stay
within a bound of the fault-free run.  ROS is used where the fault is about
ROS: commands dropped or delayed on their way over /mfd/command, the
coordinator process killed (SIGKILL) and restarted, the simulator node
replaced mid-run; the solver failures are injected in the library.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mfd_coordinator.lp.settings import ProblemSettings
from mfd_experiments import robustness as rb
from mfd_experiments.closed_loop import run_closed_loop
from mfd_model.network import load_network

# the fault runs drive the nodes in-process; some start processes too (marked there)
pytestmark = pytest.mark.ros

H = 5
# "gracefully": the relative increase of the average total time per vehicle over the fault-free run
SHORT_FAULT_BOUND_PCT = 25.0  # a few lost or late commands, a coordinator away for 8 steps, 3 failed solves
LONG_FAULT_BOUND_PCT = 100.0  # solves failing for longer than a plan lasts (H + 2 steps)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    path = rb.write_network(rb.small_network_dict(3), tmp_path_factory.mktemp("faults"))
    net = load_network(path)
    return rb.Setup(net, path, H, run_closed_loop(net, net.scenario(), ProblemSettings(horizon=H)))


def assert_sound(rep: rb.RunReport, bound_pct: float):
    """What every fault run must show, whatever the fault."""
    assert rep.crashes == [], rep.crashes
    assert rep.completed and rep.all_exited, (rep.steps, rep.metrics)
    assert rep.steps_consecutive
    # vehicles conserved at every step (the plant checks this too, relative 1e-9, and would have raised)
    assert rep.vehicles_lost < 1e-6 and rep.conservation_max_rel_error <= 1e-9
    assert rep.metrics["vehicles_requested"] == pytest.approx(rep.metrics["vehicles_exited"], rel=1e-9)
    assert rep.fallback_as_documented, rep.fallback_detail
    assert rep.degradation_pct["avg_total_min"] <= bound_pct, rep.degradation_pct


def test_baseline_clears_the_network_and_no_control_does_not(setup):
    """The reference: the fault-free closed loop empties the network; the default command alone gridlocks it."""
    from mfd_sim.plant import run_plant

    m = setup.baseline.metrics
    assert m.steps < 60 and m.vehicles_exited == pytest.approx(m.vehicles_requested, rel=1e-9)
    _, nc, _ = run_plant(setup.net, setup.net.scenario())
    assert nc.vehicles_requested - nc.vehicles_exited > 100  # so control matters here


def test_fault_free_ros_run_equals_the_closed_loop(setup):
    rep = rb.run_relay_scenario(setup, "fault-free", lambda k: 0, None)
    assert_sound(rep, 0.0)
    assert rep.sources == {"fresh": rep.steps} and rep.trajectory_equals_fault_free


def test_drop_fate_drops_ten_percent():
    fate = rb.drop_fate(seed=3)
    dropped = np.mean([fate(k) is None for k in range(20_000)])
    assert 0.09 < dropped < 0.11
    assert {rb.delay_fate(seed=3)(k) for k in range(1000)} == {0, 1, 2, 3}


def test_ten_percent_of_commands_dropped(setup):
    """A dropped command: the simulator steps on the previous command, still within its window ("held")."""
    rep = rb.run_relay_scenario(setup, "drop", rb.drop_fate(seed=0), 0)
    assert_sound(rep, SHORT_FAULT_BOUND_PCT)
    assert rep.faults["dropped"] >= 1
    dropped = {k for k, fate in enumerate(rb.drop_fate(seed=0)(k) for k in range(rep.steps)) if fate is None}
    assert {k for k, src, _ in rep.per_step if src != "fresh"} == dropped
    assert all(src == "held" and k - HOLD < applied < k for k, src, applied in rep.per_step if k in dropped and k > 0)


HOLD = rb.HOLD_STEPS


def test_commands_delayed_by_up_to_three_steps(setup):
    """Late commands are applied while their window lasts; with delays below hold_steps no step after the first
    three runs on the default command."""
    rep = rb.run_relay_scenario(setup, "delay", rb.delay_fate(seed=0), 0)
    assert_sound(rep, SHORT_FAULT_BOUND_PCT)
    assert set(rep.faults["delay_steps"]) == {1, 2, 3}
    assert all(k < 3 for k, src, _ in rep.per_step if src == "default")
    for k, src, applied in rep.per_step:
        if src == "held":
            assert applied < k <= applied + HOLD - 1  # a late command never applies beyond its window


@pytest.mark.process
def test_coordinator_process_killed_and_restarted(setup):
    """SIGKILL mid-run: held commands while the last one's window lasts, then the default, then the new coordinator."""
    rep = rb.run_coordinator_kill(setup, down_steps=7)
    assert_sound(rep, SHORT_FAULT_BOUND_PCT)
    assert rep.faults["kills"] == 1 and rep.faults["coordinator_restarts"] == 1
    assert rep.faults["steps_without_coordinator"] >= 7
    sources = [src for _, src, _ in rep.per_step]
    assert sources.count("held") >= 1 and sources.count("default") >= 1 and sources[-1] == "fresh"


@pytest.mark.process
def test_coordinator_process_frozen_and_continued(setup):
    """SIGSTOP mid-run, SIGCONT 7 steps later: held while the last command lasts, then default, then it answers."""
    rep = rb.run_coordinator_fault(setup, "coordinator-freeze", down_steps=7)
    assert_sound(rep, SHORT_FAULT_BOUND_PCT)
    assert rep.faults["freezes"] == 1 and rep.faults["steps_answered_twice"] == 0
    assert rep.faults["steps_without_coordinator"] == 7
    assert rep.sources["held"] >= 1 and rep.sources["default"] >= 1


@pytest.mark.process
@pytest.mark.parametrize("scenario", ["standby-kill", "standby-freeze"])
@pytest.mark.parametrize("repeat", [0, 1])
def test_a_standby_takes_over_a_killed_or_frozen_primary_within_the_step(setup, scenario, repeat):
    """Two coordinator processes share the lease; the primary is killed or frozen (and continued 7 steps later).

    The simulator waits for every step's command: the standby's first command
    must answer the step the primary left, no step runs on a held or the
    default command, no step is answered twice (a continued primary stands
    by), and the trajectory is the fault-free one (the standby solved the
    states too), to the LP's tolerance: on a busy machine a standby slower
    than the primary skips a state superseded while it solved, so its warm
    start differs and it may stop at another optimal vertex (once in a CI run
    under load: a total time spent 3.5e-14 % off).
    """
    rep = rb.run_coordinator_fault(setup, scenario, down_steps=7)
    assert_sound(rep, 1e-9)
    assert rep.sources == {"fresh": rep.steps}
    assert rep.faults["steps_without_coordinator"] == 0 and rep.faults["steps_answered_twice"] == 0
    assert rep.trajectory_within_solver_tolerance, rep.trajectory_difference


@pytest.mark.parametrize("mode, count", [("time-limit", 3), ("infeasible", 3), ("exception", H + 2)])
def test_solver_failing_for_several_steps(setup, mode, count):
    """The previous plan shifted one step while it lasts, then the default command; optimal solves after."""
    rep = rb.run_solver_failure(setup, mode, start=8, count=count)
    assert_sound(rep, SHORT_FAULT_BOUND_PCT if count < H else LONG_FAULT_BOUND_PCT)
    assert rep.faults["failed_solves"] == count
    window = [src for k, src, _ in rep.per_step if 8 <= k < 8 + count]
    plan_left = H - 1  # the plan of step 7 covers steps 7..7+H-1
    assert window == ["fallback-plan"] * min(count, plan_left) + ["default"] * max(0, count - plan_left)


def test_simulator_restarted_from_its_last_published_state(setup):
    """A new simulator node resumes from the last state message: the coordinator repeats itself, nothing changes."""
    rep = rb.run_simulator_restart(setup)
    assert_sound(rep, 0.0)
    assert rep.faults["restarts"] == 1 and rep.trajectory_equals_fault_free
    assert rep.sources == {"fresh": rep.steps}


@pytest.mark.process
def test_robustness_command_writes_the_table_and_the_json(tmp_path, capsys):
    out = tmp_path / "robustness.json"
    code = rb.main(["--scenarios", "solver-failure,simulator-restart", "--out", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert [r["scenario"] for r in report["runs"]] == [
        "solver-failure (time-limit)", "solver-failure (infeasible)", "solver-failure (exception)", "simulator-restart"]
    assert report["totals"]["crashes"] == 0 and report["totals"]["vehicles_lost_max"] < 1e-6
    text = capsys.readouterr().out
    assert "| solver-failure (exception) |" in text and "no control" in text


def test_robustness_command_refuses_bad_options(capsys):
    for argv in (["--scenarios", "earthquake"], ["--grid", "1"], ["--mean", "nan"]):
        with pytest.raises(SystemExit) as err:
            rb.main(argv)
        assert err.value.code == 2
    assert "earthquake" in capsys.readouterr().err


@pytest.fixture(scope="module")
def coordinator(setup):
    from mfd_coordinator.coordinator import Coordinator

    coord = Coordinator(setup.net, ProblemSettings(horizon=H))
    return coord, coord.lp.solve


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # NaN from the "solver" meets the plan's ratios
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["uniform", "huge", "negative", "nan", "mixed"]))
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck))
def test_whatever_the_solver_returns_the_plant_applies_bounded_shares(setup, coordinator, seed, kind):
    """The solver's values replaced by garbage: the coordinator either falls back or sends shares within bounds,
    and the plant moves no more vehicles than physics allows (its own checks run every step)."""
    from mfd_model.command import outflow_share_sum, validate_command
    from mfd_model.demand import demand_series
    from mfd_sim.plant import Plant

    net, sc = setup.net, setup.net.scenario()
    rng = np.random.default_rng(seed)
    coord, real = coordinator

    def garbage(values, *args, **kwargs):
        res = real(values, *args, **kwargs)
        for name, v in res.values.items():
            g = {"uniform": lambda s: rng.uniform(0, 50, s), "huge": lambda s: rng.uniform(0, 1e12, s),
                 "negative": lambda s: -rng.uniform(0, 50, s), "nan": lambda s: np.full(s, np.nan),
                 "mixed": lambda s: rng.choice([0.0, -1.0, 1e300, np.inf, 3.0], s)}[kind](v.shape)
            res.values[name] = g
        return res

    plant = Plant(net, sc)
    for _ in range(6):  # a loaded network
        plant.step()
    coord.lp.solve = garbage
    for _ in range(4):
        k = plant.state.step
        cmd = coord.step(plant.state, demand_series(net, sc, k, H)).command
        validate_command(net, cmd)
        for a in cmd.arrays():
            assert np.isfinite(a).all() and (a >= 0).all() and (a <= 1).all()
        assert (outflow_share_sum(net, cmd) <= 1.0 + 1e-12).all()  # never more than a layer sends
        before = plant.state.requested
        rec = plant.step(cmd)  # raises InvariantViolation on any physical breach
        assert rec.conservation_rel_error <= 1e-9 and (rec.density <= net.rho_j + 1e-9).all()
        assert plant.state.requested >= before
