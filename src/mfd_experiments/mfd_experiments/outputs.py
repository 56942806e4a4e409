"""What an experiment writes: trajectories (npz), the metrics table, run_info.json.

IndexMap of an output directory::

    DIR/metrics.csv, metrics.json, metrics.md   one row per (scenario, strategy[, replication])
    DIR/summary.csv, summary.md, paired.csv     with --replications: statistics over them (summary.py)
    DIR/run_info.json                           command, options, seed, git, versions, machine
    DIR/config.yaml                             the network file the runs used (verbatim copy)
    DIR/runs/<scenario>__<strategy>[__r<k>].npz per-step trajectory of every run (replication k)
    DIR/*.png                                   figures (see figures.py)

`metrics_from_trajectory` recomputes the model metrics of a row from its saved
trajectory alone (independently of `mfd_model.metrics.summarise`, which made the
table); `mfd-report --check` and the tests compare the two.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.metadata
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

from mfd_model.metrics import longest_wait_beside_free_chargers
from mfd_model.runner import everyone_exited

RUNS_DIR = "runs"
CONFIG_COPY = "config.yaml"

# Table columns, in order.  MODEL_COLUMNS are determined by the model and the
# options (identical for the same config and seed); TIMING_COLUMNS are wall
# clock and differ from run to run.
KEY_COLUMNS = ["scenario", "strategy", "replication", "mode", "horizon", "control_period", "solver"]
MODEL_COLUMNS = [
    "steps",
    "all_exited",
    "vehicles_requested",
    "vehicles_exited",
    "vehicles_remaining",
    "avg_travel_min",
    "avg_waiting_min",
    "avg_buffer_min",
    "avg_queue_min",
    "avg_total_min",
    "avg_charging_min",
    "total_time_spent_veh_h",
    "max_buffer_veh",
    "max_queue_veh",
    "max_density_veh_km",
    "conservation_max_rel_error",
    "max_wait_beside_free_chargers_steps",
    "tracking_error_mean_veh",
    "tracking_error_max_veh",
    "solves",
    "solver_failures",
]
TIMING_COLUMNS = [
    "solve_time_median_s",
    "solve_time_p99_s",
    "solve_time_max_s",
    "solve_time_total_s",
    # solves that took longer than the node's deadline (`SolverSettings.time_limit_s`), as
    # measured: an offline run lets them finish (docs/experiments.md, Reproducibility)
    "solves_over_deadline",
    # the long-horizon guide's solves (`--guide-period`), beside the fine solves above: 0
    # without a guide, NaN in a trajectory saved before they were recorded
    "guide_time_max_s",
    "guide_time_total_s",
    "build_time_s",
    "wall_time_s",
]
COLUMNS = KEY_COLUMNS + MODEL_COLUMNS + TIMING_COLUMNS + ["error"]
# what only a microscopic plant can count, from its run's counts (`sumo_counts` of a trajectory):
# vehicles SUMO teleported out of jams, and the longest wait of one EV beside free chargers of its own
# station (the station's count above can join different EVs' waits); empty in the MFD plant's rows
PLANT_COLUMNS = ["teleports", "max_ev_wait_beside_free_chargers_steps"]

# an integer column a trajectory saved before it existed cannot give (0 would claim "never")
NOT_RECORDED = -1
_INT_COLUMNS = {"replication", "horizon", "control_period", "steps", "solves", "solver_failures",
                "solves_over_deadline", "max_wait_beside_free_chargers_steps", *PLANT_COLUMNS}
_BOOL_COLUMNS = {"all_exited"}
_STR_COLUMNS = {"scenario", "strategy", "mode", "solver", "error"}

# Per-step arrays of a trajectory file (shape (steps,) unless noted).
TRAJECTORY_KEYS = (
    "step",  # step index k (the record describes what happened during step k)
    "time_min",  # end of the step, minutes since the start
    "density",  # (steps, R) veh/km after the step
    "queue",  # (steps, R) EVs queued at each station
    "charging",  # (steps, R) EVs on chargers
    "chargers",  # (R,) each station's chargers
    "in_network",
    "in_buffers",
    "in_queues",
    "on_chargers",
    "demand",  # vehicles that requested entry during the step
    "admitted",
    "exited",
    "conservation_rel_error",
    "metered",  # vehicles the command held in their regions (sending flow not sent)
    "tracking_error_veh",  # max over regions of |vehicles after the step - the plan's prediction|; NaN: no plan
    "solved",  # bool: the coordinator solved an LP for this step
    "solve_time_s",  # solver + setup time of that solve (0 where none)
    "guide_time_s",  # solver + setup time of the guide's solve before it (0 where none)
    "source",  # str: solve / plan / fallback-plan / default
    # (steps, R) with --capacity-gain > 0 only: vehicles per step each solve lowered the regions'
    # congested branches by (`mfd_coordinator.capacity`; NaN where no solve)
    "capacity_drop",
    "solver_status",  # str
    "solve_method",  # str: warm simplex / cold simplex / interior point / ... after warm (cold) stall (failure)
)


FAILED_SOURCES = ("fallback-plan", "default")  # a solve that gave no usable plan


def run_key(scenario: str, strategy: str, replication: int | None = None) -> str:
    """A run's name: scenario and strategy, and its replication in a sweep of several."""
    return f"{scenario}__{strategy}" if replication is None else f"{scenario}__{strategy}__r{replication}"


