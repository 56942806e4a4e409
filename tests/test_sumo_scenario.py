"""The generated SUMO scenario: street grid, regions by geometry, stations, seeded demand."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("libsumo")
sumolib = pytest.importorskip("sumolib")

from mfd_model.demand import demand_at  # noqa: E402
from mfd_model.network import ConfigError, load_network, network_from_dict  # noqa: E402
from mfd_sim.sumo.scenario import GridLayout, build_scenario, generate_trips, grid_shape, write_gui_config  # noqa: E402
from sumo_cases import small_net  # noqa: E402

LAYOUT = GridLayout(block=2, spacing_m=150.0)


@pytest.fixture(scope="module")
def scn(tmp_path_factory):
    return build_scenario(small_net(), "short", tmp_path_factory.mktemp("sumo"), LAYOUT, seed=3)


def test_grid_shape_of_the_default_and_the_small_case():
    assert grid_shape(load_network()) == (4, 4)
    assert grid_shape(small_net()) == (2, 2)


def test_a_network_that_is_not_a_grid_is_refused_naming_adjacency():
    d = {
        "name": "line3", "sampling_time_s": 60, "max_run_min": 60,
        "region_defaults": {"length_km": 1, "rho_c": 30, "rho_j": 130, "q_c": 1800, "b_max": 2000, "alpha": 0.25,
                            "chargers": 5, "queue": 1},
        "regions": [{"id": 1}, {"id": 2}, {"id": 3}], "adjacency": [[1, 2], [2, 3], [1, 3]],
        "origins": [1], "destinations": [3],
        "groups": [{"name": "g0", "charging_steps": 0, "share": 1.0}],
        "scenarios": {"s": {"ramp_up_end_min": 1, "plateau_end_min": 2, "end_min": 3, "mean_veh_per_h": 60}},
    }
    with pytest.raises(ConfigError, match="adjacency"):
        grid_shape(network_from_dict(d))


@pytest.mark.parametrize("field, value", [("block", 1), ("spacing_m", 10.0), ("lanes", 0), ("speed_mps", 0.0)])
def test_bad_layout_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"layout.{field}"):
        GridLayout(**{field: value})


def test_signalised_grid_with_a_square_of_intersections_per_region(scn):
    sn = sumolib.net.readNet(str(scn.net_file))
    nodes = sn.getNodes()
    assert len(nodes) == 16  # (2 regions x 2 intersections) per side
    assert all(n.getType() == "traffic_light" for n in nodes)
    per_region = np.bincount([scn.junction_region[n.getID()] for n in nodes], minlength=4)
    assert per_region.tolist() == [4, 4, 4, 4]
    # region 1 is the north-west square: x in {0, 150}, y in {300, 450}
    for n in nodes:
        x, y = n.getCoord()
        want = (0 if y >= 300 else 2) + (0 if x < 300 else 1)
        assert scn.junction_region[n.getID()] == want, n.getID()


def test_boundary_streets_join_neighbours_only(scn):
    # 2 intersections per side: 2 streets each way between neighbours, none on the diagonal
    assert sorted(scn.boundary_edges) == [(0, 1), (0, 2), (1, 0), (1, 3), (2, 0), (2, 3), (3, 1), (3, 2)]
    assert all(len(v) == 2 for v in scn.boundary_edges.values())
    for (r, _), edges in scn.boundary_edges.items():
        for e in edges:
            assert scn.edge_region[e] == r  # a boundary street is the last one of the region it leaves
    # a 2x2 square has 4 two-way streets inside it
    assert [len(e) for e in scn.inner_edges] == [8, 8, 8, 8]


def test_one_station_per_region_with_its_chargers_and_queue(scn):
    root = ET.parse(scn.additional_file).getroot()
    areas = {a.get("id"): a for a in root.iter("parkingArea")}
    stations = {c.get("id"): c for c in root.iter("chargingStation")}
    for r, rid in enumerate(scn.net.region_ids):
        assert scn.station_edge[r] in scn.inner_edges[r]
        assert areas[f"cs_{rid}"].get("roadsideCapacity") == "50"
        assert areas[f"csq_{rid}"].get("roadsideCapacity") == "10"
        assert stations[f"ch_{rid}"].get("parkingArea") == f"cs_{rid}"
        # the queue is upstream of the chargers, on the same lane
        assert areas[f"csq_{rid}"].get("lane") == areas[f"cs_{rid}"].get("lane") == f"{scn.station_edge[r]}_0"
        assert float(areas[f"csq_{rid}"].get("endPos")) < float(areas[f"cs_{rid}"].get("startPos"))


def test_demand_follows_the_scenario_to_one_vehicle_per_layer(scn):
    net = scn.net
    steps = 8
    fluid = demand_at(net, scn.scenario, np.arange(steps)).sum(axis=0)  # (O, D, G)
    got = np.zeros_like(fluid)
    for tr in scn.trips:
        got[tr.origin, tr.dest, tr.group] += 1
        assert tr.from_edge in scn.inner_edges[net.origins[tr.origin]]
        assert tr.to_edge in scn.inner_edges[net.destinations[tr.dest]]
        assert tr.step * 60 <= tr.depart_s <= (tr.step + 1) * 60
    assert np.abs(got - fluid).max() < 1.0
    assert abs(len(scn.trips) - 600 * 8 / 60) < fluid.size  # 80 requested, less than one off per layer
    # per step too: cumulative rounding never runs more than one vehicle ahead or behind in a layer
    cum_fluid = np.cumsum(demand_at(net, scn.scenario, np.arange(steps)), axis=0)
    cum_got = np.zeros_like(cum_fluid)
    for tr in scn.trips:
        cum_got[tr.step:, tr.origin, tr.dest, tr.group] += 1
    assert np.abs(cum_got - cum_fluid).max() < 1.0


def test_demand_is_seeded(scn):
    net = scn.net
    again = generate_trips(net, scn.scenario, scn.inner_edges, seed=3)
    other = generate_trips(net, scn.scenario, scn.inner_edges, seed=4)
    assert again == scn.trips
    assert other != scn.trips
    assert len(generate_trips(net, scn.scenario, scn.inner_edges, seed=3, demand_scale=0.0)) == 0
    with pytest.raises(ConfigError, match="demand_scale"):
        generate_trips(net, scn.scenario, scn.inner_edges, demand_scale=-1)


def test_gui_configuration_lists_every_trip_and_ev_stop(scn):
    cfg = write_gui_config(scn)
    routes = ET.parse(cfg.with_suffix(".rou.xml")).getroot()
    trips = list(routes.iter("trip"))
    assert len(trips) == len(scn.trips)
    evs = [t for t in trips if t.get("type") == "ev"]
    assert len(evs) == sum(1 for tr in scn.trips if tr.group) and all(t.find("stop") is not None for t in evs)
    assert ET.parse(cfg).getroot().find("input/net-file").get("value") == scn.net_file.name
