"""`mfd-suite`: simulator, coordinator and recorder as separate processes over DDS, then the results.

The pip user's counterpart of the launch file.  Discovery stays on this
machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless the caller set it);
the three nodes are managed, and a fifth process, the lifecycle manager,
configures and activates them in order (recorder, coordinator, simulator)
and ends; the simulator runs in lock-step and waits for the coordinator and the
recorder to match before step 0, so the recorded run is the ROS-free closed
loop's, step for step.  With --foxglove a fourth process serves the run live
to Foxglove (`foxglove_view`), and the simulator waits for it too.  When the
simulator ends (or on Ctrl-C / SIGTERM, or --timeout), the suite stops the
coordinator, then the view and the recorder, which finalises the bag, and
prints the run's metrics, the metrics recomputed from the bag and how the
commands were made.  Everything lands in --out.  With --standby a second
coordinator, ``coordinator_standby``, runs beside the first (roles primary
and standby, the same settings: docs/ros.md, A standby coordinator).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import yaml

from mfd_bags.evaluate import command_stats, decode_run, gaps_text, missing_steps, recorded_metrics
from mfd_bags.storage import read_bag
from mfd_bringup.processes import Child, wait_any
from mfd_coordinator.lp.settings import STRATEGIES
from mfd_model.messages import dims_of
from mfd_model.network import ConfigError, load_network
from mfd_msgs_py import command_gate, start_gate
from mfd_msgs_py.domains import ros_env

PROG = "mfd-suite"
DRAIN_S = 1.0  # after the simulator ends: the last messages reach the recorder


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0].split(": ", 1)[1])
    ap.add_argument("--params-file", default=None,
                    help="ROS parameters YAML for all three nodes (default: the installed suite.params.yaml, "
                    "the default case; '' for the nodes' own defaults)")
    ap.add_argument("--config", help="network YAML (default: the packaged Manhattan grid)")
    ap.add_argument("--scenario", help="demand scenario (default: the network's default)")
    ap.add_argument("--strategy", choices=STRATEGIES)
    ap.add_argument("--horizon", type=int, help="prediction horizon in steps")
    ap.add_argument("--plant", choices=("mfd", "sumo"),
                    help="the simulator's plant: the MFD plant (default) or a SUMO microsimulation (docs/sumo.md)")
    ap.add_argument("--steps", type=int, help="stop after this many steps (default: until the network is empty)")
    ap.add_argument("--out", help="output directory (default: results/suite/<date>-<time>)")
    ap.add_argument("--no-record", action="store_true", help="run without the recorder")
    ap.add_argument("--standby", action="store_true",
                    help="run a standby coordinator beside the primary (role primary / standby, the same settings)")
    ap.add_argument("--foxglove", action="store_true",
                    help="also serve the run live to Foxglove (the foxglove_view node; docs/ros.md)")
    ap.add_argument("--foxglove-port", type=int, default=None, metavar="PORT",
                    help="port of the live view's WebSocket server (default: its own, 8765)")
    ap.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID for the three processes")
    ap.add_argument("--timeout", type=float, default=0.0, help="stop the run after this many seconds (0: none)")
    ap.add_argument("--quiet", action="store_true", help="do not forward the nodes' output")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    return ap


def read_params_file(path: str | None) -> dict:
    """A ROS params file as a mapping (empty without one); ConfigError, one line, if it cannot be used."""
    if not path:
        return {}
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as err:
        raise ConfigError(f"--params-file {path}: cannot read: {err.strerror}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"--params-file {path}: not valid YAML: {' '.join(str(err).split())}") from None
    data = data or {}
    bad = [k for k, v in data.items() if not (isinstance(v, dict) and isinstance(v.get("ros__parameters", {}), dict))] \
        if isinstance(data, dict) else ["(top level)"]
    if bad:
        raise ConfigError(f"--params-file {path}: section {bad[0]!r} is not NODE: {{ros__parameters: {{...}}}}")
    return data


def _section(data: dict, node: str) -> dict:
    for key in (node, f"/{node}"):
        if key in data:
            return data[key].get("ros__parameters") or {}
    return {}


def _file_param(path: str | None, node: str, name: str):
    """A parameter's value in a ROS params file (node section, then /**), or None."""
    data = read_params_file(path)
    for section in (_section(data, node), (data.get("/**") or {}).get("ros__parameters") or {}):
        if section.get(name) is not None:
            return section[name]
    return None


