"""The model's physical laws, shared by the plant and the optimiser (docs/model.md section 2).

The triangular MFD, the boundary and entry capacity law, the proportional sending
flow, and the paths the laws route over.  All functions are vectorised over regions
(and broadcast over any leading axes); units are the paper's: densities veh/km,
flows veh/h, times h.
"""

from __future__ import annotations

import heapq
from collections import deque

import numpy as np

from mfd_model.network import Network


def mfd_flow(rho_hat, rho_c, rho_j, q_c):
    """Triangular MFD Q(rho) in veh/h (eq. TriMFD); 0 at and beyond jam density."""
    rho_hat = np.asarray(rho_hat, dtype=float)
    v_f = q_c / rho_c
    w = q_c / (rho_j - rho_c)
    free = v_f * rho_hat
    congested = q_c - w * (rho_hat - rho_c)
    return np.clip(np.where(rho_hat <= rho_c, free, congested), 0.0, None)


def boundary_capacity(rho_hat_receiving, rho_j, b_max, alpha):
    """Capacity of a boundary into a region of density `rho_hat_receiving`, veh/h.

    B = B_max while rho <= alpha*rho_J, then B_max/(1-alpha)*(1 - rho/rho_J),
    reaching 0 at jam density (the law of docs/model.md §2; also used for
    the entry capacity of an origin).
    """
    rho = np.asarray(rho_hat_receiving, dtype=float)
    falling = b_max / (1.0 - alpha) * (1.0 - rho / rho_j)
    return np.clip(np.where(rho <= alpha * rho_j, b_max, falling), 0.0, None)


def region_density(net: Network, n_rdl: np.ndarray) -> np.ndarray:
    """Total density rho_hat_r (veh/km) from vehicles per (r, d, l)."""
    return n_rdl.sum(axis=(-1, -2)) / net.length_km


def mfd_outflow(net: Network, rho_hat: np.ndarray) -> np.ndarray:
    return mfd_flow(rho_hat, net.rho_c, net.rho_j, net.q_c)


def sending_flow(net: Network, n_rdl: np.ndarray) -> np.ndarray:
    """Vehicles each (r, d, l) layer sends during one step: S_rdl = (n_rdl / n_hat_r) Q(rho_hat_r) T_s.

    One speed per region: the region's MFD outflow (at most the vehicles it
    holds) is shared by its layers in proportion to their vehicles. This is all
    a layer can send; a command may send less (perimeter metering), never more.
    Broadcasts over leading axes of `n_rdl` (..., R, D, G).
    """
    n_rdl = np.asarray(n_rdl, dtype=float)
    n_hat = n_rdl.sum(axis=(-1, -2))
    out = np.minimum(mfd_outflow(net, n_hat / net.length_km) * net.ts_h, n_hat)
    share = np.divide(out, n_hat, out=np.zeros_like(n_hat), where=n_hat > 0)
    return n_rdl * share[..., None, None]


def commanded_flows(net: Network, send: np.ndarray, cmd) -> tuple[np.ndarray, np.ndarray]:
    """What a command makes the regions send during one step, given their sending flows `send` (R, D, G)
    (`sending_flow`): (E,) vehicles over each boundary and (R,) vehicles out of each region, over the
    boundaries, to the stations and out at the destinations (`cmd`: a `PlantCommand`)."""
    src = net.edges[:, 0]
    crossing = (send[src] * cmd.route).sum(axis=(1, 2))
    out = np.bincount(src, crossing, net.n_regions) + (send * cmd.charge).sum(axis=(1, 2))
    np.add.at(out, net.destinations, send[net.destinations, np.arange(len(net.destinations)), 0] * cmd.exit)
    return crossing, out


def free_flow_steps(net: Network) -> np.ndarray:
    """(R, D) least steps a vehicle in region r needs to leave the network at destination d.

    A lower bound of its remaining travel time: the region-weighted shortest path
    from r to d at free-flow speed, each region on it (r and d included) crossed
    in L_k / (v_f,k T_s) steps. Infinite where d cannot be reached.
    """
    weight = net.length_km / (net.v_free * net.ts_h)  # steps to cross each region
    R = net.n_regions
    adj = [net.neighbours(r) for r in range(R)]
    out = np.full((R, len(net.destinations)), np.inf)
    for k, d in enumerate(net.destinations):
        # Dijkstra from the destination (undirected adjacency): cost of a path
        # is the sum of its regions' weights, d's own included
        dist = np.full(R, np.inf)
        dist[d] = weight[d]
        todo = [(dist[d], int(d))]
        while todo:
            c, u = heapq.heappop(todo)
            if c > dist[u]:
                continue
            for j in adj[u]:
                cj = c + weight[j]
                if cj < dist[j]:
                    dist[j] = cj
                    heapq.heappush(todo, (cj, int(j)))
        out[:, k] = dist
    return out


def edge_capacity(net: Network, rho_hat: np.ndarray) -> np.ndarray:
    """(E,) capacity B_rj, veh/h, of each directed edge (r, j) of `net.edges`."""
    j = net.edges[:, 1]
    return boundary_capacity(rho_hat[..., j], net.rho_j[j], net.b_max[j], net.alpha[j])


def entry_capacity(net: Network, rho_hat: np.ndarray) -> np.ndarray:
    """(O,) entry capacity B_o^entry, veh/h, of each origin (same law, receiving = origin)."""
    o = net.origins
    return boundary_capacity(rho_hat[..., o], net.rho_j[o], net.b_max[o], net.alpha[o])


def hop_distances(net: Network) -> np.ndarray:
    """(R, R) hop count between regions (breadth-first search); -1 where unreachable."""
    n = net.n_regions
    adj = [sorted(net.neighbours(r).tolist()) for r in range(n)]
    dist = -np.ones((n, n), dtype=int)
    for s in range(n):
        dist[s, s] = 0
        todo = deque([s])
        while todo:
            u = todo.popleft()
            for v in adj[u]:
                if dist[s, v] < 0:
                    dist[s, v] = dist[s, u] + 1
                    todo.append(v)
    return dist


def shortest_path_next_hop(net: Network) -> np.ndarray:
    """(R, D) next region on a shortest path (hop count) from r to destination d.

    Ties go to the lowest region id (docs/model.md §5); -1 where r is the
    destination itself or the destination is unreachable.
    """
    dist = hop_distances(net)
    ids = net.region_ids
    hop = -np.ones((net.n_regions, len(net.destinations)), dtype=int)
    for r in range(net.n_regions):
        nbrs = net.neighbours(r)
        for k, d in enumerate(net.destinations):
            if r == d or dist[r, d] < 0:
                continue
            best = [j for j in nbrs if dist[j, d] == dist[r, d] - 1]
            hop[r, k] = min(best, key=lambda j: _id_key(ids[j]))
    return hop


def _id_key(region_id):
    # ids may be ints or strings; order ints numerically, then strings.
    return (0, region_id, "") if isinstance(region_id, int) else (1, 0, str(region_id))
