"""The ROS nodes' pure parts, without DDS: session, command holder, command service, bags, parameters."""

import json
import threading
import time

import numpy as np
import pytest

from mfd_bags.storage import BagWriter, qos_from_spec, read_bag, string_from_cdr, string_to_cdr
from mfd_coordinator.coordinator import Coordinator, StepStatus
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.ros.command_worker import CommandWorker, status_text
from mfd_experiments.closed_loop import run_closed_loop
from mfd_model.command import default_command
from mfd_model.demand import demand_series
from mfd_model.messages import command_text, dims_of, forecast_text, state_from_msg
from mfd_model.network import load_network
from mfd_model.uncertainty import Uncertainty
from mfd_msgs_py import (
    COMMAND_TOPIC,
    STATE_TOPIC,
    TOPIC_QOS,
    MessageError,
    decode_command,
    decode_forecast,
    decode_state,
)
from mfd_msgs_py.ros_node import Param, ParamError, coerce, help_text, log_at
from mfd_sim.command_holder import CommandHolder
from mfd_sim.session import SimSession
from mfd_sim.world import make_world
from ros_harness import assert_records_equal, assert_states_equal

pytestmark = pytest.mark.ros

NET = load_network()
DIMS = dims_of(NET)
H = 5


def _cmd_text(cmd, k, until=None, status="optimal"):
    return command_text(cmd, DIMS, valid_from_step=k, valid_until_step=k if until is None else until,
                        strategy="proposed", horizon=H, status=status, objective=1.0, solve_time_s=0.01)


# -- command holder ----------------------------------------------------------------
def test_holder_applies_latest_valid_command_then_default():
    h = CommandHolder(NET, DIMS)
    assert h.command_for(0) is None
    h.offer(_cmd_text(default_command(NET), 0, until=2))
    h.offer(_cmd_text(default_command(NET), 1, until=1))
    assert h.fresh_for(1) and not h.fresh_for(2)
    assert h.command_for(1).msg.valid_from_step == 1  # the newer start wins
    assert h.command_for(2).msg.valid_from_step == 0  # held until it expires
    assert h.command_for(3) is None  # then the default


def test_holder_refuses_commands_the_plant_cannot_apply():
    h = CommandHolder(NET, DIMS)
    bad = default_command(NET)
    bad.route[:, :, 0] = 1.0  # group 0 sent over every boundary at once: shares sum to more than 1
    with pytest.raises(ValueError, match="more than 1"):
        h.offer(_cmd_text(bad, 0))
    with pytest.raises(MessageError, match="message: invalid JSON"):
        h.offer("{not json")
    with pytest.raises(MessageError, match="schema"):
        h.offer(json.dumps({"schema": "mfd/state@1"}))
    assert h.command_for(0) is None


# -- the lock-step exchange, without ROS ---------------------------------------------
def test_session_driven_by_messages_equals_the_closed_loop():
    """Texts both ways, as over DDS: the trajectory is the ROS-free closed loop's, exactly."""
    steps = 6
    sc = NET.scenario()
    ref = run_closed_loop(NET, sc, ProblemSettings(horizon=H), max_steps=steps)
    sess = SimSession(NET, sc, max_steps=steps, forecast_steps=H)
    coord = Coordinator(NET, ProblemSettings(horizon=H))
    while not sess.done:
        state = state_from_msg(decode_state(sess.state_text(), DIMS))
        forecast = decode_forecast(sess.forecast_text(), DIMS).demand
        cmd = coord.step(state, forecast).command
        sess.offer_command(_cmd_text(cmd, state.step))
        assert sess.has_fresh_command()
        assert sess.advance().source == "fresh"
    assert_records_equal(sess.records, ref.records, atol=0.0)
    assert_states_equal(sess.plant.state, ref.final_state, atol=0.0)


