"""/diagnostics: the status rules on hand-made counters (no ROS), the worker's counters, and a lock-step suite's
statuses on the real topic, equal to each node's own counters."""

import math

import numpy as np
import pytest

from mfd_bags.recorder_node import RecorderNode
from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.ros.command_worker import NO_COMMAND, CommandWorker
from mfd_coordinator.ros.coordinator_node import CoordinatorNode
from mfd_model.demand import demand_series
from mfd_model.messages import dims_of, state_from_msg
from mfd_model.network import load_network
from mfd_msgs_py import (
    COMMAND_TOPIC,
    FORECAST_TOPIC,
    METRICS_TOPIC,
    STATE_TOPIC,
    command_gate,
    decode_state,
    start_gate,
)
from mfd_msgs_py.diagnostics import (
    CONSERVATION_TOL,
    DIAGNOSTICS_TOPIC,
    ERROR,
    MAX_FALLBACKS_IN_A_ROW,
    OK,
    RECORDER_IDLE_S,
    SLOW_SOLVE_FRACTION,
    WARN,
    Status,
    coordinator_status,
    format_value,
    from_message,
    percentile,
    recorder_status,
    simulator_status,
    to_message,
)
from mfd_sim.session import SimSession
from mfd_sim.simulator_node import SimulatorNode

NET = load_network()
DIMS = dims_of(NET)
T_S = 60.0
H, N = 5, 8
DEADLINE_S = 90.0  # a busy machine: conditions, never timings


# -- the rules, on hand-made counters ------------------------------------------------------
def _coord(**kw):
    c = dict(sampling_time_s=T_S, solve_times=[0.1, 0.2], last_solve_time_s=0.2, last_status="optimal",
             no_command=False, fallbacks_in_a_row=0, plan_age_steps=0, steps_answered=2, states_skipped=0,
             messages_rejected=0)
    return coordinator_status({**c, **kw})


def test_coordinator_ok_and_its_values():
    st = _coord()
    assert (st.level, st.message) == (OK, "2 steps answered")
    assert st.values == {
        "active": "true", "role": "solo", "last_solve_time_s": "0.2", "solve_time_p99_s": "0.2",
        "solves_in_window": "2", "last_status": "optimal",
        "fallbacks_in_a_row": "0", "plan_age_steps": "0", "steps_answered": "2", "states_skipped": "0",
        "messages_rejected": "0", "sampling_time_s": "60.0"}
    before = _coord(solve_times=[], last_solve_time_s=None, last_status="", steps_answered=0, plan_age_steps=-1)
    assert (before.level, before.message) == (OK, "waiting for the first state")
    assert before.values["last_solve_time_s"] == before.values["solve_time_p99_s"] == ""
    # a lifecycle node configured but not active is no fault, and says so
    inactive = _coord(active=False)
    assert (inactive.level, inactive.message) == (OK, "inactive, answering no state (2 steps answered)")
    assert inactive.values["active"] == "false"
    # under a lease: which of the coordinators commands, and a standby's answers are followed, not sent
    standby = _coord(role="standby", lease_term=1, takeovers=0)
    assert (standby.level, standby.message) == (OK, "standby (lease term 1), 2 steps followed")
    assert (standby.values["role"], standby.values["lease_term"], standby.values["takeovers"]) == ("standby", "1", "0")
    holder = _coord(role="active", lease_term=2, takeovers=1)
    assert holder.message == "active (lease term 2), 2 steps answered" and holder.values["takeovers"] == "1"


def test_coordinator_warns_on_a_slow_solve_above_half_the_sampling_time():
    limit = SLOW_SOLVE_FRACTION * T_S
    assert _coord(last_solve_time_s=limit).level == OK
    st = _coord(last_solve_time_s=limit + 0.1)
    assert st.level == WARN and "last solve took 30.1 s > 0.5 T_s" in st.message
    # only the last solve counts: a slow one long ago shows in the p99 alone
    old = _coord(solve_times=[45.0] + [0.1] * 99, last_solve_time_s=0.1)
    assert old.level == OK and old.values["solve_time_p99_s"] == "0.1"
    assert _coord(solve_times=[45.0] * 2 + [0.1] * 98).values["solve_time_p99_s"] == "45.0"


