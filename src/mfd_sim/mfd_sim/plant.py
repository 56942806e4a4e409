"""The plant: the 'real' regional network the coordinator controls (docs/model.md §6).

One `Plant.step` advances one sampling interval T_s:

1. the step's demand joins the pre-entry buffers;
2. every region's outflow is the MFD equality Q(rho_hat) * T_s, shared by its
   (destination, group) layers in proportion to their vehicles (one speed per
   region), and split by the command's shares over edges, charging and exit;
   what the shares leave is held in the region (perimeter metering) and keeps
   counting in its density;
3. transfers over a boundary are scaled down to B_rj * T_s; admissions to the
   origin's entry capacity B_o^entry * T_s (same law, receiving = origin);
4. at each station, queued EVs are released to free chargers as commanded,
   arriving EVs take the chargers left (as many as the command connects at
   once), the others join the queue up to Q_bar; the rest stay in the network
   (turned back);
5. a region never exceeds jam density: EVs whose charge ends while their
   region has no room stay connected one more step, and inflows (transfers in,
   admissions) are scaled down to the room left;
6. chargers release their EVs exactly tau_l steps after connection (unless
   held by 5); they rejoin the network as group 0 with the same destination.

Vehicles are counted, not rounded: a fluid model.  Invariants (conservation,
non-negativity, capacities, jam density) are checked every step and a
violation raises `InvariantViolation` naming step, region and quantity.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from mfd_model.command import PlantCommand, clamped_command, default_command, validate_command
from mfd_model.demand import demand_at
from mfd_model.laws import edge_capacity, entry_capacity, sending_flow
from mfd_model.metrics import RunMetrics
from mfd_model.network import Network, Scenario
from mfd_model.runner import Controller, run
from mfd_model.state import InvariantViolation, PlantState, StepRecord, empty_state, state_fields

CONSERVATION_RTOL = 1e-9
NEG_TOL = 1e-9


def _scale_to(cap, want):
    """Factor in [0, 1] that brings `want` down to `cap` (1 where want <= cap)."""
    # over="ignore": cap / want overflows for a subnormal `want` in the branch
    # np.where then discards (want <= cap); the selected values are all <= 1.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        f = np.where(want > cap, cap / np.where(want > 0, want, 1.0), 1.0)
    return np.clip(f, 0.0, 1.0)


class Plant:
    """The simulated network. Not thread-safe; one per run."""

    def __init__(self, net: Network, scenario: Scenario | None = None, state: PlantState | None = None):
        self.net = net
        self.scenario = scenario
        self.state = state.copy() if state is not None else empty_state(net)
        self._default = default_command(net)
        self._src = net.edges[:, 0]
        self._dst = net.edges[:, 1]
        self._dpos = np.arange(len(net.destinations))
        self._tau = net.charging_steps
        S = self.state.release.shape[-1]
        if S < int(net.charging_steps.max()):
            raise ValueError(f"state.release: {S} slots, need at least tau_max = {net.charging_steps.max()}")

    @property
    def default(self) -> PlantCommand:
        return self._default

    def outflow(self, n: np.ndarray) -> np.ndarray:
        """(R, D, G) vehicles each layer can send this step: its share of the region's MFD outflow."""
        return sending_flow(self.net, n)

    def demand(self, k: int) -> np.ndarray:
        net = self.net
        if self.scenario is None:
            return np.zeros((len(net.origins), len(net.destinations), net.n_groups))
        return demand_at(net, self.scenario, k)

    def step(self, command: PlantCommand | None = None, demand: np.ndarray | None = None) -> StepRecord:
        """Advance one T_s under `command` (default command if None)."""
        net, s = self.net, self.state
        cmd = command if command is not None else self._default
        if command is not None:
            validate_command(net, cmd)
            # shares within the validation tolerance but not exact would move
            # slightly more vehicles than there are: apply them exactly
            cmd = clamped_command(net, cmd)
        d_in = self.demand(s.step) if demand is None else np.asarray(demand, dtype=float)
        if d_in.shape != s.buffer.shape or not np.isfinite(d_in).all() or (d_in < 0).any():
            raise ValueError(f"demand: need a finite non-negative array of shape {s.buffer.shape}")
        ts = net.ts_h
        R = net.n_regions
        cap_n = net.rho_j * net.length_km  # vehicles at jam density

        # 1. demand joins the buffers
        avail = s.buffer + d_in

        # 2. MFD outflow, shared in proportion to vehicles, split by the command
        n_hat = s.n.sum(axis=(1, 2))
        rho_hat = n_hat / net.length_km
        out = self.outflow(s.n)
        to_edge = out[self._src] * cmd.route
        to_station = out * cmd.charge
        to_exit = np.zeros_like(out)
        to_exit[net.destinations, self._dpos, 0] = out[net.destinations, self._dpos, 0] * cmd.exit
        metered = float(out.sum() - to_edge.sum() - to_station.sum() - to_exit.sum())

        # 3. boundary capacity
        want_e = to_edge.sum(axis=(1, 2))
        f_e = _scale_to(edge_capacity(net, rho_hat) * ts, want_e)
        to_edge = to_edge * f_e[:, None, None]

        # 5a. releases into a region without room are held one step
        releasing = s.release[..., 0]
        room0 = np.maximum(cap_n - n_hat, 0.0)
        f_rel = _scale_to(room0, releasing.sum(axis=(1, 2)))
        released = releasing * f_rel[:, None, None]
        held = releasing - released

        # 4. stations
        on_charger_after = s.release.sum(axis=(1, 2, 3)) - released.sum(axis=(1, 2))
        free = np.maximum(net.chargers - on_charger_after, 0.0)
        want_q = s.queue * cmd.queue_release
        wq = want_q * _scale_to(free, want_q.sum(axis=(1, 2)))[:, None, None]
        free = np.maximum(free - wq.sum(axis=(1, 2)), 0.0)
        want_c = to_station * cmd.connect
        rc = want_c * _scale_to(free, want_c.sum(axis=(1, 2)))[:, None, None]
        rest = to_station - rc
        q_room = np.maximum(net.queue - (s.queue - wq).sum(axis=(1, 2)), 0.0)
        rq = rest * _scale_to(q_room, rest.sum(axis=(1, 2)))[:, None, None]
        turned_back = rest - rq

        # 3b. admission up to the entry capacity
        want_a = avail * cmd.admission
        adm = want_a * _scale_to(entry_capacity(net, rho_hat) * ts, want_a.sum(axis=(1, 2)))[:, None, None]

        # 5b. jam density: scale inflows (transfers in, admissions) to the room left;
        # only outflows that cannot be undone (exits, station entries) free room
        leaving_sure = to_exit.sum(axis=(1, 2)) + (rc + rq).sum(axis=(1, 2))
        room = np.maximum(cap_n - n_hat + leaving_sure - released.sum(axis=(1, 2)), 0.0)
        inflow = np.zeros(R)
        np.add.at(inflow, self._dst, to_edge.sum(axis=(1, 2)))
        np.add.at(inflow, net.origins, adm.sum(axis=(1, 2)))
        f_in = _scale_to(room, inflow)
        to_edge = to_edge * f_in[self._dst][:, None, None]
        adm = adm * f_in[net.origins][:, None, None]
        limited = int(((f_e < 1.0) & (want_e > 0)).sum())

        # 6. update the state
        n = s.n.copy()
        np.subtract.at(n, self._src, to_edge)
        np.add.at(n, self._dst, to_edge)
        n -= to_exit + rc + rq
        n[net.origins] += adm
        n[:, :, 0] += released.sum(axis=2)

        conn = rc + wq
        release = np.zeros_like(s.release)
        release[..., :-1] = s.release[..., 1:]
        release[..., 0] += held
        for g in range(1, net.n_groups):
            release[:, :, g, self._tau[g] - 1] += conn[:, :, g]

        new = PlantState(
            step=s.step + 1,
            n=n,
            buffer=avail - adm,
            queue=s.queue - wq + rq,
            release=release,
            requested=s.requested + float(d_in.sum()),
            exited=s.exited + float(to_exit.sum()),
            ev_requested=s.ev_requested + float(d_in[:, :, 1:].sum()),
            connected=s.connected + float(conn.sum()),
            outflow=np.bincount(self._src, to_edge.sum(axis=(1, 2)), R) + (to_exit + rc + rq).sum(axis=(1, 2)),
        )
        rel_err = self._check(new)
        self.state = new
        return StepRecord(
            step=s.step,
            demand=float(d_in.sum()),
            admitted=float(adm.sum()),
            exited=float(to_exit.sum()),
            transferred=float(to_edge.sum()),
            connected=float(conn.sum()),
            released=float(released.sum()),
            turned_back=float(turned_back.sum()),
            held_release=float(held.sum()),
            boundary_limited=limited,
            metered=max(metered, 0.0),
            **state_fields(net, new),
            conservation_rel_error=rel_err,
            exits_by_destination=to_exit.sum(axis=(0, 2)),
        )

    def _check(self, st: PlantState) -> float:
        """Clean float dust, then verify the invariants; returns the conservation error."""
        net = self.net
        k = st.step - 1
        for name in ("n", "buffer", "queue", "release"):
            a = getattr(st, name)
            worst = a.min() if a.size else 0.0
            if worst < -NEG_TOL * max(1.0, st.requested):
                idx = np.unravel_index(a.argmin(), a.shape)
                where = self._where(name, idx)
                raise InvariantViolation(f"step {k}: {name} negative ({worst:.3g}) at {where}")
            np.maximum(a, 0.0, out=a)
        present = st.vehicles_present() + st.exited
        rel_err = abs(present - st.requested) / max(1.0, st.requested)
        if rel_err > CONSERVATION_RTOL:
            raise InvariantViolation(
                f"step {k}: vehicles not conserved: requested {st.requested:.9g}, "
                f"present + exited {present:.9g} (relative error {rel_err:.3g})"
            )
        tol = 1e-9
        checks = (
            ("density", st.n.sum(axis=(1, 2)) / net.length_km, net.rho_j, "rho_J"),
            ("queue", st.queue.sum(axis=(1, 2)), net.queue, "Q_bar"),
            ("chargers", st.release.sum(axis=(1, 2, 3)), net.chargers, "C_bar"),
        )
        for name, value, bound, label in checks:
            over = value - bound
            if (over > tol * np.maximum(1.0, bound)).any():
                r = int(over.argmax())
                raise InvariantViolation(
                    f"step {k}: region {net.region_ids[r]!r}: {name} {value[r]:.9g} exceeds {label} {bound[r]:.9g}"
                )
        return rel_err

    def _where(self, name: str, idx) -> str:
        net = self.net
        if name == "buffer":
            return f"origin {net.region_ids[net.origins[idx[0]]]!r}"
        return f"region {net.region_ids[idx[0]]!r}"


def run_plant(
    net: Network,
    scenario: Scenario,
    controller: Controller | None = None,
    max_steps: int | None = None,
    on_step: Callable[[StepRecord, Any], None] | None = None,
) -> tuple[list[StepRecord], RunMetrics, Plant]:
    """`run` on a new plant from an empty network; returns its records, metrics and the plant."""
    plant = Plant(net, scenario)
    trace = run(plant, controller, max_steps, on_step)
    return trace.records, trace.metrics, plant
