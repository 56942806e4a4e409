"""Plant state and demand forecast -> values of the LP's parameters."""

from __future__ import annotations

import numpy as np

from mfd_coordinator.lp.index_map import IndexMap
from mfd_coordinator.lp.problem import LPParameters
from mfd_coordinator.lp.terminal import shortest_charge
from mfd_model.laws import sending_flow
from mfd_model.network import Network
from mfd_model.state import PlantState


def lp_parameters(net: Network, lay: IndexMap, state: PlantState, forecast: np.ndarray, horizon: int) -> LPParameters:
    """`forecast` is the demand (H', O, D, G) for steps k, k+1, ...; padded with 0 to H."""
    forecast = np.asarray(forecast, dtype=float)
    H = horizon
    demand = np.zeros((H, lay.O * lay.D * lay.G))
    m = min(H, forecast.shape[0])
    demand[:m] = forecast[:m].reshape(m, -1)
    n_rdl = state.n.reshape(-1)
    rel = state.release.reshape(lay.M, -1)[lay.ev_layers]  # (V, S)
    release = np.zeros((H, len(lay.ev_layers)))
    s = min(H, rel.shape[1])
    release[:s] = rel[:, :s].T
    # after step H + s, EVs in release slots beyond H + s are still charging (slot j: released in step j)
    S = shortest_charge(net)
    slots = state.release.sum(axis=(1, 2))  # (R, slots)
    on_charger_after = np.array([slots[:, H + j + 1:].sum(axis=1) for j in range(S)]).reshape(S, net.n_regions)
    return LPParameters(
        n0=n_rdl,
        buffer0=state.buffer.reshape(-1),
        queue0=state.queue.reshape(-1)[lay.ev_layers],
        chargers0=state.release.sum(axis=(1, 2, 3)),
        demand=demand,
        release=release,
        unfulfilled0=max(0.0, state.ev_requested - state.connected),
        send0=sending_flow(net, state.n).reshape(-1),
        on_charger_after=on_charger_after,
    )
