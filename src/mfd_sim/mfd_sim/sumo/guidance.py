"""Route guidance in SUMO: where a vehicle goes when it enters a region, and its street path there.

Mixed into `SumoPlant` (the rule: `bridge`); it draws from the command's shares
(`_cmd`, else `_default`) with the plant's `_rng`, sends an EV that draws its
station there by `_to_station` (`stations`), and routes over the streets SUMO's
router finds (remembered in `_paths` and `_ways`).
"""

from __future__ import annotations

import numpy as np

from mfd_sim.sumo.fleet import _Veh


class RouteGuidance:
    """A vehicle's draw among a region's neighbours, its station and its destination, and its route."""

    def _decide(self, vid: str, v: _Veh) -> None:
        net, r = self.net, v.region
        edges = self._edges_from[r]
        v.sent_over = -1
        weights, cdf = self._shares(r, v.trip.dest, v.group)
        choice = self._pick(cdf)
        ok = False
        if choice == len(edges):
            ok = self._to_station(vid, v)
            if not ok:
                self._tally["turned_back"] += 1
                weights = weights.copy()
                weights[len(edges)] = 0.0
                if weights.sum() <= 1e-12:  # nowhere planned: any neighbour, then try again there
                    weights[: len(edges)] = 1.0
                choice = self._draw(weights)
        if not ok:
            if choice == len(edges) + 1:
                ok = self._route(vid, v, [v.trip.to_edge], "exit")
            else:
                j = int(net.edges[edges[choice], 1])
                ok = self._route(vid, v, self.scn.boundary_edges[(r, j)], "edge")
                v.goal = j
                v.sent_over = int(edges[choice]) if ok else -1
        if ok:
            v.decide, v.wait_edge = False, ""
        else:  # it cannot turn onto the chosen street from here: try on its next street
            v.wait_edge, v.target, v.sent_over = v.edge, "", -1
            self.counts["deferred"] += 1

    def _shares(self, r: int, d: int, g: int) -> tuple[np.ndarray, np.ndarray]:
        """The weights of a draw in region r for destination d and group g under this step's command, and their
        cumulative distribution (worked out once a step: `_shares_of`, emptied by `step`)."""
        got = self._shares_of.get((r, d, g))
        if got is None:
            net, cmd = self.net, self._cmd
            edges = self._edges_from[r]
            w_edge = cmd.route[edges, d, g]
            w_charge = cmd.charge[r, d, g] if g else 0.0
            w_exit = cmd.exit[d] if (g == 0 and r == net.destinations[d]) else 0.0
            if w_edge.sum() + w_charge + w_exit <= 1e-12:  # a fully metered layer: its default shares
                dflt = self._default
                w_edge = dflt.route[edges, d, g]
                w_charge = dflt.charge[r, d, g] if g else 0.0
                w_exit = dflt.exit[d] if (g == 0 and r == net.destinations[d]) else 0.0
            weights = np.concatenate([w_edge, [w_charge, w_exit]])
            got = self._shares_of[r, d, g] = (weights, self._cdf(weights))
        return got

    def _draw(self, weights: np.ndarray) -> int:
        return self._pick(self._cdf(weights))

    @staticmethod
    def _cdf(weights: np.ndarray) -> np.ndarray:
        p = np.maximum(weights, 0.0)
        cdf = np.cumsum(p / p.sum())
        return cdf / cdf[-1]

    def _pick(self, cdf: np.ndarray) -> int:
        # what `Generator.choice(len(p), p=p)` does with one uniform draw, without its checks of p
        return int(cdf.searchsorted(self._rng.random(), side="right"))

    def _route(self, vid: str, v: _Veh, via: list[str], target: str) -> bool:
        """Route `vid` from its street over the quickest of `via`, then on to its destination street."""
        key = (v.edge, tuple(via), v.trip.to_edge)
        way = self._ways.get(key, False)
        if way is False:
            way = self._ways[key] = self._way(*key)
        if way is None:
            self.counts["route_errors"] += 1
            return False
        try:
            self.ts.vehicle.setRoute(vid, way)
        except self.ts.TraCIException:
            self.counts["route_errors"] += 1
            return False
        v.target, v.station = target, -1
        return True

    def _way(self, a: str, via: tuple[str, ...], to: str) -> list[str] | None:
        """The quickest street path from `a` over one of `via` to `to`, None if there is none (remembered in
        `_ways`: the paths never change)."""
        find = self._path
        best = None
        for b in via:
            first = find(a, b)
            if not first.edges:
                continue
            rest = find(b, to) if b != to else first
            if b != to and not rest.edges:
                continue
            cost = first.travelTime + (rest.travelTime if b != to else 0.0)
            if best is None or cost < best[0]:
                best = (cost, list(first.edges) + (list(rest.edges[1:]) if b != to else []))
        return None if best is None else best[1]

    def _path(self, a: str, b: str):
        """SUMO's fastest street path from `a` to `b`, remembered.

        Without SUMO's rerouting device its router weighs streets by their free-flow
        travel time, so a path never changes during a run: one search per pair of streets.
        """
        key = (a, b)
        got = self._paths.get(key)
        if got is None:
            got = self._paths[key] = self.ts.simulation.findRoute(a, b)
        return got
