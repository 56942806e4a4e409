"""The coordinator, unchanged, in closed loop on SUMO (2 x 2 regions, short demand)."""

import collections

import pytest

pytest.importorskip("libsumo")

from mfd_coordinator.coordinator import Coordinator, controller  # noqa: E402
from mfd_coordinator.lp.settings import ProblemSettings  # noqa: E402
from mfd_model.runner import run  # noqa: E402
from mfd_sim.sumo.bridge import SumoPlant  # noqa: E402
from mfd_sim.sumo.scenario import GridLayout, build_scenario  # noqa: E402
from sumo_cases import small_net  # noqa: E402


@pytest.mark.parametrize("strategy", ["proposed", "nc"])
def test_the_coordinator_drives_a_short_sumo_run_to_the_end(tmp_path, strategy):
    scn = build_scenario(small_net(), "short", tmp_path, GridLayout(block=2, spacing_m=150.0), seed=5)
    coord = Coordinator(scn.net, ProblemSettings(horizon=10, strategy=strategy))
    with SumoPlant(scn) as plant:
        trace = run(plant, controller(coord, scn.scenario))
    # every step solved, every vehicle served, every EV charged before it left
    assert [r.source for r in trace.reports] == ["solve"] * len(trace.records)
    assert trace.final_state.exited == trace.final_state.requested == len(scn.trips)
    assert plant.counts["ev_exited_uncharged"] == 0
    assert trace.metrics.conservation_max_rel_error == 0.0
    where = collections.Counter(
        (int(scn.net.origins[v.trip.origin]), v.charged_at) for v in plant.vehicles.values() if v.trip.group)
    assert sum(where.values()) == sum(1 for tr in scn.trips if tr.group)
    if strategy == "nc":  # no charging coordination: EVs charge only in their origin region
        assert all(o == at for o, at in where)
