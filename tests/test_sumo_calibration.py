"""MFD calibration from SUMO: the triangular fit, the capacities of entries and boundaries, the cut rule, and a
network file load_network accepts."""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("libsumo")

from mfd_model.network import ConfigError, load_network, network_from_dict  # noqa: E402
from mfd_sim.sumo.calibration import (  # noqa: E402
    B_BOUNDARY,
    B_CRITICAL,
    B_ENTRY,
    CUT_WINDOWS,
    LevelRun,
    LoadingLevel,
    calibrate,
    calibrated_network_dict,
    calibration_figure,
    entry_saturated,
    fit_runs,
    fit_triangular,
    gridlocked,
    loading_network,
    loading_phase,
    loading_split,
    saturated_capacity,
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


# A triangular MFD whose numbers can be checked by hand: v_f = 30 km/h, q_c = 1800 veh/h, so rho_c = 60 veh/km;
# rho_J = 240 veh/km (w = 10 km/h).  With alpha = 0.25 the boundary law is B_max up to alpha rho_J = 60 veh/km,
# then B_max (1 - rho / 240) / 0.75: 5/6 of it at 90, 2/3 at 120, 1/2 at 150, 1/3 at 180 veh/km.
L_KM, V_F, Q_C, RHO_J = 0.5, 30.0, 1800.0, 240.0
# one window a step (window=1): the free branch, three windows at capacity, the congested branch
RHO = np.array([10, 20, 30, 40, 50, 60, 60, 60, 90, 120, 150, 180, 200, 210, 220, 230], dtype=float)
STREETS = 8  # departure streets per region


def law(rho):
    """The boundary law's shape B / B_max at the hand-checked MFD (alpha = 0.25, rho_J = 240)."""
    return np.minimum(1.0, (1.0 - rho / RHO_J) / 0.75)


def synthetic_run(net, entry=None, saturated_entry=(), boundary=None, queued=()) -> LevelRun:
    """One loading run on the hand-checked MFD in every region, per step (K = len(RHO)).

    `entry[r]`, `boundary[e]`: flows (veh/h) per step; others 300 veh/h.  `saturated_entry`:
    (region, step) where the insertion backlog holds a vehicle per departure street;
    `queued`: (edge, step) where the boundary streets are queued.
    """
    K, R, E = len(RHO), net.n_regions, len(net.edges)
    ts_h = net.ts_h
    admitted = np.full((K, R), 300.0 * ts_h)
    transfers = np.full((K, E), 300.0 * ts_h)
    for r, flow in (entry or {}).items():
        admitted[:, r] = np.asarray(flow) * ts_h
    for e, flow in (boundary or {}).items():
        transfers[:, e] = np.asarray(flow) * ts_h
    backlog = np.zeros((K, R))
    for r, k in saturated_entry:
        backlog[k, r] = STREETS
    share = np.zeros((K, E))
    for e, k in queued:
        share[k, e] = 0.6
    visits = 100.0
    return LevelRun(LoadingLevel(1.0), np.tile(RHO[:, None] * L_KM, (1, R)),
                    np.tile(triangle(RHO, V_F, Q_C, RHO_J)[:, None] * ts_h, (1, R)), transfers, admitted, backlog,
                    np.full(R, float(STREETS)), share, np.full(R, L_KM * visits), np.full(R, visits), 0.0, K, 0.0, 0.0)


def into(net, r):
    return [e for e, (a, b) in enumerate(net.edges) if b == r]


def test_fit_returns_a_known_mfd_and_a_saturated_entry_capacity_exactly():
    net = small_net()  # origins: regions 1 and 4 (indices 0 and 3)
    # region 1's entry: backlogged from step 5 on, so saturated (backlog at the start and the end of the step)
    # in steps 6-15.  B_max = 1200 veh/h: 1200 twice on the law's plateau (60 veh/km), then 1000, 800, 600
    # where the law gives 5/6, 2/3, 1/2 of it.  The five steps from 180 veh/km on (a third of B_max and less)
    # are too deep in the jam to read: 600 there would read 1800 to 10800.  Step 5 took 1500 in a burst
    # into streets that had no backlog when it began
    flow = np.full(len(RHO), 300.0)
    flow[5:] = [1500, 1200, 1200, 1000, 800, 600, 600, 600, 600, 600, 600]
    run = synthetic_run(net, entry={0: flow}, saturated_entry=[(0, k) for k in range(5, len(RHO))])
    cal = fit_runs(net, [run], window=1)
    fit = cal.fits[0]
    assert fit.length_km == pytest.approx(L_KM, rel=1e-12)
    assert fit.v_f == pytest.approx(V_F, rel=1e-9)
    assert fit.q_c == pytest.approx(Q_C, rel=1e-12)  # three windows at capacity hold the 95th percentile
    assert fit.rho_c == pytest.approx(60.0, rel=1e-9)
    assert fit.rho_j_measured and fit.rho_j == pytest.approx(RHO_J, rel=1e-9)  # the congested windows' line
    # the median of flow / law over the saturated steps: 1200 five times (1000 without dividing by the law,
    # 1500 with the readings deep in the jam)
    assert fit.b_max_rule == B_ENTRY and fit.b_max == pytest.approx(1200.0, rel=1e-9)
    assert fit.b_boundary is None  # no boundary into it was queued
    assert cal.fits[1].b_max_rule == B_CRITICAL  # nothing saturated there


def test_an_origin_takes_its_entry_capacity_and_other_regions_their_boundaries():
    net = small_net()
    rho = RHO
    sat = np.arange(6, 11)  # steps at 60, 60, 90, 120, 150 veh/km

    def at(b_max):
        flow = np.full(len(rho), 300.0)
        flow[sat] = b_max * law(rho[sat])
        return flow

    e_into_1, e_into_4 = into(net, 0)[0], into(net, 3)[0]
    e_into_2 = into(net, 1)[0]
    run = synthetic_run(
        net,
        entry={0: at(1200.0), 1: at(1500.0)},  # region 2 is no origin of the file: its entry is not its B_max
        saturated_entry=[(r, k) for r in (0, 1) for k in range(5, 11)],
        boundary={e_into_1: at(700.0), e_into_2: at(900.0), e_into_4: at(1000.0)},
        queued=[(e, k) for e in (e_into_1, e_into_2, e_into_4) for k in sat])
    fits = fit_runs(net, [run], window=1).fits
    assert (fits[0].b_max_rule, fits[0].b_max) == (B_ENTRY, pytest.approx(1200.0))
    assert fits[0].b_boundary == pytest.approx(700.0)
    assert (fits[1].b_max_rule, fits[1].b_max) == (B_BOUNDARY, pytest.approx(900.0))
    assert fits[1].b_entry == pytest.approx(1500.0)
    assert fits[2].b_max_rule == B_CRITICAL
    # region 4 is an origin whose entry never saturated: its boundary's capacity is measured, the entry's is not
    assert (fits[3].b_max_rule, fits[3].b_max, fits[3].b_entry) == (B_BOUNDARY, pytest.approx(1000.0), None)


def test_where_no_capacity_was_reached_b_max_is_the_critical_flow_and_the_file_says_so(tmp_path):
    net = small_net()
    flow = np.linspace(100.0, 1300.0, len(RHO))  # the entry follows its demand: no backlog, no queue
    cal = fit_runs(net, [synthetic_run(net, entry={0: flow})], window=1)
    fit = cal.fits[0]
    assert fit.b_max_rule == B_CRITICAL and fit.b_entry is None and fit.b_boundary is None
    # the fitted q_c (1800 here), not the busiest flow seen (1240), which is kept beside it
    assert fit.b_max == fit.q_c == pytest.approx(Q_C, rel=1e-12)
    assert fit.b_observed == pytest.approx(np.percentile(flow, 95))
    assert any("region 1: neither its entry nor a boundary into it saturated" in n for n in cal.notes)
    data = calibrated_network_dict(small_net_dict(), cal)
    assert data["regions"][0]["b_max"] == pytest.approx(Q_C)
    text = write_network_yaml(tmp_path / "calibrated.yaml", data, cal).read_text()
    assert f"# region 1: neither its entry nor a boundary into it saturated; B_max is its q_c (observed up to " \
           f"{np.percentile(flow, 95):.0f} veh/h, a lower bound of the capacity)" in text
    assert "capacity, read where" not in text
    assert load_network(tmp_path / "calibrated.yaml").b_max[0] == pytest.approx(round(fit.b_max, 1))


def test_an_entry_is_saturated_where_its_backlog_held_a_vehicle_per_street_all_through_the_step():
    backlog = np.array([[0, 9], [8, 9], [8, 3], [20, 9], [7, 9]], dtype=float)  # (steps, regions)
    full = entry_saturated(backlog, np.array([8.0, 8.0]))
    # region 1: not in step 0 (none waiting) nor 1 (none at its start: a burst), then 2 and 3, not 4 (7 < 8)
    assert full[:, 0].tolist() == [False, False, True, True, False]
    assert full[:, 1].tolist() == [False, True, False, False, True]  # step 0: nothing known before the run


def test_a_capacity_is_the_median_reading_of_enough_saturated_steps():
    rho = np.full(6, 30.0)  # on the law's plateau: a reading is the flow
    flow = np.array([1100, 1250, 1200, 1150, 1300, 2400.0])  # noise, and a step that took a burst
    assert saturated_capacity(flow, rho, np.ones(6, bool), RHO_J, 0.25) == pytest.approx(1225.0)
    assert saturated_capacity(flow, rho, np.arange(6) < 4, RHO_J, 0.25) is None  # 4 steps: too few


def test_loading_and_unloading_windows_are_told_apart():
    n = np.array([10, 20, 30, 40, 30, 20, 10, 10, 10], dtype=float)
    assert loading_phase(n).tolist() == [1, 1, 1, 0, -1, -1, -1, 0, 0]  # the top and the flat tail hold
    two = np.stack([n, n[::-1]], axis=1)  # per region (columns)
    assert loading_phase(two)[:, 1].tolist() == [0, 0, 1, 1, 1, 0, -1, -1, -1]
    assert loading_phase(np.array([100.0, 101.0, 102.0])).tolist() == [0, 0, 0]  # 1 % a window: holding


def test_the_cut_rule_stops_a_gridlocked_run_only():
    R, step_min = 4, 1.0
    load = np.linspace(10, 300, 6)[:, None] * np.ones(R)  # windows filling up, flowing
    jam = np.full((CUT_WINDOWS + 1, R), 400.0)
    n = np.vstack([load, jam])
    stuck = np.vstack([np.full((6, R), 60.0), np.full((CUT_WINDOWS + 1, R), 2.0)])  # 2 veh/step of 1600
    # the first window of the jam still differs from the last filling one: the cut comes after K more
    assert not gridlocked(n[:-1], stuck[:-1], CUT_WINDOWS, step_min)
    assert gridlocked(n, stuck, CUT_WINDOWS, step_min)
    assert not gridlocked(n, stuck, 0, step_min)  # 0: never cut
    flowing = np.vstack([np.full((6, R), 60.0), np.full((CUT_WINDOWS + 1, R), 100.0)])  # 4 steps to leave
    assert not gridlocked(n, flowing, CUT_WINDOWS, step_min)
    growing = n.copy()
    growing[-1] *= 1.2  # still filling: not flat
    assert not gridlocked(growing, stuck, CUT_WINDOWS, step_min)
    assert not gridlocked(np.zeros_like(n), np.zeros_like(n), CUT_WINDOWS, step_min)  # empty is not gridlock


def test_origin_heavy_loading_gives_the_origins_their_weight():
    net = small_net()
    sc = loading_network(net, "short", origin_weight=4.0).scenario("short")
    rows = sc.od_split.sum(axis=1)
    assert sc.od_split.sum() == pytest.approx(1.0)
    assert rows.tolist() == pytest.approx([0.4, 0.1, 0.1, 0.4])  # origins 1 and 4: 4 x the others
    assert np.allclose(sc.od_split, rows[:, None] / 4)  # destinations spread evenly
    assert LoadingLevel.of((2, 8)).label == "x2 o8" and LoadingLevel.of(2).name == "level_2"


def test_neighbours_loading_sends_every_trip_over_exactly_one_boundary():
    net = small_net()  # 2 x 2: every region has two neighbours, origins 1 and 4
    od = loading_split(net, origin_weight=4.0, pattern="neighbours")
    assert od.sum() == pytest.approx(1.0)
    assert od.sum(axis=1).tolist() == pytest.approx([0.4, 0.1, 0.1, 0.4])  # the rows keep the origins' weight
    # region 1 (index 0) neighbours 2 and 3, never itself nor the diagonal 4: a 2 x 2 grid's hand count
    assert od[0].tolist() == pytest.approx([0.0, 0.2, 0.2, 0.0])
    hops = np.zeros_like(od, dtype=bool)
    hops[net.edges[:, 0], net.edges[:, 1]] = True
    assert np.all(od[~hops] == 0) and np.all(od[hops] > 0)
    sc = loading_network(net, "short", pattern="neighbours").scenario("short")
    assert np.allclose(sc.od_split, hops / hops.sum())  # weight 1: every trip alike
    level = LoadingLevel.of((3, 1, "neighbours"))
    assert (level.label, level.name) == ("x3 nb", "level_3_nb")
    assert (LoadingLevel.of((3, 2, "spread")).label, LoadingLevel.of(3).name) == ("x3 o2", "level_3")
    islands = dataclasses.replace(net, edges=net.edges[:0])
    with pytest.raises(ConfigError, match=r"levels: a neighbours level .* regions \[1, 2, 3, 4\] share none"):
        loading_split(islands, pattern="neighbours")


def test_bad_levels_and_window_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="levels"):
        calibrate(small_net(), "short", tmp_path, levels=(0.0,))
    with pytest.raises(ConfigError, match="window"):
        calibrate(small_net(), "short", tmp_path, levels=(1.0,), window=0)
    with pytest.raises(ConfigError, match="levels: a level's origin_weight"):
        calibrate(small_net(), "short", tmp_path, levels=((2.0, -1.0),))
    with pytest.raises(ConfigError, match="levels: a level is given twice"):
        calibrate(small_net(), "short", tmp_path, levels=(2.0, (2.0, 1.0)))
    with pytest.raises(ConfigError, match="levels: a level's pattern must be one of spread, neighbours"):
        calibrate(small_net(), "short", tmp_path, levels=((2.0, 1.0, "ring"),))
    with pytest.raises(ConfigError, match="cut_windows"):
        calibrate(small_net(), "short", tmp_path, levels=(1.0,), cut_windows=-1)


