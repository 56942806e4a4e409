"""One configuration of the coordinator: what it solves, how, how often, and how it executes a held plan.

`CoordinatorConfig` is built from a node's ROS parameters (`node_params`,
`from_params`), from command-line arguments (`add_arguments`, `from_args`)
and from JSON (`from_dict`, `from_json`), and it writes itself as JSON
(`as_dict`, `to_json`): `run_info.json`, a sweep's saved runs and the
coordinator node's /mfd/coordinator_config topic (so a bag) record it, and
`mfd-replay coordinator` re-runs a bag with it.

Every default is written once, in the field of `ProblemSettings`,
`SolverSettings` or `CoordinatorConfig` that holds it; the parameter and
flag tables below read them from there.  ROS parameters have no null, so a
setting whose default is None ("from the LP's size", "every stage one step")
travels as a sentinel value that only this module translates.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from dataclasses import dataclass, field
from typing import Any

from mfd_coordinator.capacity import checked_gain
from mfd_coordinator.coordinator import OPEN_LOOP_SOLVER, STATION_HOLD_LIMIT, Coordinator, checked_hold_limit
from mfd_coordinator.lp.plan import EXECUTIONS
from mfd_coordinator.lp.settings import CLEARANCE, STRATEGIES, ProblemSettings
from mfd_coordinator.lp.solvers import CROSSOVER, EDGE_WEIGHTS, ROUTES, SolverSettings
from mfd_model.network import Network

SECTIONS = {"problem": ProblemSettings, "solver": SolverSettings}
TOP_LEVEL = ("control_period", "execution", "station_hold_limit", "capacity_gain")  # CoordinatorConfig's own


@dataclass(frozen=True)
class CoordinatorConfig:
    problem: ProblemSettings = field(default_factory=ProblemSettings)
    solver: SolverSettings = field(default_factory=SolverSettings)
    # re-solve every this many steps and execute the plan in between; None: open
    # loop (one solve, its plan executed to its end, then the plant's default command)
    control_period: int | None = 1
    # the basis of a held plan's later steps (`lp/plan.py`): the states the plan predicted, or the measured ones
    execution: str = "predicted"
    # the most consecutive steps a station keeps EVs beside free chargers (`Coordinator`); None: no limit
    station_hold_limit: int | None = STATION_HOLD_LIMIT
    # the rate at which each region's congested capacity follows the measured outflows (`capacity`); 0: off
    capacity_gain: float = 0.0

    def __post_init__(self):
        if not isinstance(self.problem, ProblemSettings):
            raise ValueError(f"problem: expected ProblemSettings, got {type(self.problem).__name__}")
        if not isinstance(self.solver, SolverSettings):
            raise ValueError(f"solver: expected SolverSettings, got {type(self.solver).__name__}")
        cp = self.control_period
        if cp is not None:
            if isinstance(cp, bool) or not isinstance(cp, int) or cp < 1:
                raise ValueError(f"control_period: must be a positive whole number of steps or None, got {cp!r}")
            if cp > self.problem.plan_steps:
                raise ValueError(f"control_period: {cp} steps, more than the plan's {self.problem.plan_steps} "
                                 "one-step stages (problem.fine_steps): a held plan executes only one-step stages")
        if self.execution not in EXECUTIONS:
            raise ValueError(f"execution: {self.execution!r} (one of {', '.join(EXECUTIONS)})")
        checked_hold_limit(self.station_hold_limit)
        checked_gain(self.capacity_gain)

    @property
    def strategy(self) -> str:
        return self.problem.strategy

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    @property
    def open_loop(self) -> bool:
        return self.control_period is None

    def replace(self, **changes) -> "CoordinatorConfig":
        """A copy with settings changed by their flat names (`SETTINGS`), e.g. ``strategy="sp"``, ``horizon=40``."""
        by_name = {s.name: s for s in SETTINGS}
        unknown = sorted(set(changes) - set(by_name))
        if unknown:
            raise ValueError(f"{unknown[0]}: not a coordinator setting (one of {', '.join(by_name)})")
        sections: dict[str, dict] = {"problem": {}, "solver": {}, "": {}}
        for name, value in changes.items():
            s = by_name[name]
            sections[s.section][s.attr] = value
        return dataclasses.replace(
            self,
            problem=dataclasses.replace(self.problem, **sections["problem"]),
            solver=dataclasses.replace(self.solver, **sections["solver"]),
            **sections[""],
        )

    def offline(self) -> "CoordinatorConfig":
        """This configuration for a run that steps its own plant: solves stop at their budgets, the clock guards.

        (`SolverSettings.guard_time_limit_s`; a guard already set is kept.)
        """
        return dataclasses.replace(self, solver=self.solver.offline())

    def coordinator(self, net: Network, **kw) -> Coordinator:
        """A new coordinator of `net` with this configuration (`kw`: `Coordinator`'s other arguments)."""
        return Coordinator(net, self.problem, self.solver, self.control_period, self.execution,
                           station_hold_limit=self.station_hold_limit, capacity_gain=self.capacity_gain, **kw)

    # -- JSON ----------------------------------------------------------------------------------

    def as_dict(self) -> dict:
        def plain(obj):
            return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}

        return {"problem": plain(self.problem), "solver": plain(self.solver),
                "control_period": self.control_period, "execution": self.execution,
                "station_hold_limit": self.station_hold_limit, "capacity_gain": self.capacity_gain}

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: Any) -> "CoordinatorConfig":
        """The configuration a JSON object describes; a setting it leaves out keeps its default.

        Raises ValueError naming the setting (``problem.horizon: ...``) for an
        unknown key, a wrong type or a value the settings refuse.
        """
        if not isinstance(data, dict):
            raise ValueError(f"coordinator config: expected a JSON object, got {type(data).__name__}")
        unknown = sorted(set(data) - {"problem", "solver", *TOP_LEVEL})
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown setting (problem, solver, {', '.join(TOP_LEVEL)})")
        parts = {}
        for section, klass in SECTIONS.items():
            given = data.get(section, {})
            if not isinstance(given, dict):
                raise ValueError(f"{section}: expected a JSON object, got {type(given).__name__}")
            parts[section] = _settings(klass, given, section)
        top = {}
        hints = typing.get_type_hints(cls)
        for name in TOP_LEVEL:
            if name in data:
                top[name] = _typed(name, data[name], hints[name])
        try:
            return cls(parts["problem"], parts["solver"], **top)
        except ValueError as err:
            raise ValueError(str(err)) from None

    @classmethod
    def from_json(cls, text: str) -> "CoordinatorConfig":
        try:
            data = json.loads(text)
        except ValueError as err:
            raise ValueError(f"coordinator config: invalid JSON: {err}") from None
        return cls.from_dict(data)


