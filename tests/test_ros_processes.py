"""The nodes as separate processes over DDS: mfd-suite end to end, the replay CLI on its bag, Ctrl-C."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mfd_bags.evaluate import decode_run
from mfd_bags.storage import read_bag
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_experiments.closed_loop import run_closed_loop
from mfd_model.messages import dims_of
from mfd_model.network import load_network
from ros_harness import fresh_domain_id, ros_env

pytestmark = [pytest.mark.ros, pytest.mark.process]

NET = load_network()
H, N = 5, 6
PY = sys.executable


def _suite_argv(out, *extra):
    return [PY, "-m", "mfd_bringup.suite", "--horizon", str(H), "--out", str(out),
            "--domain-id", str(fresh_domain_id()), *extra]


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("suite")
    p = subprocess.run(_suite_argv(out, "--steps", str(N), "--json", "--timeout", "120"),
                       capture_output=True, text=True, timeout=180, env=ros_env(0))
    return p, out


def test_suite_runs_three_processes_and_records_the_run(suite_run):
    p, out = suite_run
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    res = summary["results"]
    assert res["steps"] == N and res["command_sources"] == {"fresh": N} and res["lockstep_timeouts"] == 0
    for name in ("[recorder]", "[coordinator]", "[simulator]"):
        assert name in p.stderr  # each process's output, prefixed
    assert summary["bag"]["topics"]["/mfd/metrics"] == N and summary["bag"]["invalid"] == 0
    for key, value in res["metrics"].items():
        assert summary["metrics_from_bag"][key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    assert (out / "summary.json").exists() and (out / "results.json").exists()


def test_suite_with_a_standby_runs_both_coordinators_and_commands_each_step_once(tmp_path):
    out = tmp_path / "standby"
    p = subprocess.run(_suite_argv(out, "--standby", "--steps", str(N), "--json", "--timeout", "120"),
                       capture_output=True, text=True, timeout=180, env=ros_env(0))
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    assert summary["results"]["command_sources"] == {"fresh": N} and summary["bag"]["missing"] == {}
    assert "[coordinator_standby]" in p.stderr and "role standby" in p.stderr
    bag = read_bag(out / "bag")
    steps = [json.loads(m.text)["valid_from_step"] for m in bag.messages if m.topic == "/mfd/command"]
    assert sorted(steps) == sorted(set(steps)) and set(range(N)) <= set(steps)  # one command per step
    ref = run_closed_loop(NET, NET.scenario(), ProblemSettings(horizon=H), max_steps=N)
    run = decode_run(read_bag(out / "bag"), dims_of(NET))
    np.testing.assert_allclose(run.metrics[N - 1].density, ref.records[N - 1].density, rtol=0, atol=1e-9)


def test_suite_trajectory_equals_the_closed_loop(suite_run):
    _, out = suite_run
    ref = run_closed_loop(NET, NET.scenario(), ProblemSettings(horizon=H), max_steps=N)
    run = decode_run(read_bag(out / "bag"), dims_of(NET))
    for k, rec in enumerate(ref.records):
        got = run.metrics[k]
        np.testing.assert_allclose(got.density, rec.density, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.queue, rec.queue, rtol=0, atol=1e-9)
        assert abs(got.in_buffers - rec.in_buffers) <= 1e-9 and abs(got.exited - rec.exited) <= 1e-9
    final = run.states[N]
    np.testing.assert_allclose(final.n, ref.final_state.n, rtol=0, atol=1e-9)
    np.testing.assert_allclose(final.buffer, ref.final_state.buffer, rtol=0, atol=1e-9)
    np.testing.assert_allclose(final.release, ref.final_state.release, rtol=0, atol=1e-9)


def test_replay_cli_reevaluates_the_bag(suite_run):
    _, out = suite_run
    bag = str(out / "bag")
    m = subprocess.run([PY, "-m", "mfd_bags.replay", "metrics", bag, "--json"],
                       capture_output=True, text=True, timeout=60)
    assert m.returncode == 0, m.stderr
    recorded = json.loads((out / "results.json").read_text())["metrics"]
    assert json.loads(m.stdout)["avg_total_min"] == pytest.approx(recorded["avg_total_min"], rel=1e-12)
    # re-solving every recorded state: generous, a loaded 2-core CI machine is slow
    c = subprocess.run([PY, "-m", "mfd_bags.replay", "coordinator", bag, "--json"],
                       capture_output=True, text=True, timeout=300)
    assert c.returncode == 0, c.stdout + c.stderr
    cmp = json.loads(c.stdout)
    assert cmp["compared"] == N + 1 and cmp["max_abs_diff"] == 0.0 and cmp["differing_steps"] == []
    bad = subprocess.run([PY, "-m", "mfd_bags.replay", "metrics", str(out / "nothing")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("mfd-replay: ")


def test_the_suite_bag_is_complete_and_replay_refuses_one_with_a_gap(suite_run, tmp_path):
    from mfd_bags.storage import BagWriter, read_bag

    p, out = suite_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["bag"]["missing"] == {}  # every step's state, forecast, command and metrics
    bag = read_bag(out / "bag")
    gap = tmp_path / "gap"
    w = BagWriter(gap)
    dropped = False
    for m in bag.messages:  # the same run without the command for step 2
        if m.topic == "/mfd/command" and json.loads(m.text)["valid_from_step"] == 2 and not dropped:
            dropped = True
            continue
        if not w.has_topic(m.topic):
            w.add_topic(m.topic, bag.qos[m.topic])
        w.write(m.topic, m.timestamp_ns, m.cdr)
    w.close()
    c = subprocess.run([PY, "-m", "mfd_bags.replay", "coordinator", str(gap), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert c.returncode == 2 and c.stderr.strip() == "mfd-replay: bag incomplete: command: step 2 missing", c.stderr


def test_replay_play_republishes_the_bag_to_another_process(suite_run):
    """`replay play` as its own process, at full speed: a subscriber here receives every recorded command."""
    from std_msgs.msg import String

    from ros_harness import RosHarness

    _, out = suite_run
    want = [m.text for m in read_bag(out / "bag", {"/mfd/command"}).messages]
    ros = RosHarness()
    try:
        got = []
        ros.node("listener").create_subscription(String, "/mfd/command", lambda m: got.append(m.data), 100)
        p = subprocess.Popen([PY, "-m", "mfd_bags.replay", "play", str(out / "bag"), "--rate", "0",
                              "--topics", "/mfd/command", "--wait-subscribers", "1"],
                             env=ros_env(ros.domain_id), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ros.spin_until(lambda: len(got) >= len(want) or p.poll() is not None and p.returncode != 0, 30.0)
        _, err = p.communicate(timeout=30)
    finally:
        ros.close()
    assert p.returncode == 0, err
    assert got == want and f"played {len(want)} of {len(want)} messages" in err


def test_ctrl_c_stops_the_suite_cleanly_and_keeps_the_bag(tmp_path):
    """SIGINT mid-run: the children stop in order, the bag is finalised, the summary says what was run."""
    out = tmp_path / "run"
    p = subprocess.Popen(_suite_argv(out, "--steps", "300", "--timeout", "120"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=ros_env(0))
    try:
        end = time.monotonic() + 60
        seen = []
        for line in p.stderr:  # the simulator's progress lines come every 10 steps
            seen.append(line)
            if "[simulator]" in line and "step 10:" in line or time.monotonic() > end:
                break
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
        stderr = "".join(seen) + stderr
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr[-3000:]
    assert (out / "bag" / "metadata.yaml").exists()
    bag = read_bag(out / "bag")
    counts = bag.topic_counts()
    assert counts.get("/mfd/metrics", 0) >= 10, (counts, stderr[-3000:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["results"] is None  # the run did not end by itself
    assert "mfd-suite results" in stdout


def test_suite_refuses_a_bad_network_file(tmp_path):
    bad = tmp_path / "net.yaml"
    bad.write_text("name: x\n")
    p = subprocess.run(_suite_argv(tmp_path / "o", "--config", str(bad)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.startswith("mfd-suite: ")
