"""Each region's congested capacity as the plant shows it, learned online from the measured outflows.

The LP plans with the network file's MFDs, fitted once. Where the plant cannot
send what the fit promises (a microscopic plant past critical density: spill-back,
blocked turns), every plan assumes vehicles leave faster than they do. A region
whose command sent all its sending flow, past critical density, and that let out
less than the command asked for, shows the shortfall: the LP's congested branch
is lowered by a running estimate of it (`capacity_drop`, vehicles per step) in
every stage after the first, in the spirit of the online adaptation of perimeter
control from measured flows (Kouvelas, Saeedmanesh & Geroliminis 2017;
docs/model.md §8.10). The first stage keeps the model's sending flow, so a command
keeps asking for what the model allows and the next measurement can show that the
region sends more than estimated: the estimate can fall as well as rise. Below
critical density the estimate fades at the same rate, as nothing there measures
the congested branch.
"""

from __future__ import annotations

import numpy as np

from mfd_model.laws import commanded_flows, mfd_outflow, sending_flow
from mfd_model.network import Network

# a command that sends at least this share of a region's sending flow holds nothing back there:
# the region's outflow is then what the plant can send, not what the command chose
SENT_ALL = 0.99
# shortfalls below this many vehicles per step are a plant's rounding, not a capacity
SHORTFALL_TOLERANCE = 1e-6


def capacity_drop_update(net: Network, drop: np.ndarray, n_rdl: np.ndarray, cmd, measured: np.ndarray,
                         gain: float) -> np.ndarray:
    """(R,) the estimate `drop` after one step: the command `cmd` applied at the state `n_rdl` (R, D, G),
    and `measured` (R,) the vehicles that then left each region.

    Where the region was past critical density and the command sent all of its sending flow,
    the estimate moves by `gain` toward the shortfall (what the command asked for minus what
    left, at least 0); below critical density it fades by `gain`; elsewhere (a region the
    command meters) it stays. It never exceeds the region's top outflow.
    """
    drop = np.asarray(drop, dtype=float)
    send = sending_flow(net, n_rdl)
    _, asked = commanded_flows(net, send, cmd)
    sendable = send.sum(axis=(1, 2))
    congested = n_rdl.sum(axis=(1, 2)) / net.length_km > net.rho_c
    seen = congested & (sendable > 0) & (asked >= SENT_ALL * sendable)
    shortfall = np.maximum(asked - np.asarray(measured, dtype=float), 0.0)
    shortfall = np.where(shortfall < SHORTFALL_TOLERANCE, 0.0, shortfall)
    new = np.where(seen, drop + gain * (shortfall - drop), np.where(congested, drop, (1.0 - gain) * drop))
    return np.clip(new, 0.0, mfd_outflow(net, net.rho_c) * net.ts_h)


def checked_gain(gain) -> float:
    """`gain` as a float in [0, 1], or ValueError naming the setting."""
    if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not 0.0 <= gain <= 1.0:
        raise ValueError(f"capacity_gain: must be a number in [0, 1] (0: off), got {gain!r}")
    return float(gain)