def row_key(row: dict) -> tuple:
    """(scenario, strategy, replication) of a table row."""
    return row["scenario"], row["strategy"], int(row.get("replication") or 0)


def trajectory_path(out: Path, scenario: str, strategy: str, replication: int | None = None) -> Path:
    return Path(out) / RUNS_DIR / f"{run_key(scenario, strategy, replication)}.npz"


def save_trajectory(path: Path, traj: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in traj.items()})
    os.replace(tmp, path)


def load_trajectory(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    for k, v in list(out.items()):
        if v.ndim == 0:  # run metadata saved as 0-d arrays
            out[k] = v.item()
    return out


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if x.size else 0.0


def _p99(x: np.ndarray) -> float:
    return float(np.percentile(x, 99)) if x.size else 0.0


def tracking_columns(errors: np.ndarray) -> dict:
    """Mean and max over the steps that ran on a plan (NaN if none did)."""
    e = np.asarray(errors, dtype=float)
    e = e[np.isfinite(e)]
    return {
        "tracking_error_mean_veh": float(e.mean()) if e.size else float("nan"),
        "tracking_error_max_veh": float(e.max()) if e.size else float("nan"),
    }


def metrics_from_trajectory(traj: dict) -> dict:
    """The model and solver-time columns of a row, from a saved trajectory alone."""
    ts_h = float(traj["sampling_time_s"]) / 3600.0
    demand = np.asarray(traj["demand"], dtype=float)
    requested = float(demand.sum())
    exited = float(np.asarray(traj["exited"], dtype=float).sum())
    per_veh_min = 60.0 * ts_h / requested if requested > 0 else 0.0
    net_, buf, que, chg = (float(np.sum(traj[k])) for k in ("in_network", "in_buffers", "in_queues", "on_chargers"))
    steps = int(demand.size)
    solved = np.asarray(traj["solved"], dtype=bool)
    times = np.asarray(traj["solve_time_s"], dtype=float)[solved]
    source = np.asarray(traj["source"]).astype(str)
    present_end = (
        float(traj["in_network"][-1] + traj["in_buffers"][-1] + traj["in_queues"][-1] + traj["on_chargers"][-1])
        if steps
        else 0.0
    )
    demand_over = steps * float(traj["sampling_time_s"]) / 60.0 >= float(traj["demand_end_min"])
    return {
        "steps": steps,
        "all_exited": bool(demand_over and everyone_exited(present_end, requested)),
        "vehicles_requested": requested,
        "vehicles_exited": exited,
        "vehicles_remaining": present_end,
        "avg_travel_min": net_ * per_veh_min,
        "avg_waiting_min": (buf + que) * per_veh_min,
        "avg_buffer_min": buf * per_veh_min,
        "avg_queue_min": que * per_veh_min,
        "avg_total_min": (net_ + buf + que) * per_veh_min,
        "avg_charging_min": chg * per_veh_min,
        "total_time_spent_veh_h": (net_ + buf + que + chg) * ts_h,
        "max_buffer_veh": float(np.max(traj["in_buffers"], initial=0.0)),
        "max_queue_veh": float(np.max(traj["in_queues"], initial=0.0)),
        "max_density_veh_km": float(np.max(traj["density"], initial=0.0)),
        "conservation_max_rel_error": float(np.max(traj["conservation_rel_error"], initial=0.0)),
        "max_wait_beside_free_chargers_steps": longest_wait_beside_free_chargers(
            traj["queue"], traj["charging"], traj["chargers"]) if "chargers" in traj else NOT_RECORDED,
        **tracking_columns(traj["tracking_error_veh"]),
        "solves": int(solved.sum()),
        "solver_failures": int((solved & np.isin(source, FAILED_SOURCES)).sum()),
        **solve_time_columns(times, float(traj.get("deadline_s", 0.0))),
        **guide_time_columns(traj.get("guide_time_s")),
    }


def guide_time_columns(guide_times) -> dict:
    """The guide's time columns of a row from its per-step solve times [s] (None: not recorded)."""
    if guide_times is None:
        return {"guide_time_max_s": float("nan"), "guide_time_total_s": float("nan")}
    t = np.asarray(guide_times, dtype=float)
    return {"guide_time_max_s": float(t.max(initial=0.0)), "guide_time_total_s": float(t.sum())}


def solve_time_columns(times, deadline_s: float) -> dict:
    """The solve-time columns of a row from the run's solve times [s] and the node's deadline (0: no solves)."""
    t = np.asarray(times, dtype=float)
    return {
        "solve_time_median_s": _median(t),
        "solve_time_p99_s": _p99(t),
        "solve_time_max_s": float(t.max()) if t.size else 0.0,
        "solve_time_total_s": float(t.sum()),
        "solves_over_deadline": int((t > deadline_s).sum()) if deadline_s > 0 else 0,
    }


def conservation_from_trajectory(traj: dict) -> float:
    """Largest relative gap, over the steps, between vehicles requested and
    (present + exited), from the saved totals (an independent check)."""
    req = np.cumsum(traj["demand"])
    present = traj["in_network"] + traj["in_buffers"] + traj["in_queues"] + traj["on_chargers"]
    gap = np.abs(req - present - np.cumsum(traj["exited"]))
    return float(np.max(gap / np.maximum(1.0, req), initial=0.0))


def row_from_trajectory(traj: dict) -> dict:
    """A full table row (keys, model and solver-time columns) from a trajectory file."""
    row = {k: traj[k] for k in ("scenario", "strategy", "mode", "horizon", "control_period", "solver")}
    row["replication"] = int(traj.get("replication", 0))
    row.update(metrics_from_trajectory(traj))
    row["build_time_s"] = float(traj.get("build_time_s", float("nan")))
    row["wall_time_s"] = float(traj.get("wall_time_s", float("nan")))
    row.update(plant_columns(dict(c.split("=", 1) for c in traj.get("sumo_counts", ()))))
    row["error"] = ""
    return row


def plant_columns(counts: dict) -> dict:
    """The `PLANT_COLUMNS` a plant's run counts give (none for a plant that counts none of them)."""
    return {c: int(counts[c]) for c in PLANT_COLUMNS if c in counts}


def table_columns(rows: list[dict]) -> list[str]:
    """`COLUMNS`, with the `PLANT_COLUMNS` before "error" where a row has them: a table of MFD-plant runs
    keeps its columns, and one with SUMO runs says what SUMO counted."""
    extra = [c for c in PLANT_COLUMNS if any(c in r for r in rows)]
    return COLUMNS[:-1] + extra + COLUMNS[-1:]


# -- the table ----------------------------------------------------------------------


def _cell(v):
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else repr(float(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return "" if v is None else str(v)


def _json_value(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (float, np.floating)):
        return None if math.isnan(v) else float(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    return v


def write_metrics(out: Path, rows: list[dict]) -> None:
    out = Path(out)
    columns = table_columns(rows)
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])
    (out / "metrics.json").write_text(
        json.dumps([{c: _json_value(r.get(c)) for c in columns} for r in rows], indent=2) + "\n"
    )
    (out / "metrics.md").write_text(markdown_table(rows) + "\n")


def parse_cell(column: str, text: str):
    if column in _STR_COLUMNS:
        return text
    if text == "":
        return None if column in _INT_COLUMNS or column in _BOOL_COLUMNS else float("nan")
    if column in _BOOL_COLUMNS:
        return text == "true"
    if column in _INT_COLUMNS:
        return int(text)
    return float(text)


def read_metrics_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{c: parse_cell(c, v) for c, v in r.items()} for r in csv.DictReader(f)]


def _fmt(v, nd=1):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.{nd}f}"


