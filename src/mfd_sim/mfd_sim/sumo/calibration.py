"""A triangular MFD per region fitted from uncontrolled SUMO runs, written as a network file.

For each demand level (a multiple of the scenario's demand, spread evenly over every
region as origin and destination: `loading_network`) one uncontrolled run (the plant's
default command, with route shares spread over all shortest paths: `spread_command`)
records, every step and for every region: its accumulation
`n_r` (vehicles driving in it), its trip-completion flow (vehicles leaving it: over a
boundary, into a station, at their destination) and the vehicles crossing each boundary.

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
* `B_max`: the 95th percentile of the windows' flows over the busiest boundary into the
  region or of its entry flow, whichever is larger: an observed value, so a lower bound
  of the capacity under uncontrolled demand; where fewer than `MIN_CROSSINGS` vehicles
  ever crossed into it, the source network's value is kept (`b_max_measured`).

Nothing is tuned to a strategy; the fitted values are reported as they come out.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from mfd_model.command import PlantCommand, default_command
from mfd_model.laws import hop_distances
from mfd_model.network import ConfigError, Network, network_from_dict
from mfd_model.runner import Decision, run
from mfd_sim.sumo.bridge import SumoPlant
from mfd_sim.sumo.scenario import GridLayout, build_scenario

MIN_CONGESTED = 3
MIN_CROSSINGS = 20
MIN_VISITS = 20


@dataclass
class LevelRun:
    """What one uncontrolled run measured, per step (K) and region (R) or directed region edge (E)."""

    scale: float
    n: np.ndarray  # (K, R) vehicles driving in the region after the step
    outflow: np.ndarray  # (K, R) vehicles that left the region during the step
    transfers: np.ndarray  # (K, E) vehicles over each directed region edge
    admitted: np.ndarray  # (K, O) vehicles that entered at each origin
    region_km: np.ndarray  # (R,) street km driven in each region by vehicles that left it
    region_visits: np.ndarray  # (R,)
    wall_s: float
    steps: int
    requested: float
    exited: float


@dataclass
class RegionFit:
    length_km: float
    v_f: float
    q_c: float
    rho_c: float
    rho_j: float
    b_max: float
    rho_j_measured: bool
    b_max_measured: bool
    samples: int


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


def loading_network(net: Network, scenario: str | None) -> Network:
    """`net` with every region an origin and a destination, the scenario's demand spread evenly over them.

    The MFD is a property of a region: to measure it, every region must be loaded up to
    congestion, which the case's own O-D pairs do not do (the default case's region 13 is
    on no shortest path between them).
    """
    R = net.n_regions
    sc = net.scenario(scenario)
    every = np.arange(R)
    spread = dataclasses.replace(sc, od_split=np.full((R, R), 1.0 / (R * R)))
    return dataclasses.replace(net, origins=every, destinations=every, scenarios={sc.name: spread},
                               default_scenario=sc.name)


def measure_level(net: Network, scenario: str | None, directory: str | Path, layout: GridLayout | None,
                  seed: int, scale: float, max_steps: int | None = None) -> LevelRun:
    """One uncontrolled SUMO run at `scale` times the scenario's demand, spread over every region."""
    net = loading_network(net, scenario)
    scn = build_scenario(net, None, directory, layout, seed=seed, demand_scale=scale)
    t0 = time.perf_counter()
    cmd = spread_command(net)
    with SumoPlant(scn) as plant:
        trace = run(plant, lambda state: Decision(cmd), max_steps=max_steps)
    wall = time.perf_counter() - t0
    K = len(trace.records)
    n = np.array([r.density * net.length_km for r in trace.records]).reshape(K, net.n_regions)
    entered = np.zeros((K, len(net.origins)))
    for v in plant.vehicles.values():
        if v.admitted_s >= 0:
            entered[min(int(v.admitted_s // net.sampling_time_s), K - 1), v.trip.origin] += 1
    return LevelRun(scale, n, np.array(plant.outflow).reshape(K, -1), np.array(plant.transfers).reshape(K, -1),
                    entered, plant.region_km.copy(), plant.region_visits.copy(), wall, K,
                    trace.final_state.requested, trace.final_state.exited)


def _windows(a: np.ndarray, window: int) -> np.ndarray:
    """Means over consecutive windows of `window` steps (a trailing part window is dropped)."""
    k = (a.shape[0] // window) * window
    return a[:k].reshape(k // window, window, *a.shape[1:]).mean(axis=1)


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


def calibrate(net: Network, scenario: str | None, directory: str | Path, levels=(0.25, 0.5, 0.75, 1.0),
              layout: GridLayout | None = None, seed: int = 0, window: int = 5, max_steps: int | None = None,
              progress=None) -> Calibration:
    """Uncontrolled runs at each demand level, then one triangular MFD per region fitted to all of them."""
    if not levels or any(not s > 0 for s in levels):
        raise ConfigError(f"levels: need positive demand multiples, got {list(levels)!r}")
    if not (isinstance(window, int) and window >= 1):
        raise ConfigError(f"window: need a whole number of steps >= 1, got {window!r}")
    runs = []
    for s in levels:
        runs.append(measure_level(net, scenario, Path(directory) / f"level_{s:g}", layout, seed, s, max_steps))
        if progress:
            progress(runs[-1])
    return fit_runs(net, runs, window)


def fit_runs(net: Network, runs: list[LevelRun], window: int = 5) -> Calibration:
    ts_h = net.ts_h
    km = sum(r.region_km for r in runs)
    visits = sum(r.region_visits for r in runs)
    fits, notes = [], []
    for r in range(net.n_regions):
        rid = net.region_ids[r]
        if visits[r] < MIN_VISITS:
            notes.append(f"region {rid!r}: {visits[r]:g} vehicles drove through it; its source MFD kept")
            fits.append(RegionFit(float(net.length_km[r]), float(net.v_free[r]), float(net.q_c[r]),
                                  float(net.rho_c[r]), float(net.rho_j[r]), float(net.b_max[r]), False, False, 0))
            continue
        L = float(km[r] / visits[r])
        rho = np.concatenate([_windows(x.n[:, r], window) for x in runs]) / L
        q = np.concatenate([_windows(x.outflow[:, r], window) for x in runs]) / ts_h
        v_f, q_c, rho_c, rho_j, measured = fit_triangular(rho, q, float(net.rho_j[r] / net.rho_c[r]))
        into = [e for e, (a, b) in enumerate(net.edges) if b == r]
        crossings = sum(x.transfers[:, into].sum() for x in runs)
        flows = [np.concatenate([_windows(x.transfers[:, e], window) for x in runs]) / ts_h for e in into]
        # every region is an origin of the loading runs (`loading_network`): its entry flow too
        flows.append(np.concatenate([_windows(x.admitted[:, r], window) for x in runs]) / ts_h)
        crossings += sum(x.admitted[:, r].sum() for x in runs)
        b_measured = crossings >= MIN_CROSSINGS
        b_max = max(float(np.percentile(f, 95)) for f in flows) if b_measured else float(net.b_max[r])
        if v_f * ts_h > L:
            notes.append(f"region {rid!r}: v_f T_s = {v_f * ts_h:.3f} km exceeds L_r = {L:.3f} km")
        if not measured:
            notes.append(f"region {rid!r}: never congested; rho_J kept at the source ratio rho_J/rho_c")
        if not b_measured:
            notes.append(f"region {rid!r}: {crossings:g} vehicles crossed into it; B_max kept from the source")
        fits.append(RegionFit(L, v_f, q_c, rho_c, rho_j, b_max, measured, b_measured, int(rho.size)))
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
        head += f"# demand levels {[r.scale for r in cal.levels]}, windows of {cal.window} steps\n"
        head += "".join(f"# {n}\n" for n in cal.notes)
    path.write_text(head + yaml.safe_dump(data, sort_keys=False))
    return path


def calibration_figure(path: str | Path, cal: Calibration) -> Path:
    """Scatter of (density, flow) windows per region, coloured by demand level, with the fitted MFD."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mfd_sim.sumo.scenario import grid_shape

    net = cal.net
    rows, cols = grid_shape(net)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.2 * rows), sharex=True, sharey=True, squeeze=False)
    ts_h = net.ts_h
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(cal.levels)))
    for r, fit in enumerate(cal.fits):
        ax = axes[divmod(r, cols)]
        for x, c in zip(cal.levels, colours):
            ax.scatter(_windows(x.n[:, r], cal.window) / fit.length_km, _windows(x.outflow[:, r], cal.window) / ts_h,
                       s=5, color=c, label=f"x{x.scale:g}")
        rr = np.linspace(0, fit.rho_j, 50)
        ax.plot(rr, np.minimum(fit.v_f * rr, fit.q_c - fit.q_c / (fit.rho_j - fit.rho_c) * (rr - fit.rho_c)).clip(0),
                "k-" if fit.rho_j_measured else "k--", lw=1)
        ax.set_title(f"region {net.region_ids[r]}  L={fit.length_km:.2f} km", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("density [veh/km]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("outflow [veh/h]", fontsize=8)
    axes[0, 0].legend(fontsize=6, title="demand", title_fontsize=6)
    fig.suptitle("SUMO calibration: windows of %d steps; fitted MFD (dashed: rho_J not measured)" % cal.window,
                 fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
