"""Pure model functions shared by the plant and the optimiser (MODEL.md section 2).

All functions are vectorised over regions (and broadcast over any leading
axes); units are the paper's: densities veh/km, flows veh/h, times h.
"""

from __future__ import annotations

import heapq
from collections import deque

import numpy as np

from .network import Network, Scenario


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
    reaching 0 at jam density (the law of MODEL.md section 2; also used for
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

    Ties go to the lowest region id (MODEL.md section 5); -1 where r is the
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


def demand_rate(scenario: Scenario, t_min) -> np.ndarray:
    """Total demand rate, veh/h, of a trapezoidal profile at time t (minutes)."""
    t = np.asarray(t_min, dtype=float)
    a, b, c = scenario.ramp_up_end_min, scenario.plateau_end_min, scenario.end_min
    peak = _peak_rate(scenario)
    up = np.where(a > 0, t / max(a, 1e-300), 1.0)
    down = np.where(c > b, (c - t) / max(c - b, 1e-300), 1.0)
    shape = np.where(t < a, up, np.where(t <= b, 1.0, down))
    return np.where((t >= 0) & (t <= c), peak * np.clip(shape, 0.0, 1.0), 0.0)


def _peak_rate(scenario: Scenario) -> float:
    a, b, c = scenario.ramp_up_end_min, scenario.plateau_end_min, scenario.end_min
    # area of the unit trapezoid divided by its length gives mean / peak
    mean_over_peak = (a / 2 + (b - a) + (c - b) / 2) / c
    return scenario.mean_veh_per_h / mean_over_peak if mean_over_peak > 0 else 0.0


def _cumulative_vehicles(scenario: Scenario, t_min) -> np.ndarray:
    """Vehicles requested in [0, t] of the trapezoid, exactly (piecewise quadratic)."""
    t = np.clip(np.asarray(t_min, dtype=float), 0.0, scenario.end_min)
    a, b, c = scenario.ramp_up_end_min, scenario.plateau_end_min, scenario.end_min
    p = _peak_rate(scenario) / 60.0  # veh/min
    ramp_up = np.where(a > 0, p * np.minimum(t, a) ** 2 / (2 * max(a, 1e-300)), 0.0)
    plateau = p * np.clip(t - a, 0.0, b - a)
    s = np.clip(t - b, 0.0, c - b)
    ramp_down = np.where(c > b, p * (s - s**2 / (2 * max(c - b, 1e-300))), 0.0)
    return ramp_up + plateau + ramp_down


def demand_at(net: Network, scenario: Scenario, k) -> np.ndarray:
    """Vehicles d_od^l(k) requesting entry during step k, shape (..., O, D, G).

    The profile is integrated exactly over [k T_s, (k+1) T_s], so the total of a
    scenario is exactly mean_veh_per_h * end_min / 60.
    """
    k = np.asarray(k, dtype=float)
    step_min = net.sampling_time_s / 60.0
    total = _cumulative_vehicles(scenario, (k + 1) * step_min) - _cumulative_vehicles(
        scenario, k * step_min
    )
    return total[..., None, None, None] * scenario.od_split[:, :, None] * net.group_share


def demand_series(net: Network, scenario: Scenario, k0: int, steps: int) -> np.ndarray:
    """Demand for steps k0 .. k0+steps-1, shape (steps, O, D, G)."""
    return demand_at(net, scenario, np.arange(k0, k0 + steps))
