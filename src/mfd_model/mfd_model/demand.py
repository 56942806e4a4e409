"""The scenarios' demand profile: rates over time and vehicles per step (docs/model.md section 7).
"""

from __future__ import annotations

import numpy as np

from mfd_model.network import Network, Scenario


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
