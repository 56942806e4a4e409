"""A triangular MFD per region, and the capacity of its entry and boundaries, fitted from uncontrolled SUMO runs.

Each loading level (`LoadingLevel`: a multiple of the scenario's demand, with every region
an origin and a destination, the scenario's own origins sending `origin_weight` times what
another region sends: `loading_network`) is one uncontrolled run (the plant's default
command, with route shares spread over all shortest paths: `spread_command`).  Every step
it records, per region: the accumulation `n_r` (vehicles driving in it), the trip-completion
flow (vehicles leaving it: over a boundary, into a station, at their destination), the
vehicles that entered at it and SUMO's insertion backlog there (vehicles due to depart
that found no room); per directed region edge: the vehicles crossing it and how much of
its boundary streets was queued (SUMO's halting time on them, `edgeData`).

* `L_r`: street distance driven in the region per visit (a visit ends when the vehicle
  leaves the region), km; the density is then `rho = n / L_r`, as in the model.
* Samples are averaged over windows of `window` steps (a minute of SUMO is too noisy).
* `q_c`: the 95th percentile of the windows' flows; `v_f`: least squares through the
  origin on the free-flowing windows (density below the one where the flow first comes
  within 90 % of `q_c`); `rho_c = q_c / v_f`.
* `rho_J`: a straight line through the congested windows (density above 1.2 `rho_c`,
  at least `MIN_CONGESTED` of them), extended to zero flow.  Where SUMO never congested
  the region, `rho_J` is not measured: it keeps the source network's ratio
  `rho_J / rho_c`, and the result says so (`rho_j_measured`).
* `B_max` (`saturated_capacity`), measured where a capacity was reached, step by step:
  an entry is saturated in a step when at least one vehicle per departure street waited
  for insertion at its start and at its end; a boundary when its streets' mean queue
  held at least `QUEUED_SHARE` of their room.  A saturated step's flow is the law's
  `B(rho_receiving) = B_max * shape(rho)` (`boundary_capacity`), so `flow / shape` is
  one reading of `B_max`; `B_max` is the median of those readings over the saturated
  steps where the shape is at least `MIN_LAW_SHAPE` (deep in a jam the division would
  only blow up noise), at least `MIN_SATURATED` of them: every one reads the same
  capacity, so their spread is noise, which a high percentile would read as capacity.
  The model has one `B_max` per region for both laws: an origin of the network file
  takes its entry's, any other region its boundaries' (else the other one).  Where no
  capacity was reached, `B_max` is the region's fitted `q_c` (`B_CRITICAL`): what was
  seen there (`b_observed`, the 95th percentile of all the windows' flows over the
  busiest boundary or the entry) is a lower bound of the capacity, and the LP reads
  `B_max` as a hard cap, so a lower bound holds vehicles the streets could take (on the
  skewed jam in SUMO it more than doubled proposed's time per vehicle, docs/sumo.md).  The entries
  that were measured read 0.9-1.15 `q_c`, and the boundaries of a signalised grid queue
  only once the entries saturate or the region ahead spills back, which the law's fall
  with the receiving density still prices.  The result says which rule each region
  took (`b_max_rule`).  Where fewer than `MIN_CROSSINGS` vehicles ever crossed into the
  region, the source network's value is kept.

A level's run is cut once the network has gridlocked (`gridlocked`): more steps would only
repeat the same jammed windows, at seconds of SUMO per step.

Nothing is tuned to a strategy; the fitted values are reported as they come out.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from mfd_model.command import PlantCommand, default_command
from mfd_model.laws import boundary_capacity, hop_distances
from mfd_model.network import ConfigError, Network, network_from_dict
from mfd_model.runner import run_is_over
from mfd_sim.sumo.bridge import SumoPlant
from mfd_sim.sumo.scenario import GridLayout, SumoScenario, build_scenario

MIN_CONGESTED = 3
MIN_CROSSINGS = 20
MIN_VISITS = 20
MIN_SATURATED = 5  # saturated steps a capacity is read from
MIN_LAW_SHAPE = 0.5  # B(rho) / B_max below which a saturated step reads too little of B_max to divide
QUEUED_SHARE = 0.5  # a boundary is saturated when its streets' mean queue fills this much of them
VEHICLE_SPACE_M = 7.5  # room a halting car takes on a lane: SUMO's default passenger car, 5 m and a 2.5 m gap
# the cut rule (`gridlocked`)
CUT_WINDOWS = 3
GRIDLOCK_FLAT = 0.05  # the network's accumulation changes by at most this share from window to window
GRIDLOCK_MIN = 30.0  # at the network's outflow its vehicles would take this long to leave their regions
STEADY_SHARE = 0.02  # a region's accumulation changing by less than this per window is neither rising nor falling

B_ENTRY, B_BOUNDARY, B_CRITICAL, B_SOURCE = "entry capacity", "boundary capacity", "critical flow", "source"
PATTERNS = ("spread", "neighbours")  # where a loading level's trips go (`loading_split`)
PATTERN_TAG = {"neighbours": "nb"}  # in a level's label and name; none for "spread"


def check_pattern(pattern: str) -> str:
    """`pattern` if it is one of `PATTERNS`, else a ConfigError naming them."""
    if pattern not in PATTERNS:
        raise ConfigError(f"levels: a level's pattern must be one of {', '.join(PATTERNS)}, got {pattern!r}")
    return pattern


@dataclass(frozen=True)
class LoadingLevel:
    """`scale` x the scenario's demand, each of the scenario's origins sending `origin_weight` x another region's.

    `pattern`: where the trips go (`loading_split`): "spread", to every region alike, or
    "neighbours", to the regions sharing a boundary with the origin only.
    """

    scale: float
    origin_weight: float = 1.0
    pattern: str = "spread"

    def __post_init__(self):
        if not (isinstance(self.scale, (int, float)) and self.scale > 0):
            raise ConfigError(f"levels: a level's scale must be a positive demand multiple, got {self.scale!r}")
        if not (isinstance(self.origin_weight, (int, float)) and self.origin_weight > 0):
            raise ConfigError(f"levels: a level's origin_weight must be positive, got {self.origin_weight!r}")
        check_pattern(self.pattern)

    @classmethod
    def of(cls, item) -> "LoadingLevel":
        """A level from a number (demand spread evenly), a (scale, origin_weight[, pattern]) tuple or a level."""
        if isinstance(item, cls):
            return item
        if isinstance(item, (tuple, list)) and len(item) in (2, 3):
            return cls(*item)
        if isinstance(item, (int, float)) and not isinstance(item, bool):
            return cls(item)
        raise ConfigError("levels: need a demand multiple or a (scale, origin_weight) pair or (scale, "
                          f"origin_weight, pattern) triple, got {item!r}")

    @property
    def label(self) -> str:
        base = f"x{self.scale:g}" if self.origin_weight == 1 else f"x{self.scale:g} o{self.origin_weight:g}"
        return base if self.pattern == "spread" else f"{base} {PATTERN_TAG[self.pattern]}"

    @property
    def name(self) -> str:
        base = f"level_{self.scale:g}" if self.origin_weight == 1 else f"level_{self.scale:g}_o{self.origin_weight:g}"
        return base if self.pattern == "spread" else f"{base}_{PATTERN_TAG[self.pattern]}"


@dataclass
class LevelRun:
    """What one uncontrolled run measured, per step (K) and region (R) or directed region edge (E)."""

    level: LoadingLevel
    n: np.ndarray  # (K, R) vehicles driving in the region after the step
    outflow: np.ndarray  # (K, R) vehicles that left the region during the step
    transfers: np.ndarray  # (K, E) vehicles over each directed region edge
    admitted: np.ndarray  # (K, R) vehicles that entered at each region (every region is an origin)
    backlog: np.ndarray  # (K, R) vehicles due to depart there and not inserted by SUMO, after the step
    entry_streets: np.ndarray  # (R,) departure streets of each region
    queued: np.ndarray  # (K, E) mean halting vehicles on the edge's boundary streets / the room on them
    region_km: np.ndarray  # (R,) street km driven in each region by vehicles that left it
    region_visits: np.ndarray  # (R,)
    wall_s: float
    steps: int
    requested: float
    exited: float
    cut: str = ""  # why the run stopped before its end ("" if it did not)

    @property
    def scale(self) -> float:
        return self.level.scale

    @property
    def entry_full(self) -> np.ndarray:
        """(K, R) steps in which each region's entry was saturated (`entry_saturated`)."""
        return entry_saturated(self.backlog, self.entry_streets)

    @property
    def boundary_full(self) -> np.ndarray:
        """(K, E) steps in which each edge's boundary streets were queued."""
        return self.queued >= QUEUED_SHARE


