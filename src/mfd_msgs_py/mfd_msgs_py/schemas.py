"""The message kinds of the suite, versioned by their ``schema`` field.

Every message is one JSON object on a std_msgs/String topic.  Arrays are
nested lists in the index order of the network (see `Dims`); counts are
vehicles (not densities, except `MetricsMsg.density`), steps are sampling
steps of T_s.  SCHEMAS.md documents each field with an example.

A change that old readers would misread (a renamed, removed or re-meant
field) bumps the version; readers refuse other versions rather than guess.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .codec import MessageError, decode_as, encode_as, parse, spec, validate
from .dims import Dims

STATE = "mfd/state@2"
FORECAST = "mfd/forecast@1"
COMMAND = "mfd/command@2"
METRICS = "mfd/metrics@1"
COORDINATOR_CONFIG = "mfd/coordinator_config@1"
LEASE = "mfd/lease@1"
LEASE_ROLES = ("active", "standby")


class _Message:
    SCHEMA: ClassVar[str]
    READS: ClassVar[tuple] = ()  # earlier versions this build still reads

    @staticmethod
    def cross_check(values: dict) -> None:
        """Rules between fields, run after every field passed its own checks."""


@dataclass(eq=False)
class StateMsg(_Message):
    """Simulator -> coordinator: the plant state at the start of step ``step``."""

    SCHEMA: ClassVar[str] = STATE
    # @1 is @2 without `outflow`: read, with outflow None
    READS: ClassVar[tuple] = ("mfd/state@1",)
    network: str = spec("network")
    step: int = spec("int")
    sim_time_s: float = spec("number")
    region_ids: tuple = spec("ids", ids="region_ids")
    origin_ids: tuple = spec("ids", ids="origin_ids")
    destination_ids: tuple = spec("ids", ids="destination_ids")
    n: np.ndarray = spec("array", axes=("R", "D", "G"))
    buffer: np.ndarray = spec("array", axes=("O", "D", "G"))
    queue: np.ndarray = spec("array", axes=("R", "D", "G"))
    release: np.ndarray = spec("array", axes=("R", "D", "G", "S"))
    requested: float = spec("number")
    exited: float = spec("number")
    ev_requested: float = spec("number")
    connected: float = spec("number")
    # vehicles that left each region during step k-1, as the plant measured them; absent: not measured
    outflow: np.ndarray | None = spec("array", axes=("R",), optional=True)


@dataclass(eq=False)
class ForecastMsg(_Message):
    """Demand forecast: ``demand[k]`` vehicles request entry during step start_step + k."""

    SCHEMA: ClassVar[str] = FORECAST
    network: str = spec("network")
    start_step: int = spec("int")
    demand: np.ndarray = spec("array", axes=("steps", "O", "D", "G"))

    @staticmethod
    def cross_check(values: dict) -> None:
        if values["demand"].shape[0] == 0:
            raise MessageError("demand", "empty forecast, need at least one step")


@dataclass(eq=False)
class CommandMsg(_Message):
    """Coordinator -> simulator: shares to apply in steps valid_from_step..valid_until_step.

    Both ends are inclusive.  The arrays are `mfd_model.command.PlantCommand`.
    Version 2 (perimeter metering): route, charge and exit are shares of each
    layer's sending flow and sum to *at most* 1 per (region, destination,
    group); the rest is held in the region (version 1 required a sum of 1).
    ``edges`` is the order of the ``route`` edge axis.  That the sums stay
    within 1 is the plant's check (`validate_command`), since it needs the
    network's edge structure.
    """

    SCHEMA: ClassVar[str] = COMMAND
    network: str = spec("network")
    valid_from_step: int = spec("int")
    valid_until_step: int = spec("int")
    strategy: str = spec("text")
    horizon: int = spec("int", minimum=1)
    status: str = spec("text")
    objective: float | None = spec("number", rule="objective", nullable=True)
    solve_time_s: float = spec("number")
    edges: tuple = spec("edges")
    admission: np.ndarray = spec("array", rule="share", axes=("O", "D", "G"))
    route: np.ndarray = spec("array", rule="share", axes=("E", "D", "G"))
    charge: np.ndarray = spec("array", rule="share", axes=("R", "D", "G"))
    exit: np.ndarray = spec("array", rule="share", axes=("D",))
    queue_release: np.ndarray = spec("array", rule="share", axes=("R", "D", "G"))
    connect: np.ndarray = spec("array", rule="share", axes=("R", "D", "G"))

    @staticmethod
    def cross_check(values: dict) -> None:
        start, end = values["valid_from_step"], values["valid_until_step"]
        if end < start:
            raise MessageError("valid_until_step", f"{end} is before valid_from_step {start}")


@dataclass(eq=False)
class MetricsMsg(_Message):
    """Simulator -> loggers: what happened during step ``step`` (vehicles, after the step).

    Field names follow `mfd_sim.plant.StepRecord`, so a record encodes as it is;
    ``exited`` is the vehicles that exited during this step.
    """

    SCHEMA: ClassVar[str] = METRICS
    network: str = spec("network")
    step: int = spec("int")
    in_network: float = spec("number")
    in_buffers: float = spec("number")
    in_queues: float = spec("number")
    on_chargers: float = spec("number")
    exited: float = spec("number")
    conservation_rel_error: float = spec("number")
    density: np.ndarray = spec("array", axes=("R",))
    queue: np.ndarray = spec("array", axes=("R",))
    charging: np.ndarray = spec("array", axes=("R",))


@dataclass(eq=False)
class CoordinatorConfigMsg(_Message):
    """Coordinator -> recorders: the configuration its commands are made with, once at start (latched).

    ``config`` is `mfd_coordinator.config.CoordinatorConfig.as_dict()`: a bag
    that holds it can be re-run with exactly those settings (`mfd-replay
    coordinator`).  Its meaning is checked by the reader, its shape here.
    """

    SCHEMA: ClassVar[str] = COORDINATOR_CONFIG
    network: str = spec("network")
    config: dict = spec("object")


@dataclass(eq=False)
class LeaseMsg(_Message):
    """Coordinator -> coordinators: a heartbeat saying who holds the right to command.

    ``role`` "active": the sender holds the lease of ``term`` and publishes the
    commands; "standby": it follows the states and publishes none (a holder
    that is deactivated sends "standby" once, giving the lease up at once).
    ``rank`` orders claims of equal term (0, a primary, before 1, a standby);
    `mfd_coordinator.lease` is the rule.
    """

    SCHEMA: ClassVar[str] = LEASE
    network: str = spec("network")
    node: str = spec("text")
    role: str = spec("text")
    term: int = spec("int")
    rank: int = spec("int")

    @staticmethod
    def cross_check(values: dict) -> None:
        if values["role"] not in LEASE_ROLES:
            raise MessageError("role", f"{values['role'][:40]!r} is not one of {', '.join(LEASE_ROLES)}")


MESSAGE_TYPES: dict[str, type] = {
    cls.SCHEMA: cls for cls in (StateMsg, ForecastMsg, CommandMsg, MetricsMsg, CoordinatorConfigMsg, LeaseMsg)
}

Message = StateMsg | ForecastMsg | CommandMsg | MetricsMsg | CoordinatorConfigMsg | LeaseMsg


def encode_state(state: Any = None, dims: Dims | None = None, **fields) -> str:
    """StateMsg, PlantState, dict, ... -> JSON; ``fields`` add or replace fields."""
    return encode_as(StateMsg, state, dims, fields)


def encode_forecast(forecast: Any = None, dims: Dims | None = None, **fields) -> str:
    return encode_as(ForecastMsg, forecast, dims, fields)


def encode_command(command: Any = None, dims: Dims | None = None, **fields) -> str:
    """CommandMsg, PlantCommand plus solve fields, dict, ... -> JSON."""
    return encode_as(CommandMsg, command, dims, fields)


def encode_metrics(metrics: Any = None, dims: Dims | None = None, **fields) -> str:
    """MetricsMsg, StepRecord, dict, ... -> JSON."""
    return encode_as(MetricsMsg, metrics, dims, fields)


def encode_coordinator_config(source: Any = None, dims: Dims | None = None, **fields) -> str:
    """CoordinatorConfigMsg, dict, ... -> JSON; ``config=...`` gives the configuration's dict."""
    return encode_as(CoordinatorConfigMsg, source, dims, fields)