def test_session_forecast_error_is_seeded_off_by_default_and_the_experiments_draw():
    sc = NET.scenario()
    exact = decode_forecast(SimSession(NET, sc, forecast_steps=7).forecast_text(), DIMS).demand
    np.testing.assert_array_equal(exact, demand_series(NET, sc, 0, 7))
    unc = Uncertainty(forecast_bias=0.1, forecast_cv=0.2)
    noisy = [decode_forecast(SimSession(NET, sc, forecast_steps=7, uncertainty=unc, seed=s).forecast_text(),
                             DIMS).demand
             for s in (1, 1, 2)]
    np.testing.assert_array_equal(noisy[0], noisy[1])
    assert not np.array_equal(noisy[0], noisy[2]) and not np.array_equal(noisy[0], exact)
    assert (noisy[0] >= 0).all()
    # the same draw as mfd-experiment's world of that seed (one factory builds both)
    np.testing.assert_allclose(noisy[0], make_world(NET, sc, unc, seed=1).observe.forecast(0, exact), rtol=1e-6)


SOURCES = {"demand_noise": "poisson", "mfd_scale": [0.9, 1.0, 1.0], "mfd_region_cv": 0.1, "forecast_bias": 0.2,
           "forecast_cv": 0.1, "measurement_cv": 0.1}


def test_session_draws_the_scenario_uncertainty_as_mfd_experiment_does():
    import dataclasses

    from mfd_model.uncertainty import Uncertainty
    from mfd_sim.world import Observation, UncertainPlant

    sc = dataclasses.replace(NET.scenario("heavy"), uncertainty=SOURCES)
    unc = Uncertainty(**SOURCES)
    sess = SimSession(NET, sc, forecast_steps=8, seed=3, replication=2)
    ref = UncertainPlant(NET, sc, unc, 3, 2)  # mfd-experiment's plant of replication 2 of seed 3
    seen = Observation(NET, unc, 3, 2)  # and its coordinator's view
    assert sess.ignored_sources == ()
    for _ in range(25):
        state = decode_state(sess.state_text(), DIMS)
        expected = seen.state(ref.state)
        np.testing.assert_allclose(state.n, expected.n, rtol=1e-12)
        np.testing.assert_allclose(state.buffer, expected.buffer, rtol=1e-12)
        # the controller's forecast (H = 5 steps) is the head of the published one (8 steps), draw for draw
        published = decode_forecast(sess.forecast_text(), DIMS).demand
        k = ref.state.step
        np.testing.assert_allclose(published[:H], seen.forecast(k, demand_series(NET, sc, k, H)), rtol=1e-12)
        sess.advance()
        ref.step(None)
        assert_states_equal(sess.plant.state, ref.state, atol=0.0)
    exact = sess.plant.state
    assert not np.allclose(decode_state(sess.state_text(), DIMS).n, exact.n)  # the measurement is noisy
    assert exact.requested != pytest.approx(demand_series(NET, sc, 0, 25).sum())  # Poisson counts, not the profile


def test_session_without_uncertainty_publishes_the_exact_state_and_a_sumo_like_plant_ignores_plant_sources():
    import dataclasses

    from mfd_sim.plant import Plant

    sc = NET.scenario("heavy")
    sess = SimSession(NET, sc)
    assert not sess.uncertainty.active and sess.observation is None
    for _ in range(3):
        sess.advance()
    assert_states_equal(state_from_msg(decode_state(sess.state_text(), DIMS)), sess.plant.state, atol=0.0)
    noisy = dataclasses.replace(sc, uncertainty=SOURCES)
    given = SimSession(NET, noisy, plant=Plant(NET, noisy))  # a plant from outside, as the SUMO bridge
    assert given.ignored_sources == ("demand_noise", "mfd_scale", "mfd_region_cv")
    assert given.observation is not None  # the forecast and the measurement still carry their errors
    with pytest.raises(ValueError, match="replication"):
        SimSession(NET, noisy, replication=-1)


