"""Route guidance in SUMO: where a vehicle goes when it enters a region, and its street path there.

Mixed into `SumoPlant` (the rule: `bridge`); it draws from the command's shares
(`_cmd`, else `_default`) with the plant's `_rng`, sends an EV that draws its
station there by `_to_station` (`stations`), and routes over the streets SUMO's
router finds (remembered in `_paths`).
"""

from __future__ import annotations

import numpy as np

from mfd_sim.sumo.fleet import _Veh


class RouteGuidance:
    """A vehicle's draw among a region's neighbours, its station and its destination, and its route."""

    def _decide(self, vid: str, v: _Veh) -> None:
        net, cmd, r, d, g = self.net, self._cmd, v.region, v.trip.dest, v.group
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
        choice = self._draw(weights)
        ok = False
        if choice == len(edges):
            ok = self._to_station(vid, v)
            if not ok:
                self._tally["turned_back"] += 1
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
        if ok:
            v.decide, v.wait_edge = False, ""
        else:  # it cannot turn onto the chosen street from here: try on its next street
            v.wait_edge, v.target = v.edge, ""
            self.counts["deferred"] += 1

    def _draw(self, weights: np.ndarray) -> int:
        p = np.maximum(weights, 0.0)
        return int(self._rng.choice(len(p), p=p / p.sum()))

    def _route(self, vid: str, v: _Veh, via: list[str], target: str) -> bool:
        """Route `vid` from its street over the quickest of `via`, then on to its destination street."""
        find = self._path
        best = None
        for b in via:
            first = find(v.edge, b)
            if not first.edges:
                continue
            rest = find(b, v.trip.to_edge) if b != v.trip.to_edge else first
            if b != v.trip.to_edge and not rest.edges:
                continue
            cost = first.travelTime + (rest.travelTime if b != v.trip.to_edge else 0.0)
            if best is None or cost < best[0]:
                edges = list(first.edges) + (list(rest.edges[1:]) if b != v.trip.to_edge else [])
                best = (cost, edges)
        if best is None:
            self.counts["route_errors"] += 1
            return False
        try:
            self.ts.vehicle.setRoute(vid, best[1])
        except self.ts.TraCIException:
            self.counts["route_errors"] += 1
            return False
        v.target, v.station = target, -1
        return True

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
