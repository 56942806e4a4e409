"""When the world is not the model: stochastic demand, forecast error, plant-model mismatch, measurement noise.

Every source is off by default (`Uncertainty()`), and then nothing here
draws a number: a run is exactly the deterministic one.  What each source
draws (all multiplicative factors are lognormal with mean 1, so a relative
noise ``cv`` leaves the expected value where it was and never makes a count
negative: ``exp(s z - s^2 / 2)``, ``s^2 = ln(1 + cv^2)``, ``z ~ N(0, 1)``):

* ``demand_noise="poisson"``: the vehicles requesting entry during step k
  for each (origin, destination, group) are Poisson counts around the
  profile's mean; ``"lognormal"``: the profile times a factor of relative
  noise ``demand_cv``, per step and (o, d, l);
* ``forecast_bias``, ``forecast_cv``: the coordinator's forecast made at
  step k for step k + j is the profile times ``(1 + bias)`` times a factor
  whose relative noise grows with the lead, ``forecast_cv * sqrt(j + 1)``.
  The forecast is of the profile, never of the demand actually drawn;
* ``mfd_scale`` = (q_c, rho_c, rho_J) factors and ``mfd_region_cv``: the
  plant's triangular MFD of each region is the model's with those three
  scaled (the same factors everywhere), q_c also by a factor drawn once per
  run and region; ``mfd_scatter_cv``: each step, each region's MFD outflow
  is scattered around the curve by a factor of that relative noise;
* ``measurement_cv``: the state the coordinator receives has every vehicle
  count in the network, the buffers and the queues (not the chargers, whose
  stations know them) times a factor of that relative noise, a region's
  total capped at jam density and a station's queue at ``Q_bar``.

Each setting can come from the network file (a scenario's ``uncertainty:``
mapping, `Scenario.uncertainty`) or from the command line, which wins
(`Uncertainty.of_scenario`).

Seeds: every draw comes from ``numpy.random.default_rng([seed, replication,
source, step])`` (the run-long MFD draw without a step), one stream per
source.  So a draw depends only on the base seed, the replication and the
step, never on the strategy or on what the plant did: two strategies with
the same seed and replication meet the same demand, forecasts and MFDs
(paired comparisons), and a run is reproduced by its seed alone, on any
machine and by any executor.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from mfd_model.demand import demand_at
from mfd_model.network import Network, Scenario
from mfd_model.runner import Steppable
from mfd_model.state import PlantState
from mfd_model.uncertainty import Uncertainty
from mfd_sim.plant import Plant

# one random stream per source (the third entry of every seed)
DEMAND, FORECAST, MFD, SCATTER, MEASUREMENT = 1, 2, 3, 4, 5


def stream(seed: int, replication: int, source: int, *more: int) -> np.random.Generator:
    """The random stream of one source (and step) of one replication."""
    return np.random.default_rng([int(seed), int(replication), int(source), *map(int, more)])


def lognormal_factor(rng: np.random.Generator, cv: float, shape) -> np.ndarray:
    """Factors of mean 1 and relative standard deviation `cv` (exactly 1 where cv is 0)."""
    cv = np.broadcast_to(np.asarray(cv, dtype=float), shape)
    s2 = np.log1p(cv**2)
    return np.exp(np.sqrt(s2) * rng.standard_normal(shape) - s2 / 2)


def plant_network(net: Network, unc: Uncertainty, seed: int = 0, replication: int = 0) -> Network:
    """The network the plant runs on: the model's, with its MFDs scaled and drawn as `unc` says."""
    if unc.mfd_scale == (1.0, 1.0, 1.0) and unc.mfd_region_cv == 0:
        return net
    sq, sc, sj = unc.mfd_scale
    q_c = net.q_c * sq
    if unc.mfd_region_cv > 0:
        q_c = q_c * lognormal_factor(stream(seed, replication, MFD), unc.mfd_region_cv, q_c.shape)
    rho_c, rho_j = net.rho_c * sc, net.rho_j * sj
    if not (rho_c < rho_j).all():
        raise ValueError(f"mfd_scale: rho_c x {sc:g} must stay below rho_J x {sj:g} in every region")
    return dataclasses.replace(net, q_c=q_c, rho_c=rho_c, rho_j=rho_j)


def drawn_demand(net: Network, scenario: Scenario, k: int, unc: Uncertainty, seed: int, replication: int):
    """(O, D, G) vehicles requesting entry during step k: the profile's, or drawn around it."""
    mean = demand_at(net, scenario, k)
    if unc.demand_noise == "none":
        return mean
    rng = stream(seed, replication, DEMAND, k)
    if unc.demand_noise == "poisson":
        return rng.poisson(mean).astype(float)
    return mean * lognormal_factor(rng, unc.demand_cv, mean.shape)