def test_coordinator_warns_on_a_fallback_and_errs_on_too_many_or_none_to_fall_back_on():
    st = _coord(fallbacks_in_a_row=1, last_status="held-plan: no fresh solve")
    assert (st.level, st.message) == (WARN, "1 fallbacks in a row, last status: held-plan: no fresh solve")
    assert _coord(fallbacks_in_a_row=MAX_FALLBACKS_IN_A_ROW).level == WARN
    st = _coord(fallbacks_in_a_row=MAX_FALLBACKS_IN_A_ROW + 1)
    assert st.level == ERROR and f"{MAX_FALLBACKS_IN_A_ROW + 1} fallbacks in a row" in st.message
    st = _coord(no_command=True, fallbacks_in_a_row=1, last_status=NO_COMMAND)
    assert st.level == ERROR and st.message.startswith("no plan to fall back on")
    # every reason is named, the worst first
    st = _coord(no_command=True, fallbacks_in_a_row=1, last_solve_time_s=50.0)
    assert st.level == ERROR and "last solve took 50 s" in st.message


def _sim(**kw):
    c = dict(step=3, last_source="fresh", sources={"fresh": 3}, waiting_for_command=True, waited_s=0.5,
             lockstep_timeouts=0, commands_rejected=0, conservation_rel_error=1e-15, done=False)
    return simulator_status({**c, **kw})


def test_simulator_levels_by_command_source_and_conservation():
    st = _sim()
    assert (st.level, st.message) == (OK, "step 3")
    assert st.values == {"active": "true", "step": "3", "last_command_source": "fresh", "commands_fresh": "3",
                         "commands_held": "0", "commands_default": "0", "waiting_for_command": "true",
                         "waited_s": "0.5", "lockstep_timeouts": "0", "commands_rejected": "0",
                         "conservation_rel_error": "1e-15", "done": "false"}
    assert _sim(last_source=None, step=0, sources={}, conservation_rel_error=None).message == "waiting for step 0"
    assert (_sim(done=True).level, _sim(done=True).message) == (OK, "run over")
    assert _sim(last_source="held").level == WARN
    assert _sim(last_source="default").level == ERROR
    assert _sim(conservation_rel_error=CONSERVATION_TOL).level == OK
    st = _sim(conservation_rel_error=2e-9, last_source="held")
    assert st.level == ERROR and "conservation error 2e-09" in st.message and "held" in st.message
    assert _sim(conservation_rel_error=float("nan")).level == ERROR
    # deactivated (a lifecycle manager's deactivate): it holds its state and says so
    st = _sim(active=False)
    assert (st.level, st.message, st.values["active"]) == (OK, "inactive, holding its state (step 3)", "false")
    assert _sim(active=False, done=True).message == "run over"


def _rec(**kw):
    c = dict(written={STATE_TOPIC: 3, COMMAND_TOPIC: 2}, dropped=0, refused_by_view=0, write_errors=0,
             last_write_error="", bag_bytes=4096, idle_s=0.25)
    return recorder_status({**c, **kw})


def test_recorder_warns_when_idle_and_errs_on_a_failed_write():
    st = _rec()
    assert (st.level, st.message) == (OK, "5 messages written")
    assert st.values == {"active": "true", f"written {COMMAND_TOPIC}": "2", f"written {STATE_TOPIC}": "3",
                         "written_total": "5", "dropped": "0", "ignored_inactive": "0", "refused_by_view": "0",
                         "write_errors": "0", "bag_bytes": "4096", "idle_s": "0.25"}
    assert (_rec(written={}, idle_s=None).level, _rec(written={}, idle_s=None).message) == (OK, "waiting for messages")
    assert _rec(idle_s=RECORDER_IDLE_S).level == OK
    assert _rec(idle_s=RECORDER_IDLE_S + 1).level == WARN
    st = _rec(write_errors=2, last_write_error="/mfd/state: OSError: disk full")
    assert st.level == ERROR and "disk full" in st.message
    # inactive: nothing is written, so silence is no warning
    st = _rec(active=False, idle_s=RECORDER_IDLE_S + 1, ignored_inactive=4)
    assert (st.level, st.message) == (OK, "inactive, writing nothing (5 messages written)")
    assert st.values["ignored_inactive"] == "4"


