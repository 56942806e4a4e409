"""The nodes in one process (own Context, bounded spins): lock-step equals the closed loop, bags, replay, bad input."""

import json
import threading
import time

import numpy as np
import pytest

from mfd_bags import replay
from mfd_bags.evaluate import decode_run, recorded_config, recorded_metrics, recorded_steps, rerun_coordinator
from mfd_bags.recorder_node import RecorderNode
from mfd_bags.storage import read_bag
from mfd_coordinator import config as config_module
from mfd_coordinator.config import CoordinatorConfig
from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.ros.coordinator_node import CoordinatorNode
from mfd_experiments.closed_loop import run_closed_loop
from mfd_model.messages import dims_of, state_from_msg
from mfd_model.network import load_network
from mfd_msgs_py import (
    COMMAND_TOPIC,
    FORECAST_TOPIC,
    METRICS_TOPIC,
    STATE_TOPIC,
    command_gate,
    decode_command,
    qos_profile,
    start_gate,
)
from mfd_sim.simulator_node import SimulatorNode
from ros_harness import RosHarness, assert_records_equal, assert_states_equal

pytestmark = pytest.mark.ros

NET = load_network()
DIMS = dims_of(NET)
H, N = 5, 8
SPIN_LIMIT_S = 60.0


def _suite(ros, tmp_path, record=True, sim_params=None, coord_params=None):
    rec = ros.add(RecorderNode(context=ros.context, bag_path=str(tmp_path / "bag"))) if record else None
    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H, **command_gate(record), **(coord_params or {})))
    sim = ros.add(SimulatorNode(
        context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False, log_every=0,
        **start_gate(record),
        lockstep_timeout_s=30.0, **(sim_params or {})))
    return sim, coord, rec


def _run(ros, sim):
    assert ros.spin_until(lambda: sim.session.done, SPIN_LIMIT_S), f"stuck at step {sim.session.step}"
    ros.spin_for(0.3)  # the final state and its command reach the recorder


@pytest.fixture(scope="module")
def reference():
    return run_closed_loop(NET, NET.scenario(), ProblemSettings(horizon=H), max_steps=N)


@pytest.fixture
def recorded(ros, tmp_path, reference):
    sim, coord, rec = _suite(ros, tmp_path)
    _run(ros, sim)
    rec.close()
    return sim, coord, tmp_path / "bag"


def test_lockstep_trajectory_equals_the_closed_loop(recorded, reference):
    sim, coord, _ = recorded
    assert sim.timeouts == 0 and sim.rejected == 0 and coord.rejected == 0
    assert dict(sim.session.sources) == {"fresh": N}
    assert_records_equal(sim.session.records, reference.records, atol=1e-9)
    assert_states_equal(sim.session.plant.state, reference.final_state, atol=1e-9)


def test_bag_holds_every_step_and_its_metrics(recorded, reference):
    sim, _, bag_path = recorded
    bag = read_bag(bag_path)
    counts = bag.topic_counts()
    assert counts[STATE_TOPIC] == counts[FORECAST_TOPIC] == N + 1 and counts[METRICS_TOPIC] == N
    assert counts[COMMAND_TOPIC] >= N
    run = decode_run(bag, DIMS)
    assert run.invalid == [] and sorted(run.states) == list(range(N + 1))
    for k, rec in enumerate(reference.records):
        np.testing.assert_allclose(run.metrics[k].density, rec.density, rtol=0, atol=1e-9)
    for got, rec in zip(recorded_steps(run), reference.records, strict=True):
        # the stations' queues and chargers, which the bag's metrics rebuild from the next state
        np.testing.assert_allclose(got.queue, rec.queue, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.charging, rec.charging, rtol=0, atol=1e-9)
    assert max(rec.charging.sum() for rec in reference.records) > 0  # EVs charged: the check compares something
    got, want = recorded_metrics(NET, run).as_dict(), sim.session.summary().as_dict()
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-12, abs=1e-12), key
    # the publishers' QoS as discovery reports it (history and depth are not part of discovery)
    assert bag.qos[COMMAND_TOPIC][0].durability.name == "TRANSIENT_LOCAL"
    assert bag.qos[STATE_TOPIC][0].durability.name == "VOLATILE"
    assert {q[0].reliability.name for q in bag.qos.values()} == {"RELIABLE"}