def test_session_falls_back_to_default_and_counts_sources():
    sess = SimSession(NET, NET.scenario(), max_steps=3)
    sess.offer_command(_cmd_text(default_command(NET), 0, until=1))
    assert [sess.advance().source for _ in range(3)] == ["fresh", "held", "default"]
    assert sess.done and dict(sess.sources) == {"fresh": 1, "held": 1, "default": 1}


# -- command service -------------------------------------------------------------------
class _Log:
    def __init__(self):
        self.lines = []

    def __call__(self, level, text):
        self.lines.append((level, text))


def _service(make=None, **kw):
    made = []

    def factory():
        c = (make or (lambda: Coordinator(NET, ProblemSettings(horizon=H))))()
        made.append(c)
        return c

    sent = []
    svc = CommandWorker(NET, factory, sent.append, _Log(), **kw)
    return svc, sent, made


def _state_text(k=0):
    sess = SimSession(NET, NET.scenario())
    for _ in range(k):
        sess.advance()
    return sess.state_text(), sess.forecast_text()


def test_service_answers_on_its_thread_with_the_validity_window():
    svc, sent, _ = _service(hold_steps=3)
    svc.start()
    try:
        state, forecast = _state_text(2)
        svc.submit_forecast(forecast)
        svc.submit_state(state)
        end = time.monotonic() + 30
        while not sent and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        svc.stop()
    msg = decode_command(sent[0], DIMS)
    assert (msg.valid_from_step, msg.valid_until_step, msg.status, msg.horizon) == (2, 4, "optimal", H)


def test_service_waits_briefly_for_a_forecast_then_has_no_plan_to_send():
    svc, sent, _ = _service(forecast_wait_s=0.2)
    svc.start()
    try:
        svc.submit_state(_state_text(0)[0])
        time.sleep(0.6)
    finally:
        svc.stop()
    assert sent == []
    assert any("no forecast" in t for _, t in svc.log.lines)


def _answers(svc, sent, n, within_s=60.0):
    end = time.monotonic() + within_s
    while len(sent) < n and time.monotonic() < end:
        time.sleep(0.01)
    return len(sent)


def test_service_waits_for_the_forecast_published_with_its_state():
    """A state may come before its forecast (two topics): the command must not depend on the order."""
    seen = []

    class Recording(Coordinator):
        def step(self, state, forecast):
            seen.append((state.step, np.array(forecast)))
            return super().step(state, forecast)

    svc, sent, _ = _service(make=lambda: Recording(NET, ProblemSettings(horizon=H)), forecast_wait_s=30.0)
    (s0, _), (s1, _) = _state_text(0), _state_text(1)
    f0 = demand_series(NET, NET.scenario(), 0, H)  # as long as the horizon: its slice from step 1 falls short
    f1 = 2.0 * demand_series(NET, NET.scenario(), 1, H)  # told apart from f0's slice
    svc.start()
    try:
        svc.submit_forecast(forecast_text(0, f0, DIMS))
        svc.submit_state(s0)
        assert _answers(svc, sent, 1) == 1
        svc.submit_state(s1)  # before its forecast: f0 covers step 1, but not the horizon
        time.sleep(0.5)
        assert len(sent) == 1  # still waiting
        svc.submit_forecast(forecast_text(1, f1, DIMS))
        assert _answers(svc, sent, 2) == 2
    finally:
        svc.stop()
    assert [k for k, _ in seen] == [0, 1]
    np.testing.assert_array_equal(seen[1][1], f1)


def test_service_waits_once_at_most_for_a_forecast_published_only_once():
    svc, sent, _ = _service(forecast_wait_s=1.0)
    forecast = demand_series(NET, NET.scenario(), 0, 4 * H)  # covers the first steps' horizons
    svc.start()
    try:
        svc.submit_forecast(forecast_text(0, forecast, DIMS))
        for k in range(4):
            svc.submit_state(_state_text(k)[0])
            assert _answers(svc, sent, k + 1) == k + 1
    finally:
        svc.stop()
    assert [decode_command(t, DIMS).status for t in sent] == ["optimal"] * 4
    # step 1 waited for a forecast that might come with its state (one had come with step 0's); later ones not
    assert svc.forecast_waits == 1


