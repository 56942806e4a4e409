"""The network of the fault runs and `Setup`, what every fault run is given.

`small_network_dict` is a small grid with a short demand peak that every
vehicle leaves within a run; `write_network` writes it to a file for the nodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from mfd_model.network import Network, grid_network_dict


def small_network_dict(grid: int = 3, mean_veh_per_h: float = 3300.0) -> dict:
    """A grid x grid network with the default case's regions and a 20-minute demand peak.

    Origins at the corners, destinations mid-edge (`grid_network_dict`); EVs
    charge for 4 or 8 steps (instead of 20 and 40), so a run lasts about 35
    steps of 60 s and every vehicle exits.  At the default 3300 veh/h the 3 x 3
    grid is near its capacity: the rolling-horizon coordinator clears it in 33
    steps, the plant's default command alone (no control) gridlocks it.
    """
    d = grid_network_dict(grid, grid)
    d["groups"] = [
        {"name": "no_charging", "charging_steps": 0, "share": 0.8},
        {"name": "short_charge", "charging_steps": 4, "share": 0.1},
        {"name": "long_charge", "charging_steps": 8, "share": 0.1},
    ]
    d["max_run_min"] = 180
    d["scenarios"] = {
        "peak": {"ramp_up_end_min": 5, "plateau_end_min": 15, "end_min": 20, "mean_veh_per_h": float(mean_veh_per_h)}
    }
    d["default_scenario"] = "peak"
    d["name"] = f"grid{grid}x{grid}-robustness"
    return d


def write_network(d: dict, directory: Path) -> Path:
    path = Path(directory) / f"{d['name']}.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


@dataclass
class Setup:
    net: Network
    net_path: Path
    horizon: int
    baseline: object  # ClosedLoopResult of the ROS-free closed loop
    domain_id: int | None = None  # None: each run reserves a free one