def _jsonable(value):
    return list(value) if isinstance(value, tuple) else value


def _settings(klass, given: dict, section: str):
    names = {f.name for f in dataclasses.fields(klass)}
    unknown = sorted(set(given) - names)
    if unknown:
        raise ValueError(f"{section}.{unknown[0]}: unknown setting (one of {', '.join(sorted(names))})")
    hints = typing.get_type_hints(klass)
    values = {k: _typed(f"{section}.{k}", v, hints[k]) for k, v in given.items()}
    try:
        return klass(**values)
    except ValueError as err:
        raise ValueError(f"{section}.{err}") from None


def _typed(name: str, value, hint):
    """`value` from JSON as the type `hint` (int, float, bool, str, tuple[str, ...], or one of them | None)."""
    args = typing.get_args(hint)
    if type(None) in args:
        if value is None:
            return None
        (hint,) = [a for a in args if a is not type(None)]
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{name}: expected a list of strings, got {value!r}")
        return tuple(value)
    ok = {bool: lambda v: type(v) is bool,
          int: lambda v: type(v) is int,
          float: lambda v: type(v) in (int, float),
          str: lambda v: isinstance(v, str)}[hint](value)
    if not ok:
        raise ValueError(f"{name}: expected {hint.__name__}, got {value!r}")
    return float(value) if hint is float else value


# -- the flat settings: ROS parameters and command-line flags ------------------------------------


@dataclass(frozen=True)
class Setting:
    """One setting under its flat name: a ROS parameter of the coordinator node, a flag of the CLIs."""

    name: str  # the ROS parameter; the flag is --name with dashes unless `flag` says otherwise
    section: str  # "problem", "solver", or "" (CoordinatorConfig itself)
    attr: str
    help: str
    choices: tuple = ()
    minimum: float | None = None
    above: bool = False
    none: Any = None  # the ROS value that stands for None (ROS parameters have no null)
    flag: str = ""

    @property
    def option(self) -> str:
        return self.flag or "--" + self.name.replace("_", "-")

    def default(self, config: CoordinatorConfig | None = None):
        config = config or CoordinatorConfig()
        holder = getattr(config, self.section) if self.section else config
        return getattr(holder, self.attr)

    def to_ros(self, value):
        if value is None:
            return self.none
        return list(value) if isinstance(value, tuple) else value

    def from_ros(self, value):
        if self.none is not None and value == self.none:
            return None
        return tuple(value) if isinstance(value, list) else value


