"""The coordinator's linear program (docs/model.md §4), built once in cvxpy.

Units are vehicles and steps (not veh/h): every flow variable is the number of
vehicles moved during one stage, every state the number present after it, and
the objective is in vehicle-steps.  That keeps all coefficients near 1 (v_f*T_s/L,
w*T_s/L, B*T_s), which conditions the problem well.

The horizon of H steps is divided into stages (`ProblemSettings.stages`):
one step each at first, then, optionally, longer ones, as is common in MPC.
A stage of Delta steps moves Delta times a step's flow bounds (capacities,
the MFD), at the state of its start; its demand and known releases are those
of its steps; an EV connected in a stage is released in the stage holding
the step tau_l steps after that stage's start; and its state counts Delta
times in the objective. With one-step stages this is docs/model.md's LP exactly.

The data that change from one solve to the next (initial state, demand
forecast, release schedule of connected EVs) are `cp.Parameter`s that enter
only the right-hand side, so the problem is DPP, the constraint matrix never
changes, and a compiled problem is re-solved by setting values.

Strategies (docs/model.md §5) are restrictions added to the same program:
``wdm`` penalises buffered vehicles heavily (the plant admits all it can),
``nc`` lets an EV charge only in its origin region and never cross a boundary
before charging, ``sp`` allows flow only on shortest-path next hops.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from mfd_coordinator.lp.index_map import IndexMap, build_index_map
from mfd_model.command import sp_route_shares
from mfd_model.laws import free_flow_steps
from mfd_model.network import Network

CLEARANCE = ("regions", "buffers", "chargers")  # ProblemSettings.terminal_clearance
STRATEGIES = ("proposed", "wdm", "nc", "sp")
# The rolling horizon every entry point defaults to (mfd-experiment, the
# coordinator node, mfd-suite, make run), measured in the README (Performance).
DEFAULT_HORIZON = 20


def stage_lengths(horizon: int, fine_steps: int | None, coarse_step: int) -> tuple[int, ...]:
    """`fine_steps` stages of one step, then stages of `coarse_step` steps up to `horizon`.

    The last stage is shortened to end at the horizon. ``fine_steps=None`` (or
    >= horizon): every stage one step, the uniform grid.
    """
    if fine_steps is None or fine_steps >= horizon or coarse_step == 1:
        return (1,) * horizon
    rest = horizon - fine_steps
    tail = (rest % coarse_step,) if rest % coarse_step else ()
    return (1,) * fine_steps + (coarse_step,) * (rest // coarse_step) + tail


@dataclass(frozen=True)
class ProblemSettings:
    horizon: int = DEFAULT_HORIZON  # steps the prediction covers
    strategy: str = "proposed"
    # stages: the first `fine_steps` one step long (None: all of them), the rest
    # `coarse_step` steps long (`stage_lengths`)
    fine_steps: int | None = None
    coarse_step: int = 1
    # "penalty": rolling horizon, unfulfilled charging at the horizon's end costs
    # `unfulfilled_weight` vehicle-steps each; "hard": S^d(T) - S^c(T) = 0 (open loop).
    fulfilment: str = "penalty"
    unfulfilled_weight: float | None = None  # default: see `weight`
    # wdm: a buffered vehicle costs this many times a vehicle in the network
    wdm_buffer_weight: float = 1000.0
    # A transfer costs this many vehicle-steps: breaks the many exact ties between
    # equally fast routes (degenerate LPs stall the simplex method) and rules out
    # pointless back-and-forth moves. Small against the one vehicle-step that a
    # step in the network costs.
    transfer_cost: float = 1e-3
    # An EV due to leave its charger whose region has no room stays connected one
    # more step (the plant's rule, docs/model.md §6 / plant step 5a). In the LP
    # such a held release costs this many vehicle-steps per step: a last resort
    # that keeps the problem feasible from any measured state (a region near jam
    # density with known releases due would otherwise make it infeasible).
    held_release_weight: float = 1e6
    # Terminal cost-to-go (docs/model.md §4): every vehicle left at the horizon's
    # end costs a lower bound of its remaining time (charge still to do, free-flow
    # travel to its destination), so postponing anything past the horizon is
    # strictly worse than doing it now. Off only to measure what it does.
    terminal_cost: bool = True
    # On top of the terminal cost, what the vehicles left at the horizon's end lose
    # to capacity (lower bounds; `build_problem`), any of:
    # "regions": a region sends at most q_c L T_s a step, so the m-th of its N
    #   vehicles leaves no earlier than m / capacity steps on (`clearance_cuts`);
    # "buffers": the same for an origin's buffer at its entry capacity b_max T_s;
    # "chargers": a charger taken after the horizon is held for the shortest
    #   charge, so EVs still waiting beyond the chargers free then wait on.
    # Default "chargers" alone, by measurement (README, "Horizon and quality"): it
    # lets H = 20 see that short charges first free chargers sooner (nc heavy 22.2
    # -> 18.5 min per vehicle, 18.2 at H = 40); "regions" and "buffers" made sp
    # and light nc worse.
    terminal_clearance: tuple[str, ...] = ("chargers",)

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy: unknown strategy {self.strategy!r} (one of {', '.join(STRATEGIES)})")
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"horizon: must be a positive whole number of steps, got {self.horizon!r}")
        if self.fulfilment not in ("penalty", "hard"):
            raise ValueError(f"fulfilment: 'penalty' or 'hard', got {self.fulfilment!r}")
        if self.fine_steps is not None and (not isinstance(self.fine_steps, (int, np.integer)) or self.fine_steps < 1):
            raise ValueError(f"fine_steps: must be a positive whole number of steps or None, got {self.fine_steps!r}")
        if not isinstance(self.coarse_step, (int, np.integer)) or self.coarse_step < 1:
            raise ValueError(f"coarse_step: must be a positive whole number of steps, got {self.coarse_step!r}")
        if isinstance(self.terminal_clearance, str) or not set(self.terminal_clearance) <= set(CLEARANCE):
            raise ValueError(
                f"terminal_clearance: a selection of {', '.join(CLEARANCE)}, got {self.terminal_clearance!r}")
        object.__setattr__(self, "terminal_clearance", tuple(c for c in CLEARANCE if c in self.terminal_clearance))

    @property
    def stages(self) -> tuple[int, ...]:
        """Length in steps of each stage of the LP (they sum to `horizon`)."""
        return stage_lengths(self.horizon, self.fine_steps, self.coarse_step)

    @property
    def plan_steps(self) -> int:
        """The leading one-step stages: the steps a plan has commands for."""
        st = self.stages
        return next((i for i, d in enumerate(st) if d != 1), len(st))

    def weight(self, net: Network) -> float:
        """Cost of an EV unfulfilled at the horizon's end, on top of the terminal cost.

        With the terminal cost-to-go (the default) an unconnected EV already
        costs its whole charge and its travel, so connecting it inside the
        horizon always pays; a further price per EV would reward the *number*
        of connections inside the horizon, that is short charges over long
        ones, and a long-charge EV then waits next to a free charger (measured:
        up to 42 steps with a weight of 1, 23 with 5; README, "The model as
        implemented"). So the default is 0. Without the terminal cost: the
        horizon plus the longest charge, more than any connection can cost.
        """
        if self.unfulfilled_weight is not None:
            return float(self.unfulfilled_weight)
        if self.terminal_cost:
            return 0.0
        return float(self.horizon + net.charging_steps.max())


@dataclass
class LPParameters:
    """Values of the problem's parameters for one solve (vehicles, flat layouts)."""

    n0: np.ndarray  # (M,)
    buffer0: np.ndarray  # (O*D*G,)
    queue0: np.ndarray  # (V,)
    chargers0: np.ndarray  # (R,) EVs on chargers now
    demand: np.ndarray  # (H, O*D*G) vehicles requesting entry in each step
    release: np.ndarray  # (H, V) already connected EVs leaving the charger in each step
    unfulfilled0: float = 0.0  # S^d(0) - S^c(0)
    # (M,) what each layer can send in step 0: its sending flow S_rdl at the measured
    # state (`mfd_model.laws.sending_flow`); None: no bound beyond the LP's own
    send0: np.ndarray | None = None
    # (S, R) EVs connected before step 0 still on a charger after step H + s, s < S
    # (the shortest charge); for the terminal clearance bound. None: none.
    on_charger_after: np.ndarray | None = None


@dataclass(eq=False)
class CoordinatorProblem:
    """The compiled LP for one (network, strategy, horizon)."""

    net: Network
    settings: ProblemSettings
    layout: IndexMap
    problem: cp.Problem
    stage_sum: sp.csr_matrix  # (K, H) per-step demand and releases -> per stage (`stage_sums`), built once
    params: dict = field(default_factory=dict)
    vars: dict = field(default_factory=dict)

    def set_parameters(self, values: LPParameters) -> None:
        for name, p in self.params.items():
            value = getattr(values, name)
            if name == "send0" and value is None:
                value = self.no_send_bound
            if name == "on_charger_after" and value is None:
                value = np.zeros(p.shape)
            if name in ("demand", "release"):  # per step -> per stage
                value = self.stage_sum @ np.asarray(value, dtype=float)
            p.value = np.asarray(value, dtype=float).reshape(p.shape)

    @property
    def no_send_bound(self) -> np.ndarray:
        """(M,) a sending bound that never binds: the region's vehicles at jam density."""
        net, lay = self.net, self.layout
        return np.repeat(net.rho_j * net.length_km, lay.D * lay.G)


def stage_starts(stages) -> np.ndarray:
    """(K,) the step at which each stage starts."""
    return np.concatenate([[0], np.cumsum(stages)[:-1]]).astype(int)


def stage_sums(stages) -> sp.csr_matrix:
    """(K, H) sums per-step rows into per-stage rows."""
    H, K = int(sum(stages)), len(stages)
    return sp.csr_matrix((np.ones(H), (np.repeat(np.arange(K), stages), np.arange(H))), shape=(K, H))


def _release_matrix(stages, taus: np.ndarray) -> sp.csr_matrix:
    """(K*V, K*V): row (k, v) sums the connections (k', v) that are released in stage k.

    A connection in stage k' is released tau_v steps after the stage's start, in
    the stage holding that step (none if it is past the horizon). On one-step
    stages: row (k, v) picks (k - tau_v, v).
    """
    K, V = len(stages), len(taus)
    start = stage_starts(stages)
    stage_of_step = np.repeat(np.arange(K), stages)
    due_step = start[:, None] + taus[None, :]  # (K, V)
    ok = due_step < len(stage_of_step)
    src = np.arange(K)[:, None] * V + np.arange(V)[None, :]
    dst = np.where(ok, stage_of_step[np.minimum(due_step, len(stage_of_step) - 1)], 0) * V + np.arange(V)[None, :]
    return sp.csr_matrix((np.ones(int(ok.sum())), (dst[ok], src[ok])), shape=(K * V, K * V))


def _shift_matrix(H: int, taus: np.ndarray) -> sp.csr_matrix:
    """(H*V, H*V): row (k, v) picks (k - tau_v, v) in a row-major flattened (H, V) array."""
    V = len(taus)
    k = np.arange(H)[:, None]
    v = np.arange(V)[None, :]
    src_k = k - taus[None, :]
    ok = src_k >= 0
    rows = (k * V + v)[ok]
    cols = (src_k * V + v)[ok]
    return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(H * V, H * V))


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
    any region, so all chargers are one pool.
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


