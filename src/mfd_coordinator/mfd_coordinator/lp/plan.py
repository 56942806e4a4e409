"""An optimal plan (LP solution) turned into plant commands, one per planned step.

The plant sends from each layer (r, d, l) at most its sending flow S_rdl, its
proportional share of the region's MFD outflow (`mfd_model.laws.sending_flow`),
and holds what the command does not send.  So a planned flow becomes a share
of S_rdl, not of the planned outflow: the plant then moves exactly the
planned vehicles and holds the rest, as the plan does.

Shares are computed against a *basis* state: at step 0 the measured state the
plan was solved from; at a later step either the state the plan predicted for
it (``execution="predicted"``, the default) or the state measured when the step
comes (``execution="measured"``: the plan's flows in vehicles, applied as
``min(plan, what is there)``).  Denominators:

* route / charge / exit: S_rdl of the basis; a planned zero is a hold (share 0);
* connections: the planned ones are served from the step's arrivals first
  (``connect``: their share of the arrivals, 1 where none arrive), the rest
  from the queue (``queue_release``: their share of the basis queue, 1 where
  the basis queue is empty: there is nothing to hold, and a queued EV met
  there anyway connects as soon as a charger is free);
* admission: planned admissions over the vehicles available at the origin
  (buffer + the step's demand), 1 where none are.

Where the plan sends more from a layer than the basis lets it (a congested
region after step 0, where the LP's per-layer bound is looser than one speed
per region), the excess goes to the region's other moving layers, keeping
the planned regional outflow (`_within_sending_flows`); what still exceeds
is scaled down (`clamped_command`).

A held plan's later step is also kept from filling a region beyond the
vehicles the plan predicted for it after that step (`_no_fuller_than_planned`,
against the measured state): where the plant has fallen behind the plan (a
congested region sends less than the LP's per-layer bounds assumed), the
step's inflows into that region (transfers, and admissions unless the
strategy admits all) are scaled down to what keeps it at the plan's
occupancy.  Vehicles so held stay upstream, where the same rule applies at
the next step, so a shortfall backs up towards the origins' buffers instead
of into a jam.  Outflows, exits and station arrivals are never cut.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mfd_coordinator.lp.index_map import IndexMap
from mfd_coordinator.lp.problem import LPParameters
from mfd_model.command import PlantCommand, clamped_command, default_command, validate_command
from mfd_model.laws import commanded_flows, sending_flow
from mfd_model.network import Network
from mfd_model.state import PlantState

ZERO_FLOW = 1e-6  # vehicles
EXECUTIONS = ("predicted", "measured")


@dataclass
class Plan:
    """The commands of one solve, for steps start_step .. start_step + len - 1."""

    start_step: int
    commands: "PlannedCommands"
    objective: float
    status: str
    predicted_vehicles: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (H, R) after each step
    values: dict = field(default_factory=dict, repr=False)  # the LP solution, per variable (H, ...)

    def command_at(self, step: int, state: PlantState | None = None) -> PlantCommand | None:
        """The planned command for `step`; None outside the plan or if it cannot be made valid.

        `state`, the measured state at `step`, is the basis of the shares when
        the plan executes against measured states.
        """
        j = step - self.start_step
        if not 0 <= j < len(self.commands):
            return None
        try:
            return self.commands.command(j, state)
        except ValueError:  # the caller falls back as for a missing plan step
            return None

    def predicted_at(self, step: int) -> np.ndarray | None:
        """(R,) vehicles per region the plan predicts after `step`; None outside the plan."""
        j = step - self.start_step
        return self.predicted_vehicles[j] if 0 <= j < len(self.predicted_vehicles) else None

    @property
    def predicted_density(self) -> np.ndarray:
        """(H, R) veh/km the plan predicts after each step."""
        return self.predicted_vehicles / self.commands.net.length_km

    @property
    def valid_until(self) -> int:
        return self.start_step + len(self.commands) - 1


def _ratio(num, den, fallback):
    ok = den > ZERO_FLOW
    safe = np.where(ok, den, 1.0)
    return np.where(ok, num / safe, fallback)


class PlannedCommands(Sequence):
    """A plan's commands, each built, clamped and validated when first asked for.

    A control period of M uses M of the H planned steps (more only while a
    failed solve falls back on the plan), so building all H on every solve
    would be wasted work.
    """

    def __init__(self, net: Network, lay: IndexMap, flows: dict, basis: dict, execution: str, admit_all: bool,
                 predicted: np.ndarray | None = None, guard: bool = True, unplanned: np.ndarray | None = None):
        if execution not in EXECUTIONS:
            raise ValueError(f"execution: {execution!r} (one of {', '.join(EXECUTIONS)})")
        self.net = net
        self._lay = lay
        self._flows = flows  # per step, flat LP layouts
        self._basis = basis  # predicted state at the start of each step: n (R,D,G), buffer, queue, demand
        # (steps, R) vehicles per region the plan predicts after each step
        self.predicted = predicted
        # a later step against a measured state fills no region beyond `predicted`
        self._guard = guard and predicted is not None
        self.execution = execution
        self._admit_all = admit_all
        # (M,) layers the LP has no variable for (`problem.unplanned_layers`): the default command's shares
        self._unplanned = unplanned if unplanned is not None and unplanned.any() else None
        self._default = default_command(net) if self._unplanned is not None else None
        self._cache: dict[int, PlantCommand] = {}

    @property
    def layout(self) -> IndexMap:
        return self._lay

    def __len__(self) -> int:
        return len(self._flows["admit"])

    def __getitem__(self, j: int) -> PlantCommand:
        if j < 0:
            j += len(self)
        return self.command(j)

    def command(self, j: int, state: PlantState | None = None) -> PlantCommand:
        """Command of planned step j; against `state` if the plan executes on measured states."""
        if not 0 <= j < len(self):
            raise IndexError(j)
        if j > 0 and state is not None and self.execution == "measured":
            lay = self._lay
            basis = {
                "n": state.n,
                "buffer": state.buffer.reshape(-1),
                "queue": state.queue.reshape(-1)[lay.ev_layers],
                "demand": self._basis["demand"][j],
            }
            cmd = self._build(j, basis)
        else:
            if j not in self._cache:
                self._cache[j] = self._build(j, {k: v[j] for k, v in self._basis.items()})
            cmd = self._cache[j]
        if j > 0 and state is not None and self._guard:
            return self._no_fuller_than_planned(cmd, j, state)
        return cmd

    def _no_fuller_than_planned(self, cmd: PlantCommand, j: int, state: PlantState) -> PlantCommand:
        """`cmd` with each region's inflows cut to what keeps it at the plan's occupancy after step j.

        What the command makes the plant do at the measured state: each region
        loses its outflow (shares of the measured sending flows), gains the EVs
        due off its chargers, and receives the inflows (transfers in,
        admissions).  Where that would leave more vehicles than the plan
        predicts, the inflows are scaled down by one factor per receiving
        region, to zero at most. Step 0 needs no such guard: the LP bounds it
        by the measured sending flows.
        """
        net, lay = self.net, self._lay
        dst = net.edges[:, 1]
        crossing, out_r = commanded_flows(net, sending_flow(net, state.n), cmd)
        available = state.buffer + self._basis["demand"][j].reshape(state.buffer.shape)
        in_r = np.bincount(dst, crossing, lay.R)
        np.add.at(in_r, net.origins, (available * cmd.admission).sum(axis=(1, 2)))
        released_r = state.release[..., 0].sum(axis=(1, 2))
        room = np.maximum(self.predicted[j] - (state.n.sum(axis=(1, 2)) - out_r + released_r), 0.0)
        cut = in_r > room + ZERO_FLOW
        if not cut.any():
            return cmd
        factor = np.where(cut, room / np.where(cut, in_r, 1.0), 1.0)
        guarded = cmd.copy()
        guarded.route *= factor[dst][:, None, None]
        if not self._admit_all:  # without demand management the origins admit what they can
            guarded.admission *= factor[net.origins][:, None, None]
        return guarded

    def _within_sending_flows(self, f: dict, send: np.ndarray) -> dict:
        """The step's flows with no layer sending more than its sending flow, the region's total kept.

        After step 0 the LP bounds each layer only by its free-flow speed, so
        in a region near critical density a plan may give one layer more than
        its share of the region's outflow; the plant cannot (one speed per
        region). The excess goes to the region's other moving layers (a
        layer the plan holds entirely stays held), in proportion to what they
        can still send, each keeping its planned split over boundaries,
        charging and exit. At step 0 nothing changes: the LP bounds it by the
        sending flows themselves.
        """
        lay = self._lay
        out = f["transfer"] @ lay.edge_out.T + f["to_station"] @ lay.ev_to_layer.T + f["exit"] @ lay.exit_to_layer.T
        sent = np.minimum(out, send)
        moving = out > ZERO_FLOW
        spare = np.where(moving, send - sent, 0.0)
        deficit_r = (out - sent) @ lay.layer_region.T
        spare_r = spare @ lay.layer_region.T
        fill = np.minimum(1.0, _ratio(deficit_r, spare_r, 0.0)) @ lay.layer_region  # (M,) per layer
        factor = _ratio(sent + spare * fill, out, 1.0)
        if np.allclose(factor, 1.0, rtol=0.0, atol=1e-12):
            return f
        return {
            **f,
            "transfer": f["transfer"] * factor[lay.edge_layer_src],
            "to_station": f["to_station"] * factor[lay.ev_layers],
            "exit": f["exit"] * factor[lay.exit_layers],
        }

    def _build(self, j: int, basis: dict) -> PlantCommand:
        net, lay = self.net, self._lay
        R, D, G, E, O = lay.R, lay.D, lay.G, lay.E, lay.O
        send = sending_flow(net, basis["n"]).reshape(-1)  # (M,)
        f = self._within_sending_flows({k: v[j] for k, v in self._flows.items()}, send)
        route = _ratio(f["transfer"], send[lay.edge_layer_src], 0.0)
        charge = np.zeros(R * D * G)
        charge[lay.ev_layers] = _ratio(f["to_station"], send[lay.ev_layers], 0.0)
        exit_ = _ratio(f["exit"], send[lay.exit_layers], 0.0)
        direct = np.minimum(f["connect"], f["to_station"])
        connect = np.ones(R * D * G)
        connect[lay.ev_layers] = _ratio(direct, f["to_station"], 1.0)
        queue_release = np.ones(R * D * G)
        queue_release[lay.ev_layers] = _ratio(f["connect"] - direct, basis["queue"], 1.0)
        available = basis["buffer"] + basis["demand"]
        admission = np.ones(O * D * G) if self._admit_all else _ratio(f["admit"], available, 1.0)
        cmd = PlantCommand(
            admission=admission.reshape(O, D, G),
            route=route.reshape(E, D, G),
            charge=charge.reshape(R, D, G),
            exit=exit_,
            queue_release=queue_release.reshape(R, D, G),
            connect=connect.reshape(R, D, G),
        )
        if self._unplanned is not None:
            cmd = self._default_where_unplanned(cmd)
        # shares above 1 (the plan sends more than the basis has) are scaled
        # down, the solver's float dust clipped; then the command is exact
        cmd = clamped_command(net, cmd)
        validate_command(net, cmd)
        return cmd

    def _default_where_unplanned(self, cmd: PlantCommand) -> PlantCommand:
        """`cmd` with the default command's shares in the layers the LP has no variable for.

        The LP can only say 0 for them, which a plant would execute as a hold for good.
        """
        lay, dflt, m = self._lay, self._default, self._unplanned
        cells = m.reshape(lay.R, lay.D, lay.G)
        edge_cells = m[lay.edge_layer_src].reshape(lay.E, lay.D, lay.G)
        cmd.route[edge_cells] = dflt.route[edge_cells]
        for name in ("charge", "connect", "queue_release"):
            getattr(cmd, name)[cells] = getattr(dflt, name)[cells]
        return cmd

    @classmethod
    def from_solution(
        cls,
        net: Network,
        lay: IndexMap,
        values: dict,
        params: LPParameters,
        admit_all: bool = False,
        steps: int | None = None,
        execution: str = "predicted",
        guard: bool = True,
        unplanned: np.ndarray | None = None,
    ) -> "PlannedCommands":
        """Commands for the first `steps` (default all) planned steps of an LP solution, built lazily.

        `guard`: a later step asked for against a measured state fills no region
        beyond the plan's prediction (module docstring). Raises ValueError at once
        if the solution is not finite or its first command is not valid, so a bad
        plan is refused when it is made.
        """
        H = values["n"].shape[0]
        steps = H if steps is None else min(steps, H)
        for name in ("n", "transfer", "to_station", "exit", "connect", "admit", "buffer", "queue"):
            if not np.all(np.isfinite(values[name][:steps])):
                raise ValueError(f"{name}: the solution is not finite")
        flows = {k: np.maximum(values[k][:steps], 0.0) for k in ("transfer", "to_station", "exit", "connect", "admit")}
        n_at = np.vstack([params.n0[None], np.maximum(values["n"][: steps - 1], 0.0)])
        basis = {
            "n": n_at.reshape(steps, lay.R, lay.D, lay.G),
            "buffer": np.vstack([params.buffer0[None], values["buffer"][: steps - 1]]),
            "queue": np.vstack([params.queue0[None], values["queue"][: steps - 1]]),
            "demand": params.demand[:steps],
        }
        predicted = np.maximum(values["n"][:steps], 0.0) @ lay.layer_region.T
        cmds = cls(net, lay, flows, basis, execution, admit_all, predicted, guard, unplanned)
        cmds[0]  # noqa: B018 -- the command applied now is checked when the plan is made
        return cmds
