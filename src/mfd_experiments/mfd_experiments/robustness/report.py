"""What a fault run reports, measured against the fault-free run, and the report as text."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

from mfd_model.metrics import summarise
from mfd_model.network import Network
from mfd_model.runner import everyone_exited
from mfd_model.state import StepRecord, trajectory_difference

FAULT_KEYS = ("dropped", "delayed", "kills", "freezes", "failed_solves", "restarts")  # what counts as an injected fault
SOLVER_TOLERANCE_VEH = 1e-6  # HiGHS's primal feasibility tolerance is 1e-7, in vehicles per layer and step
METRIC_KEYS = ("avg_total_min", "avg_travel_min", "avg_waiting_min", "total_time_spent_veh_h", "max_buffer_veh")


@dataclass
class RunReport:
    scenario: str
    seed: int | None
    faults: dict  # kind -> count
    steps: int = 0
    completed: bool = False  # the run reached its end (every vehicle exited, or max_run_min)
    all_exited: bool = False
    vehicles_lost: float = float("nan")  # largest conservation gap over the steps, vehicles
    conservation_max_rel_error: float = float("nan")
    steps_consecutive: bool = False  # the records cover steps 0..n-1, each once
    crashes: list = field(default_factory=list)
    # fresh / held / default (ROS) or solve / plan / fallback-plan / default
    sources: dict = field(default_factory=dict)
    fallback_as_documented: bool = False
    fallback_detail: str = ""
    per_step: list = field(default_factory=list)  # [step, source, valid_from_step of the applied command or None]
    trajectory_equals_fault_free: bool = False  # every step record equals the fault-free run's (to 1e-9)
    # ... to the LP's own tolerance: a coordinator whose warm start came by other states (a standby that skipped
    # a state superseded while it solved) may stop at another optimal vertex, equal to the solver's tolerances
    trajectory_within_solver_tolerance: bool = False
    trajectory_difference: str = ""  # where it first differs from the fault-free run by more than 1e-9
    metrics: dict = field(default_factory=dict)
    degradation_pct: dict = field(default_factory=dict)
    wall_time_s: float = 0.0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def conservation_gap(records: list[StepRecord]) -> float:
    """Largest |requested - (present + exited)| over the steps, in vehicles, from the step records."""
    requested = exited = 0.0
    worst = 0.0
    for r in records:
        requested += r.demand
        exited += r.exited
        present = r.in_network + r.in_buffers + r.in_queues + r.on_chargers
        worst = max(worst, abs(requested - present - exited))
    return worst


def pct(value: float, ref: float) -> float:
    return 0.0 if value == ref else (100.0 * (value - ref) / ref if ref else float("inf"))


def finish_report(rep: RunReport, net: Network, records: list[StepRecord], baseline, t0: float) -> RunReport:
    """Fill in what every run reports from its records, against `baseline` (the fault-free closed loop)."""
    m = summarise(net, records)
    rep.steps = len(records)
    rep.metrics = m.as_dict()
    rep.vehicles_lost = conservation_gap(records)
    rep.conservation_max_rel_error = m.conservation_max_rel_error
    rep.steps_consecutive = [r.step for r in records] == list(range(len(records)))
    rep.trajectory_difference = trajectory_difference(records, baseline.records) or ""
    rep.trajectory_equals_fault_free = not rep.trajectory_difference
    rep.trajectory_within_solver_tolerance = (
        trajectory_difference(records, baseline.records, SOLVER_TOLERANCE_VEH) is None)
    rep.all_exited = bool(records) and everyone_exited(m.vehicles_requested - m.vehicles_exited, m.vehicles_requested)
    bm = baseline.metrics.as_dict()
    rep.degradation_pct = {k: pct(rep.metrics[k], bm[k]) for k in METRIC_KEYS}
    rep.degradation_pct["steps"] = pct(rep.steps, bm["steps"])
    rep.wall_time_s = time.monotonic() - t0
    return rep


def faults_text(rep: RunReport) -> str:
    f = {k: v for k, v in rep.faults.items() if k not in ("commands", "delay_steps")}
    return ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in f.items())


def row_text(rep: RunReport) -> str:
    return (f"{rep.scenario:27s} {'' if rep.seed is None else rep.seed!s:>4s}  {faults_text(rep)}: "
            f"{rep.steps} steps, all exited {rep.all_exited}, lost {rep.vehicles_lost:.2g} veh, "
            f"crashes {len(rep.crashes)}, fallback ok {rep.fallback_as_documented}, "
            f"avg total {rep.degradation_pct.get('avg_total_min', float('nan')):+.2f} %, {rep.wall_time_s:.1f} s")


def _lost_text(gap: float) -> str:
    """Vehicles lost: 0 when the conservation gap is float rounding (below 1e-9 veh), else the gap."""
    return "0" if gap < 1e-9 else f"{gap:.3g}"


def markdown(report: dict) -> str:
    """The report as a Markdown table (the one in docs/robustness.md)."""
    lines = [
        "| scenario | seed | faults injected | steps | all exited | vehicles lost | crashes | fallback as documented "
        "| Δ avg total time | Δ total time spent |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in report["runs"]:
        rep = RunReport(**r)
        lines.append(
            f"| {rep.scenario} | {'' if rep.seed is None else rep.seed} | {faults_text(rep) or '–'} | {rep.steps} | "
            f"{'yes' if rep.all_exited else 'NO'} | {_lost_text(rep.vehicles_lost)} | {len(rep.crashes)} | "
            f"{'yes' if rep.fallback_as_documented else 'NO'} | {rep.degradation_pct['avg_total_min']:+.2f} % | "
            f"{rep.degradation_pct['total_time_spent_veh_h']:+.2f} % |")
    nc = report["no_control"]
    nc_served = everyone_exited(nc["vehicles_requested"] - nc["vehicles_exited"], nc["vehicles_requested"])
    lines.append(f"| *no control (default command every step)* | | | {nc['steps']} | "
                 f"{'yes' if nc_served else 'NO'}"
                 f" | | | | {nc['degradation_pct']['avg_total_min']:+.2f} % | "
                 f"{nc['degradation_pct']['total_time_spent_veh_h']:+.2f} % |")
    return "\n".join(lines)
