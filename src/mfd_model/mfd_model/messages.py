"""Plant objects <-> suite messages (mfd_msgs_py), for the nodes and the bag tools.

Encoding mostly passes the core objects as they are (the schemas' field names
follow PlantState, PlantCommand and StepRecord); what the core does not hold
(simulated time, validity window, solve status) is added here.  Decoding
copies the arrays, so a core object never aliases a message.
"""

from __future__ import annotations

import numpy as np

from mfd_model.command import COMMAND_FIELDS, PlantCommand
from mfd_model.network import Network
from mfd_model.state import PlantState
from mfd_msgs_py import MAX_OBJECTIVE, CommandMsg, Dims, StateMsg, encode_command, encode_forecast, encode_state


def dims_of(net: Network) -> Dims:
    return Dims.from_network(net)


def state_text(net: Network, state: PlantState, dims: Dims) -> str:
    return encode_state(state, dims, sim_time_s=state.step * net.sampling_time_s)


def forecast_text(start_step: int, demand: np.ndarray, dims: Dims) -> str:
    return encode_forecast(None, dims, start_step=int(start_step), demand=demand)


def state_from_msg(msg: StateMsg) -> PlantState:
    return PlantState(
        step=msg.step,
        n=np.array(msg.n, dtype=float),
        buffer=np.array(msg.buffer, dtype=float),
        queue=np.array(msg.queue, dtype=float),
        release=np.array(msg.release, dtype=float),
        requested=msg.requested,
        exited=msg.exited,
        ev_requested=msg.ev_requested,
        connected=msg.connected,
        outflow=None if msg.outflow is None else np.array(msg.outflow, dtype=float),
    )


def command_from_msg(msg: CommandMsg) -> PlantCommand:
    return PlantCommand(**{name: np.array(getattr(msg, name), dtype=float) for name in COMMAND_FIELDS})


def command_text(
    cmd: PlantCommand,
    dims: Dims,
    *,
    valid_from_step: int,
    valid_until_step: int,
    strategy: str,
    horizon: int,
    status: str,
    objective: float | None,
    solve_time_s: float,
) -> str:
    """A command message; a NaN objective (no solve) or a runaway one travels as null."""
    if objective is not None and not (np.isfinite(objective) and abs(objective) <= MAX_OBJECTIVE):
        objective = None
    return encode_command(
        cmd,
        dims,
        valid_from_step=int(valid_from_step),
        valid_until_step=int(valid_until_step),
        strategy=strategy,
        horizon=int(horizon),
        status=status[:256] or "unknown",
        objective=objective,
        solve_time_s=max(0.0, float(solve_time_s)),
    )
