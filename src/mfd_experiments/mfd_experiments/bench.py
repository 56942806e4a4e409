"""`mfd-bench`: time the rolling-horizon solve, route by route, and its scaling.

Every case runs in a child process of its own (so its peak memory can be read
and a solve that runs away can be stopped at a wall-clock limit) on states
taken from the plant under the default command (a loaded network, heavy
demand), or, for the closed-loop cases, as the coordinator meets them on
the plant.  Printed as a table and written as CSV.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import platform
import queue
import resource
import sys
import time
from pathlib import Path

import numpy as np

from mfd_coordinator.lp.settings import DEFAULT_HORIZON
from mfd_coordinator.lp.solvers import SolverSettings

# A single solve of a far-from-warm state may take longer than the coordinator's
# real-time limit: the route and scaling cases measure the solver, not the loop.
SINGLE_SOLVE_LIMIT_S = 120.0


def _states(net, scenario, first: int, count: int):
    from mfd_sim.plant import run_plant

    _, _, plant = run_plant(net, scenario, max_steps=first)
    states = [plant.state.copy()]
    for _ in range(count - 1):
        plant.step()
        states.append(plant.state.copy())
    return states


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _case(q, grid, horizon, route, reps, naive, time_limit, first_step):
    """Child process: build once, solve `reps` + 1 consecutive states.

    Reports as it goes (sizes after the build, then one row per solve), so a
    case stopped at the wall-clock limit still shows its size and the solves
    it finished.
    """
    try:
        from mfd_coordinator.lp.inputs import lp_parameters
        from mfd_coordinator.lp.plan import PlannedCommands
        from mfd_coordinator.lp.problem import build_problem
        from mfd_coordinator.lp.settings import ProblemSettings
        from mfd_coordinator.lp.solvers import LPSolver, SolverSettings
        from mfd_model.demand import demand_series
        from mfd_model.network import grid_network_dict, load_network, network_from_dict

        net = load_network() if grid == (4, 4) else network_from_dict(grid_network_dict(*grid))
        sc = net.scenario("heavy")
        states = _states(net, sc, first_step, reps + 1)
        settings = ProblemSettings(horizon=horizon)
        solver_settings = SolverSettings(route=route, time_limit_s=time_limit)
        t = time.perf_counter()
        cpb = build_problem(net, settings)
        lp = LPSolver(cpb, solver_settings)
        q.put(("sizes", dict(sizes=lp.sizes(), compile_s=time.perf_counter() - t, peak_mb=_peak_mb())))
        for i, st in enumerate(states):
            t0 = time.perf_counter()
            if naive and i > 0:
                cpb = build_problem(net, settings)
                lp = LPSolver(cpb, solver_settings)
            values = lp_parameters(net, cpb.layout, st, demand_series(net, sc, st.step, horizon), horizon)
            res = lp.solve(values)
            t1 = time.perf_counter()
            if res.ok:
                PlannedCommands.from_solution(net, cpb.layout, res.values, values, steps=1)
            t2 = time.perf_counter()
            row = dict(
                status=res.status,
                objective=res.objective,
                setup_s=res.setup_time_s if not naive or i == 0 else (t1 - t0) - res.solve_time_s,
                solve_s=res.solve_time_s,
                command_s=t2 - t1,
                total_s=t2 - t0,
                iterations=res.iterations,
            )
            q.put(("row", dict(row=row, peak_mb=_peak_mb())))
        q.put(("done", {}))
    except Exception as err:  # noqa: BLE001 -- reported in the table
        q.put(("error", dict(error=f"{type(err).__name__}: {err}")))


def _closed_loop_case(q, horizon, period, steps, route, time_limit, config=None):
    """Child process: the coordinator on the plant, as in the main job, timing every solve."""
    try:
        from mfd_coordinator.coordinator import Coordinator, controller, tracking_errors
        from mfd_coordinator.lp.settings import ProblemSettings
        from mfd_coordinator.lp.solvers import SolverSettings
        from mfd_model.network import load_network, packaged_config
        from mfd_model.runner import run
        from mfd_sim.plant import Plant

        net = load_network(packaged_config(config) if config else None)
        sc = net.scenario("heavy")
        t = time.perf_counter()
        coord = Coordinator(net, ProblemSettings(horizon=horizon), SolverSettings(route=route, time_limit_s=time_limit),
                            period)
        q.put(("sizes", dict(sizes=coord.lp.sizes(), compile_s=time.perf_counter() - t, peak_mb=_peak_mb())))
        decide = controller(coord, sc)

        def timed(state):
            t0 = time.perf_counter()
            decision = decide(state)
            t1 = time.perf_counter()
            st = decision.report
            if st.source != "plan":
                row = dict(status=st.solver_status if st.source == "solve" else f"{st.source}: {st.solver_status}",
                           objective=st.objective, setup_s=st.setup_time_s, solve_s=st.solve_time_s,
                           command_s=max(0.0, (t1 - t0) - st.solve_time_s - st.setup_time_s), total_s=t1 - t0,
                           iterations=st.iterations)
                q.put(("row", dict(row=row, peak_mb=_peak_mb())))
            return decision

        def tracked(rec, st):
            q.put(("step", dict(tracking_error=float(tracking_errors(net, [rec], [st])[0]))))

        trace = run(Plant(net, sc), timed, steps, tracked)
        q.put(("metrics", dict(avg_total_min=trace.metrics.avg_total_min, steps=len(trace.records))))
        q.put(("done", {}))
    except Exception as err:  # noqa: BLE001 -- reported in the table
        q.put(("error", dict(error=f"{type(err).__name__}: {err}")))


def _grid_of(config: str) -> tuple[int, int]:
    """(rows, cols) of a packaged network file's grid, for the table; (regions, 1) if it is none."""
    from mfd_experiments.figures import grid_shape
    from mfd_model.network import load_network, packaged_config

    net = load_network(packaged_config(f"{config}.yaml"))
    return grid_shape(net) or (net.n_regions, 1)


