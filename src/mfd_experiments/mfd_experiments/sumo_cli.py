"""`mfd-sumo`: the coordinator in closed loop on a SUMO microsimulation of the network.

    mfd-sumo [--network PATH] [--scenarios heavy] [--strategies proposed,wdm,none]
             [--calibrate LEVELS] [--calibration-steps K] [--steps K] [coordinator settings: --horizon H
             --control-period M --solver ROUTE --time-limit S ...] [--seed S] [--jobs N]
             [--block B] [--spacing M] [--lanes N] [--speed MPS] [--no-mfd] [--no-figures]
             [--metering gates|signals] [--no-progress] --out DIR

Writes to DIR: `metrics.csv` / `.json` / `.md` with `mfd-experiment`'s columns (mode "sumo"
for the SUMO runs, "mpc" for the same strategies on the MFD plant), `runs/*.npz`,
`run_info.json`, the SUMO scenario of each demand scenario in `sumo/<scenario>/` with a
`sumo-gui`-loadable `uncontrolled.sumocfg`, and the figures (`sumo_travel_times_*.png`,
`sumo_accumulation_*.png`, `sumo_peak_density_*.png`; with `--calibrate`: `calibration/calibrated.yaml`, the network
file the runs then use, and `calibration.png`).  Strategy "none": no coordinator.

Exit status: 0 done, 1 a run failed, 2 bad options or network file.  See docs/sumo.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import yaml

from mfd_coordinator.config import add_arguments, given_settings
from mfd_coordinator.lp.settings import STRATEGIES
from mfd_experiments.cli import (
    UsageError,
    name_list,
    positive_float,
    positive_int,
    saved_outputs,
    strategy_config,
)
from mfd_experiments.executors import process_map, run_all
from mfd_experiments.outputs import (
    CONFIG_COPY,
    code_fingerprint,
    command_line,
    git_revision,
    machine_info,
    markdown_table,
    package_versions,
    save_trajectory,
    sha256_text,
    usable_cpus,
    write_json,
    write_metrics,
)
from mfd_experiments.run import NO_CONTROL, RunSpec, seed_everything
from mfd_experiments.summary import write_summary
from mfd_experiments.sumo_runs import TELEPORT_S, SumoRuns, mfd_runs
from mfd_model.network import ConfigError, load_network, packaged_config
from mfd_model.uncertainty import Uncertainty
from mfd_sim.sumo.metering import METERING

SUMO_STRATEGIES = (*STRATEGIES, NO_CONTROL)
# the options that shape a SUMO run besides its spec and network file (a saved run resumes only with the same)
SUMO_RUN_OPTIONS = ("time_to_teleport", "metering", "block", "spacing", "lanes", "speed")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="mfd-sumo",
        description="Run strategies in closed loop on a SUMO microsimulation of the network (and on the MFD plant "
        "beside it); write metrics, trajectories and figures to --out.",
    )
    ap.add_argument("--network", metavar="PATH", help="network YAML (default: the packaged manhattan16.yaml)")
    ap.add_argument("--scenarios", type=name_list, metavar="LIST", default=["heavy"],
                    help="comma-separated scenario names of the network file (default: heavy)")
    ap.add_argument("--strategies", type=name_list, metavar="LIST", default=["proposed", "wdm", NO_CONTROL],
                    help=f"comma-separated, from {','.join(SUMO_STRATEGIES)} (default: proposed,wdm,none)")
    ap.add_argument("--calibrate", type=_levels, metavar="LEVELS",
                    help="first fit an MFD per region from uncontrolled SUMO runs at these multiples of the first "
                    "scenario's demand, spread over every region (e.g. 1,2,3,4); S:W: S x the demand with each of "
                    "the scenario's origins sending W x what another region sends, which saturates the entries "
                    "(e.g. 4:16); S:W:neighbours: the trips go to the neighbouring regions only, which puts every "
                    "trip on a boundary (e.g. 3:1:neighbours); then run on the fitted network file.  --jobs runs "
                    "the levels side by side")
    ap.add_argument("--calibration-steps", type=positive_int, metavar="K",
                    help="stop every calibration run after K steps (default: when every vehicle has exited, at most "
                    "max_run_min); past capacity a jammed SUMO run costs seconds per step, and the windows after the "
                    "demand ends add little to the fit")
    ap.add_argument("--max-run-min", type=positive_float, metavar="MIN",
                    help="end every run at MIN minutes of simulated time (default: the network file's max_run_min); "
                    "a run that jams past the file's end counts its vehicles still inside only up to there, a lower "
                    "bound of their time, which a longer run measures")
    ap.add_argument("--steps", type=positive_int, metavar="K",
                    help="stop every run after K steps (default: when every vehicle has exited, at most max_run_min)")
    add_arguments(ap, skip=("strategy",))
    ap.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the street network, demand and SUMO")
    ap.add_argument("--seeds", type=positive_int, default=1, metavar="N",
                    help="run every (scenario, strategy) on N seeds (--seed, --seed + 1, ...: each its own "
                    "departures and SUMO run, the same for every strategy); with N > 1 writes the mean, the 95 %% "
                    "interval and the paired difference to no control (summary_sumo/, summary_mpc/) (default 1)")
    ap.add_argument("--time-to-teleport", type=_teleport, default=TELEPORT_S, metavar="S",
                    help="SUMO's --time-to-teleport: a vehicle stuck this long in a jam is moved on (counted in the "
                    f"table's teleports); -1: never (default {TELEPORT_S:g}; SUMO's own 300 hides congestion)")
    ap.add_argument("--jobs", type=positive_int, metavar="N",
                    help="SUMO runs at a time, one process each (default: usable cores, at most the runs)")
    ap.add_argument("--block", type=positive_int, default=3, metavar="B", help="intersections per region side (3)")
    ap.add_argument("--spacing", type=positive_float, default=300.0, metavar="M", help="street length, m (300)")
    ap.add_argument("--lanes", type=positive_int, default=2, metavar="N", help="lanes per direction (2)")
    ap.add_argument("--speed", type=positive_float, default=13.89, metavar="MPS", help="speed limit, m/s (13.89)")
    ap.add_argument("--metering", choices=METERING, default="gates",
                    help="perimeter metering in SUMO: gates (a vehicle stopped at the end of a boundary street when "
                    "the step's budget is used) or signals (the boundary streets' greens shortened to the budget) "
                    "(default gates; docs/sumo.md)")
    ap.add_argument("--no-mfd", action="store_true", help="skip the same runs on the MFD plant")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument("--no-progress", action="store_true",
                    help="no progress bars (drawn only when stderr is a terminal; a line per finished run either way)")
    ap.add_argument("--out", required=True, metavar="DIR", help="output directory (created; files in it replaced)")
    return ap


def _teleport(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number of seconds, or -1, expected, got {text!r}") from None
    if not (value > 0 or value == -1):
        raise argparse.ArgumentTypeError(f"must be > 0, or -1 (never), got {text!r}")
    return value


def _levels(text: str) -> list:
    """Demand multiples S (spread evenly), S:W pairs (origins weighted W) and S:W:P (trips by pattern P)."""
    from mfd_model.network import ConfigError
    from mfd_sim.sumo.calibration import check_pattern  # imports SUMO, which --help does not need

    items = []
    for x in (x.strip() for x in text.split(",")):
        if not x:
            continue
        fields = x.split(":")
        pattern = fields.pop() if len(fields) == 3 else None
        try:
            numbers = [float(v) for v in fields]
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number or an S:W pair in {x!r} of {text!r}") from None
        if len(numbers) > 2 or not all(v > 0 for v in numbers):
            raise argparse.ArgumentTypeError(f"need positive demand multiples S, S:W pairs or S:W:P, got {x!r}")
        if pattern is not None:
            try:
                check_pattern(pattern)
            except ConfigError as err:
                raise argparse.ArgumentTypeError(f"{x!r}: {err}") from None
        items.append(numbers[0] if len(numbers) == 1 else (*numbers, pattern) if pattern else tuple(numbers))
    if not items:
        raise argparse.ArgumentTypeError(f"need at least one level, got {text!r}")
    return items


def with_run_length(net, max_run_min: float | None):
    """`net` whose runs end at `max_run_min` (None: the file's own)."""
    return net if max_run_min is None else dataclasses.replace(net, max_run_min=float(max_run_min))


def config_text(text: str, max_run_min: float | None) -> str:
    """The network file's text as the runs used it: with `--max-run-min`, its `max_run_min` replaced."""
    if max_run_min is None:
        return text
    lines = text.splitlines(keepends=True)
    at = [i for i, line in enumerate(lines) if line.startswith("max_run_min:")]
    if len(at) != 1:  # the keyword is not on one top-level line of its own: rewrite the data, without comments
        data = yaml.safe_load(text)
        data["max_run_min"] = float(max_run_min)
        return f"# --max-run-min {max_run_min:g}\n" + yaml.safe_dump(data, sort_keys=False)
    lines[at[0]] = f"max_run_min: {max_run_min:g}  # --max-run-min\n"
    return "".join(lines)


def checked_options(args: argparse.Namespace):
    """The network file, its network, each strategy's coordinator settings and the street layout of `args`,
    before anything runs; ConfigError or UsageError names what is wrong."""
    from mfd_sim.sumo.scenario import GridLayout, grid_shape

    source = Path(args.network) if args.network else packaged_config()
    net = with_run_length(load_network(source), args.max_run_min)
    grid_shape(net)
    bad = [s for s in args.strategies if s not in SUMO_STRATEGIES]
    if bad:
        raise UsageError(f"--strategies: unknown {', '.join(bad)} (one of {', '.join(SUMO_STRATEGIES)})")
    unknown = [s for s in args.scenarios if s not in net.scenarios]
    if unknown:
        raise UsageError(f"--scenarios: unknown {', '.join(unknown)} (the file has {', '.join(net.scenarios)})")
    configs = {st: strategy_config(net, st, True, given_settings(args), args.steps) for st in args.strategies}
    layout = GridLayout(block=args.block, spacing_m=args.spacing, lanes=args.lanes, speed_mps=args.speed)
    return source, net, configs, layout


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mfd_sim.sumo.calibration import calibrate, calibrated_network_dict, calibration_figure, write_network_yaml
    from mfd_sim.sumo.scenario import build_scenario, write_gui_config

    try:
        source, net, configs, layout = checked_options(args)
    except (ConfigError, UsageError) as err:
        print(f"mfd-sumo: {err}", file=sys.stderr)
        return 2
    seed_everything(args.seed)
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    info = {
        "command": command_line("mfd-sumo", argv),
        "options": {k: v for k, v in vars(args).items() if not k.startswith("config_")},
        "coordinator": {st: None if c is None else c.as_dict() for st, c in configs.items()},
        "network_source": str(source),
        "git": git_revision(),
        "versions": package_versions(),
        "machine": machine_info(),
        "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    write_json(out / "run_info.json", info)

    if args.calibrate:
        print(f"mfd-sumo: calibrating at {args.calibrate} x {args.scenarios[0]} demand", file=sys.stderr)
        with process_map(args.jobs or min(usable_cpus(), len(args.calibrate))) as level_map:
            cal = calibrate(net, args.scenarios[0], out / "calibration", args.calibrate, layout, args.seed,
                            max_steps=args.calibration_steps, map_jobs=level_map,
                            progress=lambda r: print(f"  level {r.level.label}: {r.steps} steps, {r.wall_s:.0f} s"
                                                     f"{f' ({r.cut})' if r.cut else ''}", file=sys.stderr))
        info["calibration"] = {"levels": args.calibrate, "max_steps": args.calibration_steps, "notes": cal.notes,
                               "wall_s": [r.wall_s for r in cal.levels], "steps": [r.steps for r in cal.levels],
                               "cut": [r.cut for r in cal.levels]}
        if not args.no_figures:
            calibration_figure(out / "calibration.png", cal)
        try:
            data = calibrated_network_dict(yaml.safe_load(source.read_text()), cal)
        except ConfigError as err:
            write_json(out / "run_info.json", info)
            print(f"mfd-sumo: the fitted MFDs make no valid network file: {err}", file=sys.stderr)
            return 1
        source = write_network_yaml(out / "calibration" / "calibrated.yaml", data, cal)
        net = with_run_length(load_network(source), args.max_run_min)
    (out / CONFIG_COPY).write_text(config_text(source.read_text(), args.max_run_min))

    scenarios, seen = {}, {}
    seeds = [args.seed + k for k in range(args.seeds)]
    for sc in args.scenarios:
        for seed in seeds:
            # each seed its own departures, streets of departure and arrival, and SUMO run: paired by seed
            where = out / "sumo" / sc if args.seeds == 1 else out / "sumo" / sc / f"seed{seed}"
            scenarios[sc, seed] = build_scenario(net, sc, where, layout, seed=seed)
            write_gui_config(scenarios[sc, seed])
        unc = Uncertainty.of_scenario(net.scenario(sc))
        if unc.plant_sources():
            print(f"mfd-sumo: scenario {sc}: the network file's {', '.join(unc.plant_sources())} not applied "
                  "(SUMO is the plant, and the MFD plant beside it stays the model)", file=sys.stderr)
        seen[sc] = unc.observation_only()
    info["options"]["uncertainty"] = {sc: u.as_dict() for sc, u in seen.items() if u.active}
    write_json(out / "run_info.json", info)
    specs = [RunSpec(sc, configs[st], "sumo", args.steps, seed, None if args.seeds == 1 else k, seen[sc])
             for sc in args.scenarios for k, seed in enumerate(seeds) for st in args.strategies]
    jobs = args.jobs or min(usable_cpus(), len(specs))
    progress = not args.no_progress
    # a run saved with the same spec, network file (as run), SUMO options and code is not run again
    fingerprint = sha256_text(config_text(source.read_text(), args.max_run_min) + code_fingerprint()
                              + json.dumps({k: getattr(args, k) for k in SUMO_RUN_OPTIONS}, sort_keys=True))[:16]

    def path_of(spec):
        return out / "runs" / f"{spec.mode}__{spec.key}.npz"

    def save(o):  # as each run ends: a sweep stopped part way keeps what it ran
        if o.trajectory is not None:
            save_trajectory(path_of(o.spec), {**o.trajectory, "fingerprint": fingerprint})

    def run_or_resume(what, specs, execute):
        saved = saved_outputs(out, specs, fingerprint, path_of)
        todo = [s for s in specs if s.key not in saved]
        print(f"mfd-sumo: {len(todo)} {what}, {jobs} at a time"
              + (f" ({len(saved)} of {len(specs)} already in {out}, not run again)" if saved else ""), file=sys.stderr)
        ran = run_all(net, todo, jobs=jobs, progress=progress, on_done=save, execute=execute) if todo else []
        by_key = {**saved, **{o.spec.key: o for o in ran}}
        return [by_key[s.key] for s in specs]

    outputs = run_or_resume("SUMO run(s)", specs, SumoRuns(scenarios, args.time_to_teleport, args.metering))
    mfd = []
    if not args.no_mfd:
        mfd_specs = [dataclasses.replace(s, mode="mpc") for s in specs]
        mfd = run_or_resume("run(s) on the MFD plant", mfd_specs, mfd_runs)
    rows = [o.row for o in outputs + mfd]
    write_metrics(out, rows)
    tables = tables_text(rows, seeds if args.seeds > 1 else None)
    if args.seeds > 1:
        tables += "\n" + seeds_text(out, rows, args.strategies)
    (out / "metrics.md").write_text(tables)
    if not args.no_figures:
        from mfd_experiments.sumo_figures import accumulation_figure, peak_density_figure, travel_times_figure

        for sc in args.scenarios:  # the figures show the first seed
            sumo_runs = {o.spec.strategy: o.trajectory for o in outputs
                         if o.spec.scenario == sc and not o.spec.replication and o.trajectory}
            mfd_trajectories = {o.spec.strategy: o.trajectory for o in mfd
                                if o.spec.scenario == sc and not o.spec.replication and o.trajectory}
            if sumo_runs:
                travel_times_figure(out / f"sumo_travel_times_{sc}.png", sc, sumo_runs)
                accumulation_figure(out / f"sumo_accumulation_{sc}.png", net, sc, sumo_runs, mfd_trajectories)
                peak_density_figure(out / f"sumo_peak_density_{sc}.png", net, sc, sumo_runs)
    failed = [o for o in outputs + mfd if o.error]
    info["finished_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    info["wall_time_s"] = time.perf_counter() - t0
    info["sumo_counts"] = {o.spec.key: o.extra.get("counts", {}) for o in outputs}
    info["failed_runs"] = {o.spec.key: o.error for o in failed}
    write_json(out / "run_info.json", info)
    for o in failed:
        print(f"mfd-sumo: {o.spec.label} failed: {o.error}\n{o.traceback}", file=sys.stderr)
    print(tables)
    return 1 if failed else 0


def tables_text(rows: list[dict], seeds: list[int] | None = None) -> str:
    """The headline table of the SUMO runs (with SUMO's teleports and the longest wait of an EV beside free chargers
    of its station), then of the same strategies on the MFD plant; with `seeds` (the seed of each replication) a
    column says which seed each row ran on, since a sweep's rows are otherwise told apart by their order only."""
    parts = []
    for mode, title in (("sumo", "SUMO"), ("mpc", "MFD plant")):
        sel = [r for r in rows if r.get("mode") == mode]
        if sel:
            table = markdown_table(sel)
            if seeds is not None:
                table = _with_column(table, "seed", [str(seeds[int(r.get("replication") or 0)]) for r in sel], at=1)
            if mode == "sumo":
                table = _with_column(table, "teleports", [str(int(r.get("teleports", 0))) for r in sel])
                table = _with_column(table, "longest EV wait beside free chargers (steps)",
                                     [str(r.get("max_ev_wait_beside_free_chargers_steps", "")) for r in sel])
            parts.append(f"### {title}\n\n{table}\n")
    return "\n".join(parts)


def _with_column(table: str, name: str, values: list[str], at: int | None = None) -> str:
    """`table` with a column `name` of `values`, after its first `at` columns (None: last)."""
    def cells(line):
        return line.strip().strip("|").split("|")

    head, rule, *body = table.splitlines()
    lines = [(cells(head), f" {name} "), (cells(rule), "---"),
             *((cells(line), f" {v} ") for line, v in zip(body, values))]
    where = len(lines[0][0]) if at is None else at
    return "\n".join("|" + "|".join(c[:where] + [new] + c[where:]) + "|" for c, new in lines)


def seeds_text(out: Path, rows: list[dict], strategies: list[str]) -> str:
    """Over the seeds, per plant: mean and 95 % interval per strategy, and each strategy paired against no control.

    Writes `summary_<mode>.csv`, `paired_<mode>.csv` and `summary_<mode>.md` (mode sumo, or mpc for the MFD plant).
    """
    parts = []
    for mode, title in (("sumo", "SUMO"), ("mpc", "MFD plant")):
        sel = [r for r in rows if r.get("mode") == mode]
        if not sel:
            continue
        where = out / f"summary_{mode}"
        where.mkdir(exist_ok=True)
        write_summary(where, sel, reference=NO_CONTROL if NO_CONTROL in strategies else strategies[0])
        parts.append(f"### {title}, over the seeds\n\n{(where / 'summary.md').read_text()}\n")
    return "\n".join(parts)


if __name__ == "__main__":
    sys.exit(main())
