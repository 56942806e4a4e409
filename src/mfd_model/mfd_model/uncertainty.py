"""The settings of the sources of uncertainty of a run: which are on and how strong.

They are part of a scenario's description (a network file's `uncertainty:`
mapping) and of a run's configuration; `mfd_sim.world` draws what they say.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from mfd_model.network import Scenario


DEMAND_NOISES = ("none", "poisson", "lognormal")


@dataclass(frozen=True)
class Uncertainty:
    demand_noise: str = "none"
    demand_cv: float = 0.0
    forecast_bias: float = 0.0
    forecast_cv: float = 0.0
    mfd_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # q_c, rho_c, rho_J
    mfd_region_cv: float = 0.0
    mfd_scatter_cv: float = 0.0
    measurement_cv: float = 0.0

    def __post_init__(self):
        for name in ("demand_cv", "forecast_bias", "forecast_cv", "mfd_region_cv", "mfd_scatter_cv", "measurement_cv"):
            if not _is_number(getattr(self, name)):
                raise ValueError(f"{name}: must be a number, got {getattr(self, name)!r}")
        if not isinstance(self.mfd_scale, (tuple, list)) or not all(map(_is_number, self.mfd_scale)):
            raise ValueError(f"mfd_scale: three factors > 0 (q_c, rho_c, rho_J), got {self.mfd_scale!r}")
        if self.demand_noise not in DEMAND_NOISES:
            raise ValueError(f"demand_noise: {self.demand_noise!r} (one of {', '.join(DEMAND_NOISES)})")
        if self.demand_noise != "lognormal" and self.demand_cv != 0:
            raise ValueError("demand_cv: only with demand_noise 'lognormal'")
        for name in ("demand_cv", "forecast_cv", "mfd_region_cv", "mfd_scatter_cv", "measurement_cv"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        if not (np.isfinite(self.forecast_bias) and self.forecast_bias > -1):
            raise ValueError(f"forecast_bias: must be > -1 (a relative bias), got {self.forecast_bias!r}")
        scale = tuple(self.mfd_scale)
        if len(scale) != 3 or not all(np.isfinite(s) and s > 0 for s in scale):
            raise ValueError(f"mfd_scale: three factors > 0 (q_c, rho_c, rho_J), got {self.mfd_scale!r}")
        object.__setattr__(self, "mfd_scale", tuple(float(s) for s in scale))

    @property
    def changes_plant(self) -> bool:
        return bool(self.plant_sources())

    def plant_sources(self) -> tuple[str, ...]:
        """The settings in force that change the plant (a world that is not the MFD plant ignores them)."""
        off = Uncertainty()
        return tuple(name for name in ("demand_noise", "demand_cv", "mfd_scale", "mfd_region_cv", "mfd_scatter_cv")
                     if getattr(self, name) != getattr(off, name))

    def observation_only(self) -> "Uncertainty":
        """The sources of what the coordinator sees (forecast, measured state), the plant's switched off."""
        return dataclasses.replace(self, **{name: getattr(Uncertainty(), name) for name in self.plant_sources()})

    @property
    def changes_observation(self) -> bool:
        return self.forecast_bias != 0 or self.forecast_cv > 0 or self.measurement_cv > 0

    @property
    def active(self) -> bool:
        return self.changes_plant or self.changes_observation

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "mfd_scale": list(self.mfd_scale)}

    @classmethod
    def of_scenario(cls, scenario: Scenario, **overrides) -> "Uncertainty":
        """The sources the network file sets for `scenario`, with `overrides` (a command line's) on top."""
        return cls(**{**scenario.uncertainty, **overrides})


SETTINGS = tuple(f.name for f in dataclasses.fields(Uncertainty))  # every source's setting, by name


def _is_number(value) -> bool:
    # a network file's value arrives as YAML made it: a string or a bool is no number here
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
