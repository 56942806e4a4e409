"""The case-study command `mfd-experiment` and `mfd-report` on a tiny network.

A 2x2 grid, one origin (1), one destination (4), 15 minutes of demand, short
horizons: every run takes a fraction of a second, so the whole file runs in
seconds while exercising the parallel path, the files, the recomputation of
the metrics from the saved trajectories, the figures and reproducibility.
"""

from __future__ import annotations

import csv
import io
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from mfd_coordinator.config import CoordinatorConfig, from_args
from mfd_experiments import cli, figures, outputs, run
from mfd_experiments.progress import ProgressBoard
from mfd_experiments.run import RunSpec
from mfd_model.network import grid_network_dict, load_network, network_from_dict
from mfd_model.uncertainty import Uncertainty

pytestmark = [pytest.mark.slow, pytest.mark.process]  # whole case studies, in worker processes

SCENARIOS = ["light", "heavy"]
STRATEGIES = ["proposed", "sp"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
REQUIRED_COLUMNS = [
    "scenario", "strategy", "mode", "vehicles_requested", "vehicles_exited", "avg_travel_min",
    "avg_waiting_min", "avg_total_min", "avg_charging_min", "total_time_spent_veh_h", "max_buffer_veh",
    "max_queue_veh", "conservation_max_rel_error", "solve_time_median_s", "solve_time_max_s",
    "horizon", "control_period", "steps",
]
FIGURES = ["times.png", "density.png", "stations.png", "network.png", "vehicles.png", "cumulative.png", "mfd.png"]


def tiny_dict() -> dict:
    d = grid_network_dict(2, 2, origins=[1], destinations=[4])
    d["name"] = "tiny2x2"
    d["sampling_time_s"] = 60
    d["max_run_min"] = 40
    d["region_defaults"].update(chargers=5, queue=3)
    d["groups"] = [
        {"name": "g0", "charging_steps": 0, "share": 0.8},
        {"name": "ev", "charging_steps": 3, "share": 0.2},
    ]
    d["scenarios"] = {
        "light": {"ramp_up_end_min": 5, "plateau_end_min": 10, "end_min": 15, "mean_veh_per_h": 600},
        "heavy": {"ramp_up_end_min": 5, "plateau_end_min": 10, "end_min": 15, "mean_veh_per_h": 1500},
    }
    d["default_scenario"] = "light"
    return d


def write_tiny_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    path.write_text(yaml.safe_dump(tiny_dict(), sort_keys=False))
    return path


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return write_tiny_config(tmp_path_factory)


def argv(config, out, *extra):
    return [
        "--config", str(config), "--scenarios", ",".join(SCENARIOS), "--strategies", ",".join(STRATEGIES),
        "--horizon", "8", "--seed", "7", "--out", str(out), *extra,
    ]


@pytest.fixture(scope="module")
def parallel_run(config, tmp_path_factory):
    """2 scenarios x 2 strategies in 2 worker processes, progress bars on."""
    out = tmp_path_factory.mktemp("exp_parallel")
    assert cli.main(argv(config, out, "--jobs", "2")) == 0
    return out


@pytest.fixture(scope="module")
def serial_run(config, tmp_path_factory):
    """The same experiment again, in the main process."""
    out = tmp_path_factory.mktemp("exp_serial")
    assert cli.main(argv(config, out, "--jobs", "1", "--no-progress")) == 0
    return out


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_output_files_exist(parallel_run):
    for name in ["metrics.csv", "metrics.json", "metrics.md", "run_info.json", "config.yaml", *FIGURES]:
        assert (parallel_run / name).is_file(), name
    for sc in SCENARIOS:
        for st in STRATEGIES:
            assert (parallel_run / "runs" / f"{sc}__{st}.npz").is_file()


def test_metrics_csv_has_one_row_per_run_and_the_columns(parallel_run):
    rows = read_csv(parallel_run / "metrics.csv")
    header = list(rows[0])
    assert all(c in header for c in REQUIRED_COLUMNS), set(REQUIRED_COLUMNS) - set(header)
    assert [(r["scenario"], r["strategy"]) for r in rows] == [(a, b) for a in SCENARIOS for b in STRATEGIES]
    for r in rows:
        assert r["mode"] == "mpc" and r["horizon"] == "8" and r["control_period"] == "1"
        assert r["error"] == ""
        assert r["all_exited"] == "true"  # every tiny run ends well before max_run_min
        assert math.isclose(float(r["vehicles_exited"]), float(r["vehicles_requested"]), rel_tol=1e-6)
        assert float(r["conservation_max_rel_error"]) < 1e-9
        assert math.isclose(
            float(r["avg_total_min"]), float(r["avg_travel_min"]) + float(r["avg_waiting_min"]), rel_tol=1e-12
        )
        assert int(r["solves"]) == int(r["steps"])  # M = 1: a solve every step
    # the json has the same rows and numbers as the csv
    js = json.loads((parallel_run / "metrics.json").read_text())
    assert len(js) == len(rows)
    for a, b in zip(js, rows):
        assert a["scenario"] == b["scenario"] and a["strategy"] == b["strategy"]
        assert a["avg_total_min"] == float(b["avg_total_min"])


def test_requested_vehicles_equal_the_scenario_total(parallel_run):
    net = network_from_dict(tiny_dict())
    for r in read_csv(parallel_run / "metrics.csv"):
        sc = net.scenario(r["scenario"])
        assert math.isclose(float(r["vehicles_requested"]), sc.mean_veh_per_h * sc.end_min / 60.0, rel_tol=1e-9)


def test_metrics_in_the_table_equal_those_recomputed_from_the_saved_trajectories(parallel_run):
    table = outputs.read_metrics_csv(parallel_run / "metrics.csv")
    recomputed = cli.recompute_rows(parallel_run)
    assert len(recomputed) == len(table) == 4
    assert cli.compare_rows(table, recomputed) == []
    # and by hand for one run, from the raw npz arrays
    z = np.load(parallel_run / "runs" / "heavy__proposed.npz")
    row = next(r for r in table if (r["scenario"], r["strategy"]) == ("heavy", "proposed"))
    requested = z["demand"].sum()
    assert math.isclose(row["vehicles_requested"], requested, rel_tol=1e-12)
    assert math.isclose(row["vehicles_exited"], z["exited"].sum(), rel_tol=1e-12)
    ts_min = float(z["sampling_time_s"]) / 60.0
    assert math.isclose(row["avg_travel_min"], z["in_network"].sum() * ts_min / requested, rel_tol=1e-12)
    waiting = (z["in_buffers"].sum() + z["in_queues"].sum()) * ts_min / requested
    assert math.isclose(row["avg_waiting_min"], waiting, rel_tol=1e-12)
    assert math.isclose(row["avg_charging_min"], z["on_chargers"].sum() * ts_min / requested, rel_tol=1e-12)
    assert math.isclose(row["max_buffer_veh"], z["in_buffers"].max(), rel_tol=1e-12)
    assert math.isclose(row["max_queue_veh"], z["in_queues"].max(), rel_tol=1e-12)
    times = z["solve_time_s"][z["solved"]]
    assert row["solve_time_median_s"] == float(np.median(times))
    assert row["solve_time_max_s"] == float(times.max())
    # vehicles are conserved in the saved totals too
    assert outputs.conservation_from_trajectory(outputs.load_trajectory(parallel_run / "runs" / "heavy__sp.npz")) < 1e-9


def test_trajectory_files_hold_the_per_step_series(parallel_run):
    R = 4
    for sc in SCENARIOS:
        for st in STRATEGIES:
            t = outputs.load_trajectory(parallel_run / "runs" / f"{sc}__{st}.npz")
            steps = t["step"].size
            assert steps > 0
            assert np.array_equal(t["step"], np.arange(steps))
            for k in ("density", "queue", "charging"):
                assert t[k].shape == (steps, R), k
            for k in ("in_network", "in_buffers", "in_queues", "on_chargers", "demand", "exited", "solve_time_s"):
                assert t[k].shape == (steps,), k
            assert t["solved"].dtype == bool and t["solved"].all()
            assert (t["solve_time_s"] > 0).all()
            assert t["scenario"] == sc and t["strategy"] == st and t["seed"] == 7
            assert list(t["region_ids"]) == ["1", "2", "3", "4"]


def test_run_info_records_config_git_versions_command_and_seed(parallel_run, config):
    info = json.loads((parallel_run / "run_info.json").read_text())
    assert info["seed"] == 7 and info["options"]["seed"] == 7
    assert "--seed 7" in info["command"] and info["command"].startswith("mfd-experiment")
    assert info["options"]["jobs"] == 2
    # every coordinator setting in force, per strategy, as CoordinatorConfig reads it back
    for st in STRATEGIES:
        recorded = CoordinatorConfig.from_dict(info["options"]["coordinator"][st])
        assert recorded == CoordinatorConfig().replace(strategy=st, horizon=8)
        assert recorded.solver.time_limit_s == 30.0  # the limit in force, not a null
    assert (parallel_run / "config.yaml").read_text() == config.read_text()
    assert info["config"]["sha256"] == outputs.sha256_text(config.read_text())
    assert "revision" in info["git"]  # None outside a git checkout
    for pkg in ("mfd_coordinator", "mfd_sim", "numpy", "cvxpy", "highspy", "matplotlib"):
        assert info["versions"][pkg], pkg
    assert info["runs"] == [f"{a}__{b}" for a in SCENARIOS for b in STRATEGIES]
    assert info["failed_runs"] == {} and info["wall_time_s"] > 0
    assert info["machine"]["usable_cpus"] >= 1


def check_png(path, min_bytes=5000):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path.name
    assert len(data) > min_bytes, path.name
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 200
    assert img[..., :3].std() > 0.02  # not a blank canvas


def test_figures_are_non_empty_pngs(parallel_run):
    for name in FIGURES:
        check_png(parallel_run / name)


def test_same_seed_gives_identical_metrics(parallel_run, serial_run):
    """Same config and seed -> the same numbers (here also: parallel = serial)."""
    a = outputs.read_metrics_csv(parallel_run / "metrics.csv")
    b = outputs.read_metrics_csv(serial_run / "metrics.csv")
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        for c in outputs.KEY_COLUMNS + outputs.MODEL_COLUMNS:
            assert ra[c] == rb[c], c  # exact: the model, the plant and the solver are deterministic
    for name in ("heavy__proposed.npz", "light__sp.npz"):
        ta = outputs.load_trajectory(parallel_run / "runs" / name)
        tb = outputs.load_trajectory(serial_run / "runs" / name)
        for k in ("density", "queue", "charging", "in_buffers", "exited"):
            assert np.array_equal(ta[k], tb[k]), k


def test_report_checks_and_redraws(parallel_run, tmp_path, capsys):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(parallel_run, out)
    for name in FIGURES:
        (out / name).unlink()
    assert cli.report_main([str(out), "--check", "--figures"]) == 0
    assert "| heavy | proposed |" in capsys.readouterr().out
    for name in FIGURES:
        check_png(out / name)
    # a table that does not match its trajectories is caught
    rows = read_csv(out / "metrics.csv")
    rows[1]["avg_total_min"] = str(float(rows[1]["avg_total_min"]) + 0.01)
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert cli.report_main([str(out), "--check"]) == 1
    assert "avg_total_min" in capsys.readouterr().err


def test_control_period_and_max_steps(config, tmp_path):
    out = tmp_path / "m3"
    code = cli.main([
        "--config", str(config), "--scenarios", "heavy", "--strategies", "wdm", "--horizon", "6",
        "--control-period", "3", "--max-steps", "10", "--out", str(out), "--no-progress",
    ])
    assert code == 0
    (row,) = outputs.read_metrics_csv(out / "metrics.csv")
    assert row["control_period"] == 3 and row["steps"] == 10 and row["all_exited"] is False
    t = outputs.load_trajectory(out / "runs" / "heavy__wdm.npz")
    assert t["solved"].tolist() == [k % 3 == 0 for k in range(10)]  # re-solved every 3 steps
    assert row["solves"] == 4
    assert cli.compare_rows([row], cli.recompute_rows(out)) == []
    for name in FIGURES:  # one run only: the figures are still drawn
        check_png(out / name, min_bytes=3000)


def test_the_guide_s_solve_times_are_in_the_trajectory_and_the_row(config, tmp_path):
    out = tmp_path / "guided"
    code = cli.main(["--config", str(config), "--scenarios", "heavy", "--strategies", "proposed", "--horizon", "6",
                     "--guide-period", "3", "--guide-horizon", "30", "--out", str(out), "--no-progress"])
    assert code == 0
    (row,) = outputs.read_metrics_csv(out / "metrics.csv")
    t = outputs.load_trajectory(out / "runs" / "heavy__proposed.npz")
    guided = np.flatnonzero(t["guide_time_s"] > 0)
    # solved first at step 0, then after steps 2, 5, 8, ... (stage ends on the clock)
    assert guided[:3].tolist() == [0, 2, 5] and np.all((guided[1:] + 1) % 3 == 0)
    assert row["guide_time_total_s"] == pytest.approx(t["guide_time_s"].sum())
    assert row["guide_time_max_s"] == pytest.approx(t["guide_time_s"].max()) and row["guide_time_max_s"] > 0
    assert cli.compare_rows([row], cli.recompute_rows(out)) == []
    unguided = outputs.row_from_trajectory({k: v for k, v in t.items() if k != "guide_time_s"})
    assert np.isnan(unguided["guide_time_total_s"])  # saved before the column: not recorded, not 0


def test_a_zero_warm_budget_sends_every_warm_start_to_the_interior_point(config, tmp_path):
    out = tmp_path / "w"
    code = cli.main([
        "--config", str(config), "--scenarios", "heavy", "--strategies", "proposed", "--horizon", "4",
        "--max-steps", "4", "--warm-iterations", "1", "--out", str(out), "--no-progress", "--no-figures",
    ])
    assert code == 0
    t = outputs.load_trajectory(out / "runs" / "heavy__proposed.npz")
    methods = t["solve_method"].tolist()
    assert methods[0] == "cold simplex"  # a cold start has no budget
    # a warm start that needs more than one iteration gives way; one that needs none does not
    assert set(methods[1:]) <= {"interior point after warm stall", "warm simplex"}
    assert "interior point after warm stall" in methods[1:]
    assert json.loads((out / "run_info.json").read_text())["options"]["coordinator"]["proposed"][
        "solver"]["warm_iteration_limit"] == 1


def test_open_loop_mode(config, tmp_path):
    out = tmp_path / "ol"
    code = cli.main([
        "--config", str(config), "--scenarios", "light", "--strategies", "proposed", "--mode", "open-loop",
        "--out", str(out), "--no-progress", "--no-figures",
    ])
    assert code == 0
    (row,) = outputs.read_metrics_csv(out / "metrics.csv")
    net = network_from_dict(tiny_dict())
    assert row["mode"] == "open-loop" and row["horizon"] == net.max_steps and row["solves"] == 1
    assert row["solver_failures"] == 0 and row["all_exited"] is True
    # one solve with no real time to meet: the interior point, no crossover, a long limit
    assert row["solver"] == "highs-ipm"
    solver = json.loads((out / "run_info.json").read_text())["options"]["coordinator"]["proposed"]["solver"]
    assert (solver["crossover"], solver["time_limit_s"]) == ("off", 4 * 3600.0)
    t = outputs.load_trajectory(out / "runs" / "light__proposed.npz")
    assert t["solved"].sum() == 1 and t["solved"][0]
    assert cli.compare_rows([row], cli.recompute_rows(out)) == []
    assert not (out / "times.png").exists()


def test_lp_model_modes_and_measured_execution(config, tmp_path):
    # the same run on the plant and on the LP's own model, and a held plan executed
    # against the measured state: all complete, conserve vehicles and recompute
    rows = {}
    for name, extra in (("plant", []), ("lp", ["--mode", "mpc-lp"]), ("measured", ["--execution", "measured"])):
        out = tmp_path / name
        assert cli.main(["--config", str(config), "--scenarios", "light", "--strategies", "proposed",
                         "--horizon", "6", "--control-period", "2", "--out", str(out), "--no-progress",
                         "--no-figures", *extra]) == 0
        (rows[name],) = outputs.read_metrics_csv(out / "metrics.csv")
        assert cli.compare_rows([rows[name]], cli.recompute_rows(out)) == []
        assert rows[name]["all_exited"] is True and rows[name]["conservation_max_rel_error"] <= 1e-9
    assert rows["lp"]["mode"] == "mpc-lp"
    assert rows["lp"]["tracking_error_max_veh"] <= 1e-9  # on its own model a plan is followed exactly
    assert json.loads((tmp_path / "measured" / "run_info.json").read_text())["options"]["coordinator"]["proposed"][
        "execution"] == "measured"


def test_a_failed_run_is_reported_and_the_rest_still_written(config, tmp_path, monkeypatch, capsys):
    real = run.run_closed_loop

    def flaky(net, scenario, *a, coordinator, **k):
        if coordinator.settings.strategy == "sp" and scenario.name == "heavy":
            raise RuntimeError("boom")
        return real(net, scenario, *a, coordinator=coordinator, **k)

    monkeypatch.setattr(run, "run_closed_loop", flaky)
    out = tmp_path / "fail"
    assert cli.main(argv(config, out, "--jobs", "1", "--no-progress")) == 1
    rows = outputs.read_metrics_csv(out / "metrics.csv")
    bad = [r for r in rows if r["error"]]
    assert [(r["scenario"], r["strategy"]) for r in bad] == [("heavy", "sp")]
    assert "boom" in bad[0]["error"] and "boom" in capsys.readouterr().err
    assert not (out / "runs" / "heavy__sp.npz").exists()
    assert len(cli.recompute_rows(out)) == 3
    assert json.loads((out / "run_info.json").read_text())["failed_runs"] == {"heavy__sp": "RuntimeError: boom"}
    for name in FIGURES:
        check_png(out / name)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--scenarios", "nosuch"], "unknown nosuch"),
        (["--strategies", "proposed,xyz"], "unknown xyz"),
    ],
)
def test_bad_names_exit_2(config, tmp_path, capsys, extra, message):
    assert cli.main(["--config", str(config), "--out", str(tmp_path / "x"), *extra]) == 2
    assert message in capsys.readouterr().err