def test_rerunning_the_coordinator_on_the_bag_gives_the_same_commands(recorded):
    _, _, bag_path = recorded
    cmp = rerun_coordinator(NET, decode_run(read_bag(bag_path), DIMS))
    assert cmp.compared == N + 1 and cmp.max_diff == 0.0 and cmp.status_mismatches == []
    assert cmp.no_forecast == cmp.missing_recorded == []


# every setting here differs from CoordinatorConfig's default
NON_DEFAULT = dict(strategy="sp", control_period=2, execution="measured", terminal_clearance=["regions", "chargers"],
                   warm_iteration_limit=50)


def test_a_bag_recorded_with_other_settings_replays_with_them_to_zero_differences(ros, tmp_path, capsys):
    sim, coord, rec = _suite(ros, tmp_path, coord_params=NON_DEFAULT)
    _run(ros, sim)
    rec.close()
    run = decode_run(read_bag(tmp_path / "bag"), DIMS)
    assert run.invalid == [] and run.config == coord.config.as_dict()
    want = CoordinatorConfig().replace(horizon=H, **{**NON_DEFAULT, "terminal_clearance": ("regions", "chargers")})
    assert recorded_config(run) == coord.config == want
    cmp = rerun_coordinator(NET, run)
    assert cmp.compared == N + 1 and cmp.max_diff == 0.0 and cmp.status_mismatches == []
    # the defaults do not reproduce it: the recorded configuration is what makes the replay exact
    assert rerun_coordinator(NET, run, CoordinatorConfig().replace(horizon=H)).max_diff > 0.01
    # mfd-replay does the same from the bag alone
    assert replay.main(["coordinator", str(tmp_path / "bag"), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["max_abs_diff"] == 0.0 and result["config_recorded"] and result["config"] == run.config
    # a setting given on its command line replaces the recorded one (a what-if re-run)
    assert replay.main(["coordinator", str(tmp_path / "bag"), "--json", "--strategy", "proposed"]) == 1
    assert json.loads(capsys.readouterr().out)["config"]["problem"]["strategy"] == "proposed"


def test_replayed_bag_delivers_the_recorded_commands(recorded):
    """Play the bag (rate 0: as fast as possible) into a subscriber: the same command texts arrive."""
    from std_msgs.msg import String

    from mfd_bags.player import BagPlayer

    _, _, bag_path = recorded
    bag = read_bag(bag_path, {COMMAND_TOPIC, STATE_TOPIC})
    ros2 = RosHarness()
    try:
        listener = ros2.node("listener")
        got = {COMMAND_TOPIC: [], STATE_TOPIC: []}
        for topic in got:
            listener.create_subscription(String, topic, lambda m, t=topic: got[t].append(m.data), 50)
        player = BagPlayer(ros2.node("replay"), bag, rate=0.0)
        assert player.wait_for_subscribers(1, 10.0)
        th = threading.Thread(target=player.play)
        th.start()
        want = {t: [m.text for m in bag.messages if m.topic == t] for t in got}
        ros2.spin_until(lambda: all(len(got[t]) == len(want[t]) for t in got), 20.0)
        th.join(10.0)
    finally:
        ros2.close()
    assert got == want


def test_replay_keeps_the_recorded_timing(tmp_path):
    """rate 1: messages go out as far apart as they were recorded (rate 4: a quarter)."""
    from mfd_bags.player import BagPlayer
    from mfd_bags.storage import BagWriter, string_to_cdr

    w = BagWriter(tmp_path / "b")
    for i in range(3):
        w.write(METRICS_TOPIC, 1_000_000_000 + i * 200_000_000, string_to_cdr(str(i)))
    w.close()
    ros2 = RosHarness()
    try:
        for rate, span in ((1.0, 0.4), (4.0, 0.1)):
            player = BagPlayer(ros2.node(f"replay{int(rate)}"), read_bag(tmp_path / "b"), rate=rate)
            t = time.monotonic()
            assert player.play(ack_timeout_s=0.1) == 3
            assert span <= time.monotonic() - t < span + 0.3
    finally:
        ros2.close()


def test_bad_messages_are_logged_and_the_run_goes_on(ros, tmp_path, reference):
    """Garbage on every input topic: both nodes refuse it with a reason, nothing crashes, the run is unchanged.

    The simulator waits for a second state subscriber, which the vandal only
    creates once all its garbage has been delivered.
    """
    from std_msgs.msg import String

    from mfd_model.command import default_command
    from mfd_model.messages import command_text

    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H))
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=N, forecast_steps=H, exit_on_done=False,
                                log_every=0, min_state_subscribers=2, lockstep_timeout_s=30.0))
    vandal = ros.node("vandal")
    pubs = {t: vandal.create_publisher(String, t, qos_profile(t)) for t in (COMMAND_TOPIC, STATE_TOPIC, FORECAST_TOPIC)}
    assert ros.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()), 10.0)
    good = json.loads(command_text(default_command(NET), DIMS, valid_from_step=0, valid_until_step=0, strategy="sp",
                                   horizon=1, status="optimal", objective=None, solve_time_s=0.0))
    bad_commands = [
        "not json", json.dumps({"schema": "mfd/command@2"}), json.dumps({**good, "route": [[0.5]]}),
        json.dumps({**good, "exit": [float("nan")] * 4}).replace("NaN", "1e999"),
        json.dumps({**good, "route": np.ones_like(good["route"]).tolist()}),  # decodes, but shares sum to more than 1
        json.dumps({**good, "network": "other"}),
    ]
    bad_inputs = ["", "[]", json.dumps({"schema": "mfd/state@1", "step": -1})]
    for i, text in enumerate(bad_commands):
        pubs[COMMAND_TOPIC].publish(String(data=text))
        if i < len(bad_inputs):
            pubs[STATE_TOPIC].publish(String(data=bad_inputs[i]))
            pubs[FORECAST_TOPIC].publish(String(data=bad_inputs[i]))
        # forecast and command are keep-last 1: let each one arrive before the next
        assert ros.spin_until(lambda i=i: sim.rejected == i + 1 and coord.rejected == 2 * min(i + 1, 3), 5.0)
    vandal.create_subscription(String, STATE_TOPIC, lambda m: None, qos_profile(STATE_TOPIC))  # opens the gate
    _run(ros, sim)
    assert sim.rejected == len(bad_commands) and coord.rejected == 2 * len(bad_inputs)
    assert dict(sim.session.sources) == {"fresh": N}
    assert_records_equal(sim.session.records, reference.records, atol=1e-9)