NODE_MODULES = ("mfd_sim.simulator_node", "mfd_coordinator.ros.coordinator_node", "mfd_bags.recorder_node",
                "mfd_foxglove.view_node", "mfd_bringup.lifecycle_manager")
MANAGER = "lifecycle_manager"
STANDBY = "coordinator_standby"


def check_children(children: dict, params_file: str | None) -> None:
    """Check every child's parameters (params file and command line) against its node's table.

    Run before anything starts, so a bad value ends the suite with one line
    instead of a half-started run (a recorder with an empty bag, a simulator
    waiting for a coordinator that exited).  A name the node does not know in
    its own section of the params file is refused too: the node would ignore
    it silently.  Raises ParamError naming the node and the parameter.
    """
    import importlib

    from mfd_msgs_py.ros_node import ParamError, coerce

    data = read_params_file(params_file)
    wild = (data.get("/**") or {}).get("ros__parameters") or {}
    for name, (module, params) in children.items():
        table = {p.name: p for p in importlib.import_module(module).PARAMS}
        own = _section(data, name)
        unknown = sorted(set(own) - set(table))
        if unknown:
            raise ParamError(f"{name}: unknown parameter {unknown[0]!r} in {params_file} (known: {', '.join(table)})")
        merged = {**{k: v for k, v in wild.items() if k in table}, **own, **params}
        for key, value in merged.items():
            try:
                coerce(table[key], value)
            except ParamError as err:
                raise ParamError(f"{name}: {err}") from None


def _node_argv(module: str, params_file: str | None, params: dict, name: str) -> list[str]:
    argv = [sys.executable, "-m", module, "--ros-args", "-r", f"__node:={name}"]
    if params_file:
        argv += ["--params-file", str(Path(params_file).resolve())]
    for k, v in params.items():
        # YAML values: true/false, a flow list, "" for an empty string
        value = json.dumps(v) if isinstance(v, (bool, list)) or v == "" else str(v)
        argv += ["-p", f"{k}:={value}"]
    return argv


def plan_children(args, out: Path) -> dict[str, tuple[str, dict]]:
    """Module and parameter overrides of each child; options given on the command line win."""
    record = not args.no_record
    monitors = 1 if args.foxglove else 0
    sim = {
        "results_path": str(out / "results.json"),
        "exit_on_done": True,
        "mode": "lockstep",
        **start_gate(record, monitors, coordinators=2 if args.standby else 1),
    }
    coord = command_gate(record, monitors)
    rec = {"bag_path": str(out / "bag")}
    view = {} if args.foxglove_port is None else {"port": args.foxglove_port}
    for key, value, target in (
        ("network_config", args.config, (sim, coord, rec, view)),
        ("scenario", args.scenario, (sim,)),
        ("max_steps", args.steps, (sim,)),
        ("plant", args.plant, (sim,)),
        ("strategy", args.strategy, (coord,)),
        ("horizon", args.horizon, (coord,)),
    ):
        if value is not None:
            for params in target:
                params[key] = str(Path(value).resolve()) if key == "network_config" else value
    # the recorder's and the view's network is the simulator's, unless their own sections name one
    sim_net = args.config or _file_param(args.params_file, "simulator", "network_config")
    for name, params in (("recorder", rec), ("foxglove_view", view)):
        if sim_net and "network_config" not in params and not _file_param(args.params_file, name, "network_config"):
            params["network_config"] = str(Path(sim_net).resolve())
    if args.plant == "sumo":
        sim["sumo_dir"] = str(out / "sumo")
    if args.horizon is not None and _file_param(args.params_file, "simulator", "forecast_steps") is None:
        sim["forecast_steps"] = max(60, args.horizon)  # the coordinator must see its whole horizon
    children = {}
    if record:
        children["recorder"] = ("mfd_bags.recorder_node", rec)
    if args.foxglove:
        children["foxglove_view"] = ("mfd_foxglove.view_node", view)
    children["coordinator"] = ("mfd_coordinator.ros.coordinator_node", coord)
    if args.standby:
        # the params file's coordinator section does not reach a node of another name: it is passed on
        section = _section(read_params_file(args.params_file), "coordinator")
        coord["role"] = "primary"
        children[STANDBY] = ("mfd_coordinator.ros.coordinator_node", {**section, **coord, "role": "standby"})
    children["simulator"] = ("mfd_sim.simulator_node", sim)
    # the managed nodes wait for the lifecycle manager, which brings them up recorder first
    managed = [name for name in children if name != "foxglove_view"]
    for name in managed:
        children[name][1]["autostart"] = False
    children[MANAGER] = ("mfd_bringup.lifecycle_manager", {"node_names": managed})
    return children