def run_case(grid, horizon, route, reps=3, naive=False, time_limit=SINGLE_SOLVE_LIMIT_S, wall_limit=900.0,
             first_step=30):
    """Run one case in a child process; returns what it reported before finishing or the wall limit."""
    return _run_child(_case, (grid, horizon, route, reps, naive, time_limit, first_step), wall_limit)


def run_closed_loop_case(horizon, period, steps, route, time_limit=SolverSettings.time_limit_s, wall_limit=900.0,
                         config=None):
    """The default case in closed loop (heavy, proposed) for `steps` steps, one row per solve."""
    return _run_child(_closed_loop_case, (horizon, period, steps, route, time_limit, config), wall_limit)


def _run_child(target, args, wall_limit):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(q, *args))
    t = time.perf_counter()
    deadline = t + wall_limit
    out = dict(rows=[])
    p.start()
    finished = False
    last_event = time.perf_counter()
    while not finished:
        try:
            kind, msg = q.get(timeout=max(0.01, min(1.0, deadline - time.perf_counter())))
        except queue.Empty:
            if time.perf_counter() >= deadline:
                out["error"] = f"wall limit {wall_limit:.0f} s"
                if "sizes" in out:  # the solve under way when the limit struck
                    out["running_s"] = time.perf_counter() - last_event
                break
            if not p.is_alive() and q.empty():
                out["error"] = f"child exited with code {p.exitcode}"
                break
            continue
        last_event = time.perf_counter()
        if kind == "row":
            out["rows"].append(msg["row"])
            out["peak_mb"] = msg["peak_mb"]
        elif kind == "step":
            out.setdefault("tracking", []).append(msg["tracking_error"])
        elif kind == "metrics":
            out.update(msg)
        elif kind == "sizes":
            out.update(msg)
        elif kind == "error":
            out.update(msg)
            finished = True
        else:
            finished = True
    if p.is_alive():
        p.terminate()
    p.join()
    out["wall_s"] = time.perf_counter() - t
    return out


