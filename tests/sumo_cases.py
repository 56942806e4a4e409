"""The small SUMO case of the tests: 2 x 2 regions of 2 x 2 intersections, a short demand.

Origins 1 and 4, destinations 2 and 3 (regions row by row: 1 2 / 3 4).  Charging takes
2 and 3 steps so that EVs charge and leave within a short run.
"""

from __future__ import annotations

from mfd_model.network import grid_network_dict, network_from_dict

SHORT = {"ramp_up_end_min": 2, "plateau_end_min": 6, "end_min": 8, "mean_veh_per_h": 600, "od_split": "uniform"}
# The small case's congested demand: on one lane per direction (`CONGESTED_LAYOUT`) the streets leave free flow
# (total time 1.6 x the short demand's, measured) and clear again after the peak
CONGESTED = {**SHORT, "mean_veh_per_h": 3000}


def small_net(chargers: float = 50, queue: float = 10, shares=(0.6, 0.2, 0.2), **scenario):
    return network_from_dict(small_net_dict(chargers, queue, shares, **scenario))


def small_net_dict(chargers: float = 50, queue: float = 10, shares=(0.6, 0.2, 0.2), **scenario) -> dict:
    d = grid_network_dict(2, 2, origins=[1, 4], destinations=[2, 3])
    d["region_defaults"] = {**d["region_defaults"], "chargers": chargers, "queue": queue}
    d["groups"] = [
        {"name": "no_charging", "charging_steps": 0, "share": shares[0]},
        {"name": "ev_2", "charging_steps": 2, "share": shares[1]},
        {"name": "ev_3", "charging_steps": 3, "share": shares[2]},
    ]
    d["scenarios"] = {"short": {**SHORT, **scenario}}
    d["default_scenario"] = "short"
    d["max_run_min"] = 60
    return d