SETTINGS = (
    Setting("strategy", "problem", "strategy", "control strategy (docs/model.md §5)", STRATEGIES),
    Setting("horizon", "problem", "horizon", "prediction horizon H in steps", minimum=1),
    Setting("fine_steps", "problem", "fine_steps", "the LP's first stages of one step; the later ones are "
            "coarse_step steps long (0: every stage one step)", minimum=0, none=0),
    Setting("coarse_step", "problem", "coarse_step", "length in steps of the LP's stages after fine_steps",
            minimum=1),
    Setting("terminal_cost", "problem", "terminal_cost", "value what is left at the horizon's end at a lower bound "
            "of its remaining time (docs/model.md §4)"),
    Setting("terminal_clearance", "problem", "terminal_clearance", "capacity bounds added to the terminal "
            f"cost-to-go, from {', '.join(CLEARANCE)}"),
    Setting("queue_cost", "problem", "queue_cost", "vehicle-steps a queued EV costs per step on top of its time "
            "(connect as soon as a charger is free where connecting later costs the same)", minimum=0),
    Setting("station_hold_limit", "", "station_hold_limit", "the most consecutive steps a station keeps "
            "EVs queued beside free chargers before it connects them (-1: no limit, the LP decides)",
            minimum=-1, none=-1),
    Setting("capacity_gain", "", "capacity_gain", "the rate at which each region's congested capacity follows "
            "the measured outflows, in [0, 1] (0: off, the network file's MFDs; docs/model.md §8.10)", minimum=0),
    Setting("guide_period", "problem", "guide_period", "re-solve the long-horizon guide every this many steps, "
            "in stages of this many steps, and price the horizon's end by its marginal values (0: no guide; "
            "docs/model.md §8.4)", minimum=0),
    Setting("guide_horizon", "problem", "guide_horizon", "steps the long-horizon guide covers", minimum=1),
    Setting("fulfilment", "problem", "fulfilment", "EV charging demand at the horizon's end: a penalty (rolling "
            "horizon) or hard (open loop)", ("penalty", "hard")),
    Setting("unfulfilled_weight", "problem", "unfulfilled_weight", "penalty per unfulfilled charging demand at "
            "the horizon's end, vehicle-steps (-1: the default for the terminal cost in force)", none=-1.0),
    Setting("wdm_buffer_weight", "problem", "wdm_buffer_weight", "wdm: a buffered vehicle costs this many times "
            "one in the network", minimum=0),
    Setting("control_period", "", "control_period", "re-solve every this many steps, executing the plan in "
            "between", minimum=1),
    Setting("execution", "", "execution", "a held plan's later steps as shares at the predicted or the measured "
            "state", EXECUTIONS),
    Setting("solver_route", "solver", "route", "LP solver route", ROUTES, flag="--solver"),
    Setting("time_limit_s", "solver", "time_limit_s", "the deadline of a solve, s: a node's solve stops there "
            "and the last plan is kept; an offline run's solves are counted against it", minimum=0, above=True,
            flag="--time-limit"),
    Setting("guard_time_limit_s", "solver", "guard_time_limit_s", "offline runs: a solve stops only at its "
            "iteration budgets, and at this many seconds as a guard against a hung solver (0: a node's rule, the "
            "solve stops at time_limit_s; a run that steps its own plant then guards at OFFLINE_GUARD_S = 600 s, or "
            "at time_limit_s if longer)", minimum=0, none=0.0, flag="--guard-time-limit"),
    Setting("solver_threads", "solver", "threads", "solver threads", minimum=1),
    Setting("warm_iteration_limit", "solver", "warm_iteration_limit", "route highs: dual simplex iterations of a "
            "warm start before the interior point takes over (a count, so the choice does not depend on the "
            "machine's load; -1: from the LP's size)", minimum=-1, none=-1, flag="--warm-iterations"),
    Setting("cold_iteration_limit", "solver", "cold_iteration_limit", "route highs: the same for a dual simplex "
            "started without a basis (-1: from the LP's size)", minimum=-1, none=-1),
    Setting("ipm_iteration_limit", "solver", "ipm_iteration_limit", "HiGHS's interior point: at most this many "
            "iterations", minimum=1),
    Setting("crossover", "solver", "crossover", "interior point's crossover to a basic solution, for cold solves",
            CROSSOVER),
    Setting("dual_edge_weight", "solver", "dual_edge_weight", "HiGHS's dual simplex pricing", tuple(EDGE_WEIGHTS)),
    Setting("dual_cost_perturbation", "solver", "dual_cost_perturbation", "HiGHS's dual simplex cost perturbation "
            "multiplier (0: none)", minimum=0),
)


