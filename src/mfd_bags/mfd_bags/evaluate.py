"""Offline re-evaluation of a recorded run (no ROS): metrics again, or the coordinator again.

* `recorded_metrics`: the run's metrics (`mfd_model.metrics.summarise`) from the
  recorded metrics messages, with each step's demand from the cumulative
  ``requested`` counter of consecutive recorded states;
* `rerun_coordinator`: a fresh `Coordinator` answers every recorded state, in
  order, with the recorded forecast, and each new command is compared with
  the recorded command for the same step.  With the recorded configuration
  (the coordinator's /mfd/coordinator_config message, `recorded_config`) the
  differences are zero: the coordinator is deterministic, and its warm start
  sees the same sequence of problems as it did live.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mfd_bags.storage import Bag
from mfd_coordinator.config import CoordinatorConfig
from mfd_coordinator.ros.command_worker import covering_forecast, status_text
from mfd_model.command import COMMAND_FIELDS
from mfd_model.messages import command_from_msg, state_from_msg
from mfd_model.metrics import RunMetrics, summarise
from mfd_model.network import Network
from mfd_msgs_py import (
    COMMAND_TOPIC,
    COORDINATOR_CONFIG_TOPIC,
    FORECAST_TOPIC,
    METRICS_TOPIC,
    STATE_TOPIC,
    CommandMsg,
    Dims,
    MessageError,
    MetricsMsg,
    StateMsg,
    decode_command,
    decode_coordinator_config,
    decode_forecast,
    decode_metrics,
    decode_state,
)

_DECODERS = {
    STATE_TOPIC: decode_state,
    FORECAST_TOPIC: decode_forecast,
    COMMAND_TOPIC: decode_command,
    METRICS_TOPIC: decode_metrics,
    COORDINATOR_CONFIG_TOPIC: decode_coordinator_config,
}


@dataclass
class RecordedRun:
    """A bag's messages, decoded against a network; later messages of a step replace earlier ones."""

    states: dict[int, StateMsg] = field(default_factory=dict)
    forecasts: list = field(default_factory=list)  # ForecastMsg in recording order
    commands: dict[int, CommandMsg] = field(default_factory=dict)  # by valid_from_step
    metrics: dict[int, MetricsMsg] = field(default_factory=dict)
    config: dict | None = None  # the coordinator's configuration as it published it (the latest)
    invalid: list[tuple[str, str]] = field(default_factory=list)  # (topic, reason)


def _ranges(steps: list[int]) -> str:
    """[3, 4, 5, 9] -> '3-5, 9'."""
    out, start = [], None
    for i, k in enumerate(steps):
        if start is None:
            start = k
        if i + 1 == len(steps) or steps[i + 1] != k + 1:
            out.append(f"{start}" if start == k else f"{start}-{k}")
            start = None
    return ", ".join(out)


def missing_steps(run: RecordedRun, steps: int | None = None, commands: bool = True) -> dict[str, list[int]]:
    """What a complete recording of a run of `steps` steps lacks, per topic.

    Complete: the state at the start of every step 0..steps (the last is the
    final state) and a forecast published with each, the metrics of every
    step 0..steps-1 and, with `commands`, a command for every step 0..steps-1
    (a lock-step run in which every step got a fresh command; in timer mode,
    or after a lock-step timeout, a step may run on a held command and none
    was published for it). `steps` defaults to the last recorded state's step.
    """
    if steps is None:
        steps = max(run.states, default=-1)
    starts = {f.start_step for f in run.forecasts}
    want = {
        "state": (range(steps + 1), run.states),
        "forecast": (range(steps + 1), starts),
        "command": (range(steps) if commands else range(0), run.commands),
        "metrics": (range(steps), run.metrics),
    }
    return {name: [k for k in need if k not in have] for name, (need, have) in want.items()
            if any(k not in have for k in need)}


def gaps_text(missing: dict[str, list[int]]) -> str:
    """One line naming what is missing, e.g. 'command: steps 6-13 missing; state: step 20 missing'."""
    return "; ".join(f"{name}: step{'s' if len(ks) > 1 else ''} {_ranges(ks)} missing" for name, ks in missing.items())


def decode_run(bag: Bag, dims: Dims) -> RecordedRun:
    run = RecordedRun()
    for m in bag.messages:
        decoder = _DECODERS.get(m.topic)
        if decoder is None:
            continue
        try:
            msg = decoder(m.text, dims)
        except (MessageError, ValueError) as err:
            run.invalid.append((m.topic, str(err)))
            continue
        if m.topic == STATE_TOPIC:
            run.states[msg.step] = msg
        elif m.topic == FORECAST_TOPIC:
            run.forecasts.append(msg)
        elif m.topic == COMMAND_TOPIC:
            run.commands[msg.valid_from_step] = msg
        elif m.topic == COORDINATOR_CONFIG_TOPIC:
            run.config = msg.config
        else:
            run.metrics[msg.step] = msg
    return run


@dataclass
class RecordedStep:
    """The fields of `StepRecord` that `summarise` reads, rebuilt from messages."""

    demand: float
    exited: float
    in_network: float
    in_buffers: float
    in_queues: float
    on_chargers: float
    density: np.ndarray
    conservation_rel_error: float
    queue: np.ndarray  # (R,) EVs queued after the step
    charging: np.ndarray  # (R,) EVs on chargers after the step


