"""The sources of uncertainty (mfd_sim.world): what they draw, their seeds, and that zero noise is no noise."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from mfd_coordinator.config import CoordinatorConfig
from mfd_experiments.outputs import MODEL_COLUMNS
from mfd_experiments.run import RunSpec, execute_run
from mfd_model.demand import demand_at, demand_series
from mfd_model.laws import sending_flow
from mfd_model.network import grid_network_dict, load_network, network_from_dict
from mfd_model.runner import run
from mfd_model.uncertainty import Uncertainty
from mfd_sim.plant import Plant
from mfd_sim.world import Observation, UncertainPlant, drawn_demand, lognormal_factor, plant_network, stream

NET = load_network()
HEAVY = NET.scenario("heavy")

H6 = CoordinatorConfig().replace(horizon=6)  # proposed, a short horizon


def small_net(**uncertainty):
    return network_from_dict(small_net_dict(**uncertainty))


def small_net_dict(**uncertainty):
    d = grid_network_dict(2, 2, origins=[1], destinations=[4])
    d.update(name="tiny2x2", sampling_time_s=60, max_run_min=40)
    d["region_defaults"].update(chargers=5, queue=3)
    d["groups"] = [{"name": "g0", "charging_steps": 0, "share": 0.8}, {"name": "ev", "charging_steps": 3, "share": 0.2}]
    d["scenarios"] = {"s": {"ramp_up_end_min": 5, "plateau_end_min": 10, "end_min": 15, "mean_veh_per_h": 1500}}
    if uncertainty:
        d["scenarios"]["s"]["uncertainty"] = uncertainty
    d["default_scenario"] = "s"
    return d


def test_a_scenario_of_the_network_file_sets_sources_and_the_command_line_wins():
    assert small_net().scenario("s").uncertainty == {} and not Uncertainty.of_scenario(small_net().scenario("s")).active
    sc = small_net(demand_noise="lognormal", demand_cv=0.2, mfd_scale=[0.9, 1.0, 1.1]).scenario("s")
    assert sc.uncertainty == {"demand_noise": "lognormal", "demand_cv": 0.2, "mfd_scale": (0.9, 1.0, 1.1)}
    assert Uncertainty.of_scenario(sc) == Uncertainty(demand_noise="lognormal", demand_cv=0.2,
                                                      mfd_scale=(0.9, 1.0, 1.1))
    # a setting given on top replaces the file's, the others stay
    assert Uncertainty.of_scenario(sc, demand_cv=0.05, forecast_bias=0.1) == Uncertainty(
        demand_noise="lognormal", demand_cv=0.05, mfd_scale=(0.9, 1.0, 1.1), forecast_bias=0.1)


@pytest.mark.parametrize("entry, message", [
    ({"demand_cv": 0.2}, "scenarios.s.uncertainty.demand_cv: only with demand_noise 'lognormal'"),
    ({"forecast_cv": -1.0}, "scenarios.s.uncertainty.forecast_cv: must be a finite number >= 0"),
    ({"demand_noise": "gauss"}, "scenarios.s.uncertainty.demand_noise"),
    ({"mfd_scale": [1.0, 1.0]}, "scenarios.s.uncertainty.mfd_scale"),
    ({"demand_nois": "poisson"}, "scenarios.s.uncertainty.demand_nois: not a source setting"),  # misspelt
    ({"forecast_cv": "0.1"}, "scenarios.s.uncertainty.forecast_cv: must be a number, got '0.1'"),
    ({"mfd_scale": ["a", 1, 1]}, "scenarios.s.uncertainty.mfd_scale: three factors > 0"),
])
def test_a_bad_source_in_the_network_file_is_refused_naming_it(entry, message):
    from mfd_model.network import ConfigError

    with pytest.raises(ConfigError, match=re.escape(message)):
        network_from_dict(small_net_dict(**entry))


def test_off_by_default_and_bad_settings_name_the_field():
    assert not Uncertainty().active
    for kwargs, field in [({"demand_noise": "gauss"}, "demand_noise"), ({"demand_cv": 0.1}, "demand_cv"),
                          ({"forecast_cv": -0.1}, "forecast_cv"), ({"forecast_bias": -1.0}, "forecast_bias"),
                          ({"mfd_scale": (1.0, 0.0, 1.0)}, "mfd_scale"), ({"measurement_cv": float("nan")},
                                                                          "measurement_cv")]:
        with pytest.raises(ValueError, match=f"^{field}:"):
            Uncertainty(**kwargs)


def test_poisson_demand_keeps_the_profile_on_average_and_is_reproduced_by_its_seed():
    unc = Uncertainty(demand_noise="poisson")
    steps = range(0, 120)
    mean = sum(demand_at(NET, HEAVY, k).sum() for k in steps)  # 10000 vehicles over the 120 min of demand
    totals = [sum(drawn_demand(NET, HEAVY, k, unc, 3, rep).sum() for k in steps) for rep in range(5)]
    # a sum of Poisson counts is Poisson: sd = sqrt(10000) = 100; 5 replications within 4 sd
    assert mean == pytest.approx(10000.0)
    assert all(abs(t - mean) < 400 for t in totals) and len(set(totals)) == 5
    assert all(float(t).is_integer() for t in totals)
    again = [sum(drawn_demand(NET, HEAVY, k, unc, 3, rep).sum() for k in steps) for rep in range(5)]
    assert again == totals  # the same seed and replication: the same arrivals, whatever ran before


def test_lognormal_factors_have_mean_one_and_the_relative_spread_asked_for():
    f = lognormal_factor(np.random.default_rng(0), 0.3, 400_000)
    assert f.mean() == pytest.approx(1.0, abs=0.003) and f.std() == pytest.approx(0.3, rel=0.02) and f.min() > 0
    assert (lognormal_factor(np.random.default_rng(0), 0.0, 10) == 1.0).all()


def test_forecast_error_is_a_bias_times_noise_growing_with_the_lead():
    fc = demand_series(NET, HEAVY, 30, 20)
    biased = Observation(NET, Uncertainty(forecast_bias=0.2))
    np.testing.assert_array_equal(biased.forecast(30, fc), fc * 1.2)
    noisy = Observation(NET, Uncertainty(forecast_cv=0.1), seed=1)
    logs = np.array([np.log(noisy.forecast(k, fc)[:, 0, 0, 0] / fc[:, 0, 0, 0]) for k in range(30, 2030)])
    sd = logs.std(axis=0)  # per lead j: sqrt(ln(1 + (0.1 sqrt(j+1))^2))
    want = np.sqrt(np.log1p(0.01 * (np.arange(20) + 1)))
    np.testing.assert_allclose(sd, want, rtol=0.08)
    assert sd[-1] > 3.5 * sd[0]


def test_measurement_noise_keeps_counts_non_negative_below_jam_and_chargers_exact():
    plant = Plant(NET, HEAVY)
    for _ in range(40):
        plant.step()
    seen = Observation(NET, Uncertainty(measurement_cv=0.5), seed=2).state(plant.state)
    s = plant.state
    assert not np.array_equal(seen.n, s.n) and (seen.n >= 0).all() and (seen.queue >= 0).all()
    assert (seen.n.sum(axis=(1, 2)) <= NET.rho_j * NET.length_km + 1e-9).all()
    # a full station: noise never reports more queued EVs than Q_bar (the LP would be infeasible)
    full = s.copy()
    full.queue[:, :, 1:] = NET.queue[:, None, None] / (full.queue.shape[1] * (full.queue.shape[2] - 1))
    seen_full = [Observation(NET, Uncertainty(measurement_cv=0.1), seed=2, replication=r).state(full)
                 for r in range(20)]
    totals = np.array([o.queue.sum(axis=(1, 2)) for o in seen_full])
    assert (totals <= NET.queue + 1e-9).all() and (totals < NET.queue - 1e-6).any()
    assert np.isclose(totals, NET.queue).mean() > 0.3  # about half the draws came out above Q_bar, capped
    np.testing.assert_array_equal(seen.release, s.release)
    assert (seen.requested, seen.exited, seen.step) == (s.requested, s.exited, s.step)
    np.testing.assert_array_equal(plant.state.n, s.n)  # the plant's own state is untouched


def test_the_plants_mfd_is_the_models_scaled_and_drawn_per_replication():
    unc = Uncertainty(mfd_scale=(0.9, 1.1, 1.0))
    p = plant_network(NET, unc)
    np.testing.assert_allclose(p.q_c, 0.9 * NET.q_c)
    np.testing.assert_allclose(p.rho_c, 1.1 * NET.rho_c)
    np.testing.assert_allclose(p.v_free, NET.v_free * 0.9 / 1.1)
    drawn = [plant_network(NET, Uncertainty(mfd_region_cv=0.1), 0, rep).q_c for rep in (0, 1, 0)]
    assert not np.array_equal(drawn[0], drawn[1]) and np.array_equal(drawn[0], drawn[2])
    with pytest.raises(ValueError, match="^mfd_scale:"):
        plant_network(NET, Uncertainty(mfd_scale=(1.0, 5.0, 1.0)))  # rho_c 150 beyond rho_J 130


def test_scatter_never_sends_more_than_a_region_holds_and_every_vehicle_is_conserved():
    net = small_net()
    unc = Uncertainty(demand_noise="poisson", mfd_scale=(0.8, 1.0, 1.0), mfd_region_cv=0.2, mfd_scatter_cv=0.5)
    plant = UncertainPlant(net, net.scenario("s"), unc, seed=5, replication=1)
    trace = run(plant, None)
    for rec in trace.records:  # the plant checks conservation every step (raises if broken)
        assert rec.conservation_rel_error < 1e-9
    n = plant.state.n + 50.0
    out = plant.outflow(n)
    assert (out <= n + 1e-12).all() and not np.allclose(out, sending_flow(plant.net, n))


def test_with_no_noise_the_uncertain_plant_is_the_plant():
    net = small_net()
    sc = net.scenario("s")
    a = run(Plant(net, sc)).records
    b = run(UncertainPlant(net, sc, Uncertainty(), seed=9)).records
    assert [dataclasses.asdict(r).keys() for r in a] == [dataclasses.asdict(r).keys() for r in b]
    for ra, rb in zip(a, b, strict=True):
        for name, va in dataclasses.asdict(ra).items():
            np.testing.assert_array_equal(va, getattr(rb, name), err_msg=name)


def test_zero_noise_gives_the_deterministic_run_exactly():
    """Every source switched on at zero strength: the same row as a run without uncertainty, to the last bit."""
    net = small_net()
    zero = Uncertainty(demand_noise="lognormal", demand_cv=0.0, forecast_bias=0.0, forecast_cv=0.0,
                       mfd_scale=(1.0, 1.0, 1.0), mfd_region_cv=0.0, mfd_scatter_cv=0.0, measurement_cv=0.0)
    assert zero.changes_plant and not zero.changes_observation
    base = execute_run(net, RunSpec("s", H6, seed=4))
    same = execute_run(net, RunSpec("s", H6, seed=4, replication=3, uncertainty=zero))
    for c in MODEL_COLUMNS:
        assert same.row[c] == base.row[c] or (np.isnan(same.row[c]) and np.isnan(base.row[c])), c
    noisy = execute_run(net, RunSpec("s", H6, seed=4, uncertainty=Uncertainty(
        demand_noise="poisson", forecast_cv=0.2, measurement_cv=0.1)))
    assert noisy.row["vehicles_requested"] != base.row["vehicles_requested"]
    assert noisy.row["conservation_max_rel_error"] < 1e-9 and noisy.row["all_exited"]


def test_the_draws_do_not_depend_on_the_strategy():
    """Paired comparisons: two strategies of one replication meet the same arrivals."""
    net = small_net()
    unc = Uncertainty(demand_noise="poisson")
    a = execute_run(net, RunSpec("s", H6, seed=4, replication=1, uncertainty=unc))
    b = execute_run(net, RunSpec("s", H6.replace(strategy="sp"), seed=4, replication=1, uncertainty=unc))
    n = min(len(a.trajectory["demand"]), len(b.trajectory["demand"]))
    np.testing.assert_array_equal(a.trajectory["demand"][:n], b.trajectory["demand"][:n])
    assert stream(4, 1, 1, 0).random() == stream(4, 1, 1, 0).random()