class UncertainPlant(Plant):
    """The plant of one replication: drawn demand, its own MFDs (`plant_network`), outflow scattered per step.

    `net` is the coordinator's model; the plant runs on `plant_network(net,
    ...)`.  With `Uncertainty()` it is exactly `Plant(net, scenario)`.
    """

    def __init__(self, net: Network, scenario: Scenario, unc: Uncertainty, seed: int = 0, replication: int = 0):
        super().__init__(plant_network(net, unc, seed, replication), scenario)
        self.unc, self.seed, self.replication = unc, seed, replication

    def demand(self, k: int) -> np.ndarray:
        return drawn_demand(self.net, self.scenario, k, self.unc, self.seed, self.replication)

    def outflow(self, n: np.ndarray) -> np.ndarray:
        out = super().outflow(n)
        if self.unc.mfd_scatter_cv == 0:
            return out
        f = lognormal_factor(stream(self.seed, self.replication, SCATTER, self.state.step), self.unc.mfd_scatter_cv,
                             n.shape[0])
        return np.minimum(out * f[:, None, None], n)  # a region never sends more vehicles than it holds


def _cap(layers: np.ndarray, bound: np.ndarray) -> None:
    """Scale each region's (R, D, G) layers down, in place, so that their total is at most `bound` (R,)."""
    total = layers.sum(axis=(1, 2))
    over = total > bound
    layers[over] *= (bound[over] / total[over])[:, None, None]


class Observation:
    """What the coordinator sees of a replication: the forecast with its error, the state with its noise.

    A callable ``(state, forecast) -> (state, forecast)``, the `observe` hook
    of `mfd_coordinator.coordinator.controller`.
    """

    def __init__(self, net: Network, unc: Uncertainty, seed: int = 0, replication: int = 0):
        self.net, self.unc, self.seed, self.replication = net, unc, seed, replication

    def forecast(self, k: int, forecast: np.ndarray) -> np.ndarray:
        u = self.unc
        if u.forecast_bias == 0 and u.forecast_cv == 0:
            return forecast
        lead = np.arange(forecast.shape[0], dtype=float)
        cv = (u.forecast_cv * np.sqrt(lead + 1.0)).reshape((-1,) + (1,) * (forecast.ndim - 1))
        return forecast * (1.0 + u.forecast_bias) * lognormal_factor(stream(self.seed, self.replication, FORECAST, k),
                                                                       cv, forecast.shape)

    def state(self, state: PlantState) -> PlantState:
        cv = self.unc.measurement_cv
        if cv == 0:
            return state
        rng = stream(self.seed, self.replication, MEASUREMENT, state.step)
        seen = state.copy()
        for name in ("n", "buffer", "queue"):
            a = getattr(seen, name)
            a *= lognormal_factor(rng, cv, a.shape)
        # no estimate puts a region beyond jam density or a station's queue beyond Q_bar (the
        # coordinator's LP cannot start from a state the physics excludes): scale such layers down to it
        _cap(seen.n, self.net.rho_j * self.net.length_km)
        _cap(seen.queue, self.net.queue)
        return seen

    def __call__(self, state: PlantState, forecast: np.ndarray) -> tuple[PlantState, np.ndarray]:
        return self.state(state), self.forecast(state.step, forecast)


@dataclass(frozen=True)
class World:
    """What a run's coordinator acts on and what it sees of it.

    `plant` steps the network; `observe` ``(state, forecast) -> (state,
    forecast)`` is what the coordinator receives (None: the truth).
    `uncertainty` is the sources in force; `ignored` names the plant-side
    sources a given plant does not take (SUMO is the world itself).
    """

    plant: Steppable
    observe: Observation | None
    uncertainty: Uncertainty
    ignored: tuple[str, ...] = ()


def make_world(net: Network, scenario: Scenario, uncertainty: Uncertainty | None = None, seed: int = 0,
               replication: int = 0, plant: Steppable | None = None) -> World:
    """The world of one run: the plant and the coordinator's view of it, drawn from `seed` and `replication`.

    `uncertainty` None: the scenario's own sources (its network file's
    ``uncertainty:``).  `plant` given (a SUMO plant): it is the world, and
    only the observation's sources apply to it.  Every command that runs a
    plant (mfd-experiment, mfd-sumo, the simulator node) builds it here, so
    the same seed and replication give the same draws everywhere.
    """
    unc = Uncertainty.of_scenario(scenario) if uncertainty is None else uncertainty
    if unc.active and seed < 0:
        raise ValueError(f"seed: must be >= 0 with uncertainty (it seeds the draws), got {seed}")
    if isinstance(replication, bool) or not isinstance(replication, int) or replication < 0:
        raise ValueError(f"replication: must be a whole number >= 0, got {replication!r}")
    ignored: tuple[str, ...] = ()
    if plant is None:
        plant = UncertainPlant(net, scenario, unc, seed, replication) if unc.changes_plant else Plant(net, scenario)
    else:
        ignored = unc.plant_sources()
    observe = Observation(net, unc, seed, replication) if unc.changes_observation else None
    return World(plant, observe, unc, ignored)
