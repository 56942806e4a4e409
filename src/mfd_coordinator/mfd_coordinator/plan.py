"""An optimal plan (LP solution) turned into plant commands, one per planned step.

Shares are the planned flows divided by what they share: admission by the
vehicles available at the origin (buffer + demand), routing / charging / exit
by the layer's planned outflow, queue release by the planned queue.  Zero-flow
rule: where the planned denominator is below `ZERO_FLOW` vehicles the share is
that of the default command (shortest path; EVs charge where they are; queue
released as chargers free up; admit all), so a command is never NaN.
"""

from __future__ import annotations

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
    commands: list[PlantCommand]
    objective: float
    status: str
    predicted_density: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (H, R)

    def command_at(self, step: int) -> PlantCommand | None:
        j = step - self.start_step
        return self.commands[j] if 0 <= j < len(self.commands) else None

    @property
    def valid_until(self) -> int:
        return self.start_step + len(self.commands) - 1


def _ratio(num, den, fallback):
    ok = den > ZERO_FLOW
    safe = np.where(ok, den, 1.0)
    return np.where(ok, num / safe, fallback)


def plan_commands(
    net: Network,
    lay: Layout,
    values: dict,
    params: LPParameters,
    admit_all: bool = False,
    steps: int | None = None,
) -> list[PlantCommand]:
    """Commands for the first `steps` (default all) planned steps of an LP solution."""
    H = values["n"].shape[0]
    steps = H if steps is None else min(steps, H)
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
    charge_ev = _ratio(ch, ev_out, default.charge.reshape(-1)[lay.ev_layers][None, :])
    exit_ = _ratio(ex, out[:, lay.exit_layers], default.exit[None, :])
    # queue release: the planned connections not served by this step's arrivals
    from_queue = np.maximum(conn - ch, 0.0)
    release_ev = _ratio(from_queue, que_at, 1.0)
    available = buf_at + params.demand[:steps]
    admission = np.ones_like(adm) if admit_all else _ratio(adm, available, 1.0)

    cmds = []
    for j in range(steps):
        charge = np.zeros(R * D * G)
        charge[lay.ev_layers] = charge_ev[j]
        qrel = np.ones(R * D * G)
        qrel[lay.ev_layers] = release_ev[j]
        cmd = PlantCommand(
            admission=admission[j].reshape(O, D, G),
            route=route[j],
            charge=charge.reshape(R, D, G),
            exit=exit_[j],
            queue_release=qrel.reshape(R, D, G),
        )
        # every layer's shares are its planned flows over their sum, or the default
        # command's (zero-flow rule), so clipping the solver's float dust and
        # rescaling to a sum of exactly 1 is all that is left to do
        cmd = clamped_command(net, cmd)
        validate_command(net, cmd)
        cmds.append(cmd)
    return cmds

