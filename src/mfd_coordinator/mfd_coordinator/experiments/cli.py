"""`mfd-experiment` (run the case study) and `mfd-report` (recompute it from disk).

    mfd-experiment [--config PATH] [--scenarios light,moderate,heavy]
                   [--strategies proposed,wdm,nc,sp] [--mode mpc|open-loop|mpc-lp|open-loop-lp]
                   [--horizon H] [--control-period M] [--solver ROUTE]
                   [--time-limit S] [--jobs N] [--seed S] [--max-steps K]
                   [--no-progress] [--no-figures] --out DIR

    mfd-report DIR [--check] [--figures]

Exit status: 0 all runs done, 1 a run failed (or --check found a mismatch),
2 bad options or config.  See docs/experiments.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from mfd_coordinator.experiments import figures as figs
from mfd_coordinator.experiments.outputs import (
    CONFIG_COPY,
    MODEL_COLUMNS,
    command_line,
    git_revision,
    load_trajectory,
    machine_info,
    markdown_table,
    package_versions,
    read_metrics_csv,
    row_from_trajectory,
    save_trajectory,
    sha256_text,
    trajectory_path,
    usable_cpus,
    write_json,
    write_metrics,
)
from mfd_coordinator.experiments.runs import MODES, RunSpec, run_all, seed_everything
from mfd_coordinator.lp.plan import EXECUTIONS
from mfd_coordinator.lp.problem import DEFAULT_HORIZON, STRATEGIES, ProblemSettings
from mfd_coordinator.lp.solvers import ROUTES
from mfd_sim.network import ConfigError, load_network, packaged_config

DEFAULT_CONTROL_PERIOD = 1


class UsageError(ValueError):
    pass


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or math.isinf(v):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _names(text: str) -> list[str]:
    out = []
    for part in text.split(","):
        part = part.strip()
        if part and part not in out:
            out.append(part)
    if not out:
        raise argparse.ArgumentTypeError("empty list")
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="mfd-experiment",
        description=(
            "Run scenarios x strategies in closed loop on the plant (the paper's case study) and write "
            "metrics, trajectories and figures to --out."
        ),
    )
    ap.add_argument("--config", metavar="PATH", help="network YAML (default: the packaged manhattan16.yaml)")
    ap.add_argument("--scenarios", type=_names, metavar="LIST",
                    help="comma-separated scenario names from the config (default: all, in file order)")
    ap.add_argument("--strategies", type=_names, metavar="LIST", default=list(STRATEGIES),
                    help=f"comma-separated, from {','.join(STRATEGIES)} (default: all)")
    ap.add_argument("--mode", choices=MODES, default="mpc",
                    help="mpc: rolling horizon (default); open-loop: one solve over the whole run; mpc-lp / "
                    "open-loop-lp: the same on the LP's own model instead of the plant (its own prediction)")
    ap.add_argument("--horizon", type=_positive_int, metavar="H",
                    help=f"prediction horizon in steps (default: {DEFAULT_HORIZON} for mpc, the run length for "
                    "open-loop)")
    ap.add_argument("--control-period", type=_positive_int, metavar="M", default=DEFAULT_CONTROL_PERIOD,
                    help="mpc: re-solve every M steps, executing the plan in between "
                    f"(default: {DEFAULT_CONTROL_PERIOD})")
    ap.add_argument("--fine-steps", type=_positive_int, metavar="F",
                    help="mpc: the LP's first F stages are one step long, the rest --coarse-step steps "
                    "(default: every stage one step)")
    ap.add_argument("--coarse-step", type=_positive_int, metavar="S", default=1,
                    help="mpc with --fine-steps: length in steps of the later stages (default: 1)")
    ap.add_argument("--execution", choices=EXECUTIONS, default="predicted",
                    help="mpc with M > 1: a held plan's later steps as shares of the sending flow at the state the "
                    "plan predicted (predicted, default) or at the measured state (measured: the planned vehicles, "
                    "min(plan, what is there))")
    ap.add_argument("--solver", choices=ROUTES, default="highs", metavar="ROUTE",
                    help=f"solver route, one of {', '.join(ROUTES)} (default: highs)")
    ap.add_argument("--time-limit", type=_positive_float, metavar="S",
                    help="time limit per solve in seconds (default: the solver settings' default)")
    ap.add_argument("--warm-iterations", type=_positive_int, metavar="N",
                    help="route highs: dual simplex iterations of a warm start before the interior point takes over "
                    "(default: the solver settings' default, 5000)")
    ap.add_argument("--jobs", type=_positive_int, metavar="N",
                    help="parallel worker processes (default: usable cores, at most the number of runs)")
    ap.add_argument("--seed", type=int, default=0, metavar="S", help="seed for anything random (default: 0)")
    ap.add_argument("--max-steps", type=_positive_int, metavar="K",
                    help="stop every run after K steps (default: when every vehicle has exited, at most max_run_min)")
    ap.add_argument("--out", required=True, metavar="DIR", help="output directory (created; files in it are replaced)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    return ap


def _resolve(args) -> tuple:
    config_path = Path(args.config) if args.config else packaged_config()
    net = load_network(config_path)
    scenarios = args.scenarios or list(net.scenarios)
    unknown = [s for s in scenarios if s not in net.scenarios]
    if unknown:
        raise UsageError(f"--scenarios: unknown {', '.join(unknown)} (the config has {', '.join(net.scenarios)})")
    bad = [s for s in args.strategies if s not in STRATEGIES]
    if bad:
        raise UsageError(f"--strategies: unknown {', '.join(bad)} (one of {', '.join(STRATEGIES)})")
    if args.fine_steps is not None and not args.mode.startswith("mpc"):
        raise UsageError("--fine-steps: only for the rolling horizon (--mode mpc or mpc-lp): an open-loop plan "
                         "executes every stage")
    horizon = args.horizon or DEFAULT_HORIZON
    plan_steps = ProblemSettings(horizon=horizon, fine_steps=args.fine_steps, coarse_step=args.coarse_step).plan_steps
    if args.mode.startswith("mpc") and args.control_period > plan_steps:
        raise UsageError(f"--control-period: {args.control_period} steps, more than the LP's {plan_steps} one-step "
                         "stages (--fine-steps): a held plan executes only one-step stages")
    return config_path, net, scenarios


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config_path, net, scenarios = _resolve(args)
    except (ConfigError, UsageError) as err:
        print(f"mfd-experiment: {err}", file=sys.stderr)
        return 2
    seed_everything(args.seed)
    horizon = args.horizon if args.horizon is not None else (DEFAULT_HORIZON if args.mode.startswith("mpc") else None)
    specs = [
        RunSpec(sc, st, args.mode, horizon, args.control_period, args.solver, args.time_limit, args.max_steps,
                args.seed, args.execution, args.fine_steps, args.coarse_step, args.warm_iterations)
        for sc in scenarios
        for st in args.strategies
    ]
    jobs = args.jobs or min(usable_cpus(), len(specs))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    config_text = config_path.read_text()
    (out / CONFIG_COPY).write_text(config_text)
    started = datetime.now(timezone.utc)
    info = {
        "command": command_line(argv),
        "argv": list(sys.argv[1:] if argv is None else argv),
        "options": {
            "config": str(config_path),
            "scenarios": scenarios,
            "strategies": args.strategies,
            "mode": args.mode,
            "horizon": horizon,
            "control_period": args.control_period,
            "execution": args.execution,
            "fine_steps": args.fine_steps,
            "coarse_step": args.coarse_step,
            "solver": args.solver,
            "time_limit_s": args.time_limit,
            "warm_iteration_limit": args.warm_iterations,
            "jobs": jobs,
            "seed": args.seed,
            "max_steps": args.max_steps,
        },
        "seed": args.seed,
        "config": {"source": str(config_path), "copy": CONFIG_COPY, "sha256": sha256_text(config_text),
                   "network": net.name},
        "git": git_revision(),
        "versions": package_versions(),
        "machine": machine_info(),
        "runs": [s.key for s in specs],
        "started_utc": started.isoformat(timespec="seconds"),
        "finished_utc": None,
        "wall_time_s": None,
    }
    write_json(out / "run_info.json", info)

    def save(o):
        if o.trajectory is not None:
            save_trajectory(trajectory_path(out, o.spec.scenario, o.spec.strategy), o.trajectory)

    t0 = time.perf_counter()
    outputs = run_all(net, specs, jobs=jobs, progress=not args.no_progress, on_done=save)
    rows = [o.row for o in outputs]
    write_metrics(out, rows)
    if not args.no_figures:
        runs = {(o.spec.scenario, o.spec.strategy): o.trajectory for o in outputs}
        figs.all_figures(out, net, rows, runs, scenarios, args.strategies)
    failed = [o for o in outputs if o.error]
    info["finished_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    info["wall_time_s"] = time.perf_counter() - t0
    info["failed_runs"] = {o.spec.key: o.error for o in failed}
    write_json(out / "run_info.json", info)
    for o in failed:
        print(f"mfd-experiment: {o.spec.label} failed: {o.error}\n{o.traceback}", file=sys.stderr)
    if not args.no_progress:
        print(markdown_table(rows))
        print(f"\nwrote {out}/metrics.csv, metrics.json, metrics.md, run_info.json, runs/*.npz"
              + ("" if args.no_figures else ", *.png"))
    return 1 if failed else 0


# -- mfd-report ---------------------------------------------------------------------


def recompute_rows(out: Path) -> list[dict]:
    """The metrics table recomputed from the trajectories saved in `out`."""
    out = Path(out)
    keys = None
    info_path = out / "run_info.json"
    if info_path.is_file():
        import json

        keys = json.loads(info_path.read_text()).get("runs")
    paths = [out / "runs" / f"{k}.npz" for k in keys] if keys else sorted((out / "runs").glob("*.npz"))
    return [row_from_trajectory(load_trajectory(p)) for p in paths if p.is_file()]


def compare_rows(table: list[dict], recomputed: list[dict], rtol: float = 1e-9, atol: float = 1e-9) -> list[str]:
    """Differences between the table and the recomputed rows in the model and
    solver-time columns (wall-clock columns excepted)."""
    problems = []
    rec = {(r["scenario"], r["strategy"]): r for r in recomputed}
    for r in table:
        if r.get("error"):
            continue
        k = (r["scenario"], r["strategy"])
        if k not in rec:
            problems.append(f"{k}: no saved trajectory")
            continue
        for c in MODEL_COLUMNS + ["solve_time_median_s", "solve_time_p99_s", "solve_time_max_s", "solve_time_total_s"]:
            a, b = r[c], rec[k][c]
            if isinstance(a, bool) or isinstance(b, bool) or isinstance(a, int) and isinstance(b, int):
                same = a == b
            elif math.isnan(float(a)) or math.isnan(float(b)):  # a run that never ran on a plan
                same = math.isnan(float(a)) and math.isnan(float(b))
            else:
                same = math.isclose(float(a), float(b), rel_tol=rtol, abs_tol=atol)
            if not same:
                problems.append(f"{k}: {c}: table {a!r}, recomputed {b!r}")
    return problems


def report_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="mfd-report",
        description="Recompute the metrics table of an mfd-experiment output from its saved trajectories.",
    )
    ap.add_argument("dir", help="the --out directory of mfd-experiment")
    ap.add_argument("--check", action="store_true", help="compare with DIR/metrics.csv; exit 1 on a difference")
    ap.add_argument("--figures", action="store_true", help="redraw the figures in DIR from the trajectories")
    args = ap.parse_args(argv)
    out = Path(args.dir)
    rows = recompute_rows(out)
    if not rows:
        print(f"mfd-report: no trajectories in {out}/runs", file=sys.stderr)
        return 2
    print(markdown_table(rows))
    status = 0
    if args.check:
        problems = compare_rows(read_metrics_csv(out / "metrics.csv"), rows)
        for p in problems:
            print(f"mismatch: {p}", file=sys.stderr)
        verdict = f"{len(problems)} mismatches" if problems else "OK, metrics.csv equals the recomputed metrics"
        print(f"check: {verdict}")
        status = 1 if problems else 0
    if args.figures:
        try:
            net = load_network(out / CONFIG_COPY)
        except ConfigError as err:
            print(f"mfd-report: {err}", file=sys.stderr)
            return 2
        runs = {(r["scenario"], r["strategy"]): load_trajectory(trajectory_path(out, r["scenario"], r["strategy"]))
                for r in rows}
        scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
        strategies = list(dict.fromkeys(r["strategy"] for r in rows))
        figs.all_figures(out, net, rows, runs, scenarios, strategies)
        print(f"figures redrawn in {out}")
    return status


if __name__ == "__main__":
    sys.exit(main())
