"""Every entry point runs the same setting unless told otherwise: no default is a slow trap."""

import re
from pathlib import Path
from types import SimpleNamespace

import yaml

from mfd_coordinator.config import SETTINGS, CoordinatorConfig, from_args, from_params
from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.settings import DEFAULT_HORIZON
from mfd_coordinator.ros.coordinator_node import PARAMS
from mfd_experiments.cli import build_parser
from mfd_model.network import load_network
from mfd_msgs_py.ros_node import coerce

ROOT = Path(__file__).resolve().parents[1]


def test_every_entry_point_runs_the_one_configuration_s_defaults():
    """The node, the suite's parameter file, make and mfd-experiment all end at CoordinatorConfig()'s settings."""
    default = CoordinatorConfig()
    assert (default.horizon, default.solver.time_limit_s, default.control_period) == (DEFAULT_HORIZON, 30.0, 1)
    assert DEFAULT_HORIZON == 20 and Coordinator(load_network()).horizon == DEFAULT_HORIZON
    node = SimpleNamespace(**{p.name: coerce(p, p.default) for p in PARAMS})
    assert from_params(node) == default
    # the parameter file and the Makefile restate no coordinator default: left out, it is the code's
    suite = yaml.safe_load((ROOT / "config" / "suite.params.yaml").read_text())["coordinator"]["ros__parameters"]
    assert not set(suite) & {s.name for s in SETTINGS}
    assert re.search(r"^H\s*\?=\s*$", (ROOT / "Makefile").read_text(), re.M)
    assert re.search(r"^M\s*\?=\s*$", (ROOT / "Makefile").read_text(), re.M)
    assert from_args(build_parser().parse_args(["--out", "x"])) == default


def test_mfd_suite_runs_the_installed_parameter_file_unless_told_otherwise():
    from mfd_bringup.suite import packaged_params

    installed = packaged_params()
    # the repository's config/suite.params.yaml is a link to the installed file
    assert installed.is_file() and installed.read_text() == (ROOT / "config" / "suite.params.yaml").read_text()
    assert packaged_params("quick.params.yaml").is_file()