def node_params(param_type, config: CoordinatorConfig | None = None) -> tuple:
    """The coordinator node's parameter rows (`param_type`: `mfd_msgs_py.ros_node.Param`), defaults from `config`."""
    return tuple(param_type(s.name, s.to_ros(s.default(config)), s.help, s.choices, s.minimum, s.above)
                 for s in SETTINGS)


def from_params(values, base: CoordinatorConfig | None = None) -> CoordinatorConfig:
    """The configuration of a node's (checked) parameter values, any object with the settings' names as attributes."""
    base = base or CoordinatorConfig()
    return base.replace(**{s.name: s.from_ros(getattr(values, s.name)) for s in SETTINGS})


def _clearance(text: str) -> tuple[str, ...]:
    if text.strip() == "none":
        return ()
    parts = [p.strip() for p in text.split(",") if p.strip()]
    unknown = [p for p in parts if p not in CLEARANCE]
    if unknown or not parts:
        raise argparse.ArgumentTypeError(f"unknown {', '.join(unknown) or 'empty list'} "
                                         f"(from {', '.join(CLEARANCE)}, or none)")
    return tuple(p for p in CLEARANCE if p in parts)


def _boolean(text: str) -> bool:
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"true or false, got {text!r}")
    return text.lower() == "true"


def _flag_type(s: Setting, default):
    if isinstance(default, tuple):
        return _clearance
    if isinstance(default, bool):
        return _boolean
    kind = type(default) if default is not None else type(s.none)

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
        if s.none is not None and value == s.none:
            return None
        if s.minimum is not None and not (value > s.minimum if s.above else value >= s.minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if s.above else '>='} {s.minimum:g}, got {text!r}")
        return value

    return parse


def add_arguments(parser, base: CoordinatorConfig | None = None, skip: tuple[str, ...] = (), notes=None) -> None:
    """Add a flag per setting (but `skip`) to an argparse parser; every flag defaults to "not given" (None).

    `from_args` lays the given ones over a base configuration, so a command
    can choose its base (the open loop's solver, say) after parsing.  `notes`:
    extra help text per setting name.
    """
    notes = notes or {}
    group = parser.add_argument_group("coordinator (CoordinatorConfig; defaults from its settings)")
    for s in SETTINGS:
        if s.name in skip:
            continue
        default = s.default(base)
        if isinstance(default, tuple):
            shown, metavar = ",".join(default) or "none", "LIST"
        elif isinstance(default, bool):
            shown, metavar = str(default).lower(), "true|false"
        else:
            shown = s.to_ros(default)
            metavar = "N" if isinstance(shown, int) else "X"
        extra = f"; {notes[s.name]}" if s.name in notes else ""
        group.add_argument(s.option, dest=f"config_{s.name}", type=_flag_type(s, default),
                           choices=s.choices or None, metavar=None if s.choices else metavar,
                           help=f"{s.help} (default: {shown}{extra})")


def given_settings(args) -> dict:
    """The coordinator settings given on the command line, by flat name."""
    return {s.name: getattr(args, f"config_{s.name}") for s in SETTINGS
            if getattr(args, f"config_{s.name}", None) is not None}


def from_args(args, base: CoordinatorConfig | None = None) -> CoordinatorConfig:
    """`base` (default `CoordinatorConfig()`) with the settings given on the command line (`add_arguments`)."""
    return (base or CoordinatorConfig()).replace(**given_settings(args))


def open_loop_config(net: Network, strategy: str, horizon: int | None = None,
                     solver: SolverSettings | None = None) -> CoordinatorConfig:
    """One solve over `horizon` steps (default: the run length), the demand known, hard EV fulfilment."""
    problem = ProblemSettings(horizon=horizon or net.max_steps, strategy=strategy, fulfilment="hard")
    return CoordinatorConfig(problem, solver or OPEN_LOOP_SOLVER, control_period=None)