def test_service_repeats_itself_restarts_and_keeps_the_last_plan():
    svc, _, made = _service()
    state0 = state_from_msg(decode_state(_state_text(0)[0], DIMS))
    forecast = demand_series(NET, NET.scenario(), 0, 20)
    first = svc.respond(state0, forecast)
    assert svc.respond(state0, forecast) == first  # a repeated state gets the same answer
    state1 = state0.copy()
    state1.step = 1
    assert decode_command(svc.respond(state1, None), DIMS).status == "held-plan: no fresh solve"
    assert len(made) == 1
    svc.respond(state0, forecast)  # the step went back: the simulator restarted
    assert len(made) == 2


def test_service_survives_a_coordinator_that_raises():
    class Broken(Coordinator):
        def step(self, state, forecast):
            raise RuntimeError("boom")

    svc, _, _ = _service(make=lambda: Broken(NET, ProblemSettings(horizon=H)))
    state = state_from_msg(decode_state(_state_text(0)[0], DIMS))
    assert svc.respond(state, demand_series(NET, NET.scenario(), 0, H)) is None
    assert any(level == "error" and "boom" in t for level, t in svc.log.lines)


def test_service_refuses_invalid_input_with_the_reason():
    svc, _, _ = _service()
    state = json.loads(_state_text(0)[0])
    state["n"][0][0][0] = -1.0
    with pytest.raises(MessageError, match="^n: negative"):
        svc.submit_state(json.dumps(state))
    with pytest.raises(MessageError, match="network"):
        svc.submit_forecast(json.dumps({**json.loads(_state_text(0)[1]), "network": "elsewhere"}))


def test_status_text():
    assert status_text(StepStatus(0, "solve", "optimal")) == "optimal"
    assert status_text(StepStatus(0, "plan")) == "plan"
    assert status_text(StepStatus(0, "default", "time limit")) == "default: time limit"


# -- bags ----------------------------------------------------------------------------
def test_string_cdr_is_what_rclpy_serialises():
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import String

    text = _state_text(1)[0]
    assert string_to_cdr(text) == serialize_message(String(data=text))
    assert deserialize_message(string_to_cdr("ä"), String).data == string_from_cdr(string_to_cdr("ä")) == "ä"


def test_bag_round_trip_with_qos(tmp_path):
    w = BagWriter(tmp_path / "bag")
    w.add_topic(STATE_TOPIC, [qos_from_spec(TOPIC_QOS[STATE_TOPIC])])
    w.write(STATE_TOPIC, 20, string_to_cdr("b"))
    w.write(STATE_TOPIC, 10, string_to_cdr("a"))
    w.write(COMMAND_TOPIC, 15, string_to_cdr("c"))  # connection added on first use, suite QoS
    w.close()
    w.close()
    bag = read_bag(tmp_path / "bag")
    assert [(m.topic, m.timestamp_ns, m.text) for m in bag.messages] == [
        (STATE_TOPIC, 10, "a"), (COMMAND_TOPIC, 15, "c"), (STATE_TOPIC, 20, "b")]
    assert bag.qos[STATE_TOPIC] == [qos_from_spec(TOPIC_QOS[STATE_TOPIC])]
    assert bag.qos[COMMAND_TOPIC][0].durability.name == "TRANSIENT_LOCAL"
    assert "storage_identifier: mcap" in (tmp_path / "bag" / "metadata.yaml").read_text()
    with pytest.raises(Exception, match="exists"):
        BagWriter(tmp_path / "bag")


