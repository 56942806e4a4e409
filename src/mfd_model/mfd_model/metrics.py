"""Run metrics (docs/model.md §6), computed from the per-step records.

Averages are per vehicle that requested entry: travel = time in the network,
waiting = time in a pre-entry buffer plus time in a charging queue, total =
travel + waiting; time on a charger is reported apart.  Every step contributes
the vehicles present after it times T_s (a left Riemann sum of the state,
consistent with the objective J = T_s * sum_k (S^a(k) - S^b(k))).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from mfd_model.network import Network
from mfd_model.state import StepRecord


@dataclass
class RunMetrics:
    steps: int
    vehicles_requested: float
    vehicles_exited: float
    avg_travel_min: float
    avg_waiting_min: float
    avg_buffer_min: float
    avg_queue_min: float
    avg_total_min: float
    avg_charging_min: float
    total_time_spent_veh_h: float
    max_buffer_veh: float
    max_queue_veh: float
    max_density_veh_km: float
    conservation_max_rel_error: float
    # the longest run of consecutive steps in which a station held queued EVs beside
    # free chargers of its own (`longest_wait_beside_free_chargers`)
    max_wait_beside_free_chargers_steps: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


def summarise(net: Network, records: list[StepRecord]) -> RunMetrics:
    ts_h = net.ts_h
    requested = float(sum(r.demand for r in records))
    exited = float(sum(r.exited for r in records))
    per_veh_min = 60.0 * ts_h / requested if requested > 0 else 0.0
    network = sum(r.in_network for r in records)
    buffers = sum(r.in_buffers for r in records)
    queues = sum(r.in_queues for r in records)
    chargers = sum(r.on_chargers for r in records)
    return RunMetrics(
        steps=len(records),
        vehicles_requested=requested,
        vehicles_exited=exited,
        avg_travel_min=network * per_veh_min,
        avg_waiting_min=(buffers + queues) * per_veh_min,
        avg_buffer_min=buffers * per_veh_min,
        avg_queue_min=queues * per_veh_min,
        avg_total_min=(network + buffers + queues) * per_veh_min,
        avg_charging_min=chargers * per_veh_min,
        total_time_spent_veh_h=(network + buffers + queues + chargers) * ts_h,
        max_buffer_veh=max((r.in_buffers for r in records), default=0.0),
        max_queue_veh=max((r.in_queues for r in records), default=0.0),
        max_density_veh_km=max((float(r.density.max()) for r in records), default=0.0),
        conservation_max_rel_error=max((r.conservation_rel_error for r in records), default=0.0),
        max_wait_beside_free_chargers_steps=longest_wait_beside_free_chargers(
            [r.queue for r in records], [r.charging for r in records], net.chargers),
    )


# less than this many EVs queued, or chargers free, is rounding, not waiting
IDLE_EPS = 1e-6


def stations_idle(queue, charging, chargers) -> np.ndarray:
    """Which stations hold queued EVs beside a free charger of their own: (..., R) bool.

    `queue`, `charging`: (..., R) EVs queued and on chargers; `chargers`: (R,).
    """
    free = np.asarray(chargers, dtype=float) - np.asarray(charging, dtype=float)
    return np.minimum(np.asarray(queue, dtype=float), free) > IDLE_EPS


def longest_wait_beside_free_chargers(queue, charging, chargers) -> int:
    """The longest run of consecutive steps in which some station held queued EVs and had a charger free.

    `queue`, `charging`: (steps, R) EVs queued and on chargers after each step;
    `chargers`: (R,) each station's chargers.  A queued EV can use only its own
    region's chargers, so each station is judged alone.  A well-posed coordinator
    keeps this near 0: the plant connects only as commanded, so a long run means
    the plan keeps postponing a connection it could make now (the coordinator
    bounds it by its `station_hold_limit`).
    """
    q = np.asarray(queue, dtype=float)
    if q.size == 0:
        return 0
    idle = stations_idle(q, charging, chargers)
    longest = 0
    run = np.zeros(idle.shape[1], dtype=int)
    for row in idle:
        run = np.where(row, run + 1, 0)
        longest = max(longest, int(run.max()))
    return longest


TRAJECTORY_TOTALS = ("in_network", "in_buffers", "in_queues", "on_chargers", "demand", "admitted", "exited",
                     "conservation_rel_error", "metered")
TRAJECTORY_REGIONAL = ("density", "queue", "charging")


def trajectory_arrays(net: Network, records: list[StepRecord]) -> dict[str, np.ndarray]:
    """Per-step series (for figures and saved trajectories): (steps,) totals, (steps, R) per region.

    `step` is the step index k, `time_min` the time at the step's end; `chargers`
    (R,) each station's chargers, for what is judged against them.
    """
    steps = np.array([r.step for r in records], dtype=int)
    out = {"step": steps, "time_min": (steps + 1.0) * net.sampling_time_s / 60.0,
           "chargers": np.asarray(net.chargers, dtype=float)}
    for k in TRAJECTORY_REGIONAL:
        out[k] = np.array([getattr(r, k) for r in records], dtype=float).reshape(len(records), net.n_regions)
    for k in TRAJECTORY_TOTALS:
        out[k] = np.array([getattr(r, k) for r in records], dtype=float)
    return out
