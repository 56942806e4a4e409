"""The LP on non-uniform stages: one step each first, longer ones later."""

import numpy as np
import pytest

from mfd_coordinator.coordinator import Coordinator
from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.problem import build_problem
from mfd_coordinator.lp.settings import ProblemSettings
from mfd_coordinator.lp.solvers import LPSolver
from mfd_coordinator.lp.stages import _release_matrix, _shift_matrix, stage_lengths, stage_starts, stage_sums
from mfd_experiments.cli import main as experiment_main
from mfd_experiments.closed_loop import run_closed_loop
from mfd_model.network import network_from_dict
from mfd_model.state import empty_state
from mfd_sim.plant import Plant
from netfactory import single_dict


def test_stage_lengths_cover_the_horizon():
    assert stage_lengths(60, 10, 4) == (1,) * 10 + (4,) * 12 + (2,)
    assert stage_lengths(20, None, 4) == (1,) * 20
    assert stage_lengths(20, 25, 4) == (1,) * 20
    assert stage_lengths(12, 4, 4) == (1,) * 4 + (4, 4)
    s = ProblemSettings(horizon=60, fine_steps=10, coarse_step=4)
    assert sum(s.stages) == 60 and len(s.stages) == 23 and s.plan_steps == 10
    assert ProblemSettings(horizon=20).plan_steps == 20
    with pytest.raises(ValueError, match="coarse_step"):
        ProblemSettings(coarse_step=0)
    with pytest.raises(ValueError, match="fine_steps"):
        ProblemSettings(fine_steps=0)


def test_stage_sums_and_starts():
    stages = (1, 1, 3, 2)
    np.testing.assert_array_equal(stage_starts(stages), [0, 1, 2, 5])
    per_step = np.arange(7.0)[:, None]
    np.testing.assert_array_equal(stage_sums(stages) @ per_step, [[0], [1], [2 + 3 + 4], [5 + 6]])


def test_a_connection_is_released_in_the_stage_holding_its_due_step():
    stages, taus = (1, 1, 3, 2), np.array([2, 4])
    K, V = len(stages), len(taus)
    rel = _release_matrix(stages, taus).toarray().reshape(K, V, K, V)
    # tau 2: stage 0 (step 0) -> step 2, stage 2; stage 1 -> step 3, stage 2; stage 2 (step 2) -> step 4,
    # stage 2 again; stage 3 (step 5) -> step 7, past the horizon
    assert [(k, kk) for k in range(K) for kk in range(K) if rel[k, 0, kk, 0]] == [(2, 0), (2, 1), (2, 2)]
    # tau 4: stage 0 -> step 4, stage 2; stage 1 -> step 5, stage 3; stage 2 -> step 6, stage 3
    assert [(k, kk) for k in range(K) for kk in range(K) if rel[k, 1, kk, 1]] == [(2, 0), (3, 1), (3, 2)]
    assert rel[:, 0, :, 1].sum() == 0 and rel[:, 1, :, 0].sum() == 0  # groups never mix
    # one-step stages: the plain shift by tau
    one = (1,) * 6
    np.testing.assert_array_equal(_release_matrix(one, taus).toarray(), _shift_matrix(6, taus).toarray())


def _one_region(n0):
    g0 = [{"name": "g0", "charging_steps": 0, "share": 1.0}]
    net = network_from_dict(single_dict(groups=g0, sampling_time_s=60.0))
    s = empty_state(net)
    s.n[0, 0, 0] = n0
    return net, s


def test_a_coarse_stage_moves_its_steps_worth_of_flow():
    # One congested region (L = 1 km, T_s = 60 s) holding 120 vehicles: in step 0 it
    # sends Q(120) T_s = (1800 - 18 * 90) / 60 = 3 vehicles, leaving 117. A stage of
    # 3 steps then sends 3 times the congested bound at its start,
    # 3 * ((1800 + 18 * 30) / 60 - 18 / 60 * 117) = 3 * 3.9 = 11.7, leaving 105.3,
    # which counts 3 times in the objective: 117 + 3 * 105.3.
    net, s = _one_region(120.0)
    lp = build_problem(net, ProblemSettings(horizon=4, fine_steps=1, coarse_step=3, transfer_cost=0.0))
    par = lp_parameters(net, lp.layout, s, np.zeros((4, 1, 1, 1)), 4)
    res = LPSolver(lp).solve(par)
    assert res.ok, res.status
    np.testing.assert_allclose(res.values["exit"][:, 0], [3.0, 11.7], atol=1e-6)
    np.testing.assert_allclose(res.values["n"][:, 0], [117.0, 105.3], atol=1e-6)
    assert res.objective == pytest.approx(117.0 + 3 * 105.3, abs=1e-5)


def test_a_plan_on_stages_commands_only_its_one_step_stages():
    net, s = _one_region(90.0)
    coord = Coordinator(net, ProblemSettings(horizon=12, fine_steps=4, coarse_step=4))
    assert len(coord.cpb.settings.stages) == 6
    plant = Plant(net, state=s)
    coord.step(plant.state, np.zeros((12, 1, 1, 1)))
    assert len(coord.plan.commands) == 4 and coord.plan.predicted_vehicles.shape == (4, 1)
    with pytest.raises(ValueError, match="control_period"):
        Coordinator(net, ProblemSettings(horizon=12, fine_steps=4, coarse_step=4), control_period=5)


def test_closed_loop_on_stages_serves_every_vehicle_and_conserves_them():
    from test_coordinator_lp import uncongested_grid

    net = uncongested_grid()
    sc = net.scenario(list(net.scenarios)[0])
    res = run_closed_loop(net, sc, ProblemSettings(horizon=16, fine_steps=6, coarse_step=5))
    assert res.metrics.vehicles_exited == pytest.approx(res.metrics.vehicles_requested, rel=1e-6)
    assert res.metrics.conservation_max_rel_error < 1e-9
    assert all(st.source == "solve" for st in res.statuses)


def test_the_experiment_refuses_stages_it_cannot_execute(tmp_path, capsys):
    assert experiment_main(["--mode", "open-loop", "--fine-steps", "5", "--out", str(tmp_path)]) == 2
    assert "--fine-steps" in capsys.readouterr().err
    args = ["--fine-steps", "3", "--coarse-step", "4", "--control-period", "5", "--out", str(tmp_path)]
    assert experiment_main(args) == 2
    assert "--control-period" in capsys.readouterr().err
