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

Here: the parameters (`LPParameters`), the compiled problem (`CoordinatorProblem`)
and its build (`build_problem`, with the strategies' `restricted_columns`).  The
settings are in `settings`, the stages in `stages`, the terminal cost-to-go and
clearance bounds in `terminal`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from mfd_coordinator.lp.index_map import IndexMap, build_index_map
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.stages import _release_matrix, _shift_matrix, stage_starts, stage_sums
from mfd_coordinator.lp.terminal import (
    _still_charging,
    charger_pools,
    charging_tail,
    clearance_cuts,
    shortest_charge,
    terminal_costs,
)
from mfd_model.command import sp_route_shares
from mfd_model.network import Network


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
    # What a vehicle left at the horizon's end still costs, in vehicle-steps past
    # its own last step: per layer (M,), buffer layer (O*D*G,) and queued EV layer
    # (V,), and per EV layer (V,) for an EV connected inside the horizon but
    # released at its end or later, from its release on.  None: the free-flow
    # lower bounds (`terminal.terminal_costs`); the long-horizon guide's prices
    # otherwise (`guide.LongHorizonGuide`).
    terminal_n: np.ndarray | None = None
    terminal_buffer: np.ndarray | None = None
    terminal_queue: np.ndarray | None = None
    terminal_release: np.ndarray | None = None
    # (K, V) what a connection in stage k of EV layer v costs by holding its charger
    # past the horizon (the guide's price of its station's chargers then); None: 0
    terminal_charger: np.ndarray | None = None
    # (R,) vehicles per step each region's congested branch is lowered by after the first
    # stage (`mfd_coordinator.capacity`); None: the network file's MFDs
    capacity_drop: np.ndarray | None = None


TERMINAL_VALUES = {"terminal_n": "n", "terminal_buffer": "buffer", "terminal_queue": "queue",
                   "terminal_release": "released_late"}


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
    # the balance equalities of the states (n, buffer, queue), whose duals are the
    # marginal values of a vehicle in each layer and stage (`guide.LongHorizonGuide`)
    balances: dict = field(default_factory=dict)
    # the free-flow terminal costs (`terminal.terminal_costs`): the terminal values' default
    free_flow_terminal: dict = field(default_factory=dict)

    def set_parameters(self, values: LPParameters) -> None:
        for name, p in self.params.items():
            value = getattr(values, name)
            if name == "send0" and value is None:
                value = self.no_send_bound
            if name in ("on_charger_after", "terminal_charger", "capacity_drop") and value is None:
                value = np.zeros(p.shape)
            if name in TERMINAL_VALUES and value is None:
                value = self.free_flow_terminal[TERMINAL_VALUES[name]]
            if name in ("demand", "release"):  # per step -> per stage
                value = self.stage_sum @ np.asarray(value, dtype=float)
            p.value = np.asarray(value, dtype=float).reshape(p.shape)

    @property
    def no_send_bound(self) -> np.ndarray:
        """(M,) a sending bound that never binds: the region's vehicles at jam density."""
        net, lay = self.net, self.layout
        return np.repeat(net.rho_j * net.length_km, lay.D * lay.G)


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


def unplanned_layers(net: Network, lay: IndexMap, strategy: str) -> np.ndarray:
    """(M,) layers with no outflow column under `strategy`: nothing the plan says applies to their vehicles.

    Only nc has them, its EVs outside the origins (they may neither cross nor charge
    there). The model's plant never has such a vehicle, a microscopic one may (a street
    path to the origin's station that dips into a neighbour, a teleport): the plan's
    commands give these layers the default command's shares (`plan.PlannedCommands`),
    nc's rule itself, an EV charging at the station of the region it is in.
    """
    no_edge, no_charge = restricted_columns(net, lay, strategy)
    columns = np.zeros(lay.M)
    allowed_edge = np.ones(lay.E * lay.D * lay.G, dtype=bool)
    allowed_edge[no_edge] = False
    np.add.at(columns, lay.edge_layer_src[allowed_edge], 1.0)
    allowed_charge = np.ones(len(lay.ev_layers), dtype=bool)
    allowed_charge[no_charge] = False
    np.add.at(columns, lay.ev_layers[allowed_charge], 1.0)
    columns[lay.exit_layers] += 1.0
    return columns == 0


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
        # (R,) vehicles per step each region's congested branch is lowered by after the first stage
        # (`mfd_coordinator.capacity`: what the plant showed it cannot send)
        "capacity_drop": cp.Parameter(R, nonneg=True, name="capacity_drop"),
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

    # q_rd^l <= v_f rho_rd^l (the free-flow bound per layer; summed it gives q_hat <= v_f rho_hat),
    # except on long stages as point queues (`ProblemSettings.coarse_model`): there a
    # vehicle may cross several regions in one stage, each region's outflow is at most
    # its capacity, and each crossing is priced at its free-flow time instead (below)
    queues = (stages > 1) & (settings.coarse_model == "point-queue")
    if queues.any():
        mfd = np.nonzero(~queues)[0]
        free_flow = out[mfd] <= cp.multiply(n_at[mfd], dt[mfd] * vf_ts_l[None, :])
    else:
        free_flow = out <= cp.multiply(n_at, dt * vf_ts_l[None, :])
    balances = {
        "buffer": buf == buf_at + p["demand"] - adm,
        # regional vehicle balance (eq. density_dyna, in vehicles)
        "n": n
        == n_at
        + x @ T(lay.edge_in - lay.edge_out)
        - ex @ T(lay.exit_to_layer)
        - ch @ T(lay.ev_to_layer)
        + adm @ T(lay.buffer_to_layer)
        + released @ T(lay.ev_release_to_g0),
        # charging stations: arrivals join the queue or a charger; Q(k+1) >= 0
        "queue": que == que_at + ch - conn,
    }
    cons = [
        free_flow,
        # what the plant can really send in step 0: each layer's proportional share of
        # its region's MFD outflow at the measured state (one speed per region); past
        # critical density the bounds above would let one layer take more than that
        out[0] <= p["send0"],
        # congested branch of the MFD: q_hat <= q_c - w (rho_hat - rho_c), lowered after the
        # first stage by what the plant showed it cannot send (stage 0 is bounded by send0)
        out @ T(lay.layer_region)
        <= dt * (net.q_c + net.w_back * net.rho_c)[None, :] * ts - cp.multiply(n_hat, dt * w_ts_l[None, :])
        - (dt * (np.arange(H) > 0)[:, None]) @ cp.reshape(p["capacity_drop"], (1, R), order="C"),
        # boundary capacity into the receiving region (two linear upper bounds)
        x @ T(lay.edge_total) <= dt * b_ts[dst][None, :],
        x @ T(lay.edge_total) <= dt * fall[dst][None, :] - cp.multiply(n_hat[:, dst], dt * (fall / jam)[dst][None, :]),
        # entry capacity of an origin (same law)
        adm @ T(lay.buffer_origin) <= dt * b_ts[net.origins][None, :],
        adm @ T(lay.buffer_origin)
        <= dt * fall[net.origins][None, :]
        - cp.multiply(n_hat[:, net.origins], dt * (fall / jam)[net.origins][None, :]),
        *balances.values(),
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
    if queues.any():
        rows = np.nonzero(queues)[0]
        cons.append(out[rows] @ T(lay.layer_region) <= dt[rows] * (net.q_c * L * ts)[None, :])
        crossing = net.length_km / (net.v_free * ts)  # steps to cross each region at free flow
        leave_cost = (lay.edge_out.T @ crossing[reg_of_layer]) if EDG else np.zeros(0)
        exit_cost = crossing[net.destinations]
        in_system = in_system + cp.sum(x[rows] @ leave_cost) + cp.sum(ex[rows] @ exit_cost)
    ev_cols = np.nonzero(np.tile(np.arange(G), O * D) >= 1)[0]
    unfulfilled = p["unfulfilled0"] + cp.sum(p["demand"][:, ev_cols]) - cp.sum(conn)
    start = stage_starts(stages)[:, None]
    tail = charging_tail(settings.horizon, taus, start)
    term = terminal_costs(net, lay)
    late = start + taus[None, :] >= settings.horizon  # released at step H or later
    if settings.terminal_cost and settings.guide_period:
        # parameters, so that the long-horizon guide can price them (their default: `term`)
        for name, state in TERMINAL_VALUES.items():
            p[name] = cp.Parameter(term[state].shape, name=name)
        in_system = (in_system + p["terminal_n"] @ n[H - 1] + p["terminal_buffer"] @ buf[H - 1]
                     + p["terminal_queue"] @ que[H - 1]
                     + p["terminal_release"] @ cp.sum(cp.multiply(late.astype(float), conn), axis=0))
        p["terminal_charger"] = cp.Parameter(conn.shape, nonneg=True, name="terminal_charger")
        tail = tail + p["terminal_charger"]
    elif settings.terminal_cost:
        # constants without a guide: the LP's data, and so its solutions where it has
        # several optima, stay those of the free-flow cost-to-go as measured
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
        if settings.strategy != "nc":
            # one pool, but a queued EV can use only its own station's chargers: the EVs
            # queued at r beyond r's chargers free then wait whatever the others do, so
            # the larger of that sum and the pool's count is a lower bound too
            stuck = cp.Variable((S, R))
            queued = cp.reshape(que[H - 1] @ T(lay.ev_region), (1, R), order="C")
            cons += [stuck >= 0, stuck >= queued + busy - np.broadcast_to(net.chargers, (S, R)),
                     y[:, 0] >= cp.sum(stuck, axis=1)]
        in_system = in_system + cp.sum(y)
    objective = (
        in_system
        + cp.sum(cp.multiply(tail, conn))
        + settings.transfer_cost * cp.sum(x)
        + settings.held_release_weight * cp.sum(held)
    )
    if settings.queue_cost:
        objective = objective + settings.queue_cost * (w @ cp.sum(que, axis=1))
    if settings.strategy == "wdm":
        objective = objective + settings.wdm_buffer_weight * (w @ cp.sum(buf, axis=1))
    if settings.fulfilment == "hard":
        cons.append(unfulfilled == 0)
    else:
        objective = objective + settings.weight(net) * unfulfilled
    problem = cp.Problem(cp.Minimize(objective), cons + nonneg)
    return CoordinatorProblem(net=net, settings=settings, layout=lay, problem=problem, params=p, vars=v,
                              stage_sum=stage_sums(stages), balances=balances,
                              free_flow_terminal={k: term[k] for k in TERMINAL_VALUES.values()})
