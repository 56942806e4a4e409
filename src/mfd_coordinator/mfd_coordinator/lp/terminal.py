"""What the vehicles left at the horizon's end still cost (docs/model.md §4), as lower bounds.

The terminal cost-to-go (`ProblemSettings.terminal_cost`): `terminal_costs`, the
remaining time of a vehicle still counted after the horizon, and `charging_tail`, an
EV's charging time past it.  The clearance bounds (`ProblemSettings.terminal_clearance`):
`clearance_cuts` for a region or a buffer served at its capacity, and `shortest_charge`,
`charger_pools` and `_still_charging` for the chargers.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from mfd_coordinator.lp.index_map import IndexMap
from mfd_coordinator.lp.stages import stage_starts
from mfd_model.laws import free_flow_steps
from mfd_model.network import Network


def charging_tail(H: int, taus: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
    """(K, V) steps an EV connected in stage k (at step `start[k]`) spends on its charger after step H.

    Within the horizon, a step in a queue and a step on a charger cost the same,
    so without this term the LP is indifferent to *when* it connects an EV whose
    charge outlasts the horizon, and a rolling horizon keeps postponing it (EVs
    left queued forever). Counting the known charging time past step H makes
    connecting earlier strictly better, as it is in the infinite-horizon cost.
    """
    k = np.arange(H)[:, None] if start is None else np.asarray(start).reshape(-1, 1)
    return np.maximum(0, k + taus[None, :] - H).astype(float)


def terminal_costs(net: Network, lay: IndexMap) -> dict[str, np.ndarray]:
    """Lower bounds of the states a vehicle left at the horizon's end is still counted in.

    A vehicle counted after step H-1 that needs T steps to leave the network
    (`free_flow_steps`: the free-flow crossing of every region to its
    destination, the destination's own included) exits during step H-1+T, so
    it is counted T - 1 more times. An EV with demand (in the network, a queue
    or a buffer) first charges for tau_l steps, then travels: tau_l + T.  A
    buffered vehicle enters during step H: T (+ tau_l).  ``released_late``: an
    EV connected inside the horizon but released at step H or later is counted
    from its release on, T times (its remaining charge is `charging_tail`).
    """
    T = free_flow_steps(net)
    T = np.where(np.isfinite(T), T, 1.0)  # unreachable pairs carry no vehicles
    tau = net.charging_steps.astype(float)
    G = lay.G
    layer = np.where(np.arange(G)[None, None, :] == 0, T[:, :, None] - 1.0, T[:, :, None] + tau[None, None, :])
    buffer = T[net.origins][:, :, None] + tau[None, None, :]
    rr, dd, _ = np.unravel_index(lay.ev_layers, (lay.R, lay.D, lay.G))
    layer = layer.reshape(-1)
    return {"n": layer, "buffer": buffer.reshape(-1), "queue": layer[lay.ev_layers], "released_late": T[rr, dd]}


def clearance_cuts(capacity: np.ndarray, free: np.ndarray, top: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangents (slopes, intercepts), each (K, P), from below of f(N) = (N - free)_+^2 / (2 capacity).

    f is the least extra time N vehicles queued at a server of `capacity`
    vehicles per step spend beyond `free` of them served at once: the m-th
    leaves no earlier than m / capacity steps on, and sum_m (m / capacity) >=
    the integral.  A tangent of a convex function lies below it, so the
    largest of them is still a lower bound; tangents at free + capacity * 2^k
    up to `top` (the most vehicles there can be) keep K small.
    """
    capacity = np.asarray(capacity, dtype=float)
    span = np.maximum(np.asarray(top, dtype=float) - free, capacity)
    K = int(np.ceil(np.log2(np.max(span / capacity)))) + 1
    x = capacity[None, :] * 2.0 ** np.arange(K)[:, None]  # (K, P) tangent points past `free`
    slopes = x / capacity
    intercepts = -slopes * free - x**2 / (2 * capacity)  # f(x) + f'(x) (N - free - x), in N
    return slopes, intercepts


def shortest_charge(net: Network) -> int:
    """Steps of the shortest charge of any EV group (0 without EV groups): how long a charger stays taken."""
    return int(net.charging_steps[1:].min()) if net.n_groups > 1 else 0


def charger_pools(net: Network, strategy: str) -> np.ndarray:
    """(P, R) 0/1: the regions whose chargers an EV waiting in them may use.

    Under nc an EV charges at its origin's station and cannot leave before it
    has, so each origin is a pool of its own; otherwise an EV may charge in
    any region, so all chargers are one pool (and `build_problem` adds that a
    queued EV can use only its own station's).
    """
    R = net.n_regions
    if strategy == "nc":
        return np.eye(R)[net.origins]
    return np.ones((1, R))


def _still_charging(stages, taus: np.ndarray, horizon: int, S: int, ev_region: np.ndarray, R: int) -> sp.csr_matrix:
    """(S * R, K * V): EVs connected in stage k (at its start, the earliest) still on a charger after step H + s."""
    start = stage_starts(stages)
    K, V = len(start), len(taus)
    tail = start[:, None] + taus[None, :] - horizon  # (K, V) steps on the charger from step H on
    s, k, v = np.nonzero(tail[None, :, :] > np.arange(S)[:, None, None])
    return sp.csr_matrix((np.ones(len(s)), (s * R + ev_region[v], k * V + v)), shape=(S * R, K * V))