def recorded_metrics(net: Network, run: RecordedRun) -> RunMetrics:
    """Metrics of the recorded steps 0..N-1; needs the states of steps 0..N."""
    return summarise(net, recorded_steps(run))


def recorded_steps(run: RecordedRun) -> list[RecordedStep]:
    """Each recorded step's `StepRecord` fields that the metrics read, from its metrics and the next state."""
    steps = sorted(run.metrics)
    if steps != list(range(len(steps))):
        raise ValueError(f"metrics: recorded steps are not 0..{len(steps) - 1} without gaps")
    missing = [k for k in range(len(steps) + 1) if k not in run.states]
    if missing:
        raise ValueError(f"state: step {missing[0]} not recorded (needed for the demand of the steps)")
    records = []
    for k in steps:
        m = run.metrics[k]
        after = run.states[k + 1]
        demand = after.requested - run.states[k].requested
        records.append(
            RecordedStep(
                demand, m.exited, m.in_network, m.in_buffers, m.in_queues, m.on_chargers, m.density,
                m.conservation_rel_error, after.queue.sum(axis=(1, 2)), after.release.sum(axis=(1, 2, 3)),
            )
        )
    return records


@dataclass
class CommandComparison:
    compared: int = 0
    missing_recorded: list[int] = field(default_factory=list)  # states without a recorded command
    no_forecast: list[int] = field(default_factory=list)
    max_abs_diff: dict[str, float] = field(default_factory=lambda: dict.fromkeys(COMMAND_FIELDS, 0.0))
    differing_steps: list[int] = field(default_factory=list)  # any share differs by more than tol
    status_mismatches: list[tuple[int, str, str]] = field(default_factory=list)  # (step, recorded, new)

    @property
    def max_diff(self) -> float:
        return max(self.max_abs_diff.values(), default=0.0)

    def as_dict(self) -> dict:
        return {
            "compared": self.compared,
            "max_abs_diff": self.max_diff,
            "max_abs_diff_by_field": self.max_abs_diff,
            "differing_steps": self.differing_steps,
            "status_mismatches": self.status_mismatches,
            "missing_recorded": self.missing_recorded,
            "no_forecast": self.no_forecast,
        }


def recorded_config(run: RecordedRun) -> CoordinatorConfig:
    """The configuration the recorded commands were made with.

    The coordinator's own record of it when the bag holds one; else (a bag of
    an older coordinator) the defaults with the strategy and horizon the
    recorded commands name.  A record without `station_hold_limit`, or no
    record, was made before coordinators had one: no limit.  Raises ValueError naming a
    setting the record gets wrong.
    """
    if run.config is not None:
        given = run.config if not isinstance(run.config, dict) else {"station_hold_limit": None, **run.config}
        return CoordinatorConfig.from_dict(given)
    first = next(iter(run.commands.values()), None)
    older = CoordinatorConfig(station_hold_limit=None)
    if first is None:
        return older
    return older.replace(strategy=first.strategy, horizon=first.horizon)


def rerun_coordinator(net: Network, run: RecordedRun, config: CoordinatorConfig | None = None,
                      tol: float = 1e-9) -> CommandComparison:
    """Answer every recorded state with a fresh coordinator; compare with the recorded commands.

    `config` defaults to the recorded one (`recorded_config`).  States
    without a recorded command (the final state) are still answered, to keep
    the warm start's sequence, but not compared.
    """
    coord = (config or recorded_config(run)).coordinator(net)
    out = CommandComparison()
    for k in sorted(run.states):
        forecast = covering_forecast(((f.start_step, f.demand) for f in run.forecasts), k)  # as the node picks it
        if forecast is None:
            out.no_forecast.append(k)
            continue
        decision = coord.step(state_from_msg(run.states[k]), forecast)
        new = decision.command
        rec = run.commands.get(k)
        if rec is None:
            out.missing_recorded.append(k)
            continue
        out.compared += 1
        old = command_from_msg(rec)
        worst = 0.0
        for name in COMMAND_FIELDS:
            d = float(np.max(np.abs(getattr(new, name) - getattr(old, name)), initial=0.0))
            out.max_abs_diff[name] = max(out.max_abs_diff[name], d)
            worst = max(worst, d)
        if worst > tol:
            out.differing_steps.append(k)
        new_status = status_text(decision.report)
        if new_status != rec.status:
            out.status_mismatches.append((k, rec.status, new_status))
    return out


def command_stats(run: RecordedRun) -> dict:
    """How the recorded commands were made: status counts and solve times."""
    times = np.array([c.solve_time_s for c in run.commands.values()])
    statuses: dict[str, int] = {}
    for c in run.commands.values():
        statuses[c.status] = statuses.get(c.status, 0) + 1
    return {
        "commands": len(run.commands),
        "statuses": statuses,
        "solve_time_mean_s": float(times.mean()) if times.size else 0.0,
        "solve_time_max_s": float(times.max()) if times.size else 0.0,
    }
