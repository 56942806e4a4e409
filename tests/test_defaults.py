"""Every entry point runs the same setting unless told otherwise: no default is a slow trap."""

import re
from pathlib import Path

import yaml

from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.problem import DEFAULT_HORIZON, ProblemSettings
from mfd_coordinator.lp.solvers import SolverSettings
from mfd_coordinator.ros.coordinator_node import PARAMS
from mfd_experiments.cli import build_parser
from mfd_model.network import load_network

ROOT = Path(__file__).resolve().parents[1]


def test_the_horizon_and_time_limit_defaults_agree_across_entry_points():
    node = {p.name: p.default for p in PARAMS}
    suite = yaml.safe_load((ROOT / "config" / "suite.params.yaml").read_text())["coordinator"]["ros__parameters"]
    make_h = re.search(r"^H\s*\?=\s*(\d+)", (ROOT / "Makefile").read_text(), re.M).group(1)
    experiment = build_parser().parse_args(["--out", "x"])
    cli_h = experiment.horizon if experiment.horizon is not None else DEFAULT_HORIZON
    assert DEFAULT_HORIZON == 20
    assert {
        "LP": ProblemSettings().horizon,
        "Coordinator": Coordinator(load_network()).horizon,
        "node": node["horizon"],
        "suite.params": suite["horizon"],
        "make": int(make_h),
        "mfd-experiment": cli_h,
    } == dict.fromkeys(["LP", "Coordinator", "node", "suite.params", "make", "mfd-experiment"], DEFAULT_HORIZON)
    assert SolverSettings().time_limit_s == node["time_limit_s"] == suite["time_limit_s"] == 30.0
    assert node["control_period"] == suite["control_period"] == experiment.control_period == 1


def test_mfd_suite_runs_the_installed_parameter_file_unless_told_otherwise():
    from mfd_bringup.suite import packaged_params

    installed = packaged_params()
    # the repository's config/suite.params.yaml is a link to the installed file
    assert installed.is_file() and installed.read_text() == (ROOT / "config" / "suite.params.yaml").read_text()
    assert packaged_params("quick.params.yaml").is_file()
