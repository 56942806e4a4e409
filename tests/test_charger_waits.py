"""The column `max_wait_beside_free_chargers_steps`: queued EVs next to free chargers of their own station.

Hand-computed cases for the count, and a run on a line whose middle region is a
saturated bottleneck (the case the column exists for: a plan that keeps
postponing a connection so that the release falls beyond its horizon), where
the row, the saved trajectory and the plant's records must agree, and where
the coordinator's station hold limit bounds the column.
"""

from types import SimpleNamespace

import numpy as np
import pytest

from mfd_bags.evaluate import recorded_config
from mfd_coordinator.config import CoordinatorConfig
from mfd_experiments.outputs import metrics_from_trajectory
from mfd_experiments.run import RunSpec, execute_run
from mfd_model.command import connecting_at, default_command
from mfd_model.metrics import longest_wait_beside_free_chargers
from mfd_model.network import network_from_dict
from netfactory import line_dict


def test_a_station_counts_only_while_it_has_both_a_queue_and_a_free_charger():
    chargers = np.array([2.0, 3.0])
    # station 0: queued for steps 0-3, a charger free at steps 1, 2 and 3 (full at step 0)
    # station 1: chargers free throughout, a queue only at steps 0 and 3
    queue = np.array([[1.0, 1.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    charging = np.array([[2.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert longest_wait_beside_free_chargers(queue, charging, chargers) == 3
    # a run is per station: station 1's steps 0 and 3 do not join station 0's
    assert longest_wait_beside_free_chargers(queue[:, 1:], charging[:, 1:], chargers[1:]) == 1
    # full chargers, or no queue, never count; rounding is not waiting
    assert longest_wait_beside_free_chargers([[5.0]], [[2.0]], [2.0]) == 0
    assert longest_wait_beside_free_chargers([[0.0], [0.0]], [[0.0], [0.0]], [2.0]) == 0
    assert longest_wait_beside_free_chargers([[1e-9]] * 4, [[0.0]] * 4, [2.0]) == 0
    assert longest_wait_beside_free_chargers(np.zeros((0, 2)), np.zeros((0, 2)), chargers) == 0


@pytest.fixture(scope="module")
def bottleneck():
    """Origin 1 -> 2 -> 3: region 2 passes half of the demand and is the only one with chargers."""
    groups = [{"name": "g0", "charging_steps": 0, "share": 0.9}, {"name": "ev5", "charging_steps": 5, "share": 0.1}]
    scenarios = {"s": {"ramp_up_end_min": 10, "plateau_end_min": 60, "end_min": 80, "mean_veh_per_h": 1500}}
    return network_from_dict(line_dict(3, groups=groups, sampling_time_s=60, max_run_min=300, scenarios=scenarios,
                                       region={"chargers": 0.0, "queue": 0.0},
                                       regions={2: {"q_c": 900.0, "chargers": 60.0, "queue": 200.0}}))


def test_the_row_the_trajectory_and_the_records_agree_on_a_saturated_bottleneck(bottleneck):
    net = bottleneck
    out = execute_run(net, RunSpec("s", CoordinatorConfig().replace(strategy="sp")))
    traj = out.trajectory
    assert out.row["all_exited"]
    queue, charging = traj["queue"], traj["charging"]
    # the plant's records, counted here by hand: station 2's longest run of steps with
    # EVs queued while one of its 60 chargers was free
    idle = (queue[:, 1] > 1e-6) & (net.chargers[1] - charging[:, 1] > 1e-6)
    longest = run = 0
    for now in idle:
        run = run + 1 if now else 0
        longest = max(longest, run)
    assert out.row["max_wait_beside_free_chargers_steps"] == longest
    assert metrics_from_trajectory(traj)["max_wait_beside_free_chargers_steps"] == longest
    np.testing.assert_array_equal(traj["chargers"], net.chargers)
    # a trajectory saved before the stations' chargers were cannot tell: not a claim of "never"
    older = {k: v for k, v in traj.items() if k != "chargers"}
    assert metrics_from_trajectory(older)["max_wait_beside_free_chargers_steps"] == -1


def test_a_queue_cost_makes_sp_connect_beside_free_chargers_on_a_saturated_bottleneck(bottleneck):
    # without it every plan connects the queued EVs one step later (docs/performance.md,
    # EVs queued beside free chargers); with it they connect as soon as a charger is free
    waits = {}
    for cost in (0.0, 0.3):
        config = CoordinatorConfig().replace(strategy="sp", queue_cost=cost, station_hold_limit=None)
        out = execute_run(bottleneck, RunSpec("s", config))
        assert out.row["all_exited"]
        waits[cost] = out.row["max_wait_beside_free_chargers_steps"], out.row["avg_total_min"]
    assert waits[0.0][0] > 50
    assert waits[0.3][0] <= 10
    assert waits[0.3][1] <= 1.01 * waits[0.0][1]  # and no worse in total time


@pytest.mark.parametrize("limit, most", [(None, None), (10, 10), (3, 3), (0, 0)])
def test_the_hold_limit_bounds_how_long_sp_keeps_evs_beside_free_chargers_on_a_saturated_bottleneck(
        bottleneck, limit, most):
    out = execute_run(bottleneck, RunSpec("s", CoordinatorConfig().replace(strategy="sp", station_hold_limit=limit)))
    row = out.row
    assert row["all_exited"]
    assert row["conservation_max_rel_error"] < 1e-9
    if most is None:  # the LP alone postpones the connections for most of the run
        assert row["max_wait_beside_free_chargers_steps"] > 50
    else:
        assert row["max_wait_beside_free_chargers_steps"] == most


def test_a_command_connecting_at_a_station_changes_only_its_station_shares(bottleneck):
    cmd = default_command(bottleneck)
    cmd.queue_release[:] = 0.25
    cmd.connect[:] = 0.5
    out = connecting_at(cmd, np.array([False, True, False]))
    assert out is not cmd
    np.testing.assert_array_equal(out.queue_release[1], 1.0)
    np.testing.assert_array_equal(out.connect[1], 1.0)
    np.testing.assert_array_equal(out.queue_release[[0, 2]], 0.25)
    np.testing.assert_array_equal(out.connect[[0, 2]], 0.5)
    np.testing.assert_array_equal(cmd.connect, 0.5)  # the plan's own command stays as planned
    for name in ("admission", "route", "charge", "exit"):
        np.testing.assert_array_equal(getattr(out, name), getattr(cmd, name))
    assert connecting_at(cmd, np.zeros(3, dtype=bool)) is cmd


@pytest.mark.parametrize("bad", [-1, 2.5, True, "10"])
def test_a_hold_limit_that_is_not_a_whole_number_of_steps_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="station_hold_limit"):
        CoordinatorConfig(station_hold_limit=bad)
    with pytest.raises(ValueError, match="station_hold_limit"):
        CoordinatorConfig.from_dict({"station_hold_limit": bad})


@pytest.mark.parametrize("limit", [None, 0, 7])
def test_the_hold_limit_travels_in_the_configuration_json(limit):
    text = CoordinatorConfig(station_hold_limit=limit).to_json()
    assert CoordinatorConfig.from_json(text).station_hold_limit == limit
    assert CoordinatorConfig().station_hold_limit == 10


def test_a_bag_recorded_before_the_hold_limit_replays_without_one():
    older = CoordinatorConfig().as_dict()
    del older["station_hold_limit"]
    assert recorded_config(SimpleNamespace(config=older, commands={})).station_hold_limit is None
    assert recorded_config(SimpleNamespace(config=None, commands={})).station_hold_limit is None
    now = CoordinatorConfig().as_dict()
    assert recorded_config(SimpleNamespace(config=now, commands={})).station_hold_limit == 10