@dataclass
class RegionFit:
    length_km: float
    v_f: float
    q_c: float
    rho_c: float
    rho_j: float
    b_max: float
    rho_j_measured: bool
    b_max_rule: str  # B_ENTRY, B_BOUNDARY (capacities reached), B_CRITICAL (none reached: q_c) or B_SOURCE
    samples: int
    b_entry: float | None = None  # the entry's capacity, where it saturated
    b_boundary: float | None = None  # the boundaries' capacity, where one was queued
    b_observed: float | None = None  # B_CRITICAL: the busiest flow seen, a lower bound of the capacity


@dataclass
class Calibration:
    net: Network
    levels: list[LevelRun]
    fits: list[RegionFit]
    window: int
    notes: list[str] = field(default_factory=list)


def spread_command(net: Network) -> PlantCommand:
    """The plant's default command with each (r, d) split evenly over every hop-shortest next region.

    The default sends everyone along one shortest path (ties to the lowest id), which leaves
    some regions of the default case empty (region 13): no data to fit.  Spreading over the
    equally short paths uses them without holding or metering anyone.
    """
    cmd = default_command(net)
    dist = hop_distances(net)
    src, dst = net.edges[:, 0], net.edges[:, 1]
    for k, d in enumerate(net.destinations):
        on_path = (dist[dst, d] == dist[src, d] - 1) & (dist[src, d] > 0)
        share = on_path / np.maximum(np.bincount(src, weights=on_path, minlength=net.n_regions)[src], 1)
        cmd.route[:, k, 0] = share
    return cmd