def markdown_table(rows: list[dict]) -> str:
    """The headline numbers, rounded, as a Markdown table (for a README)."""
    head = (
        "| scenario | strategy | served / requested [veh] | travel [min] | waiting [min] | total [min] "
        "| charging [min] | TTS [veh·h] | max buffer [veh] | max queue [veh] | solve median / max [s] "
        "| failed solves |"
    )
    lines = [head, "|" + "|".join(["---"] * 12) + "|"]
    for r in rows:
        if r.get("error"):
            reason = r["error"].splitlines()[0][:60]
            lines.append(f"| {r['scenario']} | {r['strategy']} | failed: {reason} |" + " – |" * 9)
            continue
        served = f"{_fmt(r['vehicles_exited'], 0)} / {_fmt(r['vehicles_requested'], 0)}"
        if not r.get("all_exited"):
            served += " (run cut)"
        lines.append(
            f"| {r['scenario']} | {r['strategy']} | {served} | {_fmt(r['avg_travel_min'], 2)} "
            f"| {_fmt(r['avg_waiting_min'], 2)} | **{_fmt(r['avg_total_min'], 2)}** | {_fmt(r['avg_charging_min'], 2)} "
            f"| {_fmt(r['total_time_spent_veh_h'], 1)} | {_fmt(r['max_buffer_veh'], 1)} "
            f"| {_fmt(r['max_queue_veh'], 1)} "
            f"| {_fmt(r['solve_time_median_s'], 3)} / {_fmt(r['solve_time_max_s'], 3)} "
            f"| {r['solver_failures']} / {r['solves']} |"
        )
    return "\n".join(lines)


