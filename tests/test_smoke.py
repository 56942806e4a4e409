import numpy as np

from mfd_model.network import load_network
from mfd_sim.plant import run_plant


def test_default_case_plant_conserves_vehicles():
    net = load_network()
    records, metrics, plant = run_plant(net, net.scenario("light"), max_steps=60)
    assert len(records) == 60
    assert metrics.conservation_max_rel_error < 1e-9
    assert np.isclose(plant.state.requested, sum(r.demand for r in records))