def restricted_columns(net: Network, lay: IndexMap, strategy: str) -> tuple[np.ndarray, np.ndarray]:
    """Edge-layer and EV-layer columns a strategy fixes to zero (transfers, charging)."""
    no_edge = np.zeros(lay.E * lay.D * lay.G, dtype=bool)
    no_charge = np.zeros(len(lay.ev_layers), dtype=bool)
    if strategy == "nc":
        no_edge |= lay.edge_layer_group >= 1
        no_charge |= ~np.isin(lay.ev_region_index, net.origins)
    elif strategy == "sp":
        on_path = np.repeat(sp_route_shares(net)[:, :, None], lay.G, axis=2).ravel() > 0
        no_edge |= ~on_path
    return np.nonzero(no_edge)[0], np.nonzero(no_charge)[0]


def build_problem(net: Network, settings: ProblemSettings) -> CoordinatorProblem:
    """The LP of docs/model.md §4 for `net`, compiled once, with the measured state and forecast as parameters.

    Its variables are per stage (`settings.stages`) and flattened per layer
    (`index_map.IndexMap`); the strategy's restrictions (section 5) and the
    terminal cost-to-go are built in.  Every solve only sets the parameters
    (`CoordinatorProblem.set_parameters` with `inputs.lp_parameters`), so the
    problem is DPP and the solver's data change only in `b`.
    """
    lay = build_index_map(net)
    stages = np.asarray(settings.stages)
    H = len(stages)  # stages (one step each on the uniform grid)
    dt = stages.astype(float)[:, None]  # (H, 1) steps per stage
    R, D, G, O, M = lay.R, lay.D, lay.G, lay.O, lay.M
    V = len(lay.ev_layers)
    EDG = lay.E * D * G
    ODG = O * D * G
    ts = net.ts_h
    L = net.length_km
    dst = net.edges[:, 1]
    reg_of_layer = np.repeat(np.arange(R), D * G)
    taus = net.charging_steps[lay.ev_group]

    # parameters (right-hand side only)
    p = {
        "n0": cp.Parameter(M, nonneg=True, name="n0"),
        "buffer0": cp.Parameter(ODG, nonneg=True, name="buffer0"),
        "queue0": cp.Parameter(V, nonneg=True, name="queue0"),
        "chargers0": cp.Parameter(R, nonneg=True, name="chargers0"),
        "demand": cp.Parameter((H, ODG), nonneg=True, name="demand"),
        "release": cp.Parameter((H, V), nonneg=True, name="release"),
        "unfulfilled0": cp.Parameter(nonneg=True, name="unfulfilled0"),
        "send0": cp.Parameter(M, nonneg=True, name="send0"),
    }
    # decisions (vehicles per step) and states (vehicles after each step)
    v = {
        "n": cp.Variable((H, M), name="n"),
        "buffer": cp.Variable((H, ODG), name="buffer"),
        "queue": cp.Variable((H, V), name="queue"),
        "chargers": cp.Variable((H, R), name="chargers"),
        "admit": cp.Variable((H, ODG), name="admit"),
        "transfer": cp.Variable((H, EDG), name="transfer"),
        "exit": cp.Variable((H, D), name="exit"),
        "to_station": cp.Variable((H, V), name="to_station"),
        # connections r^c + w^q: the split into direct (r^c <= arrivals) and from
        # the queue (w^q <= Q(k)) exists iff connect <= Q(k) + arrivals, which is
        # Q(k+1) >= 0; one variable and no extra rows instead of two of each.
        "connect": cp.Variable((H, V), name="connect"),
        # EVs due to leave a charger at step k that stay connected (no room in the region)
        "held": cp.Variable((H, V), name="held"),
    }
    # Bounds as explicit constraints (not `nonneg=True`), so the compiled problem
    # keeps the variables' ids and a solution can be mapped back without cvxpy.
    nonneg = [var >= 0 for var in v.values()]
    n, buf, que, chg = v["n"], v["buffer"], v["queue"], v["chargers"]
    adm, x, ex, ch, conn, held = (v[k] for k in ("admit", "transfer", "exit", "to_station", "connect", "held"))

    def at_start(state, init):
        """State at the start of stages 0..H-1: the initial value, then stages 0..H-2's."""
        if H == 1:
            return cp.reshape(init, (1, init.shape[0]), order="C")
        return cp.vstack([cp.reshape(init, (1, init.shape[0]), order="C"), state[:-1]])

    n_at = at_start(n, p["n0"])
    buf_at = at_start(buf, p["buffer0"])
    que_at = at_start(que, p["queue0"])
    chg_at = at_start(chg, p["chargers0"])
    shift = _release_matrix(stages, taus)
    due = p["release"] + cp.reshape(shift @ cp.vec(conn, order="C"), (H, V), order="C")
    # held at stage k are due again at stage k+1 (the plant puts them in release slot 0,
    # so the measured state already contains the ones held before step 0)
    held_before = cp.reshape(_shift_matrix(H, np.ones(V, dtype=int)) @ cp.vec(held, order="C"), (H, V), order="C")
    released = due + held_before - held

    T = lambda a: a.T.tocsr()  # noqa: E731  (sparse transpose for right-multiplication)
    out = x @ T(lay.edge_out) + ch @ T(lay.ev_to_layer) + ex @ T(lay.exit_to_layer)
    n_hat = n_at @ T(lay.layer_region)
    vf_ts_l = (net.v_free * ts / L)[reg_of_layer]
    w_ts_l = net.w_back * ts / L
    b_ts = net.b_max * ts
    jam = net.rho_j * L
    fall = b_ts / (1.0 - net.alpha)

    cons = [
        # q_rd^l <= v_f rho_rd^l (the free-flow bound per layer; summed it gives q_hat <= v_f rho_hat)
        out <= cp.multiply(n_at, dt * vf_ts_l[None, :]),
        # what the plant can really send in step 0: each layer's proportional share of
        # its region's MFD outflow at the measured state (one speed per region); past
        # critical density the bounds above would let one layer take more than that
        out[0] <= p["send0"],
        # congested branch of the MFD: q_hat <= q_c - w (rho_hat - rho_c)
        out @ T(lay.layer_region)
        <= dt * (net.q_c + net.w_back * net.rho_c)[None, :] * ts - cp.multiply(n_hat, dt * w_ts_l[None, :]),
        # boundary capacity into the receiving region (two linear upper bounds)
        x @ T(lay.edge_total) <= dt * b_ts[dst][None, :],
        x @ T(lay.edge_total) <= dt * fall[dst][None, :] - cp.multiply(n_hat[:, dst], dt * (fall / jam)[dst][None, :]),
        # entry capacity of an origin (same law)
        adm @ T(lay.buffer_origin) <= dt * b_ts[net.origins][None, :],
        adm @ T(lay.buffer_origin)
        <= dt * fall[net.origins][None, :]
        - cp.multiply(n_hat[:, net.origins], dt * (fall / jam)[net.origins][None, :]),
        # pre-entry buffers
        buf == buf_at + p["demand"] - adm,
        # regional vehicle balance (eq. density_dyna, in vehicles)
        n
        == n_at
        + x @ T(lay.edge_in - lay.edge_out)
        - ex @ T(lay.exit_to_layer)
        - ch @ T(lay.ev_to_layer)
        + adm @ T(lay.buffer_to_layer)
        + released @ T(lay.ev_release_to_g0),
        # charging stations: arrivals join the queue or a charger; Q(k+1) >= 0
        que == que_at + ch - conn,
        que @ T(lay.ev_region) <= np.broadcast_to(net.queue, (H, R)),
        chg == chg_at + conn @ T(lay.ev_region) - released @ T(lay.ev_region),
        chg <= np.broadcast_to(net.chargers, (H, R)),
        released >= 0,
        # jam density (implied by the MFD bound for steps before H; explicit for the last)
        n @ T(lay.layer_region) <= np.broadcast_to(jam, (H, R)),
    ]
    no_edge, no_charge = restricted_columns(net, lay, settings.strategy)
    if no_edge.size:
        cons.append(x[:, no_edge] == 0)
    if no_charge.size:
        cons.append(ch[:, no_charge] == 0)

    # each stage's state counts once per step of the stage
    w = stages.astype(float)
    in_system = w @ (cp.sum(n, axis=1) + cp.sum(buf, axis=1) + cp.sum(que, axis=1) + cp.sum(chg, axis=1))
    ev_cols = np.nonzero(np.tile(np.arange(G), O * D) >= 1)[0]
    unfulfilled = p["unfulfilled0"] + cp.sum(p["demand"][:, ev_cols]) - cp.sum(conn)
    start = stage_starts(stages)[:, None]
    tail = charging_tail(settings.horizon, taus, start)
    if settings.terminal_cost:
        term = terminal_costs(net, lay)
        late = start + taus[None, :] >= settings.horizon  # released at step H or later
        tail = tail + late * term["released_late"][None, :]
        in_system = in_system + term["n"] @ n[H - 1] + term["buffer"] @ buf[H - 1] + term["queue"] @ que[H - 1]
    clearance = settings.terminal_clearance
    queues = []
    if "regions" in clearance:
        # every vehicle in region r leaves by its MFD outflow, at most q_c L T_s a
        # step, after the free-flow crossing the terminal cost already counts
        region_cap = net.q_c * L * ts
        ff_region = net.length_km / (net.v_free * ts)
        queues.append((n[H - 1] @ T(lay.layer_region), region_cap, ff_region * region_cap, jam))
    if "buffers" in clearance:
        # origin o's buffer enters at most b_max T_s a step; beyond the last tangent
        # (a whole run's entries) the bound is looser, still valid
        entry_cap = b_ts[net.origins]
        top_buffer = np.full(O, float(net.max_steps) * entry_cap.max())
        queues.append((buf[H - 1] @ T(lay.buffer_origin), entry_cap, np.zeros(O), top_buffer))
    for total, cap, free, top in queues:
        slopes, intercepts = clearance_cuts(cap, free, top)
        z = cp.Variable(total.shape[0])
        cons.append(z >= 0)
        cons.append(cp.reshape(z, (1, z.shape[0]), order="C")
                    >= cp.multiply(slopes, cp.reshape(total, (1, total.shape[0]), order="C")) + intercepts)
        in_system = in_system + cp.sum(z)
    # chargers: an EV connected after step H - 1 holds its charger for at least the
    # shortest charge S, so until step H + S - 1 at most the chargers free at step
    # H + s can have taken the EVs still waiting (in the network, a queue or a
    # buffer); every one beyond waits that step, past the terminal cost's
    # connection at once. Connections that end sooner free chargers sooner.
    S = shortest_charge(net)
    if "chargers" in clearance and V and S >= 1:
        p["on_charger_after"] = cp.Parameter((S, R), nonneg=True, name="on_charger_after")
        pools = charger_pools(net, settings.strategy)
        to_region = sp.csr_matrix(  # EV buffer layers -> their origin's region
            (np.ones(len(ev_cols)), (net.origins[ev_cols // (D * G)], ev_cols)), shape=(R, ODG))
        waiting = (n[H - 1][lay.ev_layers] + que[H - 1]) @ T(lay.ev_region) + buf[H - 1] @ T(to_region)
        busy = cp.reshape(_still_charging(stages, taus, settings.horizon, S, lay.ev_region_index, R)
                          @ cp.vec(conn, order="C"), (S, R), order="C") + p["on_charger_after"]
        y = cp.Variable((S, pools.shape[0]))
        cons.append(y >= 0)
        free = np.broadcast_to(pools @ net.chargers, (S, pools.shape[0]))
        cons.append(y >= cp.reshape(waiting @ pools.T, (1, pools.shape[0]), order="C") + busy @ pools.T - free)
        in_system = in_system + cp.sum(y)
    objective = (
        in_system
        + cp.sum(cp.multiply(tail, conn))
        + settings.transfer_cost * cp.sum(x)
        + settings.held_release_weight * cp.sum(held)
    )
    if settings.strategy == "wdm":
        objective = objective + settings.wdm_buffer_weight * (w @ cp.sum(buf, axis=1))
    if settings.fulfilment == "hard":
        cons.append(unfulfilled == 0)
    else:
        objective = objective + settings.weight(net) * unfulfilled
    problem = cp.Problem(cp.Minimize(objective), cons + nonneg)
    return CoordinatorProblem(net=net, settings=settings, layout=lay, problem=problem, params=p, vars=v,
                              stage_sum=stage_sums(stages))
