"""MFD calibration from SUMO: the triangular fit, and a network file load_network accepts."""

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mfd_model.network import ConfigError, load_network, network_from_dict  # noqa: E402
from mfd_sim.sumo.calibration import (
    calibrate,
    calibrated_network_dict,
    calibration_figure,
    fit_triangular,
    write_network_yaml,
)
from mfd_sim.sumo.scenario import GridLayout  # noqa: E402
from sumo_cases import small_net, small_net_dict  # noqa: E402


def triangle(rho, v_f, q_c, rho_j):
    rho_c = q_c / v_f
    return np.minimum(v_f * rho, q_c - q_c / (rho_j - rho_c) * (rho - rho_c))


def test_fit_recovers_a_triangle_from_both_branches():
    rho = np.linspace(1, 95, 60)
    v_f, q_c, rho_c, rho_j, measured = fit_triangular(rho, triangle(rho, 40.0, 1200.0, 100.0), jam_ratio=4.0)
    assert measured
    assert q_c == pytest.approx(np.percentile(triangle(rho, 40.0, 1200.0, 100.0), 95))
    assert v_f == pytest.approx(40.0, rel=1e-9)  # free windows lie exactly on v_f * rho
    assert rho_c == pytest.approx(q_c / 40.0)
    assert rho_j == pytest.approx(100.0, rel=0.02)  # the congested line, the 95th percentile cuts its top


def test_without_congestion_rho_j_keeps_the_source_ratio():
    rho = np.linspace(1, 20, 30)
    q = 50.0 * rho
    v_f, q_c, rho_c, rho_j, measured = fit_triangular(rho, q, jam_ratio=130 / 30)
    assert not measured and v_f == pytest.approx(50.0, rel=0.05)
    assert rho_j == pytest.approx(rho_c * 130 / 30)
    with pytest.raises(ValueError, match="at least 3 windows"):
        fit_triangular([0.0, 1.0], [0.0, 5.0], 4.0)


def test_bad_levels_and_window_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="levels"):
        calibrate(small_net(), "short", tmp_path, levels=(0.0,))
    with pytest.raises(ConfigError, match="window"):
        calibrate(small_net(), "short", tmp_path, levels=(1.0,), window=0)


@pytest.mark.slow
def test_calibration_of_the_small_case_writes_a_loadable_network_and_a_figure(tmp_path):
    net = network_from_dict(small_net_dict(mean_veh_per_h=1200))
    layout = GridLayout(block=2, spacing_m=300.0, speed_mps=8.33)
    cal = calibrate(net, "short", tmp_path, levels=(0.5, 1.0, 2.0), layout=layout,
                    seed=2, window=1)
    assert [r.scale for r in cal.levels] == [0.5, 1.0, 2.0]
    for run in cal.levels:  # uncontrolled runs to the end: every vehicle served
        assert run.exited == run.requested > 0
        # vehicles that left a region = transfers + station entries + exits, so at least the transfers
        assert run.outflow.sum() >= run.transfers.sum() > 0
    for fit in cal.fits:
        # a visit is at least a part of one 300 m block street, at most the region's 8 streets end to end
        assert 0.1 < fit.length_km < 8 * 0.3
        assert fit.q_c > 0 and fit.rho_j > fit.rho_c > 0
    data = calibrated_network_dict(small_net_dict(mean_veh_per_h=1200), cal)
    path = write_network_yaml(tmp_path / "calibrated.yaml", data, cal)
    loaded = load_network(path)
    assert np.allclose(loaded.length_km, [round(f.length_km, 4) for f in cal.fits])
    assert np.allclose(loaded.q_c, [round(f.q_c, 1) for f in cal.fits])
    assert calibration_figure(tmp_path / "mfd.png", cal).stat().st_size > 10_000



def test_calibration_spreads_routes_over_every_shortest_path():
    from mfd_model.command import validate_command
    from mfd_sim.sumo.calibration import spread_command

    net = load_network()
    cmd = spread_command(net)
    validate_command(net, cmd)
    k, r = list(net.destinations).index(net.index_of(9)), net.index_of(16)
    shares = {net.region_ids[b]: cmd.route[e, k, 0] for e, (a, b) in enumerate(net.edges) if a == r}
    assert shares == {12: 0.5, 15: 0.5}  # 16 -> 9 is 4 hops either way round
    k2 = list(net.destinations).index(net.index_of(14))
    assert {net.region_ids[b]: cmd.route[e, k2, 0] for e, (a, b) in enumerate(net.edges) if a == r} == {
        12: 0.0, 15: 1.0}
    assert (cmd.route[:, :, 1:] == 0).all() and (cmd.charge[:, :, 1:] == 1).all()  # EVs: as the default
