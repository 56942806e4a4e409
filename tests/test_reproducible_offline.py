"""An offline run's metrics do not depend on the machine's load: its solves stop at iteration budgets, not clocks.

A node's solve stops at its deadline (`SolverSettings.time_limit_s`) and the
node falls back; which solves do depends on how busy the machine is. A run that
steps its plant itself (`RunSpec`, so mfd-experiment and mfd-sumo) lets them
finish and counts them (`solves_over_deadline`). Here the deadline is set far
below any solve, so the node's rule would fall back at nearly every step, and the
same run is made once alone and once with every core kept busy.
"""

import multiprocessing as mp
import os

import numpy as np
import pytest

from mfd_coordinator.config import CoordinatorConfig
from mfd_coordinator.coordinator import controller
from mfd_coordinator.lp.solvers import OFFLINE_GUARD_S, SolverSettings
from mfd_experiments.outputs import MODEL_COLUMNS
from mfd_experiments.run import RunSpec, execute_run
from mfd_model.network import load_network
from mfd_model.runner import run
from mfd_sim.plant import Plant

STEPS = 25
TINY_DEADLINE_S = 1e-4  # no LP of the default case solves this fast
TIMED = {"solve_time_s", "wall_time_s", "build_time_s", "row"}


def _spin(stop):
    while not stop.is_set():
        sum(i * i for i in range(10_000))


class CoresBusy:
    """Keeps every core busy with a spinning process while it is entered."""

    def __enter__(self):
        ctx = mp.get_context("spawn")
        self.stop = ctx.Event()
        self.procs = [ctx.Process(target=_spin, args=(self.stop,), daemon=True) for _ in range(os.cpu_count() or 2)]
        for p in self.procs:
            p.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for p in self.procs:
            p.join(10)
            if p.is_alive():
                p.terminate()


@pytest.fixture(scope="module")
def net():
    return load_network()


def _spec():
    config = CoordinatorConfig().replace(strategy="wdm", time_limit_s=TINY_DEADLINE_S)
    return RunSpec("heavy", config, max_steps=STEPS)


def test_a_run_spec_is_offline_and_records_it():
    spec = _spec()
    assert spec.config.solver.guard_time_limit_s == OFFLINE_GUARD_S
    assert spec.config.solver.time_limit_s == TINY_DEADLINE_S  # the deadline is kept, to count against
    assert '"guard_time_limit_s": 600.0' in spec.as_json()
    assert RunSpec("heavy", None).config is None
    # a guard given explicitly is kept, and an open loop's long limit is not cut to the guard
    assert RunSpec("heavy", CoordinatorConfig().replace(guard_time_limit_s=5.0)).config.solver.guard_time_limit_s == 5
    assert SolverSettings(time_limit_s=4 * 3600.0).offline().guard_time_limit_s == 4 * 3600.0


@pytest.mark.process
def test_heavy_wdm_is_identical_alone_and_under_load_apart_from_solve_times(net):
    alone = execute_run(net, _spec())
    with CoresBusy():
        loaded = execute_run(net, _spec())
    for out in (alone, loaded):
        assert out.error == ""
        assert out.row["solver_failures"] == 0
        # every solve missed the deadline and was let finish
        assert out.row["solves"] == STEPS and out.row["solves_over_deadline"] == STEPS
    for c in MODEL_COLUMNS:
        assert alone.row[c] == loaded.row[c] or (np.isnan(alone.row[c]) and np.isnan(loaded.row[c])), c
    assert alone.trajectory.keys() == loaded.trajectory.keys()
    for k in sorted(alone.trajectory.keys() - TIMED):
        np.testing.assert_array_equal(alone.trajectory[k], loaded.trajectory[k], err_msg=k)
    assert set(alone.trajectory["source"]) == {"solve"}


def test_the_node_s_rule_falls_back_at_the_same_deadline(net):
    """Without the guard the same deadline stops the solves: the guard is what the run above depends on."""
    coord = CoordinatorConfig().replace(strategy="wdm", time_limit_s=TINY_DEADLINE_S).coordinator(net)
    trace = run(Plant(net, net.scenario("heavy")), controller(coord, net.scenario("heavy")), 10)
    sources = [r.source for r in trace.reports]
    # the first solve has no plan to fall back on and may take a sampling interval; the rest stop at once
    assert sources[0] == "solve"
    assert sources[1:].count("solve") == 0 and set(sources[1:]) <= {"fallback-plan", "default"}