def loading_network(net: Network, scenario: str | None, origin_weight: float = 1.0,
                    pattern: str = "spread") -> Network:
    """`net` with every region an origin and a destination, the scenario's demand split by `loading_split`.

    The MFD is a property of a region: to measure it, every region must be loaded up to
    congestion, which the case's own O-D pairs do not do (the default case's region 13 is
    on no shortest path between them).  An entry's capacity is only seen where more wants
    to enter than it takes: `origin_weight` > 1 gives each of `net`'s origins that many
    times the demand of another region.  A boundary's likewise: `pattern` "neighbours"
    sends every trip over exactly one boundary.
    """
    sc = net.scenario(scenario)
    every = np.arange(net.n_regions)
    spread = dataclasses.replace(sc, od_split=loading_split(net, origin_weight, pattern))
    return dataclasses.replace(net, origins=every, destinations=every, scenarios={sc.name: spread},
                               default_scenario=sc.name)


def loading_split(net: Network, origin_weight: float = 1.0, pattern: str = "spread") -> np.ndarray:
    """(R, R) O-D split of a loading level over every region of `net`; it sums to 1.

    Each region's row is its share of the demand: `origin_weight` for `net`'s origins, 1
    for the others.  "spread" splits a row evenly over every region (itself included);
    "neighbours" evenly over the regions it shares a boundary with (`net.edges`), so that
    every trip crosses exactly one boundary.  A spread level loads the regions, and a
    boundary there carries only the trips that happen to cross it on the way, below
    what it could take: its flow is an observed flow, a lower bound of its capacity.  A
    capacity is only seen where more wants to cross than it takes, and a neighbours level
    puts all of the demand on the boundaries (on a signalised grid they still queue only
    once the entries saturate or the region ahead spills back: docs/sumo.md).
    """
    check_pattern(pattern)
    R = net.n_regions
    rows = np.ones(R)
    rows[net.origins] = origin_weight
    if pattern == "spread":
        to = np.ones((R, R))
    else:
        to = np.zeros((R, R))
        to[net.edges[:, 0], net.edges[:, 1]] = 1.0
        lonely = [net.region_ids[r] for r in range(R) if not to[r].any()]
        if lonely:
            raise ConfigError(f"levels: a neighbours level needs every region to share a boundary with another; "
                              f"regions {lonely} share none")
    return rows[:, None] * to / to.sum(axis=1, keepdims=True) / rows.sum()


