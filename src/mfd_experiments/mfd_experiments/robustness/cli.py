"""`mfd-robustness`: closed-loop faults on a small network, measured against the fault-free run.

    mfd-robustness [--grid N] [--mean VEH_PER_H] [--horizon H] [--seeds S]
                   [--scenarios LIST] [--out PATH] [--json] [--domain-id D]

Scenarios (docs/robustness.md explains each and the expected fallback):

* ``fault-free``: the ROS lock-step run without faults (it must equal the
  ROS-free closed loop, the reference of every degradation figure);
* ``drop``: 10 % of the commands are lost between coordinator and simulator;
* ``delay``: every command arrives 0 to 3 steps late;
* ``coordinator-kill``: the coordinator *process* is killed (SIGKILL) mid-run
  and a new one is started a few plant steps later;
* ``solver-failure``: the LP fails for several consecutive steps, by a real
  HiGHS time limit, by infeasible data, and by an exception in the solver
  (library only: the fault is not about ROS);
* ``simulator-restart``: the simulator node is destroyed mid-run and a new one
  continues from the last state the old one published.

Every run reports: faults injected, whether it completed (every vehicle
exited), the largest gap in vehicle conservation over all steps, crashes,
where each step's command came from and whether that is the documented
fallback, and the metrics against the fault-free run (relative change, %).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mfd_experiments.robustness.report import markdown
from mfd_experiments.robustness.scenarios import SCENARIOS, run_all

PROG = "mfd-robustness"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description="Closed-loop fault scenarios on a small network "
                                 "(docs/robustness.md); prints the table and writes the figures as JSON.")
    ap.add_argument("--grid", type=int, default=3, help="grid size N: an N x N network (default 3)")
    ap.add_argument("--mean", type=float, default=3300.0,
                    help="mean demand over the 20-minute peak, veh/h (default 3300)")
    ap.add_argument("--horizon", type=int, default=5, help="prediction horizon in steps (default 5)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds of the random drop / delay runs (default 1)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of {','.join(SCENARIOS)}")
    ap.add_argument("--out", default="results/robustness.json",
                    help="JSON file to write (default results/robustness.json)")
    ap.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID (default: one derived from the process id)")
    ap.add_argument("--json", action="store_true", help="print the JSON report instead of the table")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    scenarios = tuple(s.strip() for s in args.scenarios.split(",") if s.strip())
    for name, value, lo in (("--grid", args.grid, 2), ("--horizon", args.horizon, 1), ("--seeds", args.seeds, 1)):
        if value < lo:
            ap.error(f"{name}: must be >= {lo}, got {value}")
    if not args.mean > 0:
        ap.error(f"--mean: must be > 0, got {args.mean}")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        ap.error(f"--domain-id: must be in 0..232, got {args.domain_id}")
    bad = [s for s in scenarios if s not in SCENARIOS]
    if bad or not scenarios:
        ap.error(f"--scenarios: unknown scenario {bad[0] if bad else ''!r} (one of {', '.join(SCENARIOS)})")
    report = run_all(args.grid, args.mean, args.horizon, args.seeds, scenarios, args.domain_id,
                     progress=None if args.json else lambda line: print(line, file=sys.stderr, flush=True))
    report["command"] = [PROG, *(sys.argv[1:] if argv is None else argv)]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        t = report["totals"]
        print(markdown(report))
        print(f"\n{t['runs']} runs, {t['faults_injected']} faults injected, {t['crashes']} crashes, "
              f"largest conservation gap {t['vehicles_lost_max']:.2g} veh, {t['incomplete_runs']} incomplete, "
              f"{t['fallback_not_as_documented']} with an undocumented fallback; {report['wall_time_s']:.0f} s; "
              f"written to {out}")
    t = report["totals"]
    return 0 if t["crashes"] == 0 and t["incomplete_runs"] == 0 and t["fallback_not_as_documented"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