def summarise_run(out: Path, config: str | None, record: bool) -> dict:
    results_path = out / "results.json"
    summary = {"out": str(out), "results": json.loads(results_path.read_text()) if results_path.exists() else None}
    bag_path = out / "bag"
    if record and (bag_path / "metadata.yaml").exists():
        net = load_network(config)
        bag = read_bag(bag_path)
        run = decode_run(bag, dims_of(net))
        summary["bag"] = {"path": str(bag_path), "topics": bag.topic_counts(), "invalid": len(run.invalid)}
        res = summary["results"]
        steps = res["steps"] if res else None
        # a command for every step only where the simulator got a fresh one for every step
        every_fresh = bool(res) and res["command_sources"] == {"fresh": steps}
        summary["bag"]["missing"] = missing_steps(run, steps, commands=every_fresh or steps == 0)
        summary["commands"] = command_stats(run)
        try:
            summary["metrics_from_bag"] = recorded_metrics(net, run).as_dict()
        except ValueError as err:  # an interrupted run may lack the final state
            summary["metrics_from_bag"] = {"error": str(err)}
    return summary


def print_summary(summary: dict, file=sys.stdout) -> None:
    res = summary.get("results")
    print(f"\n== mfd-suite results ({summary['out']})", file=file)
    if res is None:
        print("no results: the simulator did not finish", file=file)
    else:
        print(f"{res['network']} / {res['scenario']}: {res['steps']} steps, commands {res['command_sources']}, "
              f"{res['lockstep_timeouts']} lock-step timeouts, {res['rejected_commands']} rejected", file=file)
    bag = summary.get("bag")
    from_bag = summary.get("metrics_from_bag", {})
    if res is not None:
        print(f"{'metric':32s}{'simulator':>16s}{'from the bag':>16s}", file=file)
        for k, v in res["metrics"].items():
            b = from_bag.get(k)
            print(f"{k:32s}{v:16.6g}{'' if b is None else format(b, '16.6g')}", file=file)
    if bag is not None:
        print(f"bag {bag['path']}: {bag['topics']}", file=file)
        c = summary["commands"]
        print(f"commands: {c['statuses']}, solve time mean {c['solve_time_mean_s']:.3f} s, "
              f"max {c['solve_time_max_s']:.3f} s", file=file)
    if "error" in from_bag:
        print(f"metrics from the bag: {from_bag['error']}", file=file)


