"""mfd-bench: its table and CSV on a small case, and a case stopped at the wall limit."""

import csv

import pytest

from mfd_experiments.bench import _summary, main, run_case

pytestmark = [pytest.mark.slow, pytest.mark.process]  # each case runs in its own process


def test_bench_routes_agree_and_csv_has_every_case(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--horizon", "4", "--routes", "highs,highs-ipm,clarabel",
                 "--reps", "3", "--scaling", "3x3:3", "--no-naive",
                 "--closed-loop", "4:2:7,manhattan16:3:1:2", "--closed-loop-routes", "highs"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "bench.csv")))
    assert [(r["case"], r["grid"], r["horizon"], r["route"]) for r in rows] == [
        ("route", "4x4", "4", "highs"), ("route", "4x4", "4", "highs-ipm"), ("route", "4x4", "4", "clarabel"),
        ("scaling", "3x3", "3", "highs-ipm"), ("closed loop M=2, 7 steps", "4x4", "4", "highs"),
        ("closed loop M=1, 2 steps, manhattan16", "4x4", "3", "highs"),  # a named network file
    ]
    named = rows.pop()
    assert named["status"] == "optimal" and int(named["steps"]) == 2 and int(named["re_solves"]) == 1
    for r in rows:
        assert r["status"] == "optimal", r
        assert int(r["re_solves"]) == 3  # closed loop: solves at steps 0, 2, 4, 6
        assert float(r["solve_s"]) > 0 and int(r["variables"]) > 0 and float(r["peak_mb"]) > 0
    loop = rows[-1]  # closed loop: the solve-time tail over all 4 solves, the run's quality, the tracking
    assert float(loop["p50_s"]) <= float(loop["p95_s"]) <= float(loop["p99_s"]) <= float(loop["max_s"])
    assert int(loop["steps"]) == 7 and float(loop["avg_total_min"]) > 0
    assert 0 <= float(loop["tracking_error_mean_veh"]) <= float(loop["tracking_error_max_veh"])
    objs = [float(r["objective"]) for r in rows[:3]]
    assert max(objs) - min(objs) <= 1e-4 * max(1.0, abs(objs[0]))
    out = capsys.readouterr().out
    assert "| route | 4x4 | 4 | highs |" in out and "machine:" in out
    assert "| closed loop M=2, 7 steps | 4 | highs | 7 |" in out


def test_case_stopped_at_wall_limit_keeps_sizes_and_shows_a_lower_bound():
    # Clarabel needs minutes for the default case at H = 30 (about 250 s); the wall limit stops it
    out = run_case((4, 4), 30, "clarabel", reps=1, wall_limit=20.0)
    row = _summary("route", (4, 4), 30, "clarabel", out)
    assert "wall limit 20 s" in row["status"]
    assert row["variables"] > 40_000 and row["re_solves"] == 0
    assert str(row["first_solve_s"]).startswith(">") and float(row["first_solve_s"][1:]) > 0


def test_summary_takes_the_objective_of_the_solves_that_finished():
    rows = [dict(status=s, objective=o, setup_s=0.1, solve_s=t, command_s=0.0, total_s=t, iterations=1)
            for s, o, t in [("time limit reached", float("nan"), 300.0), ("optimal", 12.5, 250.0)]]
    row = _summary("scaling", (8, 8), 60, "highs-ipm", dict(rows=rows, sizes=dict(variables=1), compile_s=2.0))
    assert row["objective"] == 12.5 and row["first_solve_s"] == 300.0 and row["solve_s"] == 250.0
    assert row["status"] == "optimal,time limit reached" and row["re_solves"] == 1
