"""CoordinatorConfig: one configuration from JSON, node parameters and command-line flags, each default once."""

import argparse
import dataclasses
import json
from types import SimpleNamespace

import pytest

from mfd_coordinator.config import (
    SETTINGS,
    CoordinatorConfig,
    add_arguments,
    from_args,
    from_params,
    node_params,
    open_loop_config,
)
from mfd_coordinator.coordinator import OPEN_LOOP_SOLVER
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import SolverSettings
from mfd_model.network import load_network
from mfd_msgs_py.ros_node import Param, coerce

OTHER = CoordinatorConfig(
    ProblemSettings(horizon=12, strategy="nc", fine_steps=4, coarse_step=2, terminal_clearance=("regions",),
                    unfulfilled_weight=3.0, terminal_cost=False),
    SolverSettings(route="highs-ipm", time_limit_s=12.5, warm_iteration_limit=0, crossover="off", threads=2),
    control_period=3, execution="measured")


@pytest.mark.parametrize("config", [CoordinatorConfig(), OTHER], ids=["defaults", "other"])
def test_json_round_trip(config):
    assert CoordinatorConfig.from_json(config.to_json()) == config
    assert CoordinatorConfig.from_dict(json.loads(json.dumps(config.as_dict()))) == config


def test_json_holds_every_setting_of_every_part():
    d = CoordinatorConfig().as_dict()
    assert set(d["problem"]) == {f.name for f in dataclasses.fields(ProblemSettings)}
    assert set(d["solver"]) == {f.name for f in dataclasses.fields(SolverSettings)}
    assert (d["control_period"], d["execution"]) == (1, "predicted")
    assert d["solver"]["time_limit_s"] == 30.0 and d["problem"]["horizon"] == 20


def test_a_partial_object_keeps_the_other_defaults():
    got = CoordinatorConfig.from_dict({"problem": {"strategy": "sp"}, "control_period": 2})
    assert got == CoordinatorConfig().replace(strategy="sp", control_period=2)


@pytest.mark.parametrize("data, message", [
    ({"problem": {"horizn": 3}}, "problem.horizn: unknown setting"),
    ({"solvr": {}}, "solvr: unknown setting"),
    ({"problem": {"horizon": "20"}}, "problem.horizon: expected int"),
    ({"problem": {"horizon": 2.5}}, "problem.horizon: expected int"),
    ({"problem": {"terminal_cost": 1}}, "problem.terminal_cost: expected bool"),
    ({"problem": {"terminal_clearance": "chargers"}}, "problem.terminal_clearance: expected a list of strings"),
    ({"problem": {"strategy": "best"}}, "problem.strategy: unknown strategy 'best'"),
    ({"solver": {"route": "gurobi"}}, "solver.route: unknown solver route 'gurobi'"),
    ({"solver": {"time_limit_s": 0}}, "solver.time_limit_s: must be positive"),
    ({"problem": {"fine_steps": 2, "coarse_step": 3}, "control_period": 3},
     "control_period: 3 steps, more than the plan's 2"),
    ({"execution": "later"}, "execution: 'later'"),
    ({"problem": []}, "problem: expected a JSON object"),
    ([], "coordinator config: expected a JSON object"),
])
def test_a_bad_setting_is_refused_naming_it(data, message):
    with pytest.raises(ValueError) as err:
        CoordinatorConfig.from_dict(data)
    assert str(err.value).startswith(message)


def test_invalid_json_is_refused():
    with pytest.raises(ValueError, match="invalid JSON"):
        CoordinatorConfig.from_json("{problem")


def test_replace_by_flat_name_and_refuse_an_unknown_one():
    c = CoordinatorConfig().replace(horizon=7, solver_route="clarabel", control_period=2)
    assert (c.problem.horizon, c.solver.route, c.control_period) == (7, "clarabel", 2)
    with pytest.raises(ValueError, match="horizn: not a coordinator setting"):
        CoordinatorConfig().replace(horizn=7)


def test_every_flat_setting_is_a_field_once():
    for s in SETTINGS:
        holder = CoordinatorConfig() if not s.section else getattr(CoordinatorConfig(), s.section)
        assert hasattr(holder, s.attr), s.name
    assert len({s.name for s in SETTINGS}) == len({s.option for s in SETTINGS}) == len(SETTINGS)


def test_the_node_parameters_default_to_the_configuration_s_defaults():
    params = {p.name: p for p in node_params(Param)}
    assert params["horizon"].default == 20 and params["time_limit_s"].default == 30.0
    # ROS parameters have no null: None travels as a sentinel and comes back as None
    assert params["fine_steps"].default == 0 and params["warm_iteration_limit"].default == -1
    assert params["terminal_clearance"].default == ["chargers"]
    values = SimpleNamespace(**{name: coerce(p, p.default) for name, p in params.items()})
    assert from_params(values) == CoordinatorConfig()


def test_node_parameters_of_another_configuration_give_it_back():
    params = node_params(Param, OTHER)
    values = SimpleNamespace(**{p.name: coerce(p, p.default) for p in params})
    assert from_params(values) == OTHER
    with pytest.raises(Exception, match="'strategy'"):
        coerce(next(p for p in params if p.name == "strategy"), "best")


def _parse(*argv, base=None):
    ap = argparse.ArgumentParser()
    add_arguments(ap, base)
    return ap.parse_args(list(argv))


def test_flags_given_lay_over_the_base_and_the_rest_keep_it():
    assert from_args(_parse()) == CoordinatorConfig()
    got = from_args(_parse("--horizon", "9", "--solver", "clarabel", "--terminal-cost", "false", "--fine-steps", "0",
                           "--warm-iterations", "-1", "--terminal-clearance", "none", "--time-limit", "5"))
    assert got == CoordinatorConfig(ProblemSettings(horizon=9, terminal_cost=False, terminal_clearance=()),
                                    SolverSettings(route="clarabel", time_limit_s=5.0))
    assert from_args(_parse("--control-period", "2"), OTHER) == dataclasses.replace(OTHER, control_period=2)


@pytest.mark.parametrize("argv", [["--horizon", "0"], ["--horizon", "x"], ["--time-limit", "0"],
                                  ["--terminal-cost", "maybe"], ["--terminal-clearance", "walls"],
                                  ["--solver", "gurobi"]])
def test_a_bad_flag_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as err:
        _parse(*argv)
    assert err.value.code == 2 and argv[0] in capsys.readouterr().err


def test_the_open_loop_configuration():
    net = load_network()
    c = open_loop_config(net, "wdm")
    assert c.open_loop and c.horizon == net.max_steps and c.solver == OPEN_LOOP_SOLVER
    assert c.problem.fulfilment == "hard" and c.strategy == "wdm"
    assert CoordinatorConfig.from_dict(c.as_dict()) == c


def test_a_configuration_builds_its_coordinator():
    net = load_network()
    coord = OTHER.coordinator(net)
    assert coord.settings == OTHER.problem and coord.control_period == 3 and coord.execution == "measured"