def with_boundary_data(scn: SumoScenario, output: str = "boundaries.xml") -> tuple[SumoScenario, Path]:
    """`scn` whose SUMO also writes, per step, its boundary streets' halting time (`edgeData`)."""
    streets = sorted(s for per_edge in scn.boundary_edges.values() for s in per_edge)
    ts = scn.net.sampling_time_s
    text = scn.additional_file.read_text()
    # SUMO aggregates the halting seconds itself, so a step's queue is its mean, not a snapshot of its last second
    data = (f'    <edgeData id="calibration" period="{ts:g}" begin="0" file="{output}" '
            f'edges="{" ".join(streets)}" writeAttributes="waitingTime"/>\n')
    path = scn.directory / "calibration.add.xml"
    path.write_text(text.replace("</additional>", data + "</additional>"))
    return dataclasses.replace(scn, additional_file=path), scn.directory / output


def boundary_queues(path: Path, scn: SumoScenario, steps: int) -> np.ndarray:
    """(K, E) each directed region edge's mean halting vehicles per step over the room on its boundary streets."""
    net = scn.net
    ts = net.sampling_time_s
    edge_of = {(int(a), int(b)): e for e, (a, b) in enumerate(net.edges)}
    street_edge = {s: edge_of[rj] for rj, streets in scn.boundary_edges.items() for s in streets}
    room = np.zeros(len(net.edges))
    for s, e in street_edge.items():
        room[e] += scn.edge_length[s] * scn.layout.lanes / VEHICLE_SPACE_M
    halting_s = np.zeros((steps, len(net.edges)))
    if path.is_file():
        for interval in ET.parse(path).getroot().iter("interval"):
            k = int(round(float(interval.get("begin")) / ts))
            if k >= steps:
                continue
            for street in interval.iter("edge"):
                halting_s[k, street_edge[street.get("id")]] += float(street.get("waitingTime", 0.0))
    return halting_s / ts / np.maximum(room, 1e-9)


def gridlocked(n: np.ndarray, outflow: np.ndarray, cut_windows: int, step_min: float) -> bool:
    """Whether the last `cut_windows` windows of a run are gridlock: the cut rule.

    `n`, `outflow`: (W, R) per-step means over each window so far.  Gridlock: the network
    holds at least `MIN_VISITS` vehicles, its accumulation changed by at most
    `GRIDLOCK_FLAT` from window to window, and at its outflow its vehicles would take at
    least `GRIDLOCK_MIN` minutes to leave the regions they are in (free flow: a few), for
    `cut_windows` windows in a row.  Teleports keep a little flowing, so "no outflow" is
    a turnover that slow.  `cut_windows` = 0: never.
    """
    if cut_windows < 1 or n.shape[0] < cut_windows + 1:
        return False
    total = n[-cut_windows - 1:].sum(axis=1)
    out = outflow[-cut_windows:].sum(axis=1)
    if total.min() < MIN_VISITS:
        return False
    flat = np.abs(np.diff(total)) <= GRIDLOCK_FLAT * total[:-1]
    stalled = out * GRIDLOCK_MIN <= total[1:] * step_min
    return bool(flat.all() and stalled.all())