def test_values_read_back_exactly_and_the_message_round_trips():
    assert format_value(np.float64(0.1)) == "0.1" and float(format_value(1 / 3)) == 1 / 3
    assert format_value(np.int64(7)) == "7" and format_value(True) == "true" and format_value(None) == ""
    assert percentile([], 99) is None and percentile(range(1, 101), 99) == 99.0 and percentile([5.0], 99) == 5.0
    assert percentile(range(1, 201), 99) == 198.0
    msg = to_message(Status(WARN, "slow", {"a": "1"}), "mfd_x: x", "manhattan16")
    assert from_message(msg) == [{"name": "mfd_x: x", "level": WARN, "message": "slow",
                                  "hardware_id": "manhattan16", "values": {"a": "1"}}]


# -- the coordinator's own counters ---------------------------------------------------------
class _Failing(Coordinator):
    """Solves once, then every solve fails: the first plan is all it has to fall back on."""

    def solve(self, state, forecast):
        plan, st = super().solve(state, forecast)
        if self.plan is None:
            return plan, st
        st.solver_status = "time limit"
        return None, st


def _state(k):
    sess = SimSession(NET, NET.scenario())
    for _ in range(k):
        sess.advance()
    return state_from_msg(decode_state(sess.state_text(), DIMS))


def test_the_worker_counts_fallbacks_and_the_plans_age():
    h = MAX_FALLBACKS_IN_A_ROW + 4  # a plan long enough to fall back on at every failed solve
    worker = CommandWorker(NET, lambda: _Failing(NET, ProblemSettings(horizon=h)), lambda _: None,
                           lambda *_: None)
    forecast = demand_series(NET, NET.scenario(), 0, 2 * h)
    assert coordinator_status({**worker.diagnostics(), "messages_rejected": 0}).level == OK
    worker.respond(_state(0), forecast)
    d = worker.diagnostics()
    assert (d["fallbacks_in_a_row"], d["plan_age_steps"], d["steps_answered"], len(d["solve_times"])) == (0, 0, 1, 1)
    assert d["last_solve_time_s"] == d["solve_times"][0] > 0
    for k in range(1, MAX_FALLBACKS_IN_A_ROW + 2):
        worker.respond(_state(k), forecast[k:])
    d = worker.diagnostics()
    assert d["fallbacks_in_a_row"] == MAX_FALLBACKS_IN_A_ROW + 1 and d["plan_age_steps"] == MAX_FALLBACKS_IN_A_ROW + 1
    assert d["last_status"] == "fallback-plan: time limit" and len(d["solve_times"]) == MAX_FALLBACKS_IN_A_ROW + 2
    assert coordinator_status({**d, "messages_rejected": 0}).level == ERROR
    # no forecast and a plan that has run out: nothing is sent
    k = h + 1
    assert worker.respond(_state(k), None) is None
    d = worker.diagnostics()
    assert d["no_command"] and d["last_status"] == NO_COMMAND and d["steps_answered"] == MAX_FALLBACKS_IN_A_ROW + 2
    assert coordinator_status({**d, "messages_rejected": 0}).message.startswith("no plan to fall back on")


# -- through the real topic -----------------------------------------------------------------

