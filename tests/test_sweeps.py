"""Replication sweeps: the summary, the executors (local processes, Dask), a worker that dies, resuming.

On the tiny 2x2 network of test_experiments.py (runs of a fraction of a
second), two replications of two strategies under Poisson demand and a
forecast error.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest

from mfd_coordinator.config import CoordinatorConfig
from mfd_experiments import cli, executors, outputs, run, summary
from mfd_experiments.run import RunSpec
from mfd_model.network import network_from_dict
from mfd_model.uncertainty import Uncertainty
from test_experiments import PNG_SIGNATURE, tiny_dict, write_tiny_config

pytestmark = [pytest.mark.slow, pytest.mark.process]

NOISE = ["--demand-noise", "poisson", "--forecast-cv", "0.1"]

H6 = CoordinatorConfig().replace(horizon=6)


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    return write_tiny_config(tmp_path_factory)


def sweep(config, out, *extra):
    return ["--config", str(config), "--scenarios", "heavy", "--strategies", "proposed,sp", "--horizon", "6",
            "--replications", "2", "--seed", "11", *NOISE, "--no-progress", "--out", str(out), *extra]


def model_table(out):
    rows = outputs.read_metrics_csv(out / "metrics.csv")
    return [{c: r[c] for c in outputs.KEY_COLUMNS + outputs.MODEL_COLUMNS} for r in rows]


@pytest.fixture(scope="module")
def local_sweep(config, tmp_path_factory):
    out = tmp_path_factory.mktemp("local")
    assert cli.main(sweep(config, out, "--jobs", "2")) == 0
    return out


def test_a_sweep_writes_one_row_per_replication_and_its_summary(local_sweep):
    rows = outputs.read_metrics_csv(local_sweep / "metrics.csv")
    assert [(r["strategy"], r["replication"]) for r in rows] == [("proposed", 0), ("proposed", 1), ("sp", 0),
                                                                ("sp", 1)]
    assert all(r["error"] == "" and r["all_exited"] for r in rows)
    # the two replications drew different arrivals; the two strategies of one replication the same
    req = {(r["strategy"], r["replication"]): r["vehicles_requested"] for r in rows}
    assert req[("proposed", 0)] != req[("proposed", 1)]
    assert req[("proposed", 0)] == req[("sp", 0)] and req[("proposed", 1)] == req[("sp", 1)]
    for name in ("summary.csv", "summary.md", "paired.csv", "run_info.json"):
        assert (local_sweep / name).is_file(), name
    assert (local_sweep / "spread.png").read_bytes()[:8] == PNG_SIGNATURE
    s = {(r["strategy"], r["metric"]): r for r in summary.summary_rows(rows)}
    t = [r["avg_total_min"] for r in rows if r["strategy"] == "sp"]
    # two values: mean, sd = |a - b| / sqrt(2), 95 % half-width = t(0.975, 1) sd / sqrt(2) = 12.706 |a - b| / 2
    assert s[("sp", "avg_total_min")]["mean"] == pytest.approx(np.mean(t))
    assert s[("sp", "avg_total_min")]["ci95"] == pytest.approx(12.7062047 * abs(t[0] - t[1]) / 2, rel=1e-6)
    (p,) = summary.paired_comparisons(rows)
    d = [a["avg_total_min"] - b["avg_total_min"] for a, b in zip(rows[2:], rows[:2])]
    assert p["strategy"] == "sp" and p["pairs"] == 2 and p["mean_difference"] == pytest.approx(np.mean(d))
    assert cli.compare_rows(rows, cli.recompute_rows(local_sweep)) == []


def test_paired_verdicts_follow_the_interval():
    rows = [{"scenario": "s", "strategy": st, "replication": k, "avg_total_min": v}
            for st, vals in (("proposed", [4.0, 5.0, 6.0]), ("wdm", [5.0, 6.1, 6.9]), ("sp", [3.0, 6.0, 6.0]))
            for k, v in enumerate(vals)]
    verdicts = {p["strategy"]: p["verdict"] for p in summary.paired_comparisons(rows)}
    # wdm - proposed = 1.0, 1.1, 0.9: mean 1.0, sd 0.1, half-width 4.303 * 0.1 / sqrt(3) = 0.248
    assert verdicts == {"wdm": "proposed better", "sp": "no difference shown"}


def test_dask_gives_the_same_rows_as_local_processes(config, local_sweep, tmp_path):
    out = tmp_path / "dask"
    assert cli.main(sweep(config, out, "--executor", "dask", "--jobs", "2")) == 0
    assert model_table(out) == model_table(local_sweep)


def die_on_sp_1(net, spec, report=None):
    """Kills the process that runs replication 1 of sp, as a crashed worker would be."""
    if spec.strategy == "sp" and spec.replication == 1:
        os._exit(13)
    return run.safe_execute(net, spec, report)


# one worker: the runs after the one that kills it must not be lost with it
# (a Dask worker may hold more tasks than it runs)
@pytest.mark.parametrize("executor,jobs", [("local", 2), ("dask", 1), ("dask", 2)])
def test_a_run_whose_worker_dies_is_reported_and_the_rest_complete(config, executor, jobs):
    net = network_from_dict(tiny_dict())
    unc = Uncertainty(demand_noise="poisson")
    specs = [RunSpec("heavy", H6.replace(strategy=st), seed=11, replication=k, uncertainty=unc)
             for st, k in (("proposed", 0), ("sp", 1), ("sp", 0), ("proposed", 1))]
    outs = executors.run_all(net, specs, jobs=jobs, progress=False, executor=executor, execute=die_on_sp_1)
    assert [o.spec.key for o in outs] == [s.key for s in specs]
    failed = [o.spec.key for o in outs if o.error]
    assert failed == ["heavy__sp__r1"], [o.error for o in outs]
    assert all(o.row["all_exited"] for o in outs if not o.error)


def test_a_sweep_resumes_where_it_stopped(config, local_sweep, tmp_path, capsys):
    out = tmp_path / "resumed"
    shutil.copytree(local_sweep, out)
    os.remove(out / "runs" / "heavy__sp__r1.npz")  # as if interrupted before its last run was saved
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.npz")}
    capsys.readouterr()
    assert cli.main(sweep(config, out, "--jobs", "1")) == 0
    assert "3 of 4 runs already in" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.npz") if p.name in kept} == kept
    assert (out / "runs" / "heavy__sp__r1.npz").is_file()
    assert model_table(out) == model_table(local_sweep)
    # other options are other runs: nothing is reused
    assert cli.main(sweep(config, out, "--jobs", "1", "--forecast-bias", "0.1", "--max-steps", "2")) == 0
    assert "already in" not in capsys.readouterr().err


def test_the_code_fingerprint_follows_the_packages_not_the_documentation(tmp_path):
    """A sweep resumes across a commit of README or tests, and not across a change of the source under src/."""
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@example.org", *args],
                       check=True, capture_output=True)

    pkg = tmp_path / "src" / "pkg"
    pkg.mkdir(parents=True)
    (pkg / "model.py").write_text("RATE = 1\n")
    (tmp_path / "README.md").write_text("one\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "one")
    first = outputs.code_fingerprint(pkg)
    (tmp_path / "README.md").write_text("two\n")
    git("commit", "-q", "-am", "docs")
    assert outputs.code_fingerprint(pkg) == first
    (pkg / "model.py").write_text("RATE = 2\n")
    dirty = outputs.code_fingerprint(pkg)
    assert dirty != first
    git("commit", "-q", "-am", "code")
    assert outputs.code_fingerprint(pkg) not in (first, dirty)


def _config_with(tmp_path, uncertainty: dict):
    import yaml

    d = tiny_dict()
    d["scenarios"]["heavy"]["uncertainty"] = uncertainty
    path = tmp_path / "noisy.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def test_sources_set_in_the_network_file_give_the_command_lines_sweep(local_sweep, tmp_path):
    import json

    base = ["--scenarios", "heavy", "--strategies", "proposed,sp", "--horizon", "6", "--replications", "2",
            "--seed", "11", "--no-progress", "--jobs", "1"]
    # the file alone
    cfg = _config_with(tmp_path, {"demand_noise": "poisson", "forecast_cv": 0.1})
    assert cli.main(["--config", str(cfg), *base, "--out", str(tmp_path / "file")]) == 0
    assert model_table(tmp_path / "file") == model_table(local_sweep)
    info = json.loads((tmp_path / "file" / "run_info.json").read_text())
    assert info["options"]["uncertainty"]["heavy"]["demand_noise"] == "poisson"
    # the command line over the file: its forecast noise replaces the file's, the file's demand noise stays
    cfg = _config_with(tmp_path, {"demand_noise": "poisson", "forecast_cv": 0.5})
    assert cli.main(["--config", str(cfg), *base, "--forecast-cv", "0.1", "--out", str(tmp_path / "both")]) == 0
    assert model_table(tmp_path / "both") == model_table(local_sweep)


def test_a_bad_or_clashing_source_names_the_file_field_and_the_option(tmp_path, capsys):
    base = ["--scenarios", "heavy", "--strategies", "proposed", "--no-progress", "--max-steps", "2"]
    # a file whose sources are invalid alone is refused as it loads, naming the file and the field
    cfg = _config_with(tmp_path, {"demand_cv": 0.2})  # valid only with lognormal demand noise
    assert cli.main(["--config", str(cfg), *base, "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "noisy.yaml: scenarios.heavy.uncertainty.demand_cv: only with demand_noise 'lognormal'" in err
    # a valid file and a command line that clash: the file's field, and the option it clashes with
    cfg = _config_with(tmp_path, {"demand_noise": "lognormal", "demand_cv": 0.2})
    assert cli.main(["--config", str(cfg), *base, "--demand-noise", "poisson", "--out", str(tmp_path / "b")]) == 2
    assert ("scenarios.heavy.uncertainty.demand_cv: only with demand_noise 'lognormal' (with --demand-noise)"
            in capsys.readouterr().err)


@pytest.mark.parametrize("extra, message", [
    (["--demand-cv", "0.2"], "--demand-cv: only with demand_noise 'lognormal'"),
    (["--mode", "mpc-lp"], "--mode mpc-lp: the LP's own model has no uncertainty"),
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler: only with --executor dask"),
    (["--seed", "-1"], "--seed: must be >= 0 with uncertainty"),
])
def test_bad_sweep_options_are_refused_naming_the_option(config, tmp_path, capsys, extra, message):
    assert cli.main(sweep(config, tmp_path / "bad", *extra)) == 2
    assert message in capsys.readouterr().err