def test_a_slow_solve_does_not_starve_the_executor(ros, tmp_path, monkeypatch, reference):
    """Solves of 0.3 s each: the executor keeps serving timers meanwhile, and the plant still gets every command."""

    class Slow(Coordinator):
        def step(self, state, forecast):
            time.sleep(0.3)
            return super().step(state, forecast)

    monkeypatch.setattr(config_module, "Coordinator", Slow)  # what the node builds its coordinator with
    sim, coord, _ = _suite(ros, tmp_path, record=False)
    ticks = []
    ros.node("clock").create_timer(0.01, lambda: ticks.append(time.monotonic()))
    t0 = time.monotonic()
    _run(ros, sim)
    elapsed = time.monotonic() - t0
    assert elapsed >= 0.3 * N
    gaps = np.diff(ticks)
    # an executor blocked by the solves would miss its timer for at least a
    # solve's length (0.3 s) at each of the N solves; on a loaded machine the
    # process itself is sometimes descheduled for a while (0.28 s seen), but
    # not at every solve
    long_gaps = int((gaps >= 0.3).sum())
    assert long_gaps <= N // 4, (long_gaps, np.sort(gaps)[-N:])
    assert np.median(gaps) < 0.05
    assert dict(sim.session.sources) == {"fresh": N} and sim.timeouts == 0
    assert_records_equal(sim.session.records, reference.records, atol=1e-9)


