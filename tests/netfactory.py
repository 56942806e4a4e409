"""Small network descriptions for tests (plain dicts for `network_from_dict`).

Region parameters default to the paper's (docs/model.md §7); tests override
what their hand computation needs.
"""

from __future__ import annotations

import copy

import numpy as np

PAPER_REGION = {
    "length_km": 1.0,
    "rho_c": 30.0,
    "rho_j": 130.0,
    "q_c": 1800.0,
    "b_max": 2000.0,
    "alpha": 0.25,
    "chargers": 50.0,
    "queue": 10.0,
}

ONE_SCENARIO = {
    "s": {
        "ramp_up_end_min": 30,
        "plateau_end_min": 90,
        "end_min": 120,
        "mean_veh_per_h": 3000,
    }
}


def net_dict(
    ids,
    adjacency,
    origins,
    destinations,
    groups=None,
    region=None,
    regions=None,
    sampling_time_s=36.0,
    scenarios=None,
    **extra,
):
    """A network dict; `region` overrides the defaults, `regions` maps id -> per-region overrides.

    The default T_s = 36 s makes T_s = 0.01 h, so a flow of X veh/h moves X/100 vehicles a step.
    """
    regions = regions or {}
    d = {
        "name": "test",
        "sampling_time_s": sampling_time_s,
        "max_run_min": 360,
        "region_defaults": {**PAPER_REGION, **(region or {})},
        "regions": [{"id": i, **regions.get(i, {})} for i in ids],
        "adjacency": [list(e) for e in adjacency],
        "origins": list(origins),
        "destinations": list(destinations),
        "groups": groups
        if groups is not None
        else [
            {"name": "g0", "charging_steps": 0, "share": 0.8},
            {"name": "ev", "charging_steps": 3, "share": 0.2},
        ],
        "scenarios": copy.deepcopy(scenarios if scenarios is not None else ONE_SCENARIO),
    }
    d.update(extra)
    return d


def line_dict(n=2, **kw):
    """Regions 1..n on a line; origin 1, destination n (unless given)."""
    ids = list(range(1, n + 1))
    kw.setdefault("origins", [1])
    kw.setdefault("destinations", [n])
    return net_dict(ids, [(i, i + 1) for i in ids[:-1]], **kw)


def single_dict(**kw):
    """One region (id 1), origin and destination at once, no boundaries."""
    return net_dict([1], [], [1], [1], **kw)


def zeros_demand(net):
    return np.zeros((len(net.origins), len(net.destinations), net.n_groups))
