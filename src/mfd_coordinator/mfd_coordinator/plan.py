"""An optimal plan (LP solution) turned into plant commands, one per planned step.

Shares are the planned flows divided by what they share: admission by the
vehicles available at the origin (buffer + demand), routing / charging / exit
by the layer's planned outflow, queue release by the planned queue.  Zero-flow
rule: where the planned denominator is below `ZERO_FLOW` vehicles the share is
that of the default command (shortest path; EVs charge where they are; queue
released as chargers free up; admit all), so a command is never NaN.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mfd_sim.command import PlantCommand, clamped_command, default_command, validate_command
from mfd_sim.network import Network

from .layout import Layout
from .problem import LPParameters

ZERO_FLOW = 1e-6  # vehicles


@dataclass
class Plan:
    """The commands of one solve, for steps start_step .. start_step + len - 1."""

    start_step: int
    commands: Sequence[PlantCommand]
    objective: float
    status: str
    predicted_density: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (H, R)

    def command_at(self, step: int) -> PlantCommand | None:
        """The planned command for `step`; None outside the plan or if it cannot be made valid."""
        j = step - self.start_step
        if not 0 <= j < len(self.commands):
            return None
        try:
            return self.commands[j]
        except ValueError:  # the caller falls back as for a missing plan step
            return None

    @property
    def valid_until(self) -> int:
        return self.start_step + len(self.commands) - 1


def _ratio(num, den, fallback):
    ok = den > ZERO_FLOW
    safe = np.where(ok, den, 1.0)
    return np.where(ok, num / safe, fallback)


class PlannedCommands(Sequence):
    """A plan's commands, each clamped and validated when first asked for.

    A control period of M uses M of the H planned steps (more only while a
    failed solve falls back on the plan), so building all H on every solve
    would be wasted work.
    """

    def __init__(self, net: Network, shares: dict):
        self._net = net
        self._shares = shares
        self._cache: dict[int, PlantCommand] = {}

    def __len__(self) -> int:
        return len(self._shares["admission"])

    def __getitem__(self, j: int) -> PlantCommand:
        if j < 0:
            j += len(self)
        if not 0 <= j < len(self):
            raise IndexError(j)
        if j not in self._cache:
            cmd = PlantCommand(**{k: v[j] for k, v in self._shares.items()})
            # every layer's shares are its planned flows over their sum, or the default
            # command's (zero-flow rule), so clipping the solver's float dust and
            # rescaling to a sum of exactly 1 is all that is left to do
            cmd = clamped_command(self._net, cmd)
            validate_command(self._net, cmd)
            self._cache[j] = cmd
        return self._cache[j]


def planned_commands(
    net: Network,
    lay: Layout,
    values: dict,
    params: LPParameters,
    admit_all: bool = False,
    steps: int | None = None,
) -> PlannedCommands:
    """Commands for the first `steps` (default all) planned steps of an LP solution, built lazily.

    Raises ValueError at once if the solution is not finite or its first
    command is not valid, so a bad plan is refused when it is made.
    """
    H = values["n"].shape[0]
    steps = H if steps is None else min(steps, H)
    for name in ("n", "transfer", "to_station", "exit", "connect", "admit", "buffer", "queue"):
        if not np.all(np.isfinite(values[name][:steps])):
            raise ValueError(f"{name}: the solution is not finite")
    R, D, G, E, O = lay.R, lay.D, lay.G, lay.E, lay.O
    default = default_command(net)
    x = np.maximum(values["transfer"][:steps], 0.0)
    ch = np.maximum(values["to_station"][:steps], 0.0)
    ex = np.maximum(values["exit"][:steps], 0.0)
    conn = np.maximum(values["connect"][:steps], 0.0)
    adm = np.maximum(values["admit"][:steps], 0.0)
    buf_at = np.vstack([params.buffer0[None], values["buffer"][: steps - 1]])
    que_at = np.vstack([params.queue0[None], values["queue"][: steps - 1]])
    out = x @ lay.edge_out.T + ch @ lay.ev_to_layer.T + ex @ lay.exit_to_layer.T  # (steps, M)

    out_e = out[:, lay.edge_layer_src]
    route = _ratio(x, out_e, default.route.reshape(-1)[None, :]).reshape(steps, E, D, G)
    ev_out = out[:, lay.ev_layers]
    charge = np.zeros((steps, R * D * G))
    charge[:, lay.ev_layers] = _ratio(ch, ev_out, default.charge.reshape(-1)[lay.ev_layers][None, :])
    exit_ = _ratio(ex, out[:, lay.exit_layers], default.exit[None, :])
    # queue release: the planned connections not served by this step's arrivals
    from_queue = np.maximum(conn - ch, 0.0)
    queue_release = np.ones((steps, R * D * G))
    queue_release[:, lay.ev_layers] = _ratio(from_queue, que_at, 1.0)
    available = buf_at + params.demand[:steps]
    admission = np.ones_like(adm) if admit_all else _ratio(adm, available, 1.0)
    cmds = PlannedCommands(net, dict(
        admission=admission.reshape(steps, O, D, G),
        route=route,
        charge=charge.reshape(steps, R, D, G),
        exit=exit_,
        queue_release=queue_release.reshape(steps, R, D, G),
    ))
    cmds[0]  # noqa: B018 -- the command applied now is checked when the plan is made
    return cmds


def plan_commands(
    net: Network,
    lay: Layout,
    values: dict,
    params: LPParameters,
    admit_all: bool = False,
    steps: int | None = None,
) -> list[PlantCommand]:
    """Every command of `planned_commands`, built now."""
    return list(planned_commands(net, lay, values, params, admit_all, steps))