def test_timer_mode_runs_at_the_real_time_factor(ros, tmp_path):
    """Timer mode: a step every T_s / rtf of wall time; commands apply when they have arrived."""
    sim, coord, _ = _suite(ros, tmp_path, record=False, sim_params={"mode": "timer", "real_time_factor": 600.0})
    # the clock does not wait for the coordinator: note, for each command, the plant's step
    # when it went out and the last step it is valid for
    sent = []
    publish = coord.service.publish

    def noted(text):
        sent.append((sim.session.step, json.loads(text)["valid_until_step"]))
        publish(text)

    coord.service.publish = noted
    t0 = time.monotonic()
    _run(ros, sim)
    assert time.monotonic() - t0 >= N * 0.1 * 0.9
    assert sim.session.step == N and sum(sim.session.sources.values()) == N
    # a command sent with two ticks of its validity to spare is applied; on a machine too busy
    # to answer in time every command comes too late, is refused as expired, and the steps run
    # on the default command (a command that just makes it may still apply)
    if any(at <= until - 2 and at < N - 2 for at, until in sent):
        assert sim.session.sources["fresh"] + sim.session.sources["held"] >= 1
    elif not sent:
        assert sim.session.sources["default"] == N


def test_state_messages_decode_to_the_plant_state(recorded):
    sim, _, bag_path = recorded
    run = decode_run(read_bag(bag_path), DIMS)
    assert_states_equal(state_from_msg(run.states[N]), sim.session.plant.state, atol=0.0)
    cmd = decode_command(read_bag(bag_path, {COMMAND_TOPIC}).messages[0].text, DIMS)
    assert (cmd.strategy, cmd.horizon, cmd.valid_until_step - cmd.valid_from_step) == ("proposed", H, 4)


def test_the_coordinator_node_takes_the_lp_stages_and_the_iteration_budget(ros):
    coord = ros.add(CoordinatorNode(context=ros.context, horizon=12, fine_steps=4, coarse_step=4,
                                    warm_iteration_limit=300))
    c = coord.service.coord
    assert c.settings.stages == (1, 1, 1, 1, 4, 4) and c.lp.settings.warm_iteration_limit == 300
    # a held plan can only execute one-step stages: refused at start, naming the parameter
    with pytest.raises(ValueError, match="control_period"):
        CoordinatorNode(context=ros.context, horizon=12, fine_steps=4, coarse_step=4, control_period=5)


def test_the_first_command_waits_until_every_expected_subscriber_has_matched(ros):
    # a coordinator told to expect two subscribers (simulator + recorder) holds its
    # first command while only the simulator listens; a late listener (the
    # recorder, say) then gets every command from step 0 on
    from std_msgs.msg import String

    coord = ros.add(CoordinatorNode(context=ros.context, horizon=H, min_command_subscribers=2))
    sim = ros.add(SimulatorNode(context=ros.context, max_steps=3, forecast_steps=H, exit_on_done=False,
                                log_every=0, lockstep_timeout_s=60.0, **start_gate(False)))
    # the state of step 0 reaches the coordinator, and it has solved
    assert ros.spin_until(lambda: coord.service.coord.plan is not None, SPIN_LIMIT_S)
    ros.spin_for(0.5)
    assert sim.session.step == 0 and dict(sim.session.sources) == {}  # no command sent yet
    got = []
    # it counts every command, so it keeps as many as the recorder does (depth 1 loses one when it lags)
    ros.node("late").create_subscription(String, COMMAND_TOPIC, lambda m: got.append(m.data),
                                         qos_profile(COMMAND_TOPIC, "recorder"))
    assert ros.spin_until(lambda: sim.session.done, SPIN_LIMIT_S)
    ros.spin_for(0.3)
    assert dict(sim.session.sources) == {"fresh": 3}
    assert [decode_command(t, DIMS).valid_from_step for t in got][:3] == [0, 1, 2]


def test_an_answer_solved_while_the_node_shuts_down_is_dropped_without_an_error(ros):
    import rclpy

    ctx = ros.add_context()
    coord = CoordinatorNode(context=ctx, horizon=H)
    coord.service.stop()
    rclpy.try_shutdown(context=ctx)
    coord._publish("a command nobody can take any more")
    assert coord.dropped_at_shutdown == 1
    coord.destroy_node()
