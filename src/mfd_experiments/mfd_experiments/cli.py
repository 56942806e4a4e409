"""`mfd-experiment` (run the case study) and `mfd-report` (recompute it from disk).

    mfd-experiment [--config PATH] [--scenarios light,moderate,heavy]
                   [--strategies proposed,wdm,nc,sp] [--mode mpc|open-loop|mpc-lp|open-loop-lp]
                   [--horizon H] [--control-period M] [--solver ROUTE]
                   [--time-limit S] [--jobs N] [--seed S] [--max-steps K]
                   [--replications N] [--demand-noise none|poisson|lognormal] [--demand-cv CV]
                   [--forecast-bias B] [--forecast-cv CV] [--mfd-scale Q,C,J] [--mfd-region-cv CV]
                   [--mfd-scatter-cv CV] [--measurement-cv CV] [--executor local|dask]
                   [--scheduler tcp://HOST:PORT] [--no-progress] [--no-figures] --out DIR

    mfd-report DIR [--check] [--figures]

Exit status: 0 all runs done, 1 a run failed (or --check found a mismatch),
2 bad options or config.  See docs/experiments.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from mfd_coordinator.config import SETTINGS, CoordinatorConfig, add_arguments, given_settings, open_loop_config
from mfd_coordinator.coordinator import OPEN_LOOP_SOLVER
from mfd_coordinator.lp.settings import STRATEGIES
from mfd_experiments import figures as figs
from mfd_experiments.executors import EXECUTORS, run_all
from mfd_experiments.outputs import (
    CONFIG_COPY,
    MODEL_COLUMNS,
    code_fingerprint,
    command_line,
    git_revision,
    load_trajectory,
    machine_info,
    markdown_table,
    package_versions,
    read_metrics_csv,
    row_from_trajectory,
    row_key,
    save_trajectory,
    sha256_text,
    trajectory_path,
    usable_cpus,
    write_json,
    write_metrics,
)
from mfd_experiments.run import MODES, NO_CONTROL, RunOutput, RunSpec, seed_everything
from mfd_experiments.summary import write_summary
from mfd_model.network import ConfigError, load_network, packaged_config
from mfd_model.uncertainty import DEMAND_NOISES, Uncertainty
from mfd_model.uncertainty import SETTINGS as UNCERTAINTY_SETTINGS


class UsageError(ValueError):
    pass


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _float(text: str, low: float, inclusive: bool) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v >= low if inclusive else v > low) or math.isinf(v):
        raise argparse.ArgumentTypeError(f"must be {'>=' if inclusive else '>'} {low:g} and finite, got {text}")
    return v


def positive_float(text: str) -> float:
    return _float(text, 0.0, inclusive=False)


def _cv(text: str) -> float:
    return _float(text, 0.0, inclusive=True)


def _scale(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"three numbers Q,C,J expected, got {text!r}") from None
    if len(values) != 3 or not all(v > 0 and not math.isinf(v) for v in values):
        raise argparse.ArgumentTypeError(f"three factors > 0 (q_c, rho_c, rho_J) expected, got {text!r}")
    return values


def name_list(text: str) -> list[str]:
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
    ap.add_argument("--scenarios", type=name_list, metavar="LIST",
                    help="comma-separated scenario names from the config (default: all, in file order)")
    ap.add_argument("--strategies", type=name_list, metavar="LIST", default=list(STRATEGIES),
                    help=f"comma-separated, from {','.join(STRATEGIES)} (default: all)")
    ap.add_argument("--mode", choices=MODES, default="mpc",
                    help="mpc: rolling horizon (default); open-loop: one solve over the whole run; mpc-lp / "
                    "open-loop-lp: the same on the LP's own model instead of the plant (its own prediction)")
    add_arguments(ap, skip=("strategy",), notes={
        "horizon": "open loop: the run length",
        "control_period": "mpc only",
        "fine_steps": "mpc only",
        "fulfilment": "open loop: hard",
        "solver_route": f"open loop: {OPEN_LOOP_SOLVER.route}",
        "crossover": f"open loop: {OPEN_LOOP_SOLVER.crossover}",
        "time_limit_s": f"open loop: {OPEN_LOOP_SOLVER.time_limit_s:g}",
    })
    ap.add_argument("--jobs", type=positive_int, metavar="N",
                    help="parallel worker processes (default: usable cores, at most the number of runs)")
    ap.add_argument("--seed", type=int, default=0, metavar="S", help="seed for anything random (default: 0)")
    ap.add_argument("--max-steps", type=positive_int, metavar="K",
                    help="stop every run after K steps (default: when every vehicle has exited, at most max_run_min)")
    ap.add_argument("--replications", type=positive_int, default=1, metavar="N",
                    help="run every (scenario, strategy) N times, replication k with the draws of seed (S, k), the "
                    "same for every strategy; writes summary.csv / summary.md / paired.csv and spread.png (default 1)")
    unc = ap.add_argument_group(
        "uncertainty (all off unless the network file's scenario sets them, which these override; "
        "docs/experiments.md, mfd_sim/world.py)")
    unc.add_argument("--demand-noise", choices=DEMAND_NOISES,
                     help="arrivals per step and (o, d, l): Poisson counts around the profile, or the profile times a "
                     "lognormal factor of relative noise --demand-cv (default none)")
    unc.add_argument("--demand-cv", type=_cv, metavar="CV",
                     help="--demand-noise lognormal: its relative noise")
    unc.add_argument("--forecast-bias", type=float, metavar="B",
                     help="the coordinator's forecast is the profile times (1 + B) (default 0)")
    unc.add_argument("--forecast-cv", type=_cv, metavar="CV",
                     help="relative forecast noise one step ahead, growing with the square root of the lead "
                     "(default 0)")
    unc.add_argument("--mfd-scale", type=_scale, metavar="Q,C,J",
                     help="the plant's MFD: q_c, rho_c and rho_J times these factors (default 1,1,1)")
    unc.add_argument("--mfd-region-cv", type=_cv, metavar="CV",
                     help="the plant's q_c per region times a factor of this relative noise, drawn once a run")
    unc.add_argument("--mfd-scatter-cv", type=_cv, metavar="CV",
                     help="each step, each region's MFD outflow scattered around the curve by this relative noise")
    unc.add_argument("--measurement-cv", type=_cv, metavar="CV",
                     help="relative noise on the vehicle counts of the state the coordinator receives")
    ap.add_argument("--executor", choices=EXECUTORS, default="local",
                    help="local: worker processes (--jobs); dask: a Dask cluster, --scheduler's or a LocalCluster "
                    "of --jobs workers started here (default local)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="--executor dask: a running scheduler, e.g. tcp://HOST:8786 (default: a LocalCluster)")
    ap.add_argument("--out", required=True, metavar="DIR",
                    help="output directory (created; runs already saved in it with the same options are not run again)")
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bars (they are drawn only when stderr is a terminal; a line per finished run "
                    "either way)")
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
    given = given_settings(args)
    rolling = args.mode.startswith("mpc")
    for name in ("control_period", "fine_steps", "coarse_step", "execution"):
        if name in given and not rolling:
            raise UsageError(f"{_flag(name)}: only for the rolling horizon (--mode mpc or mpc-lp): an open-loop plan "
                             "is solved once and executes every stage")
    configs = {st: strategy_config(net, st, rolling, given, args.max_steps) for st in args.strategies}
    uncertainty = {sc: _uncertainty(args, net.scenario(sc)) for sc in scenarios}
    if any(u.active for u in uncertainty.values()):
        if args.mode.endswith("-lp"):
            raise UsageError(f"--mode {args.mode}: the LP's own model has no uncertainty (use mpc or open-loop)")
        if args.seed < 0:
            raise UsageError(f"--seed: must be >= 0 with uncertainty (it seeds the draws), got {args.seed}")
    if args.scheduler and args.executor != "dask":
        raise UsageError("--scheduler: only with --executor dask")
    return config_path, net, scenarios, uncertainty, configs


def _flag(name: str) -> str:
    return next(s.option for s in SETTINGS if s.name == name)


def strategy_config(net, strategy: str, rolling: bool, given: dict, max_steps: int | None) -> CoordinatorConfig | None:
    """The strategy's coordinator: the command line's settings over the rolling horizon's or the open loop's.

    None for `NO_CONTROL` (no coordinator).  Raises UsageError naming the flag of a setting that does not fit.
    """
    if strategy == NO_CONTROL:
        return None
    if rolling:  # (a RunSpec makes it offline: `CoordinatorConfig.offline`)
        base = CoordinatorConfig()
    else:  # one solve over the run, with no real time to meet (coordinator.OPEN_LOOP_SOLVER)
        base = open_loop_config(net, strategy, min(net.max_steps, max_steps or net.max_steps))
    try:
        return base.replace(**{**given, "strategy": strategy})
    except ValueError as err:
        field, _, reason = str(err).partition(": ")
        setting = next((s for s in SETTINGS if s.attr == field.rpartition(".")[2]), None)
        raise UsageError(f"{setting.option if setting else field}: {reason}") from None


def _uncertainty(args, scenario) -> Uncertainty:
    """The scenario's sources of uncertainty from the network file, those given on the command line on top."""
    given = {name: getattr(args, name) for name in UNCERTAINTY_SETTINGS if getattr(args, name) is not None}
    try:
        return Uncertainty.of_scenario(scenario, **given)
    except ValueError as err:
        name, _, reason = str(err).partition(": ")
        if name in given:
            raise UsageError(f"--{name.replace('_', '-')}: {reason}") from None
        # the file's settings are valid alone (load_network checks them): the clash is with the command line's
        flags = ", ".join(f"--{k.replace('_', '-')}" for k in given)
        raise UsageError(f"scenarios.{scenario.name}.uncertainty.{name}: {reason} (with {flags})") from None