def test_bad_numbers_are_usage_errors(config, tmp_path):
    for bad in (["--control-period", "0"], ["--horizon", "-3"], ["--jobs", "x"], ["--mode", "closed"],
                ["--terminal-clearance", "chargers,queues"]):
        with pytest.raises(SystemExit) as e:
            cli.main(["--config", str(config), "--out", str(tmp_path / "x"), *bad])
        assert e.value.code == 2


def test_network_layout_uses_the_grid_when_there_is_one():
    assert figures.grid_shape(load_network()) == (4, 4)
    assert figures.grid_shape(network_from_dict(grid_network_dict(2, 3))) == (2, 3)
    pos = figures.layout_positions(load_network())
    assert np.array_equal(pos[0], [0, 0]) and np.array_equal(pos[15], [3, -3])
    d = tiny_dict()
    d["regions"] = [{"id": x} for x in "ABCDE"]
    d["adjacency"] = [["A", "B"], ["B", "C"], ["C", "A"], ["C", "D"], ["D", "E"]]
    d["origins"], d["destinations"] = ["A", "E"], ["E", "C"]
    net = network_from_dict(d)
    assert figures.grid_shape(net) is None
    pos = figures.layout_positions(net)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)[np.triu_indices(5, 1)]
    assert dist.min() > 0.1  # no two regions on top of each other
    assert np.array_equal(pos, figures.layout_positions(net))  # deterministic


