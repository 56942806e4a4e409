"""The plant command: what the coordinator tells the network to do for one step.

All entries are shares in [0, 1], so a command stays meaningful when the
measured state differs from the one it was planned on:

* ``admission[o, d, l]``: share of the vehicles available at origin o (buffer
  plus new demand) that is admitted this step;
* ``route[e, d, l]``: share of the sending flow of (r, d, l) sent over directed
  edge e = (r, j) of ``Network.edges``;
* ``charge[r, d, l]``: share of the sending flow of (r, d, l), l >= 1, that
  heads for the charging station of r;
* ``exit[d]``: share of the group-0 sending flow of destination region d that exits;
* ``queue_release[r, d, l]``: share of the charging queue released to chargers;
* ``connect[r, d, l]``: share of the EVs arriving at r's station that connect
  at once (while chargers are free); the rest join the queue.

The sending flow of a layer is its proportional part of the region's MFD
outflow, S_rdl = (n_rdl / n_hat_r) Q(rho_hat_r) T_s (`model.sending_flow`).
For every (r, d, l) the outflow shares (route over r's edges, charge, exit)
sum to at most 1; the rest, ``1 - sum``, is held in the region this step
(perimeter metering: Geroliminis et al. 2013, with route guidance as in
Sirmatel & Geroliminis 2018). Held vehicles keep counting in their region's
density. The default command holds nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from mfd_model.laws import shortest_path_next_hop
from mfd_model.network import Network

SHARE_TOL = 1e-6


@dataclass
class PlantCommand:
    admission: np.ndarray  # (O, D, G)
    route: np.ndarray  # (E, D, G)
    charge: np.ndarray  # (R, D, G); group 0 column is 0
    exit: np.ndarray  # (D,)
    queue_release: np.ndarray  # (R, D, G)
    connect: np.ndarray  # (R, D, G); group 0 never arrives at a station

    def copy(self) -> "PlantCommand":
        return PlantCommand(*(np.array(a, dtype=float, copy=True) for a in self.arrays()))

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The share arrays, in COMMAND_FIELDS order."""
        return tuple(getattr(self, name) for name in COMMAND_FIELDS)


# the command's arrays by name, in field order: messages, bags and comparisons use this list
COMMAND_FIELDS = tuple(f.name for f in fields(PlantCommand))


def command_shapes(net: Network) -> dict[str, tuple]:
    R, D, G, E, O = net.n_regions, len(net.destinations), net.n_groups, len(net.edges), len(net.origins)
    return {
        "admission": (O, D, G),
        "route": (E, D, G),
        "charge": (R, D, G),
        "exit": (D,),
        "queue_release": (R, D, G),
        "connect": (R, D, G),
    }


def outflow_share_sum(net: Network, cmd: PlantCommand) -> np.ndarray:
    """(R, D, G) sum of the outflow shares of every (r, d, l): at most 1; 1 - sum is held."""
    total = np.zeros((net.n_regions, len(net.destinations), net.n_groups))
    np.add.at(total, net.edges[:, 0], cmd.route)
    total += cmd.charge
    total[net.destinations, np.arange(len(net.destinations)), 0] += cmd.exit
    return total


def sp_route_shares(net: Network, next_hop: np.ndarray | None = None) -> np.ndarray:
    """(E, D) 1 on the shortest-path next-hop edge of each (r, d), else 0."""
    hop = shortest_path_next_hop(net) if next_hop is None else next_hop
    src, dst = net.edges[:, 0], net.edges[:, 1]
    return (hop[src, :] == dst[:, None]).astype(float)


def default_command(net: Network) -> PlantCommand:
    """The command the plant applies when it has none, or the last one expired.

    No control: admit everything the origins can take; every vehicle follows
    its shortest path (hop count, ties to the lowest id); group 0 exits at its
    destination; an EV charges at the station of the region it is in (the
    nearest one), connecting at once if a charger is free, and queued EVs are
    connected as soon as a charger is free.
    """
    R, D, G = net.n_regions, len(net.destinations), net.n_groups
    shapes = command_shapes(net)
    sp = sp_route_shares(net)
    route = np.repeat(sp[:, :, None], G, axis=2)
    route[:, :, 1:] = 0.0
    charge = np.zeros((R, D, G))
    charge[:, :, 1:] = 1.0
    exit_ = np.ones(D)
    return PlantCommand(
        admission=np.ones(shapes["admission"]),
        route=route,
        charge=charge,
        exit=exit_,
        queue_release=np.ones(shapes["queue_release"]),
        connect=np.ones(shapes["connect"]),
    )


def connecting_at(cmd: PlantCommand, stations: np.ndarray) -> PlantCommand:
    """`cmd` with the given stations ((R,) bool) releasing their whole queue and connecting every arrival.

    The plant then connects at those stations as many EVs as their free chargers
    take, queued ones first; the other shares are unchanged.
    """
    if not np.any(stations):
        return cmd
    out = cmd.copy()
    out.queue_release[stations] = 1.0
    out.connect[stations] = 1.0
    return out


def validate_command(net: Network, cmd: PlantCommand) -> None:
    """Raise ValueError naming the field if `cmd` cannot be applied to `net`."""
    for name, shape in command_shapes(net).items():
        a = getattr(cmd, name)
        if not isinstance(a, np.ndarray) or a.shape != shape:
            got = getattr(a, "shape", type(a).__name__)
            raise ValueError(f"command.{name}: shape {got}, expected {shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"command.{name}: contains NaN or infinity")
        if (a < -SHARE_TOL).any() or (a > 1 + SHARE_TOL).any():
            raise ValueError(f"command.{name}: shares must lie in [0, 1]")
    if (cmd.charge[:, :, 0] > SHARE_TOL).any():
        raise ValueError("command.charge: group 0 has no charging demand, its share must be 0")
    total = outflow_share_sum(net, cmd)
    bad = np.argwhere(total > 1.0 + SHARE_TOL)
    if bad.size:
        r, d, l = bad[0]
        raise ValueError(
            f"command.route: outflow shares of region {net.region_ids[r]!r}, destination "
            f"{net.region_ids[net.destinations[d]]!r}, group {l} sum to {total[r, d, l]:.6g}, more than 1"
        )


def clamped_command(net: Network, cmd: PlantCommand) -> PlantCommand:
    """A copy of `cmd` with its shares made exact (clipped to [0, 1], sums at most 1).

    `validate_command` accepts shares up to SHARE_TOL outside the rules (float
    dust from a solver).  Applied as they are, such shares can move more
    vehicles than there are (an exit share of 1 + 5e-7 on a region that empties
    in one step leaves -5e-7 vehicles per vehicle), which the plant's invariant
    checks then reject.  So clip every share to [0, 1], zero group 0's charging
    share and scale down each (r, d, l) whose outflow shares sum to more than 1.
    """
    c = cmd.copy()
    for a in c.arrays():
        np.clip(a, 0.0, 1.0, out=a)
    c.charge[:, :, 0] = 0.0
    scale = 1.0 / np.maximum(outflow_share_sum(net, c), 1.0)
    c.route *= scale[net.edges[:, 0]]
    c.charge *= scale
    c.exit *= scale[net.destinations, np.arange(len(net.destinations)), 0]
    return c