# -- provenance ---------------------------------------------------------------------

PACKAGES = (
    "mfd_coordinator",
    "mfd_sim",
    "mfd_msgs_py",
    "numpy",
    "scipy",
    "cvxpy",
    "highspy",
    "clarabel",
    "matplotlib",
    "tqdm",
    "pydantic",
    "PyYAML",
)


def package_versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _git(where: Path, *args: str, timeout: float = 10) -> str | None:
    """`git -C where args...`'s output, or None when git is missing or fails (outside a checkout)."""
    try:
        p = subprocess.run(["git", "-C", str(where), *args], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() if p.returncode == 0 else None


def git_revision(where: Path | None = None) -> dict:
    """`git rev-parse HEAD` of the source tree (None outside a git checkout)."""
    where = Path(where or Path(__file__).resolve().parent)
    rev = _git(where, "rev-parse", "HEAD")
    if rev is None:
        return {"revision": None, "dirty": None}
    status = _git(where, "status", "--porcelain", "--untracked-files=no")
    return {"revision": rev, "dirty": bool(status) if status is not None else None}


SOURCE_DIR = "src"  # the checkout's packages: what a run's results depend on besides its options and network file


def code_fingerprint(where: Path | None = None) -> str:
    """What the results depend on besides the options: the committed packages (`src/`) and any uncommitted change.

    A commit that changes only the documentation, the tests or the scripts keeps it, so a sweep resumes
    across it. Outside a git checkout, the installed package versions stand for it.
    """
    where = Path(where or Path(__file__).resolve().parent)
    tree = _git(where, "rev-parse", f"HEAD:{SOURCE_DIR}")
    diff = _git(where, "diff", "HEAD", "--", f":/{SOURCE_DIR}", timeout=30)
    if tree is None or diff is None:
        text = json.dumps(package_versions(), sort_keys=True)
    else:
        text = tree + diff
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "usable_cpus": usable_cpus(),
        "hostname_hash": hashlib.sha256(platform.node().encode()).hexdigest()[:12],
    }


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def write_json(path: Path, data) -> None:
    Path(path).write_text(json.dumps(data, indent=2, default=_json_value) + "\n")


def command_line(prog: str, argv: list[str] | None) -> str:
    import shlex

    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(shlex.quote(a) for a in [prog, *args])
