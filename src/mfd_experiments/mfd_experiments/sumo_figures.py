"""`mfd-sumo`'s figures: travel times of SUMO's vehicles, and SUMO's regions against the MFD plant."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mfd_experiments.figures import save_figure, strategy_colour
from mfd_model.network import Network
from mfd_sim.sumo.scenario import grid_shape


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def travel_times_figure(path: Path, scenario: str, runs: dict[str, dict]) -> Path:
    """Per strategy: the distribution of time in the network and of total time (request to exit), minutes."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    top = 1.0
    for i, (strategy, traj) in enumerate(runs.items()):
        done = traj["veh_exited_s"] >= 0
        travel = (traj["veh_exited_s"][done] - traj["veh_entered_s"][done] - traj["veh_charge_s"][done]) / 60.0
        total = (traj["veh_exited_s"][done] - traj["veh_request_s"][done] - traj["veh_charge_s"][done]) / 60.0
        if done.any():
            top = max(top, float(np.percentile(total, 99.5)))
        label = f"{strategy} ({done.sum()} / {done.size} exited)"
        for ax, x in zip(axes, (travel, total)):
            ax.hist(x, bins=np.linspace(0, top, 60), histtype="step", color=strategy_colour(strategy, i), label=label,
                    density=True)
    axes[0].set_title(f"SUMO, {scenario}: time driving (entry to exit, charging excluded)", fontsize=9)
    axes[1].set_title("total time (request to exit: buffer, queue and driving; charging excluded)", fontsize=9)
    for ax in axes:
        ax.set_xlabel("minutes")
        ax.set_xlim(0, top)
    axes[0].set_ylabel("share of vehicles per minute")
    axes[1].legend(fontsize=7)
    return save_figure(fig, path)


def accumulation_figure(path: Path, net: Network, scenario: str, sumo: dict[str, dict], mfd: dict[str, dict]) -> Path:
    """Vehicles in each region over time: SUMO (solid) against the MFD plant (dashed), per strategy."""
    plt = _plt()
    rows, cols = grid_shape(net)
    fig, axes = plt.subplots(rows, cols, figsize=(2.8 * cols, 2.0 * rows), sharex=True, sharey=True, squeeze=False)
    for i, (strategy, traj) in enumerate(sumo.items()):
        c = strategy_colour(strategy, i)
        for r in range(net.n_regions):
            ax = axes[divmod(r, cols)]
            ax.plot(traj["time_min"], traj["density"][:, r] * net.length_km[r], color=c, lw=1,
                    label=f"{strategy} SUMO" if r == 0 else None)
            if strategy in mfd:
                m = mfd[strategy]
                ax.plot(m["time_min"], m["density"][:, r] * net.length_km[r], color=c, lw=1, ls="--",
                        label=f"{strategy} MFD plant" if r == 0 else None)
    for r in range(net.n_regions):
        axes[divmod(r, cols)].set_title(f"region {net.region_ids[r]}", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("minutes")
    for ax in axes[:, 0]:
        ax.set_ylabel("vehicles")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(f"{scenario}: vehicles driving in each region, SUMO (solid) and the MFD plant (dashed)", fontsize=9)
    return save_figure(fig, path)