@pytest.mark.ros
def test_each_node_publishes_its_own_counters_on_diagnostics(ros, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    period = {"diagnostics_period_s": 0.2}  # a few per step, so that the end comes soon after the run's
    latest = {}
    monitor = ros.node("monitor")
    monitor.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC,
                                lambda m: latest.update({s["name"]: s for s in from_message(m)}), QoSProfile(depth=10))
    rec = ros.add(RecorderNode(context=ros.context, bag_path=str(tmp_path / "bag"), **period))
    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H, **command_gate(True), **period))
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False, log_every=0,
                                lockstep_timeout_s=60.0, **start_gate(True), **period))
    names = {"sim": "mfd_sim: simulator", "coord": "mfd_coordinator: coordinator", "rec": "mfd_bags: recorder"}
    assert ros.spin_until(lambda: set(names.values()) <= set(latest), DEADLINE_S), sorted(latest)
    assert ros.spin_until(lambda: sim.session.done, DEADLINE_S), f"stuck at step {sim.session.step}"

    def agree():
        if not all(n in latest for n in names.values()):
            return False
        s, c, r = (latest[names[k]]["values"] for k in ("sim", "coord", "rec"))
        src = sim.session.sources
        return (
            s["step"] == str(sim.session.step) and s["done"] == "true"
            and [s[f"commands_{k}"] for k in ("fresh", "held", "default")]
            == [str(src.get(k, 0)) for k in ("fresh", "held", "default")]
            and s["lockstep_timeouts"] == str(sim.timeouts) and s["commands_rejected"] == str(sim.rejected)
            and s["conservation_rel_error"] == repr(float(sim.session.records[-1].conservation_rel_error))
            and coord.service.answered == N + 1  # the final state's answer too
            and c["steps_answered"] == str(coord.service.answered) and c["messages_rejected"] == str(coord.rejected)
            and c["last_status"] == coord.service.last_status
            and c["solves_in_window"] == str(len(coord.service.solve_times))
            and all(r.get(f"written {t}") == str(n) for t, n in rec.written.items())
            and r["written_total"] == str(sum(rec.written.values()))
        )

    # the last messages reach the recorder and the coordinator's last answer goes out: then they all agree
    assert ros.spin_until(agree, DEADLINE_S), latest
    sim_st, coord_st, rec_st = (latest[names[k]] for k in ("sim", "coord", "rec"))
    assert sim.session.step == N and dict(sim.session.sources) == {"fresh": N}
    assert sim_st["values"]["last_command_source"] == "fresh" and sim_st["level"] == OK, sim_st
    assert {s["hardware_id"] for s in (sim_st, coord_st, rec_st)} == {NET.name}
    assert coord_st["values"]["fallbacks_in_a_row"] == "0"
    slow = float(coord_st["values"]["last_solve_time_s"]) > SLOW_SOLVE_FRACTION * NET.sampling_time_s
    assert coord_st["level"] == (WARN if slow else OK), coord_st
    assert rec.written[STATE_TOPIC] == rec.written[FORECAST_TOPIC] == N + 1 and rec.written[METRICS_TOPIC] == N
    assert rec.written[COMMAND_TOPIC] >= N and int(rec_st["values"]["bag_bytes"]) > 0
    idle = float(rec_st["values"]["idle_s"])
    assert rec_st["level"] == (WARN if idle > RECORDER_IDLE_S else OK), rec_st
    # the ROS default profile, as diagnostic_updater's
    for info in monitor.get_publishers_info_by_topic(DIAGNOSTICS_TOPIC):
        assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
        assert info.qos_profile.durability == DurabilityPolicy.VOLATILE
    assert len(monitor.get_publishers_info_by_topic(DIAGNOSTICS_TOPIC)) == 3
    assert math.isfinite(float(coord_st["values"]["solve_time_p99_s"]))


@pytest.mark.ros
def test_a_period_of_zero_turns_diagnostics_off(ros):
    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H, diagnostics_period_s=0.0))
    assert coord.diagnostics.publisher is None and coord.count_publishers(DIAGNOSTICS_TOPIC) == 0
    assert coord.status().level == OK  # the status itself is still there, for a supervisor