def decode_coordinator_config(text: str | bytes, dims: Dims | None) -> CoordinatorConfigMsg:
    return decode_as(CoordinatorConfigMsg, text, dims)


def encode_lease(source: Any = None, dims: Dims | None = None, **fields) -> str:
    return encode_as(LeaseMsg, source, dims, fields)


def decode_lease(text: str | bytes, dims: Dims | None) -> LeaseMsg:
    return decode_as(LeaseMsg, text, dims)


def decode_state(text: str | bytes, dims: Dims | None) -> StateMsg:
    """JSON -> StateMsg; with ``dims=None`` shapes and ids are not checked against a network."""
    return decode_as(StateMsg, text, dims)


def decode_forecast(text: str | bytes, dims: Dims | None) -> ForecastMsg:
    return decode_as(ForecastMsg, text, dims)


def decode_command(text: str | bytes, dims: Dims | None) -> CommandMsg:
    return decode_as(CommandMsg, text, dims)


def decode_metrics(text: str | bytes, dims: Dims | None) -> MetricsMsg:
    return decode_as(MetricsMsg, text, dims)


def encode(msg: Message, dims: Dims | None = None) -> str:
    """Any message dataclass -> JSON."""
    return encode_as(type(msg), msg, dims, {})


def decode(text: str | bytes, dims: Dims | None = None) -> Message:
    """JSON of any kind -> its message dataclass (for bag tools and loggers)."""
    obj = parse(text)
    schema = obj.get("schema")
    name = schema.rpartition("@")[0] if isinstance(schema, str) else None
    for cls in MESSAGE_TYPES.values():
        if cls.SCHEMA.rpartition("@")[0] == name:
            return validate(cls, obj, dims)
    if schema is None:
        raise MessageError("schema", "missing field")
    raise MessageError("schema", f"unknown message kind {str(schema)[:80]!r}")
