"""Configuration errors at start-up: every executable refuses them with one line naming the culprit, exit code 2.

The console scripts of .venv/bin run as processes, as a user would start
them.  Each case also checks that nothing half-started: no results file,
no bag directory, no suite output directory, and no child process output.
The processes run a few at a time (each start costs an interpreter, rclpy
and, for the coordinator, cvxpy).
"""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from ros_harness import fresh_domain_id, ros_env

pytestmark = [pytest.mark.ros, pytest.mark.process]

BIN = Path(sys.executable).parent
WORKERS = 3
TIMEOUT_S = 120  # a case that is not refused waits for subscribers and times out: a failure


def _cases(tmp: Path) -> dict:
    """name -> (executable, args, fragments the error line must contain, paths that must not exist[, env])."""
    (tmp / "bad.yaml").write_text("name: [\n")
    (tmp / "schema.yaml").write_text("name: x\n")
    (tmp / "notros.yaml").write_text("foo: 1\n")
    (tmp / "unknown.yaml").write_text("coordinator:\n  ros__parameters:\n    horizn: 10\n")
    (tmp / "h0.yaml").write_text("coordinator:\n  ros__parameters:\n    horizon: 0\n")
    (tmp / "exists").mkdir()
    (tmp / "a-file").write_text("")  # a bag cannot go below a file
    res = tmp / "results.json"

    def sim(*args):
        return ("simulator", ["--ros-args", "-p", f"results_path:={res}", *args])

    c = {
        "sim-missing-network": (*sim("-p", f"network_config:={tmp / 'none.yaml'}"), ["none.yaml", "cannot read"],
                                [res]),
        "sim-invalid-yaml": (*sim("-p", f"network_config:={tmp / 'bad.yaml'}"), ["bad.yaml", "not valid YAML"], [res]),
        "sim-network-schema": (*sim("-p", f"network_config:={tmp / 'schema.yaml'}"), ["schema.yaml", "regions"], [res]),
        "sim-unknown-scenario": (*sim("-p", "scenario:=rush"), ["scenario", "'rush'"], [res]),
        "sim-bad-choice": (*sim("-p", "mode:=fast"), ["'mode'", "'fast'"], [res]),
        "sim-wrong-type": (*sim("-p", "max_steps:=abc"), ["'max_steps'", "expected int"], [res]),
        "sim-below-bound": (*sim("-p", "forecast_steps:=0"), ["'forecast_steps'", ">= 1"], [res]),
        "sim-nan": (*sim("-p", "real_time_factor:=.nan"), ["'real_time_factor'"], [res]),
        "sim-malformed-rule": (*sim("-p", "max_steps"), ["cannot start ROS", "-p max_steps"], [res]),
        "sim-missing-params-file": (*sim("--params-file", str(tmp / "none.params.yaml")),
                                    ["cannot start ROS", "none.params.yaml"], [res]),
        "coord-horizon": ("coordinator", ["--ros-args", "-p", "horizon:=0"], ["'horizon'", ">= 1"], []),
        "coord-strategy": ("coordinator", ["--ros-args", "-p", "strategy:=best"], ["'strategy'", "'best'"], []),
        "coord-solver": ("coordinator", ["--ros-args", "-p", "solver_route:=gurobi"], ["'solver_route'"], []),
        "coord-time-limit": ("coordinator", ["--ros-args", "-p", "time_limit_s:=0.0"], ["'time_limit_s'", "> 0"], []),
        "coord-network": ("coordinator", ["--ros-args", "-p", f"network_config:={tmp / 'bad.yaml'}"],
                          ["bad.yaml", "not valid YAML"], []),
        "coord-params-file": ("coordinator", ["--ros-args", "--params-file", str(tmp / "notros.yaml")],
                              ["cannot start ROS", "notros.yaml"], []),
        "rec-bag-exists": ("recorder", ["--ros-args", "-p", f"bag_path:={tmp / 'exists'}"], ["'bag_path'", "exists"],
                           []),
        "rec-bag-parent": ("recorder", ["--ros-args", "-p", f"bag_path:={tmp / 'a-file' / 'bag'}"],
                           ["'bag_path'", "cannot create"], [tmp / "a-file" / "bag"]),
        "rec-unknown-topic": ("recorder", ["--ros-args", "-p", f"bag_path:={tmp / 'b1'}", "-p", "topics:=[/mfd/stat]"],
                              ["'topics'", "'/mfd/stat'"], [tmp / "b1"]),
        "rec-no-topics": ("recorder", ["--ros-args", "-p", f"bag_path:={tmp / 'b2'}", "-p", "topics:=[]"],
                          ["'topics'", "empty"], [tmp / "b2"]),
        "rec-topics-type": ("recorder", ["--ros-args", "-p", f"bag_path:={tmp / 'b3'}", "-p", "topics:=5"],
                            ["'topics'", "string list"], [tmp / "b3"]),
    }
    for name, args, frags in (
        ("suite-network", ["--config", str(tmp / "schema.yaml")], ["schema.yaml"]),
        ("suite-missing-params-file", ["--params-file", str(tmp / "none.params.yaml")],
         ["--params-file", "cannot read"]),
        ("suite-invalid-params-file", ["--params-file", str(tmp / "bad.yaml")], ["--params-file", "not valid YAML"]),
        ("suite-not-a-params-file", ["--params-file", str(tmp / "notros.yaml")], ["--params-file", "'foo'"]),
        ("suite-unknown-param", ["--params-file", str(tmp / "unknown.yaml")],
         ["coordinator", "unknown parameter 'horizn'"]),
        ("suite-child-param", ["--params-file", str(tmp / "h0.yaml")], ["coordinator", "'horizon'", ">= 1"]),
        ("suite-horizon", ["--horizon", "0"], ["--horizon", ">= 1"]),
        ("suite-steps", ["--steps", "-1"], ["--steps", ">= 0"]),
        ("suite-scenario", ["--scenario", "rush"], ["scenario", "'rush'"]),
    ):
        out = tmp / f"out-{name}"
        c[name] = ("mfd-suite", [*args, "--out", str(out)], frags, [out])
    c["suite-bad-choice"] = ("mfd-suite", ["--strategy", "best", "--out", str(tmp / "out-choice")],
                             ["--strategy", "'best'"], [tmp / "out-choice"])
    # SROS2 enforced without the enclave's keys: the node must not start unprotected
    secure = {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Enforce",
              "ROS_SECURITY_KEYSTORE": str(tmp / "no-keystore")}
    c["sim-security-enforced"] = ("simulator",
                                  ["--ros-args", "--enclave", "/mfd/simulator", "-p", f"results_path:={res}"],
                                  ["cannot start ROS", "SECURITY ERROR", "mfd/simulator"], [res], secure)
    c["coord-security-enforced"] = ("coordinator", ["--ros-args", "--enclave", "/mfd/coordinator"],
                                    ["cannot start ROS", "SECURITY ERROR", "mfd/coordinator"], [], secure)
    return c


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("config")
    cases = _cases(tmp)

    def run(item):
        name, (exe, args, _, _, *env) = item
        try:
            p = subprocess.run([str(BIN / exe), *args], capture_output=True, text=True, timeout=TIMEOUT_S,
                               env={**ros_env(fresh_domain_id()), **(env[0] if env else {})}, stdin=subprocess.DEVNULL)
            return name, p.returncode, p.stdout, p.stderr
        except subprocess.TimeoutExpired as err:
            out = err.stderr.decode(errors="replace") if isinstance(err.stderr, bytes) else (err.stderr or "")
            return name, None, "", f"still running after {TIMEOUT_S} s (the error was not caught): {out[-1500:]}"

    with ThreadPoolExecutor(WORKERS) as pool:
        results = {name: r for name, *r in pool.map(run, cases.items())}
    return cases, results


def _names():
    """The case names (the table built once in a throw-away directory, at collection)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        return list(_cases(Path(d)))


@pytest.mark.parametrize("name", _names())
def test_bad_configuration_is_refused_with_one_line(runs, name):
    cases, results = runs
    exe, _, fragments, must_not_exist, *_ = cases[name]
    code, stdout, stderr = results[name]
    assert code == 2, (code, stderr[-2000:])
    lines = stderr.strip().splitlines()
    if name == "suite-bad-choice":  # argparse: its usage, then one error line
        assert all(line.startswith(("usage:", " ")) for line in lines[:-1]), lines
        lines = lines[-1:]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{exe}: "), lines[0]
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    assert "Traceback" not in stderr and stdout == "", (stdout, stderr)
    for path in must_not_exist:
        assert not Path(path).exists(), f"{path} was created: half-started"
