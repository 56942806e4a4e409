"""The small congested SUMO case: no control leaves free flow and recovers; the coordinator drives it to the end.

Teleporting is off, so a jam is never cleared by moving its vehicles: what the
runs report is what the streets did.
"""

import pytest

pytest.importorskip("libsumo")

from mfd_coordinator.config import CoordinatorConfig  # noqa: E402
from mfd_coordinator.coordinator import controller  # noqa: E402
from mfd_model.runner import run  # noqa: E402
from mfd_sim.sumo.bridge import SumoPlant  # noqa: E402
from mfd_sim.sumo.scenario import GridLayout, build_scenario  # noqa: E402
from sumo_cases import CONGESTED, small_net  # noqa: E402

pytestmark = pytest.mark.slow
LAYOUT = GridLayout(block=2, spacing_m=150.0, lanes=1)


def _run(tmp_path, name, config=None, **scenario):
    scn = build_scenario(small_net(**scenario), "short", tmp_path / name, LAYOUT, seed=3)
    with SumoPlant(scn, seed=3, teleport_s=-1) as plant:
        decide = None if config is None else controller(config.coordinator(scn.net), scn.scenario)
        trace = run(plant, decide, 60)
        return scn, trace, dict(plant.counts)


@pytest.fixture(scope="module")
def free_flow(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("free"), "free")


@pytest.fixture(scope="module")
def congested(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("congested"), "congested", **CONGESTED)


def test_without_control_the_congested_case_leaves_free_flow_and_recovers(free_flow, congested):
    (_, free, _), (scn, jam, counts) = free_flow, congested
    assert jam.metrics.avg_total_min >= 1.5 * free.metrics.avg_total_min
    assert jam.metrics.avg_travel_min >= 1.4 * free.metrics.avg_travel_min  # slower streets, not only waiting
    # everyone served before the run's end, every vehicle counted against SUMO's own, nobody teleported
    assert jam.final_state.exited == jam.final_state.requested == len(scn.trips)
    assert len(jam.records) < scn.net.max_steps and counts["teleports"] == 0
    assert jam.metrics.conservation_max_rel_error == 0.0


def test_the_coordinator_drives_the_congested_case_to_the_end(tmp_path, congested):
    scn, trace, counts = _run(tmp_path, "proposed", CoordinatorConfig().replace(horizon=8), **CONGESTED)
    assert trace.final_state.exited == trace.final_state.requested == len(scn.trips)
    assert counts["teleports"] == 0 and counts["ev_exited_uncharged"] == 0
    assert trace.metrics.conservation_max_rel_error == 0.0
    assert {r.source for r in trace.reports} <= {"solve", "plan"}
