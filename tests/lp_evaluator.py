"""An independent check of coordinator plans, written from docs/model.md sections 2-5.

It does not use `mfd_coordinator.lp.problem` (nor its layout matrices): it reads
the solution arrays through the flat index conventions documented in
`mfd_coordinator.lp.index_map` (reshaping them to (H, R, D, G) and friends),
recomputes every balance step by step with plain numpy, and checks every
constraint of the linear program of docs/model.md §4 and the strategy
restrictions of section 5.  Units are those of the LP: vehicles and steps
(a flow X veh/h moves X*T_s vehicles in one step).

Index conventions (flat, row-major):

* layer (r, d, l) -> (r*D + d)*G + l          (n, and the released EVs as group 0)
* edge layer (e, d, l) -> (e*D + d)*G + l     (transfer; e indexes Network.edges)
* EV layer (r, d, l>=1) -> (r*D + d)*(G-1) + l-1   (queue, to_station, connect, release)
* buffer layer (o, d, l) -> (o*D + d)*G + l   (buffer, admit, demand)
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.terminal import clearance_cuts


@dataclass
class Report:
    """Largest violation (vehicles) per constraint family; `failures` lists those above tolerance."""

    tol: float
    worst: dict = field(default_factory=dict)
    objective: float = float("nan")

    def add(self, name: str, violation) -> None:
        v = np.asarray(violation, dtype=float)
        w = float(v.max()) if v.size else 0.0
        if not np.isfinite(v).all():
            w = float("inf")
        self.worst[name] = max(self.worst.get(name, 0.0), w)

    @property
    def failures(self) -> dict:
        return {k: v for k, v in self.worst.items() if v > self.tol}

    def __str__(self) -> str:
        rows = [f"  {k}: {v:.3g}" + ("  <-- VIOLATED" if v > self.tol else "") for k, v in self.worst.items()]
        return f"tolerance {self.tol:.3g} vehicles\n" + "\n".join(rows)


def next_hops(net) -> np.ndarray:
    """(R, D) shortest-path next hop (hop count; ties to the lowest region id), -1 at d.

    Written again here (breadth-first search from each destination) rather than
    taken from mfd_sim, so the sp restriction is checked against docs/model.md itself.
    """
    R = net.n_regions
    nbrs = {r: sorted({int(b) for a, b in net.edges if a == r}) for r in range(R)}
    hop = -np.ones((R, len(net.destinations)), dtype=int)
    for k, d in enumerate(net.destinations):
        dist = np.full(R, -1)
        dist[d] = 0
        todo = deque([int(d)])
        while todo:
            u = todo.popleft()
            for v in nbrs[u]:
                if dist[v] < 0:
                    dist[v] = dist[u] + 1
                    todo.append(v)
        for r in range(R):
            if r == d or dist[r] < 0:
                continue
            best = [j for j in nbrs[r] if dist[j] == dist[r] - 1]
            hop[r, k] = min(best, key=lambda j: net.region_ids[j])
    return hop


def free_flow_steps(net) -> np.ndarray:
    """(R, D) least steps from region r to leaving at destination d at free flow.

    Each region on the path, r and d included, takes L / (v_f T_s) steps
    (docs/model.md §4, the terminal cost-to-go). Written again here
    (Floyd-Warshall on region weights) rather than taken from mfd_sim.
    """
    R = net.n_regions
    cross = net.length_km * net.rho_c / (net.q_c * net.ts_h)  # L / (v_f T_s)
    dist = np.full((R, R), np.inf)
    np.fill_diagonal(dist, cross)
    for a, b in net.edges:
        dist[a, b] = cross[a] + cross[b]
    for k in range(R):
        dist = np.minimum(dist, dist[:, k : k + 1] + dist[k : k + 1, :] - cross[k])
    return dist[:, net.destinations]


def _boundary_law(rho, rho_j, b_max, alpha):
    """B(rho) of docs/model.md §2, veh/h (0 beyond jam density)."""
    falling = b_max / (1.0 - alpha) * (1.0 - rho / rho_j)
    return np.maximum(np.where(rho <= alpha * rho_j, b_max, falling), 0.0)


def check_plan(
    net,
    params,
    values: dict,
    strategy: str = "proposed",
    fulfilment: str = "penalty",
    unfulfilled_weight: float | None = None,
    wdm_buffer_weight: float = 1000.0,
    transfer_cost: float = 0.0,
    held_release_weight: float = 1e6,
    terminal_cost: bool = True,
    terminal_clearance: tuple[str, ...] = ProblemSettings.terminal_clearance,
    rtol: float = 1e-6,
) -> Report:
    """Check an LP solution against docs/model.md; returns a `Report` (see `.failures`).

    The tolerance is `rtol` times the number of vehicles involved (at least 1).
    The report's `objective` is J recomputed from the states (vehicle-steps) plus
    the documented extra terms (transfer cost, wdm buffer weight, penalty).
    """
    R, D, G = net.n_regions, len(net.destinations), net.n_groups
    O, E = len(net.origins), len(net.edges)
    V1 = G - 1
    ts = net.ts_h
    L = net.length_km
    H = values["n"].shape[0]

    n = values["n"].reshape(H, R, D, G)
    buf = values["buffer"].reshape(H, O, D, G)
    adm = values["admit"].reshape(H, O, D, G)
    x = values["transfer"].reshape(H, E, D, G)
    ex = values["exit"].reshape(H, D)
    que = values["queue"].reshape(H, R, D, V1)
    ch = values["to_station"].reshape(H, R, D, V1)
    conn = values["connect"].reshape(H, R, D, V1)
    chg = values["chargers"].reshape(H, R)
    # EVs due to leave a charger that stay connected because their region has no room
    # (the plant's rule, docs/model.md §6); due again one step later
    held = values["held"].reshape(H, R, D, V1) if "held" in values else np.zeros((H, R, D, V1))

    n0 = np.asarray(params.n0, float).reshape(R, D, G)
    b0 = np.asarray(params.buffer0, float).reshape(O, D, G)
    q0 = np.asarray(params.queue0, float).reshape(R, D, V1)
    c0 = np.asarray(params.chargers0, float).reshape(R)
    dem = np.asarray(params.demand, float).reshape(H, O, D, G)
    rel_known = np.asarray(params.release, float).reshape(H, R, D, V1)

    scale = max(1.0, float(n0.sum() + b0.sum() + q0.sum() + c0.sum() + dem.sum()))
    rep = Report(tol=rtol * scale)

    def start(state, init):
        return np.concatenate([init[None], state[:-1]], axis=0)

    n_at, buf_at, que_at, chg_at = start(n, n0), start(buf, b0), start(que, q0), start(chg, c0)
    nhat_at = n_at.sum(axis=(2, 3))  # (H, R)
    rho_at = nhat_at / L

    # -- non-negativity of every flow and state
    for name, a in (("n", n), ("buffer", buf), ("admit", adm), ("transfer", x), ("exit", ex),
                    ("queue", que), ("to_station", ch), ("connect", conn), ("chargers", chg),
                    ("held", held)):
        rep.add(f"nonneg {name}", -a)

    # -- outflow of every layer: transfers out + station entries + exit
    out = np.zeros((H, R, D, G))
    for e, (a, _) in enumerate(net.edges):
        out[:, a] += x[:, e]
    out[:, :, :, 1:] += ch
    for k, d in enumerate(net.destinations):
        out[:, d, k, 0] += ex[:, k]

    # -- MFD: q_rd^l <= v_f rho_rd^l, and q_hat <= q_c - w (rho_hat - rho_c)
    v_f = net.q_c / net.rho_c
    w = net.q_c / (net.rho_j - net.rho_c)
    rep.add("MFD free flow per layer", out - (v_f * ts / L)[None, :, None, None] * n_at)
    rep.add("MFD free flow, region", out.sum(axis=(2, 3)) - v_f * rho_at * ts)
    rep.add("MFD congested branch", out.sum(axis=(2, 3)) - (net.q_c - w * (rho_at - net.rho_c)) * ts)
    # step 0: one speed per region, each layer sends at most its share of the MFD outflow
    rho0 = n0.sum(axis=(1, 2)) / L
    mfd0 = np.minimum(v_f * rho0, net.q_c - w * (rho0 - net.rho_c)) * ts
    share0 = np.divide(mfd0, n0.sum(axis=(1, 2)), out=np.zeros(R), where=n0.sum(axis=(1, 2)) > 0)
    rep.add("step 0 within the plant's sending flow", out[0] - n0 * np.minimum(share0, 1.0)[:, None, None])

    # -- boundary capacity into the receiving region
    j = net.edges[:, 1]
    cap_e = _boundary_law(rho_at[:, j], net.rho_j[j], net.b_max[j], net.alpha[j]) * ts  # (H, E)
    rep.add("boundary capacity", x.sum(axis=(2, 3)) - cap_e)

    # -- entry capacity of each origin (same law, receiving region = origin)
    o = net.origins
    cap_o = _boundary_law(rho_at[:, o], net.rho_j[o], net.b_max[o], net.alpha[o]) * ts  # (H, O)
    rep.add("entry capacity", adm.sum(axis=(2, 3)) - cap_o)

    # -- pre-entry buffers (eq. buffer) and 0 <= admitted <= available
    rep.add("buffer balance", np.abs(buf - (buf_at - adm + dem)))
    rep.add("admit <= available", adm - (buf_at + dem))

    # -- EV releases: known schedule plus connections exactly tau_l steps earlier
    due = rel_known.copy()
    for l in range(1, G):
        tau = int(net.charging_steps[l])
        if tau < H:
            due[tau:, :, :, l - 1] += conn[: H - tau, :, :, l - 1]
    released = due + start(held, np.zeros_like(held[0])) - held
    rep.add("nonneg released", -released)

    # -- regional vehicle balance (eq. density_dyna, in vehicles)
    inflow = np.zeros((H, R, D, G))
    for e, (_, b) in enumerate(net.edges):
        inflow[:, b] += x[:, e]
    entered = np.zeros((H, R, D, G))
    for i, oi in enumerate(net.origins):
        entered[:, oi] += adm[:, i]
    back = np.zeros((H, R, D, G))
    back[:, :, :, 0] = released.sum(axis=3)  # finished EVs rejoin as group 0, same destination
    expect_n = n_at + inflow - out + entered + back
    rep.add("vehicle balance", np.abs(n - expect_n))

    # -- charging stations (eq. cs1 ... qrdout)
    # r^q + r^c = arrivals, w^q <= Q(k): connections r^c + w^q can be split so iff
    # 0 <= connect <= arrivals + Q(k), and then Q(k+1) = Q(k) + arrivals - connect.
    rep.add("connect <= arrivals + queue", conn - (ch + que_at))
    rep.add("queue balance", np.abs(que - (que_at + ch - conn)))
    rep.add("queue cap", que.sum(axis=(2, 3)) - net.queue)
    rep.add("charger balance", np.abs(chg - (chg_at + conn.sum(axis=(2, 3)) - released.sum(axis=(2, 3)))))
    rep.add("charger cap", chg - net.chargers)

    # -- jam density
    rep.add("jam density", n.sum(axis=(2, 3)) / L - net.rho_j)
    # a release is held only when the region is full after the step
    rep.add("held release while the region has room",
            np.minimum(held.sum(axis=(2, 3)), net.rho_j * L - n.sum(axis=(2, 3))))

    # -- charging fulfilment (eq. C_fulfillment)
    unfulfilled = float(params.unfulfilled0) + float(dem[..., 1:].sum()) - float(conn.sum())
    if fulfilment == "hard":
        rep.add("fulfilment S^d(T) = S^c(T)", abs(unfulfilled))

    # -- strategy restrictions (docs/model.md §5)
    if strategy == "nc":
        rep.add("nc: EV transfers", np.abs(x[..., 1:]))
        not_origin = np.setdiff1d(np.arange(R), net.origins)
        rep.add("nc: charging outside origins", np.abs(ch[:, not_origin]))
    elif strategy == "sp":
        hop = next_hops(net)
        src, dst = net.edges[:, 0], net.edges[:, 1]
        off_path = hop[src, :] != dst[:, None]  # (E, D)
        rep.add("sp: flow off the shortest-path next hop", np.abs(x * off_path[None, :, :, None]))
    elif strategy == "wdm":
        # no holding: a vehicle stays buffered only if the origin cannot take more
        # (entry capacity binding, or the origin at jam density after the step).
        # Checked where the origin stays uncongested (rho <= rho_c after the step):
        # on the congested branch a linear penalty can make holding a little now
        # cheaper in buffered vehicle-steps (each vehicle admitted lowers the
        # origin's outflow and next step's entry capacity), so the LP may hold
        # there by choice; the plant admits all it can anyway (wdm commands admit all).
        waiting = buf.sum(axis=(2, 3))  # (H, O)
        slack_entry = cap_o - adm.sum(axis=(2, 3))
        n_o = n[:, o].sum(axis=(2, 3))
        slack_jam = net.rho_j[o] * L[o] - n_o
        free = n_o <= net.rho_c[o] * L[o]
        rep.add("wdm: held while the origin can receive",
                np.where(free, np.minimum(waiting, np.minimum(slack_entry, slack_jam)), 0.0))

    # -- objective: J = sum over the horizon of the vehicles in the system, plus the
    # documented extra terms
    J = float(n.sum() + buf.sum() + que.sum() + chg.sum())
    J += transfer_cost * float(x.sum()) + held_release_weight * float(held.sum())
    # charging time past the horizon of EVs connected within it: connected at step
    # k, on the charger through step k + tau, of which k + tau - H steps lie beyond
    for l in range(1, G):
        tau = int(net.charging_steps[l])
        beyond = np.maximum(0, np.arange(H) + tau - H)
        J += float((conn[..., l - 1].sum(axis=(1, 2)) * beyond).sum())
    if terminal_cost:
        # every vehicle left at the end is counted again until it exits: T - 1 more
        # times if it needs T steps at free flow; an EV not yet connected first
        # charges (tau, then T counted steps of travel); a buffered vehicle enters
        # first (T); an EV released at step H or later: T from its release on
        T = free_flow_steps(net)
        T = np.where(np.isfinite(T), T, 1.0)
        tau = net.charging_steps.astype(float)
        J += float((n[-1, :, :, 0] * (T - 1.0)).sum())
        J += float((n[-1, :, :, 1:] * (T[:, :, None] + tau[None, None, 1:])).sum())
        J += float((buf[-1] * (T[net.origins][:, :, None] + tau[None, None, :])).sum())
        J += float((que[-1] * (T[:, :, None] + tau[None, None, 1:])).sum())
        for l in range(1, G):
            late = np.arange(H) + int(net.charging_steps[l]) >= H
            J += float((conn[late, :, :, l - 1] * T[None]).sum())
    if terminal_clearance:
        J += clearance_bound(net, params, n[-1], buf[-1], que[-1], conn, strategy, terminal_clearance)
    if strategy == "wdm":
        J += wdm_buffer_weight * float(buf.sum())
    if fulfilment == "penalty":
        # default: 0 with the terminal cost (it already prices an unconnected EV),
        # else the horizon plus the longest charge (see ProblemSettings.weight)
        default = 0.0 if terminal_cost else float(H + net.charging_steps.max())
        weight = default if unfulfilled_weight is None else float(unfulfilled_weight)
        J += weight * unfulfilled
    rep.objective = J
    return rep


def clearance_bound(net, params, n_end, buf_end, que_end, conn, strategy: str, parts) -> float:
    """The terminal clearance bound of the vehicles left after the horizon's last step (vehicle-steps).

    Regions and buffers: the tangent bound of `problem.clearance_cuts` (checked by
    hand in its own test). Chargers, counted here step by step: after step H + s,
    s below the shortest charge, at most the chargers free then can have taken the
    EVs still waiting; each EV beyond waits that step.
    """
    H = conn.shape[0]
    ts, L = net.ts_h, net.length_km
    total = 0.0
    queues = {
        "regions": (n_end.sum(axis=(1, 2)), net.q_c * L * ts, L / (net.v_free * ts) * net.q_c * L * ts,
                    net.rho_j * L),
        "buffers": (buf_end.sum(axis=(1, 2)), net.b_max[net.origins] * ts, np.zeros(len(net.origins)),
                    np.full(len(net.origins), net.max_steps * (net.b_max[net.origins] * ts).max())),
    }
    for N, cap, free, top in (queues[p] for p in parts if p in queues):
        slopes, intercepts = clearance_cuts(cap, free, top)
        total += float(np.maximum(0.0, (slopes * N[None, :] + intercepts).max(axis=0)).sum())
    taus = net.charging_steps[1:]
    if "chargers" not in parts or taus.size == 0 or taus.min() < 1:
        return total
    waiting = n_end[:, :, 1:].sum(axis=(1, 2)) + que_end.sum(axis=(1, 2))  # (R,)
    waiting[net.origins] += buf_end[:, :, 1:].sum(axis=(1, 2))
    pools = [[o] for o in net.origins] if strategy == "nc" else [list(range(net.n_regions))]
    after = np.asarray(params.on_charger_after, float)
    for s in range(int(taus.min())):
        # connected in step k for tau steps: on the charger after step H + s iff k + tau - 1 >= H + s
        busy = after[s].copy()
        for li, tau in enumerate(taus):
            late = np.arange(H) + tau - 1 >= H + s
            busy += conn[late, :, :, li].sum(axis=(0, 2))
        # outside nc, the larger of the pool's count and the EVs queued at each station
        # beyond its own free chargers (a queued EV cannot use another station's)
        stuck = 0.0 if strategy == "nc" else float(np.maximum(0.0, que_end.sum(axis=(1, 2)) + busy
                                                                    - net.chargers).sum())
        for pool in pools:
            total += max(0.0, stuck, float(waiting[pool].sum() + busy[pool].sum() - net.chargers[pool].sum()))
    return total
