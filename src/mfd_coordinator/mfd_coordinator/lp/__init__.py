"""The coordinator's linear program: index map, problem, solver routes, plan -> command, inputs.

* `index_map`: the LP's index map (layers, edges, EV layers) and incidence matrices;
* `settings`: the problem's settings (`ProblemSettings`), strategies and default horizon;
* `stages`: the horizon's stages and the matrices between steps and stages;
* `terminal`: the terminal cost-to-go and clearance bounds at the horizon's end;
* `problem`: the DPP problem in cvxpy (docs/model.md §4), its parameters and its build;
* `solvers`: the solver routes (HiGHS warm simplex by default) behind `LPSolver`;
* `plan`: an LP solution turned into plant commands;
* `inputs`: the LP's parameter values from a measured plant state and a forecast.

No ROS here: the rolling horizon (`mfd_coordinator.coordinator`) and the node
(`mfd_coordinator.ros`) are built on it.
"""

from mfd_coordinator.lp.index_map import IndexMap, build_index_map
from mfd_coordinator.lp.inputs import lp_parameters
from mfd_coordinator.lp.plan import Plan, PlannedCommands
from mfd_coordinator.lp.problem import CoordinatorProblem, LPParameters, build_problem
from mfd_coordinator.lp.settings import DEFAULT_HORIZON, STRATEGIES, ProblemSettings
from mfd_coordinator.lp.solvers import ROUTES, LPSolver, SolveResult, SolverSettings

__all__ = [
    "DEFAULT_HORIZON",
    "ROUTES",
    "STRATEGIES",
    "CoordinatorProblem",
    "LPParameters",
    "LPSolver",
    "IndexMap",
    "Plan",
    "PlannedCommands",
    "ProblemSettings",
    "SolveResult",
    "SolverSettings",
    "build_index_map",
    "build_problem",
    "lp_parameters",
]