def packaged_params(name: str = "suite.params.yaml") -> Path:
    """An installed parameter file (found by importlib.resources: pip, editable and colcon installs)."""
    return Path(str(resources.files("mfd_bringup") / "config" / name))


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.params_file is None:
        args.params_file = str(packaged_params())
    out = Path(args.out or Path("results") / "suite" / time.strftime("%Y%m%d-%H%M%S")).resolve()
    if (out / "bag").exists():
        print(f"{PROG}: {out / 'bag'} exists already; choose another --out", file=sys.stderr)
        return 2
    for option, value, ok, bound in (
        ("--horizon", args.horizon, args.horizon is None or args.horizon >= 1, ">= 1"),
        ("--steps", args.steps, args.steps is None or args.steps >= 0, ">= 0"),
        ("--timeout", args.timeout, args.timeout >= 0, ">= 0"),
        ("--domain-id", args.domain_id, args.domain_id is None or 0 <= args.domain_id <= 232, "in 0..232"),
        ("--foxglove-port", args.foxglove_port, args.foxglove_port is None or 0 <= args.foxglove_port <= 65535,
         "in 0..65535"),
    ):
        if not ok:  # NaN is refused too
            print(f"{PROG}: {option}: must be {bound}, got {value!r}", file=sys.stderr)
            return 2
    # everything is checked before anything starts: one line, and no half-started run
    try:
        config = args.config or _file_param(args.params_file, "simulator", "network_config") or None
        net = load_network(config)  # fail here, with one line, rather than in three children
        planned = plan_children(args, out)
        check_children(planned, args.params_file)
        net.scenario(planned["simulator"][1].get("scenario") or _file_param(args.params_file, "simulator", "scenario"))
    except ValueError as err:  # ConfigError, ParamError
        print(f"{PROG}: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)

    stop = threading.Event()
    interrupted = threading.Event()

    def on_signal(signum, frame):
        interrupted.set()
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    env = ros_env(args.domain_id)
    children: dict[str, Child] = {}
    code = 0
    try:
        for name, (module, params) in planned.items():
            children[name] = Child(name, _node_argv(module, args.params_file, params, name), env, quiet=args.quiet)
        deadline = time.monotonic() + args.timeout if args.timeout > 0 else None
        ended = wait_any(list(children.values()), stop, deadline)
        if ended is not None and ended.name == MANAGER and ended.returncode == 0:  # all up: the run goes on
            ended = wait_any([c for c in children.values() if c.name != MANAGER], stop, deadline)
        if ended is not None and ended.name != "simulator":
            print(f"[suite] {ended.name} ended early (exit code {ended.returncode}):", file=sys.stderr)
            print("\n".join(ended.lines[-20:]), file=sys.stderr)
            code = 1
        elif ended is None and not interrupted.is_set():
            print(f"[suite] stopping after --timeout {args.timeout:g} s", file=sys.stderr)
            code = 1
    finally:
        if MANAGER in children:
            children[MANAGER].stop()
        # order matters: nothing new after the simulator, and the recorder stops last
        sim = children.get("simulator")
        if sim is not None:
            sim_code = sim.stop()
            code = code or (1 if sim_code not in (0, None) and not interrupted.is_set() else 0)
        for name in ("coordinator", STANDBY):
            if name in children:
                children[name].stop()
        if "recorder" in children or "foxglove_view" in children:
            time.sleep(DRAIN_S)
        if "foxglove_view" in children:
            children["foxglove_view"].stop()
        if "recorder" in children:
            if children["recorder"].stop() not in (0, None):
                code = code or 1
        for s, handler in old.items():
            signal.signal(s, handler)
    summary = summarise_run(out, config, not args.no_record)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print_summary(summary)
    if summary["results"] is None and not interrupted.is_set():
        code = code or 1
    missing = summary.get("bag", {}).get("missing")
    if missing and not interrupted.is_set():  # a run that says it finished but whose bag lacks steps
        print(f"{PROG}: bag incomplete: {gaps_text(missing)}", file=sys.stderr)
        code = code or 1
    return 130 if interrupted.is_set() else code


if __name__ == "__main__":
    sys.exit(main())