def test_terminal_clearance_reaches_the_lp(config, tmp_path):
    out = tmp_path / "tc"
    assert cli.main(["--config", str(config), "--scenarios", "light", "--strategies", "nc", "--horizon", "6",
                     "--terminal-clearance", "chargers,regions", "--max-steps", "3", "--out", str(out),
                     "--no-progress", "--no-figures"]) == 0
    assert json.loads((out / "run_info.json").read_text())["options"]["coordinator"]["nc"][
        "problem"]["terminal_clearance"] == ["regions", "chargers"]
    spec = json.loads(str(outputs.load_trajectory(out / "runs" / "light__nc.npz")["spec"]))
    assert spec["config"]["problem"]["terminal_clearance"] == ["regions", "chargers"]
    parse = lambda *a: cli.build_parser().parse_args(["--out", str(out), *a])  # noqa: E731
    assert from_args(parse("--terminal-clearance", "none")).problem.terminal_clearance == ()
    assert from_args(parse()).problem.terminal_clearance == ("chargers",)  # the default, not given


def _finished(spec, steps):
    row = {"steps": steps, "avg_total_min": 4.0, "avg_travel_min": 3.0, "avg_waiting_min": 1.0,
           "solve_time_median_s": 0.01, "solve_time_max_s": 0.02, "wall_time_s": 1.0}
    return SimpleNamespace(spec=spec, error=None, row=row)


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_weighs_runs_by_steps_and_a_log_gets_one_line_per_run_without_bars():
    specs = [RunSpec("heavy", None, "mpc", 10, 0, None, Uncertainty()),
             RunSpec("light", None, "mpc", 10, 0, None, Uncertainty())]
    log = io.StringIO()  # not a terminal: a captured log
    board = ProgressBoard(specs, [10, 10], stream=log)
    for spec, steps in zip(specs, (4, 10)):
        board.handle(spec.key, spec.label, "start", {"total": 10})
        for _ in range(steps):
            board.handle(spec.key, spec.label, "step", {"solved": False})
        board.finish(_finished(spec, steps))
    board.close()
    tail = "avg total 4.00 min (travel 3.00, waiting 1.00), solve median 0.010s max 0.020s, wall 1.0s"
    assert log.getvalue().splitlines() == [f"heavy/none: 4 steps, {tail}", f"light/none: 10 steps, {tail}"]
    # the first run's 6 steps it did not need left the total: the bar ends full
    assert board.overall.total == 14 and sum(board.taken.values()) == 14

    tty = _Terminal()
    board = ProgressBoard(specs[:1], [10], stream=tty)
    board.handle(specs[0].key, specs[0].label, "start", {"total": 10})
    for _ in range(4):
        board.handle(specs[0].key, specs[0].label, "step", {"solved": True, "solve_time_s": 0.5, "source": "solve"})
    bar = board.bars[specs[0].key]
    board.finish(_finished(specs[0], 4))
    assert (bar.n, bar.total) == (4, 4)  # the run's bar ends at 100 %
    assert "heavy/none: 4 steps" in tty.getvalue() and "100%" in tty.getvalue()
    assert ProgressBoard(specs, [10, 10], bars=False, stream=_Terminal()).disable


def test_equal_curves_stay_apart_and_region_axes_mark_origins_and_destinations():
    styles = {(figures.strategy_line(s, k, 100)["linestyle"], figures.strategy_line(s, k, 100)["marker"])
              for k, s in enumerate(("proposed", "wdm", "nc", "sp"))}
    assert len(styles) == 4
    net = load_network(None)
    fig, ax = figures.plt.subplots()
    figures._region_ticks(ax, net.region_ids, net=net)
    labels = [t.get_text() for t in ax.get_yticklabels()]
    figures.plt.close(fig)
    assert labels[0] == "1 O" and labels[1] == "2 D" and labels[4] == "5"  # corners send, mid-edges receive
    assert "nc" in figures.STATION_STRATEGIES