def saved_outputs(out: Path, specs: list[RunSpec], fingerprint: str, path_of=None) -> dict[str, RunOutput]:
    """The runs of `specs` already saved in `out` with the same spec, network file and code (a sweep resumes).

    `fingerprint`: of the network file's text and the code (`run_fingerprint`); `path_of(spec)`: where
    a spec's trajectory is saved (default `trajectory_path`).
    """
    path_of = path_of or (lambda spec: trajectory_path(out, spec.scenario, spec.strategy, spec.replication))
    found = {}
    for spec in specs:
        path = path_of(spec)
        if not path.is_file():
            continue
        try:
            traj = load_trajectory(path)
        except (OSError, ValueError):  # a file cut short: run it again
            continue
        if traj.get("spec") == spec.as_json() and traj.get("fingerprint") == fingerprint and "row" in traj:
            found[spec.key] = RunOutput(spec, json.loads(traj["row"]), traj)
    return found


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config_path, net, scenarios, uncertainty, configs = _resolve(args)
    except (ConfigError, UsageError) as err:
        print(f"mfd-experiment: {err}", file=sys.stderr)
        return 2
    seed_everything(args.seed)
    reps = [None] if args.replications == 1 else list(range(args.replications))
    specs = [
        RunSpec(sc, configs[st], args.mode, args.max_steps, args.seed, rep, uncertainty[sc])
        for sc in scenarios
        for st in args.strategies
        for rep in reps
    ]
    jobs = args.jobs or min(usable_cpus(), len(specs))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    config_text = config_path.read_text()
    (out / CONFIG_COPY).write_text(config_text)
    started = datetime.now(timezone.utc)
    info = {
        "command": command_line("mfd-experiment", argv),
        "argv": list(sys.argv[1:] if argv is None else argv),
        "options": {
            "config": str(config_path),
            "scenarios": scenarios,
            "strategies": args.strategies,
            "mode": args.mode,
            # every coordinator setting in force, the strategy's own (the rest are the same for all)
            "coordinator": {st: c.as_dict() for st, c in configs.items()},
            "jobs": jobs,
            "seed": args.seed,
            "max_steps": args.max_steps,
            "replications": args.replications,
            "uncertainty": {sc: u.as_dict() for sc, u in uncertainty.items()},  # per scenario
            "executor": args.executor,
            "scheduler": args.scheduler,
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

    fingerprint = sha256_text(config_text + code_fingerprint())[:16]

    def save(o):
        if o.trajectory is not None:
            path = trajectory_path(out, o.spec.scenario, o.spec.strategy, o.spec.replication)
            save_trajectory(path, {**o.trajectory, "fingerprint": fingerprint})

    t0 = time.perf_counter()
    saved = saved_outputs(out, specs, fingerprint)
    todo = [s for s in specs if s.key not in saved]
    if saved:
        print(f"mfd-experiment: {len(saved)} of {len(specs)} runs already in {out}, not run again", file=sys.stderr)
    ran = run_all(net, todo, jobs=jobs, progress=not args.no_progress, on_done=save, executor=args.executor,
                  scheduler=args.scheduler) if todo else []
    by_key = {**saved, **{o.spec.key: o for o in ran}}
    outputs = [by_key[s.key] for s in specs]
    rows = [o.row for o in outputs]
    write_metrics(out, rows)
    if args.replications > 1:
        write_summary(out, rows)
    if not args.no_figures:
        # the figures of single runs show replication 0 of a sweep
        runs = {(o.spec.scenario, o.spec.strategy): o.trajectory for o in outputs if not o.spec.replication}
        first = [r for r in rows if not r.get("replication")]
        figs.all_figures(out, net, first, runs, scenarios, args.strategies)
        if args.replications > 1:
            figs.spread_figure(out / "spread.png", rows, scenarios, args.strategies, net)
    failed = [o for o in outputs if o.error]
    info["finished_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    info["wall_time_s"] = time.perf_counter() - t0
    info["failed_runs"] = {o.spec.key: o.error for o in failed}
    write_json(out / "run_info.json", info)
    for o in failed:
        print(f"mfd-experiment: {o.spec.label} failed: {o.error}\n{o.traceback}", file=sys.stderr)
    print(markdown_table(rows) if args.replications == 1 else (out / "summary.md").read_text())
    print(f"\nwrote {out}/metrics.csv, metrics.json, metrics.md, run_info.json, runs/*.npz"
          + (", summary.csv, summary.md, paired.csv" if args.replications > 1 else "")
          + ("" if args.no_figures else ", *.png"))
    return 1 if failed else 0


# -- mfd-report ---------------------------------------------------------------------


def saved_trajectories(out: Path) -> list[dict]:
    """The trajectories saved in `out`, in the order of its run_info.json (else by file name)."""
    out = Path(out)
    keys = None
    info_path = out / "run_info.json"
    if info_path.is_file():
        keys = json.loads(info_path.read_text()).get("runs")
    paths = [out / "runs" / f"{k}.npz" for k in keys] if keys else sorted((out / "runs").glob("*.npz"))
    return [load_trajectory(p) for p in paths if p.is_file()]


def recompute_rows(out: Path) -> list[dict]:
    """The metrics table recomputed from the trajectories saved in `out`."""
    return [row_from_trajectory(t) for t in saved_trajectories(out)]


def compare_rows(table: list[dict], recomputed: list[dict], rtol: float = 1e-9, atol: float = 1e-9) -> list[str]:
    """Differences between the table and the recomputed rows in the model and
    solver-time columns (wall-clock columns excepted)."""
    problems = []
    rec = {row_key(r): r for r in recomputed}
    for r in table:
        if r.get("error"):
            continue
        k = row_key(r)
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
        runs = {(t["scenario"], t["strategy"]): t for t in saved_trajectories(out) if not t.get("replication", 0)}
        scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
        strategies = list(dict.fromkeys(r["strategy"] for r in rows))
        figs.all_figures(out, net, [r for r in rows if not r.get("replication")], runs, scenarios, strategies)
        if any(r.get("replication") for r in rows):
            figs.spread_figure(out / "spread.png", rows, scenarios, strategies, net)
        print(f"figures redrawn in {out}")
    return status


if __name__ == "__main__":
    sys.exit(main())
