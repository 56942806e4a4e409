"""Perimeter metering by signal timing: the greens of the boundary streets where they end.

`SumoPlant(..., metering="signals")` meters with this instead of the gates (`metering`).
Every intersection runs SUMO's fixed-time programme, and a boundary street (r -> j)
ends at a junction whose signals decide when its vehicles enter j.  Each step of `T_s`
seconds `SignalTiming.apply` takes the step's budget per directed region edge (the
gates' budget, `PerimeterMetering._budgets`) and turns it into green time:

* an edge's budget is shared among its boundary streets in proportion to the vehicles
  on each (plus one, so that an empty street keeps a share) at the step's start, and a
  street's share becomes whole seconds of green at the saturation flow of its lanes:
  `green = clip(share / (SATURATION_VEH_H_LANE / 3600 * lanes) + START_UP_LOST_S,
  MIN_GREEN_S, the default programme's green for the street during the step)`;
* every junction where a metered street ends runs, for the step, a fixed-time programme
  (`METERED_PROGRAM`, one phase per run of equal signal states) that is its default
  programme second by second, except that the metered street's movements, once their
  green of the step is used, show yellow for the programme's yellow time and then red
  until the default's own green ends.  Every other movement, and the cycle, stay the
  default's: the crossing streets lose nothing, and the junction stays in step with its
  neighbours.  The green is given front first, in the default's green seconds of the
  step (one or two green intervals where the default's cycle is longer than a step);
* a junction with nothing metered runs its default programme, at the phase it would be
  in had it never been changed.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

# The saturation flow a green is computed with: what SUMO's default car discharges from a
# standing queue straight through a junction of these grids (measured: docs/sumo.md,
# "Metering by signal timing").  Turning movements discharge slower, so a green computed
# with it passes at most the budget.
SATURATION_VEH_H_LANE = 1800.0
# What a green loses to the queue's start-up, net of the vehicles that still pass on its
# yellow (measured there too): without it a short green passes less than its budget.
START_UP_LOST_S = 1
# The least green a metered street gets in a step, budget 0 included: a street held on red
# throughout would have its queue wait for SUMO's teleport (its vehicles jumped over the
# boundary), and a signal that never turns green is not one drivers obey.
MIN_GREEN_S = 5
YELLOW_S = 3  # for a programme that has no yellow phase of its own
METERED_PROGRAM = "metered"
_GREEN, _YELLOW = "Gg", "yY"


@dataclass
class _Junction:
    """A signalised junction where boundary streets end, with its default programme per second."""

    tls: str
    program: str  # the default programme's id
    cycle: list[str]  # the default's state in each second of its cycle
    starts: list[int]  # second of the cycle each default phase starts at, then the cycle's length
    t0: int  # a time at which the default cycle starts
    links: dict[str, list[int]]  # boundary street -> indices of its movements at this junction
    yellow_s: int
    metered: bool = False  # running METERED_PROGRAM
    light: dict[int, tuple[str, int]] = field(default_factory=dict)  # metered movement -> its light, yellow shown

    def default_at(self, t: int) -> str:
        return self.cycle[(t - self.t0) % len(self.cycle)]


class SignalTiming:
    """The metered programmes of the junctions where boundary streets end, set once a step."""

    def __init__(self, ts, boundary_of: dict[str, int], n_edges: int, step_s: float):
        self.ts = ts
        self.step_s = int(round(step_s))
        self._streets: list[list[str]] = [[] for _ in range(n_edges)]
        for street, e in sorted(boundary_of.items()):
            self._streets[e].append(street)
        self._lanes = {s: ts.edge.getLaneNumber(s) for s in boundary_of}
        self.junctions = _junctions(ts, set(boundary_of))
        # the last step's: budget per region edge, green allowed per metered street, and the
        # seconds of green each boundary street's movements (any of them) had
        self.budget = np.full(n_edges, np.inf)
        self.green: dict[str, int] = {}
        self.green_s: dict[str, int] = {}

    def apply(self, budget: np.ndarray) -> None:
        """At a step's start: each junction's programme for the step, from the budget per region edge."""
        now = int(round(self.ts.simulation.getTime()))
        self.budget = budget.copy()
        self.green = self._greens(budget)
        for j in self.junctions:
            self._program(j, now, {s: g for s, g in self.green.items() if s in j.links})

    def lanes(self, street: str) -> int:
        return self._lanes[street]

    def held(self) -> int:
        """Vehicles standing on the metered streets: the queues behind their red (a street's end is its only stop)."""
        return sum(self.ts.edge.getLastStepHaltingNumber(s) for s in self.green)

    def _greens(self, budget: np.ndarray) -> dict[str, int]:
        """Seconds of green each metered boundary street gets this step."""
        out = {}
        rate = SATURATION_VEH_H_LANE / 3600.0
        for e, streets in enumerate(self._streets):
            if not streets or not np.isfinite(budget[e]):
                continue
            weight = np.array([1.0 + self.ts.edge.getLastStepVehicleNumber(s) for s in streets])
            seconds = budget[e] * weight / weight.sum() / (rate * np.array([self._lanes[s] for s in streets]))
            for s, g in zip(streets, _whole(seconds)):
                out[s] = max(int(g) + START_UP_LOST_S, MIN_GREEN_S)
        return out

    def _program(self, j: _Junction, now: int, green: dict[str, int]) -> None:
        tl = self.ts.trafficlight
        window = [j.default_at(now + i) for i in range(self.step_s)]
        rows, light = self._metered_rows(j, now, window, green) if green else (window, {})
        for street, idx in j.links.items():
            self.green_s[street] = sum(1 for s in rows if any(s[i] in _GREEN for i in idx))
        if rows == window:
            if j.metered:
                self._restore(j, now)
            return
        phases = []
        for s in rows:
            if phases and phases[-1][1] == s:
                phases[-1][0] += 1
            else:
                phases.append([1, s])
        tl.setProgramLogic(j.tls, tl.Logic(METERED_PROGRAM, 0, 0, [tl.Phase(d, s, d, d) for d, s in phases]))
        # a replaced programme keeps the old phase's timing, and one not running is not
        # switched to: set it running from its first phase, now
        if not j.metered:
            tl.setProgram(j.tls, METERED_PROGRAM)
        tl.setPhase(j.tls, 0)
        j.metered, j.light = True, light

    def _metered_rows(self, j: _Junction, now: int, window: list[str], green: dict[str, int]):
        """The junction's state in each second of the step with its metered streets' greens cut, and their lights."""
        states = [list(s) for s in window]
        light = {}
        for street, g in green.items():
            links = j.links[street]
            lit = {idx: self._light(j, now, idx) for idx in links}
            for i, state in enumerate(window):
                for idx, c in _metered_street(state, links, g, lit, j.yellow_s).items():
                    states[i][idx] = c
                g -= any(c in _GREEN for c in (states[i][idx] for idx in links))
            light.update(lit)
        return ["".join(s) for s in states], light

    def _light(self, j: _Junction, now: int, idx: int) -> tuple[str, int]:
        """Movement `idx`'s light in the second before `now`, and how long it has been yellow."""
        if j.metered and idx in j.light:
            return j.light[idx]
        c = j.default_at(now - 1)[idx]
        if c in _GREEN:
            return "G", 0
        if c in _YELLOW:
            shown = 1
            while shown < len(j.cycle) and j.default_at(now - 1 - shown)[idx] in _YELLOW:
                shown += 1
            return "y", shown
        return "r", 0

    def _restore(self, j: _Junction, now: int) -> None:
        tl = self.ts.trafficlight
        tau = (now - j.t0) % len(j.cycle)
        phase = bisect.bisect_right(j.starts, tau) - 1
        tl.setProgram(j.tls, j.program)
        tl.setPhase(j.tls, phase)
        tl.setPhaseDuration(j.tls, j.starts[phase + 1] - tau)
        j.metered, j.light = False, {}


def _metered_street(state: str, links: list[int], green_s: int, lit: dict[int, tuple[str, int]],
                    yellow_s: int) -> dict[int, str]:
    """The signal of a metered street's movements in one second, given `green_s` seconds of green left.

    A movement shows the default's green while the street has green left; once it has
    none, a green movement shows yellow for `yellow_s`, then red, as after the default's
    own green.  A yellow that has begun is shown to its end before the movement may turn
    green again.  `lit` (movement -> its light and the seconds of yellow shown) is updated.
    """
    out = {}
    for idx in links:
        c = state[idx]
        light, shown = lit[idx]
        if c in _GREEN and light != "y" and green_s > 0:
            light = "G"
            out[idx] = c
        elif c in _GREEN or c in _YELLOW:
            if light == "G":
                light, shown = "y", 0
            if light == "y" and shown < yellow_s:
                shown += 1
                out[idx] = "y"
            else:
                light = "r"
                out[idx] = "r"
        else:
            light = "r"
            out[idx] = c
        lit[idx] = (light, shown)
    return out


def _whole(x: np.ndarray) -> np.ndarray:
    """`x` in whole numbers summing to its rounded sum (largest remainders get the rest)."""
    base = np.floor(x + 1e-9)
    rest = int(round(float(x.sum()))) - int(base.sum())
    if rest > 0:
        base[np.argsort(-(x - base), kind="stable")[:rest]] += 1
    return base


def _junctions(ts, boundary_streets: set[str]) -> list[_Junction]:
    tl = ts.trafficlight
    now = int(round(ts.simulation.getTime()))
    out = []
    for tls in tl.getIDList():
        links: dict[str, list[int]] = {}
        for idx, connections in enumerate(tl.getControlledLinks(tls)):
            for lane, _, _ in connections:
                street = ts.lane.getEdgeID(lane)
                if street in boundary_streets and idx not in links.setdefault(street, []):
                    links[street].append(idx)
        if not links:
            continue
        program = tl.getProgram(tls)
        logic = next(lg for lg in tl.getAllProgramLogics(tls) if lg.programID == program)
        # the bridge steps whole seconds, so SUMO switches phases on whole seconds
        durations = [max(1, int(round(p.duration))) for p in logic.phases]
        cycle = [p.state for p, d in zip(logic.phases, durations) for _ in range(d)]
        starts = [0]
        for d in durations:
            starts.append(starts[-1] + d)
        phase = tl.getPhase(tls)
        left = int(math.ceil(tl.getNextSwitch(tls) - now - 1e-9))
        yellow = [d for p, d in zip(logic.phases, durations) if any(c in _YELLOW for c in p.state)]
        out.append(_Junction(tls, program, cycle, starts, now - (starts[phase + 1] - left), links,
                             max(yellow, default=YELLOW_S)))
    return out