@pytest.mark.slow
def test_calibration_of_the_small_case_writes_a_loadable_network_and_a_figure(tmp_path):
    from mfd_experiments.executors import process_map

    net = network_from_dict(small_net_dict(mean_veh_per_h=1200))
    layout = GridLayout(block=2, spacing_m=300.0, speed_mps=8.33)
    # three spread levels, and one where the origins (regions 1 and 4) send 8 x what the others do
    levels = (0.5, 1.0, 2.0, (8.0, 8.0))
    with process_map(2) as level_map:  # two SUMOs side by side, one per worker process
        cal = calibrate(net, "short", tmp_path, levels=levels, layout=layout, seed=2, window=1, map_jobs=level_map)
    assert [r.level.label for r in cal.levels] == ["x0.5", "x1", "x2", "x8 o8"]  # in the order given
    for run in cal.levels:  # uncontrolled runs to the end: every vehicle served
        assert run.exited == run.requested > 0 and run.cut == ""
        # vehicles that left a region = transfers + station entries + exits, so at least the transfers
        assert run.outflow.sum() >= run.transfers.sum() > 0
    for fit in cal.fits:
        # a visit is at least a part of one 300 m block street, at most the region's 8 streets end to end
        assert 0.1 < fit.length_km < 8 * 0.3
        assert fit.q_c > 0 and fit.rho_j > fit.rho_c > 0
    spread_entries = np.concatenate([r.admitted[:, [0, 3]] for r in cal.levels[:3]]) / net.ts_h
    for o in (0, 3):
        # the origin-heavy run saturated the origins' entries: a capacity, above every flow they took when
        # their demand was a quarter of the total (the spread levels: an observed flow, below the capacity)
        assert cal.levels[3].entry_full[:, o].any() and not any(r.entry_full[:, o].any() for r in cal.levels[:3])
        assert cal.fits[o].b_max_rule == B_ENTRY and cal.fits[o].b_max > spread_entries.max()
    data = calibrated_network_dict(small_net_dict(mean_veh_per_h=1200), cal)
    path = write_network_yaml(tmp_path / "calibrated.yaml", data, cal)
    assert "# B_max is its entry's capacity, read where the entry saturated: regions [1, 4]" in path.read_text()
    loaded = load_network(path)
    assert np.allclose(loaded.length_km, [round(f.length_km, 4) for f in cal.fits])
    assert np.allclose(loaded.q_c, [round(f.q_c, 1) for f in cal.fits])
    assert np.allclose(loaded.b_max, [round(f.b_max, 1) for f in cal.fits])
    assert calibration_figure(tmp_path / "mfd.png", cal).stat().st_size > 10_000


@pytest.mark.slow
def test_levels_run_side_by_side_measure_what_they_measure_one_after_the_other(tmp_path):
    from mfd_experiments.executors import process_map

    net = network_from_dict(small_net_dict(mean_veh_per_h=1200))
    layout = GridLayout(block=2, spacing_m=300.0, speed_mps=8.33)
    serial = calibrate(net, "short", tmp_path / "serial", levels=(0.5, 1.0), layout=layout, seed=2, window=1,
                       max_steps=6)
    with process_map(2) as level_map:
        parallel = calibrate(net, "short", tmp_path / "parallel", levels=(0.5, 1.0), layout=layout, seed=2,
                             window=1, max_steps=6, map_jobs=level_map)
    for a, b in zip(serial.levels, parallel.levels):
        assert a.steps == b.steps == 6
        for name in ("n", "outflow", "transfers", "admitted", "backlog", "queued"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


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
