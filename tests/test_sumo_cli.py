"""`mfd-sumo` on the small case: the table has mfd-experiment's columns, the figures and GUI file are written."""

import csv
import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("libsumo")

from mfd_experiments.outputs import (  # noqa: E402
    COLUMNS,
    PLANT_COLUMNS,
    TIMING_COLUMNS,
    load_trajectory,
    row_from_trajectory,
)
from mfd_experiments.sumo_cli import build_parser, checked_options, config_text, main  # noqa: E402
from mfd_experiments.sumo_figures import peak_step  # noqa: E402
from sumo_cases import small_net_dict  # noqa: E402


@pytest.fixture
def network_file(tmp_path):
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(small_net_dict()))
    return path


@pytest.mark.slow
def test_mfd_sumo_writes_the_experiment_table_figures_and_a_gui_configuration(tmp_path, network_file, capsys):
    out = tmp_path / "out"
    rc = main(["--network", str(network_file), "--scenarios", "short", "--strategies", "proposed,none",
               "--block", "2", "--spacing", "150", "--horizon", "10", "--jobs", "1", "--out", str(out)])
    assert rc == 0
    shown = capsys.readouterr()
    # progress as runs complete: what runs where, then a line per finished run
    assert "2 SUMO run(s), 1 at a time" in shown.err and "on the MFD plant" in shown.err
    done = [line for line in (shown.out + shown.err).splitlines() if "steps, avg total" in line]
    assert len(done) == 4 and all(line.startswith(("short/proposed", "short/none")) for line in done), done
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    # what SUMO counted has its columns, before "error"; the MFD plant counts none of it
    assert rows[0] == COLUMNS[:-1] + PLANT_COLUMNS + ["error"]
    table = [dict(zip(rows[0], r)) for r in rows[1:]]
    counts = json.loads((out / "run_info.json").read_text())["sumo_counts"]
    for r in table:
        for c in PLANT_COLUMNS:
            assert r[c] == (str(counts[f"short__{r['strategy']}"][c]) if r["mode"] == "sumo" else ""), (r["mode"], c)
    # and a table rebuilt from the saved trajectory says the same
    again = row_from_trajectory(load_trajectory(out / "runs" / "sumo__short__proposed.npz"))
    assert [str(again[c]) for c in PLANT_COLUMNS] == [table[0][c] for c in PLANT_COLUMNS]
    assert [(r["mode"], r["strategy"]) for r in table] == [
        ("sumo", "proposed"), ("sumo", "none"), ("mpc", "proposed"), ("mpc", "none")]
    for r in table:
        assert r["all_exited"] == "true"
        assert float(r["vehicles_exited"]) == pytest.approx(float(r["vehicles_requested"]), rel=1e-9)
        assert r["error"] == ""
    assert table[0]["vehicles_requested"] == "80.0"  # SUMO counts vehicles, the MFD plant a fluid
    assert table[0]["solves"] == table[0]["steps"] and table[1]["solves"] == "0"
    for name in ("sumo_travel_times_short.png", "sumo_accumulation_short.png", "sumo_peak_density_short.png",
                 "sumo/short/uncontrolled.sumocfg",
                 "runs/sumo__short__proposed.npz", "runs/mpc__short__none.npz", "run_info.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "run_info.json").read_text())["command"].startswith("mfd-sumo --network ")


def test_max_run_min_ends_every_run_there_and_the_config_copy_says_so(tmp_path, network_file):
    out = tmp_path / "out"
    # the short demand lasts 8 minutes (sumo_cases.SHORT): 4 minutes cut it on both plants
    rc = main(["--network", str(network_file), "--scenarios", "short", "--strategies", "none", "--max-run-min", "4",
               "--block", "2", "--spacing", "150", "--jobs", "1", "--no-figures", "--no-progress", "--out", str(out)])
    assert rc == 0
    with open(out / "metrics.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [(r["mode"], r["steps"], r["all_exited"]) for r in table] == [("sumo", "4", "false"), ("mpc", "4", "false")]
    copy = yaml.safe_load((out / "config.yaml").read_text())
    assert copy["max_run_min"] == 4 and copy["regions"] == small_net_dict()["regions"]
    assert json.loads((out / "run_info.json").read_text())["options"]["max_run_min"] == 4.0


def test_the_config_copy_replaces_max_run_min_and_keeps_the_comments():
    text = "# fitted\nname: x\nmax_run_min: 360  # the cut\nscenarios: {}\n"
    assert config_text(text, None) == text
    assert config_text(text, 720) == "# fitted\nname: x\nmax_run_min: 720  # --max-run-min\nscenarios: {}\n"
    flow = "{name: x, max_run_min: 360}\n"  # not a line of its own: the data rewritten, the comments lost
    assert yaml.safe_load(config_text(flow, 720)) == {"name": "x", "max_run_min": 720.0}


def test_bad_options_name_the_option(tmp_path, network_file, capsys):
    assert main(["--network", str(network_file), "--strategies", "best", "--out", str(tmp_path)]) == 2
    assert "--strategies: unknown best" in capsys.readouterr().err
    assert main(["--network", str(network_file), "--scenarios", "rush", "--out", str(tmp_path)]) == 2
    assert "--scenarios: unknown rush" in capsys.readouterr().err
    assert main(["--network", str(network_file), "--block", "1", "--scenarios", "short", "--out",
                 str(tmp_path)]) == 2
    assert "layout.block" in capsys.readouterr().err


def test_calibration_levels_parse_multiples_weights_and_patterns(tmp_path, network_file, capsys):
    args = build_parser().parse_args(["--calibrate", "1, 4:16,3:1:neighbours", "--out", str(tmp_path)])
    assert args.calibrate == [1.0, (4.0, 16.0), (3.0, 1.0, "neighbours")]
    for bad, why in (("3:1:ring", "pattern must be one of spread, neighbours"), ("2:-1", "positive"),
                     ("x", "not a number"), (",", "at least one level"), ("1:2:3:4", "positive")):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["--calibrate", bad])
        assert why in capsys.readouterr().err, bad


def test_calibration_steps_cut_every_calibration_run(tmp_path, network_file, capsys):
    import json

    out = tmp_path / "out"
    rc = main(["--network", str(network_file), "--scenarios", "short", "--strategies", "none", "--calibrate", "1,2",
               "--calibration-steps", "12", "--steps", "2", "--block", "2", "--spacing", "150", "--speed", "8.33",
               "--jobs", "1",
               "--no-mfd", "--no-figures", "--no-progress", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    cal = json.loads((out / "run_info.json").read_text())["calibration"]
    assert cal["max_steps"] == 12 and cal["steps"] == [12, 12]
    assert (out / "calibration" / "calibrated.yaml").is_file()
    with pytest.raises(SystemExit) as exit_:
        main(["--network", str(network_file), "--calibration-steps", "0", "--out", str(tmp_path)])
    assert exit_.value.code == 2 and "--calibration-steps" in capsys.readouterr().err


def test_scenario_uncertainty_on_sumo_keeps_the_observation_sources_and_names_the_plant_ones(tmp_path, capsys):
    import json

    data = small_net_dict()
    data["scenarios"]["short"]["uncertainty"] = {"demand_noise": "poisson", "mfd_region_cv": 0.1,
                                                 "measurement_cv": 0.1, "forecast_cv": 0.05}
    path = tmp_path / "noisy.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    rc = main(["--network", str(path), "--scenarios", "short", "--strategies", "proposed", "--steps", "3",
               "--block", "2", "--spacing", "150", "--horizon", "5", "--jobs", "1", "--no-figures",
               "--no-progress", "--out", str(out)])
    assert rc == 0
    assert "scenario short: the network file's demand_noise, mfd_region_cv not applied" in capsys.readouterr().err
    applied = json.loads((out / "run_info.json").read_text())["options"]["uncertainty"]["short"]
    assert (applied["demand_noise"], applied["mfd_region_cv"]) == ("none", 0.0)
    assert (applied["measurement_cv"], applied["forecast_cv"]) == (0.1, 0.05)


def test_a_run_that_raises_comes_back_as_its_failed_row_on_either_plant():
    from mfd_coordinator.config import CoordinatorConfig
    from mfd_experiments.run import RunSpec
    from mfd_experiments.sumo_runs import SumoRuns, mfd_runs
    from mfd_model.network import network_from_dict

    net = network_from_dict(small_net_dict())
    for execute, spec in ((SumoRuns({}), RunSpec("short", CoordinatorConfig(), "sumo")),  # no SUMO files for it
                          (mfd_runs, RunSpec("rush", CoordinatorConfig()))):  # no such scenario
        out = execute(net, spec)
        assert out.trajectory is None and out.row["error"] and out.error == out.row["error"]
        assert out.row["scenario"] == spec.scenario and "Traceback" in out.traceback


@pytest.mark.slow
def test_seeds_pair_every_strategy_with_no_control_and_count_teleports(tmp_path, network_file):
    import json

    out = tmp_path / "out"
    rc = main(["--network", str(network_file), "--scenarios", "short", "--strategies", "proposed,none",
               "--seeds", "2", "--seed", "5", "--steps", "4", "--block", "2", "--spacing", "150", "--horizon", "5",
               "--time-to-teleport", "-1", "--jobs", "1", "--no-figures", "--no-progress", "--out", str(out)])
    assert rc == 0
    rows = json.loads((out / "metrics.json").read_text())
    sumo = [r for r in rows if r["mode"] == "sumo"]
    assert sorted((r["strategy"], r["replication"]) for r in sumo) == [
        ("none", 0), ("none", 1), ("proposed", 0), ("proposed", 1)]
    # each seed its own SUMO scenario: the departures differ between seeds, not between strategies
    for seed in (5, 6):
        assert (out / "sumo" / "short" / f"seed{seed}" / "uncontrolled.sumocfg").is_file()
    with open(out / "summary_sumo" / "paired.csv", newline="") as f:
        (paired,) = list(csv.DictReader(f))
    assert (paired["strategy"], paired["reference"], paired["pairs"]) == ("proposed", "none", "2")
    table = (out / "metrics.md").read_text()
    assert "| teleports |" in table and "over the seeds" in table
    # each row names its seed (5 and 6), not only its place in the table
    assert "| scenario | seed | strategy |" in table
    assert all(f"| short | {seed} | {st} |" in table for seed in (5, 6) for st in ("proposed", "none"))
    assert json.loads((out / "run_info.json").read_text())["options"]["time_to_teleport"] == -1
    with pytest.raises(SystemExit):
        main(["--network", str(network_file), "--time-to-teleport", "0", "--out", str(tmp_path)])


def test_the_peak_is_when_the_uncontrolled_run_has_the_most_vehicles_driving():
    runs = {"proposed": {"in_network": np.array([1, 9, 3])}, "none": {"in_network": np.array([2, 5, 7, 1])}}
    assert peak_step(runs) == ("none", 2)
    del runs["none"]
    assert peak_step(runs) == ("proposed", 1)


def test_make_sumo_s_commands_name_files_scenarios_and_strategies_that_exist(tmp_path):
    """`make sumo` runs for hours: a renamed file, scenario or option must fail here, not after the calibration."""
    root = Path(__file__).resolve().parents[1]
    recipe = re.search(r"^sumo:.*?\n((?:\t.*\n)+)", (root / "Makefile").read_text().replace("\\\n", " "), re.M)
    lines = [line.strip() for line in recipe.group(1).splitlines() if "mfd-sumo" in line]
    assert len(lines) == 2, lines  # the default case with its calibration, and the skewed jam
    for line in lines:
        line = line.replace("$(COORD)", "").replace("$(JOBS)", "2").replace("$(OUT)", str(tmp_path))
        argv = shlex.split(line)[1:]
        args = build_parser().parse_args(argv)
        args.network = str(root / args.network)  # a file of the repository, wherever the tests run from
        checked_options(args)  # raises on an unknown file, scenario or strategy
        assert set(args.strategies) == {"proposed", "wdm", "nc", "sp", "none"} and args.seeds >= 5, line


def test_a_sweep_run_again_resumes_from_the_runs_it_saved_with_the_same_options(tmp_path, network_file, capsys):
    """make sumo runs for hours: run again after a stop, it runs only what it had not saved, with the same table."""
    out = tmp_path / "out"
    argv = ["--network", str(network_file), "--scenarios", "short", "--strategies", "proposed,none",
            "--steps", "4", "--block", "2", "--spacing", "150", "--horizon", "5", "--jobs", "1",
            "--no-figures", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    first = (out / "metrics.csv").read_text()
    (out / "runs" / "sumo__short__none.npz").unlink()  # as if the sweep had stopped before this run ended
    capsys.readouterr()
    assert main(argv) == 0
    shown = capsys.readouterr().err
    assert "1 SUMO run(s), 1 at a time (1 of 2 already in" in shown, shown
    assert "0 run(s) on the MFD plant, 1 at a time (2 of 2 already in" in shown, shown
    again = list(csv.DictReader((out / "metrics.csv").read_text().splitlines()))
    # the saved rows as they were, and the run made again the same but for its wall clock
    for a, b in zip(list(csv.DictReader(first.splitlines())), again):
        assert {k: v for k, v in a.items() if k not in TIMING_COLUMNS} == {
            k: v for k, v in b.items() if k not in TIMING_COLUMNS}
    assert again[0]["teleports"] != ""  # the resumed SUMO row keeps what SUMO counted
    # another SUMO option is another run: nothing resumes
    assert main([*argv, "--time-to-teleport", "900"]) == 0
    assert "2 SUMO run(s), 1 at a time\n" in capsys.readouterr().err
