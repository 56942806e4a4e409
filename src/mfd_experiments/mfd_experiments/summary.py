"""Statistics over replications: mean, spread and 95 % intervals per (scenario, strategy), and paired comparisons.

A sweep with ``--replications N`` runs every (scenario, strategy) N times
with the seeds of replications 0..N-1, the same for every strategy (see
`mfd_sim.world`), so the strategies of one replication met the same
demand and the same MFDs.  `paired_comparisons` uses that: the difference
between a strategy and the reference in each replication, its mean and the
95 % interval of that mean (Student's t, N - 1 degrees of freedom).  "better"
or "worse" is said only where the interval excludes 0.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from scipy import stats

# the metrics summarised, in the order of the tables
SUMMARY_METRICS = ("avg_total_min", "avg_travel_min", "avg_waiting_min", "total_time_spent_veh_h",
                   "vehicles_exited", "max_buffer_veh", "max_density_veh_km")
CONFIDENCE = 0.95


def interval(values) -> dict:
    """n, mean, standard deviation and the half-width of the 95 % interval of the mean (NaN below 2 values)."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = int(x.size)
    mean = float(x.mean()) if n else float("nan")
    std = float(x.std(ddof=1)) if n > 1 else float("nan")
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * std / math.sqrt(n)) if n > 1 else float("nan")
    return {"n": n, "mean": mean, "std": std, "ci95": half}


def _ok(rows):
    return [r for r in rows if not r.get("error")]


def summary_rows(rows: list[dict]) -> list[dict]:
    """One row per (scenario, strategy) and metric: n, mean, std, ci95 (half-width), low, high."""
    out = []
    groups: dict[tuple, list[dict]] = {}
    for r in _ok(rows):
        groups.setdefault((r["scenario"], r["strategy"]), []).append(r)
    for (scenario, strategy), group in groups.items():
        served = [bool(r["all_exited"]) for r in group]
        for metric in SUMMARY_METRICS:
            s = interval(r[metric] for r in group)
            out.append({"scenario": scenario, "strategy": strategy, "metric": metric, **s,
                        "low": s["mean"] - s["ci95"], "high": s["mean"] + s["ci95"],
                        "runs_all_served": sum(served)})
    return out


def paired_comparisons(rows: list[dict], reference: str = "proposed", metric: str = "avg_total_min") -> list[dict]:
    """Per scenario and strategy other than `reference`: the replications' mean of (strategy - reference)."""
    ok = _ok(rows)
    by = {(r["scenario"], r["strategy"], int(r.get("replication") or 0)): r[metric] for r in ok}
    out = []
    for scenario in dict.fromkeys(r["scenario"] for r in ok):
        reps = sorted({k[2] for k in by if k[0] == scenario and k[1] == reference})
        for strategy in dict.fromkeys(r["strategy"] for r in ok if r["scenario"] == scenario):
            if strategy == reference:
                continue
            pairs = [(by[(scenario, strategy, k)], by[(scenario, reference, k)]) for k in reps
                     if (scenario, strategy, k) in by]
            d = interval(a - b for a, b in pairs)
            if d["n"] > 1 and d["mean"] - d["ci95"] > 0:
                verdict = f"{reference} better"
            elif d["n"] > 1 and d["mean"] + d["ci95"] < 0:
                verdict = f"{strategy} better"
            else:
                verdict = "no difference shown"
            out.append({"scenario": scenario, "strategy": strategy, "reference": reference, "metric": metric,
                        "pairs": d["n"], "mean_difference": d["mean"], "ci95": d["ci95"],
                        "low": d["mean"] - d["ci95"], "high": d["mean"] + d["ci95"], "verdict": verdict})
    return out


def _write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        if not rows:
            return
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})


def _num(v, nd=2) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def summary_markdown(summary: list[dict], paired: list[dict]) -> str:
    lines = ["Average total time per vehicle [min] over the replications: mean ± half-width of the 95 % interval "
             "(standard deviation), runs in which every vehicle was served.", "",
             "| scenario | strategy | n | total [min] | travel [min] | waiting [min] | TTS [veh·h] | all served |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    by = {(s["scenario"], s["strategy"], s["metric"]): s for s in summary}

    def cell(key, metric, nd=2):
        s = by[(*key, metric)]
        return f"{_num(s['mean'], nd)} ± {_num(s['ci95'], nd)} ({_num(s['std'], nd)})"

    for key in dict.fromkeys((s["scenario"], s["strategy"]) for s in summary):
        t = by[(*key, "avg_total_min")]
        lines.append(f"| {key[0]} | {key[1]} | {t['n']} | **{cell(key, 'avg_total_min')}** "
                     f"| {cell(key, 'avg_travel_min')} | {cell(key, 'avg_waiting_min')} "
                     f"| {cell(key, 'total_time_spent_veh_h', 1)} | {t['runs_all_served']} / {t['n']} |")
    if paired:
        lines += ["", "Paired differences (strategy − reference, same seeds), average total time [min]:", "",
                  "| scenario | strategy | reference | pairs | mean difference | 95 % interval | verdict |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for p in paired:
            lines.append(f"| {p['scenario']} | {p['strategy']} | {p['reference']} | {p['pairs']} "
                         f"| {_num(p['mean_difference'], 3)} | [{_num(p['low'], 3)}, {_num(p['high'], 3)}] "
                         f"| {p['verdict']} |")
    return "\n".join(lines)


def write_summary(out: Path, rows: list[dict], reference: str = "proposed") -> tuple[list[dict], list[dict]]:
    """summary.csv, paired.csv and summary.md in `out`; returns the two tables."""
    out = Path(out)
    summary = summary_rows(rows)
    strategies = {r["strategy"] for r in rows}
    paired = paired_comparisons(rows, reference) if reference in strategies else []
    _write_csv(out / "summary.csv", summary)
    _write_csv(out / "paired.csv", paired)
    (out / "summary.md").write_text(summary_markdown(summary, paired) + "\n")
    return summary, paired