def measure_level(net: Network, scenario: str | None, directory: str | Path, layout: GridLayout | None,
                  seed: int, level: LoadingLevel | float, max_steps: int | None = None, window: int = 5,
                  cut_windows: int = CUT_WINDOWS) -> LevelRun:
    """One uncontrolled SUMO run at `level`, to its end, `max_steps`, or the cut rule (`gridlocked`)."""
    level = LoadingLevel.of(level)
    net = loading_network(net, scenario, level.origin_weight, level.pattern)
    scn, queue_file = with_boundary_data(build_scenario(net, None, directory, layout, seed=seed,
                                                        demand_scale=level.scale))
    t0 = time.perf_counter()
    cmd = spread_command(net)
    limit = net.max_steps if max_steps is None else max_steps
    n, backlog, cut = [], [], ""
    with SumoPlant(scn) as plant:
        while plant.state.step < limit and not run_is_over(net, plant.scenario, plant.state):
            plant.step(cmd)
            n.append(plant.driving.copy())
            backlog.append(plant.state.buffer.sum(axis=(1, 2)))  # uncontrolled: every waiting vehicle is SUMO's
            if plant.state.step % window == 0 and gridlocked(
                    _windows(np.array(n), window), _windows(np.array(plant.outflow), window), cut_windows,
                    net.sampling_time_s / 60.0):
                cut = f"gridlocked at step {plant.state.step}"
                break
        final = plant.state
    wall = time.perf_counter() - t0
    K = len(n)
    entered = np.zeros((K, len(net.origins)))
    for v in plant.vehicles.values():
        if v.admitted_s >= 0:
            entered[min(int(v.admitted_s // net.sampling_time_s), K - 1), v.trip.origin] += 1
    return LevelRun(level, np.array(n).reshape(K, net.n_regions), np.array(plant.outflow).reshape(K, -1),
                    np.array(plant.transfers).reshape(K, -1), entered, np.array(backlog).reshape(K, -1),
                    np.array([len(e) for e in scn.inner_edges], dtype=float), boundary_queues(queue_file, scn, K),
                    plant.region_km.copy(), plant.region_visits.copy(), wall, K, final.requested, final.exited, cut)


def _windows(a: np.ndarray, window: int, reduce=np.mean) -> np.ndarray:
    """`reduce` over consecutive windows of `window` steps (a trailing part window is dropped)."""
    k = (a.shape[0] // window) * window
    return reduce(a[:k].reshape(k // window, window, *a.shape[1:]), axis=1)


def fit_triangular(rho: np.ndarray, q: np.ndarray, jam_ratio: float) -> tuple[float, float, float, float, bool]:
    """(v_f, q_c, rho_c, rho_j, rho_j_measured) of a triangular MFD through the samples (rho veh/km, q veh/h)."""
    rho, q = np.asarray(rho, dtype=float), np.asarray(q, dtype=float)
    keep = (rho > 0) | (q > 0)
    rho, q = rho[keep], q[keep]
    if rho.size < 3 or q.max() <= 0:
        raise ValueError(f"fit: need at least 3 windows with traffic, have {rho.size}")
    q_c = float(np.percentile(q, 95))
    near = rho[q >= 0.9 * q_c]
    rho_knee = float(near.min()) if near.size else float(rho.max())
    free = rho <= rho_knee
    v_f = float((rho[free] * q[free]).sum() / max((rho[free] ** 2).sum(), 1e-12))
    if not v_f > 0:
        raise ValueError("fit: no free-flowing windows to fit v_f")
    rho_c = q_c / v_f
    cong = rho > 1.2 * rho_c
    if cong.sum() >= MIN_CONGESTED:
        b, a = np.polyfit(rho[cong], q[cong], 1)
        if b < 0 and a / -b > rho_c * 1.05:
            return v_f, q_c, rho_c, float(a / -b), True
    return v_f, q_c, rho_c, rho_c * jam_ratio, False


def saturated_capacity(flow: np.ndarray, rho: np.ndarray, saturated: np.ndarray, rho_j: float,
                       alpha: float) -> float | None:
    """`B_max` read from the saturated steps (flow veh/h into a region of density rho), None if too few."""
    flow, rho, saturated = np.asarray(flow, float), np.asarray(rho, float), np.asarray(saturated, bool)
    shape = boundary_capacity(rho, rho_j, 1.0, alpha)
    use = saturated & (shape >= MIN_LAW_SHAPE)
    if use.sum() < MIN_SATURATED:
        return None
    return float(np.median(flow[use] / shape[use]))


def entry_saturated(backlog: np.ndarray, streets: np.ndarray) -> np.ndarray:
    """(K, R) whether each step's entry was saturated: a vehicle per departure street waiting at its start and end."""
    busy = backlog >= np.maximum(streets, 1)
    before = np.vstack([np.zeros_like(busy[:1]), busy[:-1]])
    return busy & before


def loading_phase(n: np.ndarray) -> np.ndarray:
    """+1 where the accumulation rises (loading), -1 where it falls (unloading), 0 where it holds, per window.

    `n`: (W, ...) per-window accumulations of one run.  The change is the centred
    difference (one-sided at the ends); a change below `STEADY_SHARE` of `n`, or half a
    vehicle, counts as holding.
    """
    n = np.asarray(n, dtype=float)
    if n.shape[0] < 2:
        return np.zeros(n.shape, dtype=int)
    d = np.gradient(n, axis=0)
    phase = np.sign(d).astype(int)
    phase[np.abs(d) <= np.maximum(STEADY_SHARE * n, 0.5)] = 0
    return phase


def calibrate(net: Network, scenario: str | None, directory: str | Path, levels=(0.25, 0.5, 0.75, 1.0),
              layout: GridLayout | None = None, seed: int = 0, window: int = 5, max_steps: int | None = None,
              progress=None, map_jobs=map, cut_windows: int = CUT_WINDOWS) -> Calibration:
    """Uncontrolled runs at each loading level, then one triangular MFD and `B_max` per region fitted to them all.

    `levels`: demand multiples (spread evenly), `(scale, origin_weight)` pairs or
    `LoadingLevel`s.  `map_jobs(function, levels)` runs the levels and yields their
    `LevelRun`s in order: the builtin `map` runs them one after the other; a process
    pool's `map` (one SUMO per process: libsumo is one simulation per process) runs them
    side by side.  `progress(run)` is called as each run comes back.
    """
    if not isinstance(levels, (list, tuple)) or not levels:
        raise ConfigError(f"levels: need a list of demand multiples, got {levels!r}")
    levels = [LoadingLevel.of(s) for s in levels]
    if len({lv.name for lv in levels}) < len(levels):
        raise ConfigError(f"levels: a level is given twice in {[lv.label for lv in levels]}")
    if not (isinstance(window, int) and window >= 1):
        raise ConfigError(f"window: need a whole number of steps >= 1, got {window!r}")
    if not (isinstance(cut_windows, int) and cut_windows >= 0):
        raise ConfigError(f"cut_windows: need a whole number of windows >= 0 (0: never cut), got {cut_windows!r}")
    job = functools.partial(_level_job, net=net, scenario=scenario, directory=Path(directory), layout=layout,
                            seed=seed, max_steps=max_steps, window=window, cut_windows=cut_windows)
    runs = []
    for run in map_jobs(job, levels):
        runs.append(run)
        if progress:
            progress(run)
    return fit_runs(net, runs, window)


def _level_job(level: LoadingLevel, *, net, scenario, directory: Path, layout, seed, max_steps, window,
               cut_windows) -> LevelRun:
    return measure_level(net, scenario, directory / level.name, layout, seed, level, max_steps, window, cut_windows)


def fit_runs(net: Network, runs: list[LevelRun], window: int = 5) -> Calibration:
    """One triangular MFD and `B_max` per region of `net` (the network file the runs were made from)."""
    ts_h = net.ts_h
    km = sum(r.region_km for r in runs)
    visits = sum(r.region_visits for r in runs)
    fits, notes = [], []
    origins = set(int(o) for o in net.origins)

    def pooled(name: str, col: int, reduce=np.mean, w: int = window) -> np.ndarray:
        return np.concatenate([_windows(getattr(x, name)[:, col], w, reduce) for x in runs])

    for r in range(net.n_regions):
        rid = net.region_ids[r]
        if visits[r] < MIN_VISITS:
            notes.append(f"region {rid!r}: {visits[r]:g} vehicles drove through it; its source MFD kept")
            fits.append(RegionFit(float(net.length_km[r]), float(net.v_free[r]), float(net.q_c[r]),
                                  float(net.rho_c[r]), float(net.rho_j[r]), float(net.b_max[r]), False, B_SOURCE, 0))
            continue
        L = float(km[r] / visits[r])
        rho = pooled("n", r) / L
        q = pooled("outflow", r) / ts_h
        v_f, q_c, rho_c, rho_j, measured = fit_triangular(rho, q, float(net.rho_j[r] / net.rho_c[r]))
        alpha = float(net.alpha[r])
        # capacities step by step: saturation is a step's (the backlog at its start and end), and a
        # window mixing saturated and free steps would read neither
        rho_k = pooled("n", r, w=1) / L
        b_entry = saturated_capacity(pooled("admitted", r, w=1) / ts_h, rho_k, pooled("entry_full", r, w=1), rho_j,
                                     alpha)
        into = [e for e, (a, b) in enumerate(net.edges) if b == r]
        b_boundary = saturated_capacity(
            np.concatenate([pooled("transfers", e, w=1) / ts_h for e in into]), np.tile(rho_k, len(into)),
            np.concatenate([pooled("boundary_full", e, w=1) for e in into]), rho_j, alpha) if into else None
        crossings = sum(x.transfers[:, into].sum() + x.admitted[:, r].sum() for x in runs)
        measured_b = [(B_ENTRY, b_entry), (B_BOUNDARY, b_boundary)]
        if r not in origins:  # the entry law applies to the network file's origins only
            measured_b.reverse()
        rule, b_max = next(((rule, b) for rule, b in measured_b if b is not None), (None, None))
        b_observed = None
        if rule is None and crossings >= MIN_CROSSINGS:
            # every region is an origin of the loading runs, so its entry flow counts too
            flows = [pooled("transfers", e) / ts_h for e in into] + [pooled("admitted", r) / ts_h]
            b_observed = max(float(np.percentile(f, 95)) for f in flows)
            rule, b_max = B_CRITICAL, q_c
            notes.append(f"region {rid!r}: neither its entry nor a boundary into it saturated; B_max is its q_c "
                         f"(observed up to {b_observed:.0f} veh/h, a lower bound of the capacity)")
        elif rule is None:
            rule, b_max = B_SOURCE, float(net.b_max[r])
            notes.append(f"region {rid!r}: {crossings:g} vehicles crossed into it; B_max kept from the source")
        if v_f * ts_h > L:
            notes.append(f"region {rid!r}: v_f T_s = {v_f * ts_h:.3f} km exceeds L_r = {L:.3f} km")
        if not measured:
            notes.append(f"region {rid!r}: never congested; rho_J kept at the source ratio rho_J/rho_c")
        fits.append(RegionFit(L, v_f, q_c, rho_c, rho_j, b_max, measured, rule, int(rho.size), b_entry, b_boundary,
                              b_observed))
    notes += [f"level {x.level.label}: {x.cut}; cut there" for x in runs if x.cut]
    return Calibration(net, runs, fits, window, notes)


def calibrated_network_dict(source: dict, cal: Calibration, name: str | None = None) -> dict:
    """`source` (the network file the runs were made from, as a dict) with each region's fitted MFD."""
    out = copy.deepcopy(source)
    ids = [reg["id"] for reg in out["regions"]]
    if tuple(ids) != tuple(cal.net.region_ids):
        raise ConfigError("regions: the source file's regions are not the calibrated network's")
    out["name"] = name or f"{source.get('name', 'network')}-sumo"
    for reg, fit in zip(out["regions"], cal.fits):
        reg.update(length_km=round(fit.length_km, 4), rho_c=round(fit.rho_c, 3), rho_j=round(fit.rho_j, 3),
                   q_c=round(fit.q_c, 1), b_max=round(fit.b_max, 1))
    network_from_dict(out, source="calibrated network")  # refuse to write a file load_network would refuse
    return out


def write_network_yaml(path: str | Path, data: dict, cal: Calibration | None = None) -> Path:
    path = Path(path)
    head = "# Network file with a triangular MFD per region fitted from uncontrolled SUMO runs (mfd_sim.sumo).\n"
    if cal is not None:
        head += f"# loading levels {[r.level.label for r in cal.levels]}, windows of {cal.window} steps\n"
        ids = cal.net.region_ids
        for rule, what in ((B_ENTRY, "its entry's capacity, read where the entry saturated"),
                           (B_BOUNDARY, "its boundaries' capacity, read where they were queued")):
            regions = [ids[r] for r, f in enumerate(cal.fits) if f.b_max_rule == rule]
            if regions:
                head += f"# B_max is {what}: regions {regions}\n"
        head += "".join(f"# {n}\n" for n in cal.notes)
    path.write_text(head + yaml.safe_dump(data, sort_keys=False))
    return path


PHASE_STYLE = {1: ("tab:red", "loading (n rising)"), -1: ("tab:blue", "unloading (n falling)"),
               0: ("0.55", "holding")}
LEVEL_MARKERS = "os^Dv<>pXh"


def calibration_figure(path: str | Path, cal: Calibration) -> Path:
    """Scatter of (density, flow) windows per region, coloured by loading / unloading, with the fitted MFD.

    The marker is the loading level; the colour whether the region's accumulation was
    rising or falling in the window (`loading_phase`): the two branches of a hysteresis
    loop that a single-valued MFD cannot tell apart.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from mfd_sim.sumo.scenario import grid_shape

    net = cal.net
    rows, cols = grid_shape(net)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.2 * rows), sharex=True, sharey=True, squeeze=False)
    ts_h = net.ts_h
    markers = {x.level.name: LEVEL_MARKERS[i % len(LEVEL_MARKERS)] for i, x in enumerate(cal.levels)}
    for r, fit in enumerate(cal.fits):
        ax = axes[divmod(r, cols)]
        for x in cal.levels:
            n = _windows(x.n[:, r], cal.window)
            q = _windows(x.outflow[:, r], cal.window) / ts_h
            phase = loading_phase(n)
            for p, (colour, _) in PHASE_STYLE.items():
                sel = phase == p
                ax.scatter(n[sel] / fit.length_km, q[sel], s=6, color=colour, marker=markers[x.level.name],
                           linewidths=0)
        rr = np.linspace(0, fit.rho_j, 50)
        ax.plot(rr, np.minimum(fit.v_f * rr, fit.q_c - fit.q_c / (fit.rho_j - fit.rho_c) * (rr - fit.rho_c)).clip(0),
                "k-" if fit.rho_j_measured else "k--", lw=1)
        ax.set_title(f"region {net.region_ids[r]}  L={fit.length_km:.2f} km", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("density [veh/km]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("outflow [veh/h]", fontsize=8)
    handles = [Line2D([], [], ls="", marker=markers[x.level.name], color="k", ms=4, label=x.level.label)
               for x in cal.levels]
    handles += [Line2D([], [], ls="", marker="o", color=c, ms=4, label=lab) for c, lab in PHASE_STYLE.values()]
    axes[0, 0].legend(handles=handles, fontsize=6, title="level / phase", title_fontsize=6)
    fig.suptitle("SUMO calibration: windows of %d steps; fitted MFD (dashed: rho_J not measured)" % cal.window,
                 fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