def _summary(name, grid, horizon, route, out):
    """One table row: medians of the re-solves (every solve after the first).

    A case stopped at the wall limit keeps its sizes and finished solves; a
    solve it did not finish shows as a lower bound, e.g. ``>585``.
    """
    base = dict(case=name, grid=f"{grid[0]}x{grid[1]}", horizon=horizon, route=route)
    rows = out.get("rows", [])
    statuses = sorted({r["status"] for r in rows})
    if "error" in out:
        statuses.append(out["error"])
    row = {**base, "status": ",".join(statuses), **out.get("sizes", {})}
    if "compile_s" in out:
        row["compile_s"] = round(out["compile_s"], 3)
    unfinished = f">{out['running_s']:.0f}" if "running_s" in out else ""
    row["first_solve_s"] = round(rows[0]["solve_s"], 3) if rows else unfinished
    rest = rows[1:]
    if not rest:
        row["solve_s"] = row["total_s"] = unfinished if rows else ""
    else:
        med = lambda k: float(np.median([r[k] for r in rest]))  # noqa: E731
        row.update(
            setup_s=round(med("setup_s"), 4),
            solve_s=round(med("solve_s"), 3),
            command_s=round(med("command_s"), 4),
            total_s=round(med("total_s"), 3),
            iterations=int(med("iterations")),
        )
    solved = [r["objective"] for r in rows if np.isfinite(r["objective"])]  # time-outs have none
    if solved:
        row["objective"] = round(float(np.median(solved)), 4)
    row["re_solves"] = len(rest)
    if rows and "tracking" in out:  # closed loop: the tail of every solve, the run's quality
        every = np.array([r["total_s"] for r in rows])
        for p in (50, 95, 99):
            row[f"p{p}_s"] = round(float(np.percentile(every, p)), 3)
        row["max_s"] = round(float(every.max()), 3)
        errors = np.array(out["tracking"])
        errors = errors[np.isfinite(errors)]
        if errors.size:
            row["tracking_error_mean_veh"] = round(float(errors.mean()), 4)
            row["tracking_error_max_veh"] = round(float(errors.max()), 4)
        if "avg_total_min" in out:
            row["avg_total_min"] = round(out["avg_total_min"], 3)
            row["steps"] = out["steps"]
    if "peak_mb" in out:
        row["peak_mb"] = round(out["peak_mb"], 0)
    return row


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, Python {platform.python_version()}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mfd-bench", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench-results", help="folder for bench.csv")
    ap.add_argument("--horizon", type=int, default=DEFAULT_HORIZON,
                    help=f"horizon of the route comparison (default {DEFAULT_HORIZON}, the coordinator's)")
    ap.add_argument("--routes", default="highs,highs-ipm,clarabel,cvxpy-highs,cvxpy-clarabel")
    ap.add_argument("--reps", type=int, default=3,
                    help="re-solves per case after the first solve, on consecutive MPC states (median reported)")
    ap.add_argument("--time-limit", type=float, default=None,
                    help=f"solver time limit per solve, s (default {SINGLE_SOLVE_LIMIT_S:g} for the route and "
                         f"scaling cases; the coordinator's, {SolverSettings.time_limit_s:g}, in closed loop)")
    ap.add_argument("--wall-limit", type=float, default=900.0, help="wall-clock limit per case, s")
    ap.add_argument("--scaling", default="4x4:20,4x4:40,4x4:60,8x8:20,12x12:20",
                    help="grid:horizon cases for the scaling table (route highs-ipm); '' for none")
    ap.add_argument("--scaling-route", default="highs-ipm")
    ap.add_argument("--no-naive", action="store_true", help="skip the rebuild-every-step route")
    ap.add_argument("--closed-loop", default=f"{DEFAULT_HORIZON}:1:360,40:1:360,grid12x12:{DEFAULT_HORIZON}:1:15",
                    help="[NETWORK:]H:M:steps cases in closed loop (heavy, proposed, from an empty network, "
                         "until every vehicle exited or `steps`; NETWORK a packaged network file without .yaml, "
                         "default manhattan16), each with --closed-loop-routes; '' for none")
    ap.add_argument("--closed-loop-routes", default="highs")
    args = ap.parse_args(argv)

    cases = [("route", (4, 4), args.horizon, r, False) for r in args.routes.split(",") if r]
    if not args.no_naive:
        cases.append(("naive rebuild", (4, 4), args.horizon, "cvxpy-highs", True))
    for item in filter(None, args.scaling.split(",")):
        g, h = item.split(":")
        rows, cols = (int(v) for v in g.split("x"))
        cases.append(("scaling", (rows, cols), int(h), args.scaling_route, False))

    for item in filter(None, args.closed_loop.split(",")):
        *config, h, m, k = item.split(":")
        config = config[0] if config else None
        grid = _grid_of(config) if config else (4, 4)
        for r in filter(None, args.closed_loop_routes.split(",")):
            name = f"closed loop M={m}, {k} steps" + (f", {config}" if config else "")
            cases.append((name, grid, int(h), r, (int(m), int(k), f"{config}.yaml" if config else None)))

    print(f"machine: {machine()}", flush=True)
    table = []
    for name, grid, H, route, extra in cases:
        if name.startswith("closed loop"):
            m, k, config = extra
            limit = args.time_limit or SolverSettings.time_limit_s
            out = run_closed_loop_case(H, m, k, route, limit, args.wall_limit, config)
        else:
            limit = args.time_limit or SINGLE_SOLVE_LIMIT_S
            out = run_case(grid, H, route, args.reps, extra, limit, args.wall_limit)
        row = _summary(name, grid, H, route, out)
        table.append(row)
        print("  " + "  ".join(f"{k}={v}" for k, v in row.items()), flush=True)

    Path(args.out).mkdir(parents=True, exist_ok=True)
    keys = []
    for r in table:
        keys += [k for k in r if k not in keys]
    with open(Path(args.out) / "bench.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(table)
    cols = ["case", "grid", "horizon", "route", "variables", "constraints", "nonzeros", "compile_s",
            "first_solve_s", "setup_s", "solve_s", "command_s", "total_s", "re_solves", "iterations", "objective",
            "peak_mb", "status"]
    loop_cols = ["case", "horizon", "route", "steps", "first_solve_s", "p50_s", "p95_s", "p99_s", "max_s",
                 "avg_total_min", "tracking_error_mean_veh", "tracking_error_max_veh", "status"]
    print()
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in table:
        print("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    loops = [r for r in table if "p50_s" in r]
    if loops:  # closed loop: the solve-time tail over every solve, and how the plant followed the plans
        print()
        print("| " + " | ".join(loop_cols) + " |")
        print("|" + "---|" * len(loop_cols))
        for r in loops:
            print("| " + " | ".join(str(r.get(c, "")) for c in loop_cols) + " |")
    print(f"\nmachine: {machine()}; CSV: {Path(args.out) / 'bench.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
