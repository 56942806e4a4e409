"""`mfd-sumo`: the coordinator in closed loop on a SUMO microsimulation of the network.

    mfd-sumo [--network PATH] [--scenarios heavy] [--strategies proposed,wdm,none]
             [--calibrate LEVELS] [--calibration-steps K] [--steps K] [coordinator settings: --horizon H
             --control-period M --solver ROUTE --time-limit S ...] [--seed S] [--jobs N]
             [--block B] [--spacing M] [--lanes N] [--speed MPS] [--no-mfd] [--no-figures]
             [--no-progress] --out DIR

Writes to DIR: `metrics.csv` / `.json` / `.md` with `mfd-experiment`'s columns (mode "sumo"
for the SUMO runs, "mpc" for the same strategies on the MFD plant), `runs/*.npz`,
`run_info.json`, the SUMO scenario of each demand scenario in `sumo/<scenario>/` with a
`sumo-gui`-loadable `uncontrolled.sumocfg`, and the figures (`sumo_travel_times_*.png`,
`sumo_accumulation_*.png`; with `--calibrate`: `calibration/calibrated.yaml`, the network
file the runs then use, and `calibration.png`).  Strategy "none": no coordinator.

Exit status: 0 done, 1 a run failed, 2 bad options or network file.  See docs/sumo.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import yaml

from mfd_coordinator.config import add_arguments, given_settings
from mfd_coordinator.lp.settings import STRATEGIES
from mfd_experiments.cli import UsageError, name_list, positive_float, positive_int, strategy_config
from mfd_experiments.executors import run_all
from mfd_experiments.outputs import (
    CONFIG_COPY,
    command_line,
    git_revision,
    machine_info,
    markdown_table,
    package_versions,
    save_trajectory,
    usable_cpus,
    write_json,
    write_metrics,
)
from mfd_experiments.run import NO_CONTROL, RunSpec, seed_everything
from mfd_experiments.sumo_runs import SumoRuns, mfd_runs
from mfd_model.network import ConfigError, load_network, packaged_config
from mfd_model.uncertainty import Uncertainty

SUMO_STRATEGIES = (*STRATEGIES, NO_CONTROL)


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
                    "scenario's demand (e.g. 0.25,0.5,0.75,1), and run on the fitted network file")
    ap.add_argument("--calibration-steps", type=positive_int, metavar="K",
                    help="stop every calibration run after K steps (default: when every vehicle has exited, at most "
                    "max_run_min); past capacity a jammed SUMO run costs seconds per step, and the windows after the "
                    "demand ends add little to the fit")
    ap.add_argument("--steps", type=positive_int, metavar="K",
                    help="stop every run after K steps (default: when every vehicle has exited, at most max_run_min)")
    add_arguments(ap, skip=("strategy",))
    ap.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the street network, demand and SUMO")
    ap.add_argument("--jobs", type=positive_int, metavar="N",
                    help="SUMO runs at a time, one process each (default: usable cores, at most the runs)")
    ap.add_argument("--block", type=positive_int, default=3, metavar="B", help="intersections per region side (3)")
    ap.add_argument("--spacing", type=positive_float, default=300.0, metavar="M", help="street length, m (300)")
    ap.add_argument("--lanes", type=positive_int, default=2, metavar="N", help="lanes per direction (2)")
    ap.add_argument("--speed", type=positive_float, default=13.89, metavar="MPS", help="speed limit, m/s (13.89)")
    ap.add_argument("--no-mfd", action="store_true", help="skip the same runs on the MFD plant")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (runs and steps, on stderr)")
    ap.add_argument("--out", required=True, metavar="DIR", help="output directory (created; files in it replaced)")
    return ap


def _levels(text: str) -> list[float]:
    try:
        levels = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not levels or any(not x > 0 for x in levels):
        raise argparse.ArgumentTypeError(f"need positive demand multiples, got {text!r}")
    return levels


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from mfd_sim.sumo.calibration import calibrate, calibrated_network_dict, calibration_figure, write_network_yaml
    from mfd_sim.sumo.scenario import GridLayout, build_scenario, grid_shape, write_gui_config

    try:
        source = Path(args.network) if args.network else packaged_config()
        net = load_network(source)
        grid_shape(net)
        bad = [s for s in args.strategies if s not in SUMO_STRATEGIES]
        if bad:
            raise UsageError(f"--strategies: unknown {', '.join(bad)} (one of {', '.join(SUMO_STRATEGIES)})")
        unknown = [s for s in args.scenarios if s not in net.scenarios]
        if unknown:
            raise UsageError(f"--scenarios: unknown {', '.join(unknown)} (the file has {', '.join(net.scenarios)})")
        configs = {st: strategy_config(net, st, True, given_settings(args), args.steps) for st in args.strategies}
        layout = GridLayout(block=args.block, spacing_m=args.spacing, lanes=args.lanes, speed_mps=args.speed)
    except (ConfigError, UsageError) as err:
        print(f"mfd-sumo: {err}", file=sys.stderr)
        return 2
    seed_everything(args.seed)
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    info = {
        "command": command_line(argv),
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
        cal = calibrate(net, args.scenarios[0], out / "calibration", args.calibrate, layout, args.seed,
                        max_steps=args.calibration_steps,
                        progress=lambda r: print(f"  level {r.scale:g}: {r.steps} steps, {r.wall_s:.0f} s",
                                                 file=sys.stderr))
        info["calibration"] = {"levels": args.calibrate, "max_steps": args.calibration_steps, "notes": cal.notes,
                               "wall_s": [r.wall_s for r in cal.levels], "steps": [r.steps for r in cal.levels]}
        if not args.no_figures:
            calibration_figure(out / "calibration.png", cal)
        try:
            data = calibrated_network_dict(yaml.safe_load(source.read_text()), cal)
        except ConfigError as err:
            write_json(out / "run_info.json", info)
            print(f"mfd-sumo: the fitted MFDs make no valid network file: {err}", file=sys.stderr)
            return 1
        source = write_network_yaml(out / "calibration" / "calibrated.yaml", data, cal)
        net = load_network(source)
    (out / CONFIG_COPY).write_text(source.read_text())

    scenarios, seen = {}, {}
    for sc in args.scenarios:
        scenarios[sc] = build_scenario(net, sc, out / "sumo" / sc, layout, seed=args.seed)
        write_gui_config(scenarios[sc])
        unc = Uncertainty.of_scenario(net.scenario(sc))
        if unc.plant_sources():
            print(f"mfd-sumo: scenario {sc}: the network file's {', '.join(unc.plant_sources())} not applied "
                  "(SUMO is the plant, and the MFD plant beside it stays the model)", file=sys.stderr)
        seen[sc] = unc.observation_only()
    info["options"]["uncertainty"] = {sc: u.as_dict() for sc, u in seen.items() if u.active}
    write_json(out / "run_info.json", info)
    specs = [RunSpec(sc, configs[st], "sumo", args.steps, args.seed, uncertainty=seen[sc])
             for sc in args.scenarios for st in args.strategies]
    jobs = args.jobs or min(usable_cpus(), len(specs))
    progress = not args.no_progress
    if progress:
        print(f"mfd-sumo: {len(specs)} SUMO run(s), {jobs} at a time", file=sys.stderr)
    outputs = run_all(net, specs, jobs=jobs, progress=progress, execute=SumoRuns(scenarios))
    mfd = []
    if not args.no_mfd:
        if progress:
            print(f"mfd-sumo: the same {len(specs)} run(s) on the MFD plant", file=sys.stderr)
        mfd_specs = [dataclasses.replace(s, mode="mpc") for s in specs]
        mfd = run_all(net, mfd_specs, jobs=jobs, progress=progress, execute=mfd_runs)
    for o in outputs + mfd:
        if o.trajectory is not None:
            save_trajectory(out / "runs" / f"{o.row['mode']}__{o.spec.scenario}__{o.spec.strategy}.npz", o.trajectory)
    rows = [o.row for o in outputs + mfd]
    write_metrics(out, rows)
    tables = tables_text(rows)
    (out / "metrics.md").write_text(tables)
    if not args.no_figures:
        from mfd_experiments.sumo_figures import accumulation_figure, travel_times_figure

        for sc in args.scenarios:
            sumo_runs = {o.spec.strategy: o.trajectory for o in outputs if o.spec.scenario == sc and o.trajectory}
            mfd_trajectories = {o.spec.strategy: o.trajectory for o in mfd if o.spec.scenario == sc and o.trajectory}
            if sumo_runs:
                travel_times_figure(out / f"sumo_travel_times_{sc}.png", sc, sumo_runs)
                accumulation_figure(out / f"sumo_accumulation_{sc}.png", net, sc, sumo_runs, mfd_trajectories)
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


def tables_text(rows: list[dict]) -> str:
    """The headline table of the SUMO runs, then of the same strategies on the MFD plant."""
    parts = []
    for mode, title in (("sumo", "SUMO"), ("mpc", "MFD plant")):
        sel = [r for r in rows if r.get("mode") == mode]
        if sel:
            parts.append(f"### {title}\n\n{markdown_table(sel)}\n")
    return "\n".join(parts)


if __name__ == "__main__":
    sys.exit(main())