# -- parameters ------------------------------------------------------------------------
def test_param_coercion_and_help():
    assert coerce(Param("x", 1.0, ""), 2) == 2.0
    with pytest.raises(ParamError, match="'x': expected float"):
        coerce(Param("x", 1.0, ""), "2")
    with pytest.raises(ParamError, match="expected int"):
        coerce(Param("n", 1, ""), True)
    with pytest.raises(ParamError, match="not one of a, b"):
        coerce(Param("m", "a", "", ("a", "b")), "c")
    assert coerce(Param("t", ["/a"], ""), ("/b",)) == ["/b"]
    assert coerce(Param("k", 1, "", minimum=0), 0) == 0
    with pytest.raises(ParamError, match="'k': must be >= 1, got -2"):
        coerce(Param("k", 1, "", minimum=1), -2)
    for bad in (0.0, float("nan")):
        with pytest.raises(ParamError, match="must be > 0"):
            coerce(Param("rate", 1.0, "", minimum=0, above=True), bad)
    text = help_text("prog", "does things", [Param("x", 1.0, "the x")])
    assert "x (float, default 1.0)" in text and "the x" in text


def test_threads_left_behind():
    """The services above stopped their workers (a leak would slow every later test)."""
    assert not [t for t in threading.enumerate() if t.name == "coordinator-solve" and t.is_alive()]


def test_docs_list_every_parameter():
    """docs/ros.md documents each node's parameters; a new parameter must be added there too."""
    from pathlib import Path

    from mfd_bags.recorder_node import PARAMS as REC
    from mfd_coordinator.ros.coordinator_node import PARAMS as COORD
    from mfd_foxglove.view_node import PARAMS as VIEW
    from mfd_sim.simulator_node import PARAMS as SIM

    doc = (Path(__file__).resolve().parents[1] / "docs" / "ros.md").read_text()
    for node, params in (("simulator", SIM), ("coordinator", COORD), ("recorder", REC), ("foxglove_view", VIEW)):
        section = doc.split(f"#### `{node}`", 1)[1].split("####", 1)[0]
        for p in params:
            assert f"| `{p.name}` |" in section, (node, p.name)


def test_missing_steps_of_a_recording_are_named_in_one_line():
    from mfd_bags.evaluate import RecordedRun, gaps_text, missing_steps

    run = RecordedRun()
    run.states = {k: object() for k in range(21) if k != 20}
    run.forecasts = [type("F", (), {"start_step": k})() for k in range(21) if not 6 <= k <= 14]
    run.commands = {k: object() for k in range(20) if not 6 <= k <= 13}
    run.metrics = {k: object() for k in range(20)}
    missing = missing_steps(run, 20)
    assert missing == {"state": [20], "forecast": list(range(6, 15)), "command": list(range(6, 14))}
    assert gaps_text(missing) == "state: step 20 missing; forecast: steps 6-14 missing; command: steps 6-13 missing"
    run.states[20] = object()
    run.commands.update({k: object() for k in range(6, 14)})
    run.forecasts += [type("F", (), {"start_step": k})() for k in range(6, 15)]
    assert missing_steps(run, 20) == {} and missing_steps(run) == {}
    del run.commands[7]  # a step that ran on a held command (timer mode): only a lock-step run needs it
    assert missing_steps(run, 20) == {"command": [7]} and missing_steps(run, 20, commands=False) == {}


@pytest.mark.ros
def test_one_logging_helper_logs_at_every_severity():
    """rclpy refuses a second severity from one call site; the nodes' shared helper has one per severity."""
    import rclpy.logging

    logger = rclpy.logging.get_logger("log_at_test")
    for level in ("info", "warning", "error", "debug", "info", "unknown"):
        log_at(logger, level, f"at {level}")
    with pytest.raises(ValueError, match="severity cannot be changed"):
        for level in ("info", "warning"):
            getattr(logger, level)(f"at {level}")  # what the nodes did before: one line, two severities
