"""The network dimensions a message is checked against.

Messages carry plain nested lists; whether a list of 16 x 4 x 3 numbers is a
valid state depends on the network both sides loaded.  The caller builds a
`Dims` from its network (`Dims.from_network`, duck-typed so this package never
imports mfd_sim, which depends on it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _region_id(value, where: str):
    # YAML region ids are ints or strings; numpy ints appear when callers index arrays.
    if isinstance(value, np.integer):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise ValueError(f"{where}: region id {value!r} must be an int or a string")
    return value


@dataclass(frozen=True)
class Dims:
    """Sizes and ids of one network, in the index order of the message arrays.

    ``R``, ``O``, ``D`` and ``E`` follow from the id tuples; ``G`` (vehicle
    groups, group 0 without charging demand) and ``S`` (release slots of the
    charger schedule, at least tau_max) are given.  ``network`` (the network's
    name), when set, must match the ``network`` field of every message.
    """

    region_ids: tuple
    origin_ids: tuple
    destination_ids: tuple
    edges: tuple  # directed (from_id, to_id) pairs, in the order of Network.edges
    G: int
    S: int
    network: str | None = None

    def __post_init__(self):
        regions = tuple(_region_id(r, "region_ids") for r in self.region_ids)
        if len(set(regions)) != len(regions):
            raise ValueError("region_ids: duplicate region id")
        known = set(regions)

        def members(name: str, ids) -> tuple:
            out = tuple(_region_id(r, name) for r in ids)
            unknown = [r for r in out if r not in known]
            if unknown:
                raise ValueError(f"{name}: unknown region id {unknown[0]!r}")
            return out

        edges = tuple(members("edges", pair) for pair in self.edges)
        if any(len(pair) != 2 for pair in edges):
            raise ValueError("edges: every edge is a (from_id, to_id) pair")
        for name in ("G", "S"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: must be a positive integer, got {value!r}")
        # Frozen dataclass: normalised values can only be stored this way.
        object.__setattr__(self, "region_ids", regions)
        object.__setattr__(self, "origin_ids", members("origin_ids", self.origin_ids))
        object.__setattr__(self, "destination_ids", members("destination_ids", self.destination_ids))
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "G", int(self.G))
        object.__setattr__(self, "S", int(self.S))

    @property
    def R(self) -> int:
        return len(self.region_ids)

    @property
    def O(self) -> int:  # noqa: E743 - the model's name for the origin count
        return len(self.origin_ids)

    @property
    def D(self) -> int:
        return len(self.destination_ids)

    @property
    def E(self) -> int:
        return len(self.edges)

    @classmethod
    def from_network(cls, net, S: int | None = None) -> "Dims":
        """Dims of an `mfd_model.network.Network` (any object with the same attributes).

        ``S`` defaults to the plant's release slots, max(1, tau_max); pass the
        state's ``release.shape[-1]`` if the plant was started with more.
        """
        ids = tuple(net.region_ids)
        return cls(
            region_ids=ids,
            origin_ids=tuple(ids[i] for i in net.origins),
            destination_ids=tuple(ids[i] for i in net.destinations),
            edges=tuple((ids[a], ids[b]) for a, b in net.edges),
            G=len(net.group_names),
            S=S if S is not None else max(1, int(np.max(net.charging_steps))),
            network=net.name,
        )
