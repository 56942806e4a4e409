"""Solver routes for the compiled LP, all selectable by name.

cvxpy compiles the DPP problem once; each solve re-applies the parameter
values (cheap: docs/performance.md, Where the time goes) to get the conic data ``A x + s = b`` with
``s`` in {0}^z x R_+^l.  Routes:

* ``highs`` (default): the data are handed to HiGHS directly; singleton rows
  become column bounds, the matrix is passed once and kept, and each re-solve
  only changes bounds, so dual simplex starts from the previous optimal basis
  (still dual feasible: the matrix never changes, and the cost only when the
  long-horizon guide re-prices the terminal values, every few steps);
  when a warm start stalls (``warm_iteration_limit`` simplex iterations), the
  interior point finishes the solve with crossover, and its optimal basis
  seeds the next warm start; a start without a basis (the first solve, or
  after a failed one) runs the dual simplex within ``cold_budget`` iterations,
  then the interior point in the same way.  The budgets count iterations, not seconds, so
  which way a solve goes (and so the plan, where the LP has several optima)
  is the same on an idle and on a loaded machine; ``time_limit_s`` is only
  the real-time safety net, after which the caller falls back (a node), or,
  with ``guard_time_limit_s`` set (an offline run that steps its own plant),
  only the deadline a solve is reported against: the solve then stops at its
  iteration budgets (the interior point's too), or at the guard;
* ``highs-ipm``: HiGHS interior point on the same model, cold every time;
* ``clarabel``: Clarabel on the extracted data (``clarabel.DefaultSolver``),
  its linear solver chosen by Clarabel (``direct_solve_method = "auto"``);
  ``clarabel-qdldl`` / ``clarabel-faer`` name that linear solver;
* ``cvxpy-clarabel`` / ``cvxpy-highs``: the plain ``problem.solve`` routes.

Every route returns a `SolveResult` with the variables as arrays and a
status; it never raises for solver trouble (the caller falls back).  A
programming error (a `TypeError`, `AttributeError`, ... in this code) is not
solver trouble: it propagates, so it is seen instead of silently falling back.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from mfd_coordinator.lp.problem import CoordinatorProblem, LPParameters

IPM = "ipx"  # HiGHS's interior point, named explicitly
ITERATION_LIMIT = "warm start iteration limit"
TIME_LIMIT = "time limit reached"
MAX_ITERATIONS = 2**31 - 1  # HiGHS's default: no limit
CROSSOVER = ("choose", "on", "off")
EDGE_WEIGHTS = {"choose": -1, "dantzig": 0, "devex": 1, "steepest-edge": 2}  # HiGHS's option values
ROUTES = ("highs", "highs-ipm", "clarabel", "clarabel-qdldl", "clarabel-faer", "cvxpy-clarabel", "cvxpy-highs")
# What solver trouble raises: the solvers' own errors (HiGHS and Clarabel raise
# RuntimeError), parameter values cvxpy refuses (ValueError), numerical failure
# An offline run's guard against a hung solver: ten sampling intervals of the
# default case, far beyond any solve measured (the interior point's worst at the
# default horizon is about 25 s, docs/performance.md).
OFFLINE_GUARD_S = 600.0
SOLVER_ERRORS = (cp.error.SolverError, RuntimeError, ValueError, ArithmeticError, np.linalg.LinAlgError, MemoryError)


@dataclass(frozen=True)
class SolverSettings:
    route: str = "highs"
    # the real-time deadline: half the sampling interval of the default case
    # (the coordinator node's default too), so a command is always in time
    time_limit_s: float = 30.0
    # None (a node): a solve stops at time_limit_s and the caller falls back.  A
    # number (an offline run, which steps its plant itself and has no real time to
    # meet): a solve stops only at its iteration budgets, so which solves fall back
    # does not depend on the machine's load, and at this many seconds only as a
    # guard against a hung solver; time_limit_s is then the deadline solves are
    # counted against (the rows' `solves_over_deadline`).
    guard_time_limit_s: float | None = None
    tolerance: float = 1e-7
    # first solve of the warm-started route: "ipm" (then crossover for a basis) or "simplex"
    first_solve: str = "simplex"
    # route "highs": a warm dual simplex that has not finished after this many
    # iterations gives way to a cold interior-point solve (within time_limit_s).
    # Warm re-solves mostly take a few hundred iterations but, in a congested
    # network, a few stall for many thousands; the interior point's time hardly
    # depends on the state.  None: from the LP's size (`warm_budget`).
    warm_iteration_limit: int | None = None
    # route "highs": the same for a dual simplex started without a basis (the
    # first solve, or after a failed one).  None: from the LP's size (`cold_budget`).
    cold_iteration_limit: int | None = None
    # HiGHS's interior point (IPX): at most this many iterations.  It takes 55-110 on
    # this LP (docs/performance.md, The benchmark); the budget makes a solve that
    # would not converge stop after the same work on any machine.
    ipm_iteration_limit: int = 1000
    # HiGHS's dual simplex pricing: "choose" (its default, dual steepest edge
    # here), "devex" or "dantzig"
    dual_edge_weight: str = "choose"
    # HiGHS's dual simplex cost perturbation (its option
    # dual_simplex_cost_perturbation_multiplier; HiGHS's default 1): the perturbation
    # is sized from the largest cost (the held-release weight, 1e6), and 0 halved the
    # warm iterations of heavy / wdm's jammed states (docs/performance.md, Levers measured)
    dual_cost_perturbation: float = 1.0
    # the interior point's crossover to a basic solution, for solves that need no
    # basis after them (route highs-ipm; the warm route's own always runs it):
    # "choose" (only when IPX stops imprecise), "on" or "off"
    crossover: str = "choose"
    threads: int = 1

    def __post_init__(self):
        if self.route not in ROUTES:
            raise ValueError(f"route: unknown solver route {self.route!r} (one of {', '.join(ROUTES)})")
        if not self.time_limit_s > 0:
            raise ValueError(f"time_limit_s: must be positive, got {self.time_limit_s!r}")
        if self.guard_time_limit_s is not None and not self.guard_time_limit_s > 0:
            raise ValueError(f"guard_time_limit_s: must be positive or None, got {self.guard_time_limit_s!r}")
        if self.crossover not in CROSSOVER:
            raise ValueError(f"crossover: {self.crossover!r} (one of {', '.join(CROSSOVER)})")
        if not self.dual_cost_perturbation >= 0:
            raise ValueError(f"dual_cost_perturbation: must be >= 0, got {self.dual_cost_perturbation!r}")
        if self.dual_edge_weight not in EDGE_WEIGHTS:
            raise ValueError(f"dual_edge_weight: {self.dual_edge_weight!r} (one of {', '.join(EDGE_WEIGHTS)})")
        for name in ("warm_iteration_limit", "cold_iteration_limit"):
            limit = getattr(self, name)
            if limit is not None and (not isinstance(limit, (int, np.integer)) or isinstance(limit, bool) or limit < 0):
                raise ValueError(
                    f"{name}: must be a whole number of iterations >= 0 (or None: from the LP's size), got {limit!r}"
                )
        ipm = self.ipm_iteration_limit
        if not isinstance(ipm, (int, np.integer)) or isinstance(ipm, bool) or ipm < 1:
            raise ValueError(f"ipm_iteration_limit: must be a whole number of iterations >= 1, got {ipm!r}")

    @property
    def wall_limit_s(self) -> float:
        """Where a solve stops on the clock: the guard in an offline run, else the deadline."""
        return self.time_limit_s if self.guard_time_limit_s is None else self.guard_time_limit_s

    def offline(self) -> "SolverSettings":
        """These settings for a run that steps its own plant: the clock only guards (`guard_time_limit_s`).

        A guard already set is kept; else `OFFLINE_GUARD_S`, or the deadline if that is longer.
        """
        if self.guard_time_limit_s is not None:
            return self
        return dataclasses.replace(self, guard_time_limit_s=max(OFFLINE_GUARD_S, self.time_limit_s))


# The warm start's default budget grows with the LP: a cold interior point costs
# more, relative to one simplex iteration, the larger the LP. Per variable, with
# a floor for small LPs, as measured on 16 and 144 regions (docs/performance.md,
# Solver budgets).
WARM_ITERATIONS_MIN = 5000
WARM_ITERATIONS_PER_VARIABLE = 0.175


def warm_budget(settings: SolverSettings, variables: int) -> int:
    """The warm start's iteration budget: the setting, or from the LP's size when it is None."""
    if settings.warm_iteration_limit is not None:
        return int(settings.warm_iteration_limit)
    return max(WARM_ITERATIONS_MIN, round(WARM_ITERATIONS_PER_VARIABLE * variables))


# A cold dual simplex (no basis: the first solve, or after a failed warm start)
# is fast from a nearly empty network and slow from a loaded one, so it too
# has a budget, after which the interior point (with crossover, whose basis
# seeds the warm starts) finishes the solve. One iteration per variable lets every
# start from an empty network run through and stops the loaded ones early
# (docs/performance.md, Solver budgets).
COLD_ITERATIONS_PER_VARIABLE = 1.0


def cold_budget(settings: SolverSettings, variables: int) -> int:
    """The iteration budget of a dual simplex started without a basis: the setting, or from the LP's size."""
    if settings.cold_iteration_limit is not None:
        return int(settings.cold_iteration_limit)
    return max(WARM_ITERATIONS_MIN, round(COLD_ITERATIONS_PER_VARIABLE * variables))


@dataclass
class SolveResult:
    status: str  # "optimal" or the reason it is not
    ok: bool
    objective: float = float("nan")
    solve_time_s: float = 0.0  # solver only
    setup_time_s: float = 0.0  # parameter application and data update
    iterations: int = 0
    values: dict = field(default_factory=dict)  # variable name -> array (H, ...)
    # the equality rows' duals, d(optimum)/d(right-hand side) of cvxpy's stuffed
    # A x = b (route highs, when `LPSolver.keep_duals`): `LPSolver.equality_dual`
    row_duals: np.ndarray | None = None
    # the columns' duals (reduced costs): for a column at a bound, d(optimum)/d(that bound)
    # (`LPSolver.bound_dual`)
    col_duals: np.ndarray | None = None
    # how the solution was found: "warm simplex", "cold simplex", "interior point",
    # "interior point after warm stall" / "... after cold stall" (route highs: the
    # simplex ran out of its budget), "... after warm failure" / "... after cold
    # failure" (it stopped without an optimum), or the route's solver
    method: str = ""

    @classmethod
    def from_error(cls, err: BaseException, solve_time_s: float) -> "SolveResult":
        """A solve the solver raised out of: not ok, with the error as its status."""
        return cls(status=f"error: {type(err).__name__}: {err}", ok=False, solve_time_s=solve_time_s)


class LPSolver:
    """Solves one compiled problem again and again with new parameter values."""

    def __init__(self, cpb: CoordinatorProblem, settings: SolverSettings | None = None):
        self.cpb = cpb
        self.settings = settings or SolverSettings()
        self._highs = None
        self._solved_once = False
        self.keep_duals = False  # route highs: return the equality rows' duals (`equality_dual`)
        self._extract_structure()

    def forget_warm_start(self) -> None:
        """The next solve starts cold: no kept model or basis (route highs)."""
        self._highs = None

    @property
    def warm_iteration_limit(self) -> int:
        """Route highs: the warm start's iteration budget for this LP (`warm_budget`)."""
        return warm_budget(self.settings, self._n)

    # -- data extraction -------------------------------------------------------------
    def _problem_data(self) -> dict:
        """c, the objective's constant and b for the current parameter values.

        `apply_parameters` is the cheap part of cvxpy's compilation (a sparse
        product); A never changes, so it is not rebuilt.
        """
        c, d, _, b = self._param_prob.apply_parameters()
        return {"c": np.asarray(c), "offset": float(np.asarray(d).sum()), "b": np.asarray(b)}

    def _extract_structure(self):
        data, _, inv = self.cpb.problem.get_problem_data(cp.CLARABEL)
        self._param_prob = data["param_prob"]
        stuffing = next(i for i in inv if type(i).__name__ == "InverseData" and hasattr(i, "minimize"))
        # the zero cone's rows, constraint after constraint (cvxpy keeps the ids through the chain)
        self._eq_rows, row = {}, 0
        for con in inv[-1]["eq_constr"]:
            self._eq_rows[con.id] = (row, con.shape)
            row += con.size
        self._offsets = {}
        for name, var in self.cpb.vars.items():
            # a zero-size variable (no EV group, no boundary) is dropped by cvxpy: no offset
            self._offsets[name] = (stuffing.var_offsets.get(var.id, 0) if var.size else 0, var.shape)
        A = data["A"].tocsr()
        self._A = A
        self._A_csc = A.tocsc()
        z, nl = data["dims"].zero, data["dims"].nonneg
        self._z = z
        m, nv = A.shape
        if z + nl != m:
            raise RuntimeError("LP expected: only zero and non-negative cones")
        nnz_row = np.diff(A.indptr)
        ineq = np.arange(z, m)
        single = ineq[nnz_row[ineq] == 1]
        self._single_rows = single
        self._single_cols = A.indices[A.indptr[single]]
        self._single_coef = A.data[A.indptr[single]]
        self._keep = np.setdiff1d(np.arange(m), single)
        self._Ak = A[self._keep].tocsc()
        self._n = nv

    def equality_dual(self, res: SolveResult, constraint) -> np.ndarray:
        """d(optimum)/d(rhs) of an equality ``lhs == rhs`` of the problem, shaped like it, from `res`'s row duals.

        cvxpy stuffs ``lhs == rhs`` as ``A x = b`` with b = rhs's constant part, so
        the dual of b is that of the constraint's right-hand side.
        """
        if res.row_duals is None:
            raise ValueError("equality_dual: the solve kept no duals (route highs with keep_duals)")
        start, shape = self._eq_rows[constraint.id]
        size = int(np.prod(shape))
        return np.asarray(res.row_duals[start:start + size]).reshape(shape, order="F")

    def bound_dual(self, res: SolveResult, name: str) -> np.ndarray:
        """d(optimum)/d(bound) of variable `name`'s elements at a bound, 0 elsewhere, shaped like it, from `res`.

        A constraint on one element alone (``var <= c``) is passed to HiGHS as the
        column's bound, so its dual is the column's reduced cost.
        """
        if res.col_duals is None:
            raise ValueError("bound_dual: the solve kept no duals (route highs with keep_duals)")
        return self._unpack(res.col_duals)[name]

    def sizes(self) -> dict:
        return {
            "variables": int(self._n),
            "constraints": int(self._A.shape[0]),
            "nonzeros": int(self._A.nnz),
            "rows_after_bounds": int(len(self._keep)),
        }

    def _bounds(self, b):
        lb = np.full(self._n, -np.inf)
        ub = np.full(self._n, np.inf)
        lim = b[self._single_rows] / self._single_coef
        pos = self._single_coef > 0
        np.minimum.at(ub, self._single_cols[pos], lim[pos])
        np.maximum.at(lb, self._single_cols[~pos], lim[~pos])
        bk = b[self._keep]
        rl = np.where(self._keep < self._z, bk, -np.inf)
        return lb, ub, rl, bk

    def _unpack(self, x) -> dict:
        out = {}
        for name, (off, shape) in self._offsets.items():
            size = int(np.prod(shape))
            out[name] = np.asarray(x[off : off + size]).reshape(shape, order="F")
        return out

    # -- routes ----------------------------------------------------------------------
    def solve(self, values: LPParameters, time_limit_s: float | None = None) -> SolveResult:
        """Solve with `values`; `time_limit_s` overrides the settings' limit for this solve."""
        limit = self.settings.wall_limit_s if time_limit_s is None else float(time_limit_s)
        t0 = time.perf_counter()
        try:
            self.cpb.set_parameters(values)
            route = self.settings.route
            if route.startswith("cvxpy-"):
                return self._solve_cvxpy(route, t0, limit)
            data = self._problem_data()
            if route.startswith("clarabel"):
                return self._solve_clarabel(data, t0, route.partition("-")[2] or "auto", limit)
            if route == "highs-ipm":
                return self._solve_highs(data, t0, warm=False, limit=limit)
            res = self._solve_highs(data, t0, warm=True, limit=limit)
            left = limit - res.solve_time_s
            if res.ok or left <= 0 or res.status == TIME_LIMIT:
                return res
            # a simplex out of its budget, or one that stopped without an optimum
            # ("unknown" came back in 0.04-0.08 s on jammed SUMO states): the interior
            # point from scratch, in the time left, rather than the previous plan; with
            # crossover its solution comes with an optimal basis, which then seeds the
            # next warm start
            cold = self._solve_highs(data, t0, warm=False, limit=left, seed_warm=True)
            cold.solve_time_s += res.solve_time_s
            cold.setup_time_s = res.setup_time_s  # t0 is before the warm attempt, which is solve time
            cold.iterations += res.iterations
            cold.status = cold.status if cold.ok else f"{res.status}, then interior point: {cold.status}"
            why = "stall" if res.status == ITERATION_LIMIT else "failure"
            cold.method = f"interior point after {res.method.split()[0]} {why}"  # warm or cold simplex
            return cold
        except SOLVER_ERRORS as err:
            return SolveResult.from_error(err, time.perf_counter() - t0)

    def _solve_highs(self, data, t0, warm: bool, limit: float, seed_warm: bool = False) -> SolveResult:
        import highspy

        lb, ub, rl, ru = self._bounds(data["b"])
        h = self._highs if warm else None
        has_basis = h is not None
        if h is None:
            h = highspy.Highs()
            h.setOptionValue("output_flag", False)
            h.setOptionValue("threads", self.settings.threads)
            h.setOptionValue("primal_feasibility_tolerance", self.settings.tolerance)
            h.setOptionValue("dual_feasibility_tolerance", self.settings.tolerance)
            lp = highspy.HighsLp()
            lp.num_col_ = self._n
            lp.num_row_ = len(self._keep)
            lp.col_cost_ = data["c"]
            lp.col_lower_ = lb
            lp.col_upper_ = ub
            lp.row_lower_ = rl
            lp.row_upper_ = ru
            lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
            lp.a_matrix_.start_ = self._Ak.indptr
            lp.a_matrix_.index_ = self._Ak.indices
            lp.a_matrix_.value_ = self._Ak.data
            h.passModel(lp)
            self._cost = np.array(data["c"], dtype=float)
            if warm:
                self._highs = h
        else:
            h.changeColsBounds(self._n, np.arange(self._n, dtype=np.int32), lb, ub)
            if not np.array_equal(self._cost, data["c"]):
                # a new terminal pricing: the basis stays primal feasible, HiGHS repairs its dual
                self._cost = np.array(data["c"], dtype=float)
                h.changeColsCost(self._n, np.arange(self._n, dtype=np.int32), self._cost)
            h.changeRowsBounds(len(self._keep), np.arange(len(self._keep), dtype=np.int32), rl, ru)
        if not warm or (not self._solved_once and self.settings.first_solve == "ipm"):
            # "ipx", not "ipm": with the optional highspy-extras installed, "ipm"
            # means HiPO, slower on this LP (docs/performance.md, What mattered)
            h.setOptionValue("solver", IPM)
            # "choose": no crossover when the interior point is accurate (the fast
            # case); crossover when IPX stops imprecise (seen on tiny, degenerate LPs)
            # (and a basis for warm starts when asked for one)
            h.setOptionValue("run_crossover", "on" if seed_warm or warm else self.settings.crossover)
            method = "interior point"
        else:
            h.setOptionValue("solver", "simplex")
            h.setOptionValue("simplex_strategy", 1)  # dual simplex: stays dual feasible after bound changes
            h.setOptionValue("simplex_dual_edge_weight_strategy", EDGE_WEIGHTS[self.settings.dual_edge_weight])
            h.setOptionValue("dual_simplex_cost_perturbation_multiplier", float(self.settings.dual_cost_perturbation))
            method = "warm simplex" if has_basis else "cold simplex"
        # HiGHS counts iterations per run. The simplex gives way to the interior point
        # at its budget (from a basis or cold); the interior point's own budget only
        # stops a solve that would not converge.
        if method == "interior point":
            budget = MAX_ITERATIONS
        else:
            budget = self.warm_iteration_limit if has_basis else cold_budget(self.settings, self._n)
        h.setOptionValue("simplex_iteration_limit", int(budget))
        h.setOptionValue("ipm_iteration_limit", int(self.settings.ipm_iteration_limit))
        # HiGHS measures time_limit against the instance's total run time, which
        # keeps growing across warm re-solves: give each solve its own budget.
        h.setOptionValue("time_limit", float(h.getRunTime() + limit))
        t1 = time.perf_counter()
        h.run()
        t2 = time.perf_counter()
        status = h.getModelStatus()
        info = h.getInfo()
        ok = status == highspy.HighsModelStatus.kOptimal
        stopped = (highspy.HighsModelStatus.kTimeLimit, highspy.HighsModelStatus.kIterationLimit)
        if not ok and warm and status not in stopped:
            # a failed warm start leaves an unknown basis: start cold next time
            # (a stopped one leaves a valid basis, a fine start for the next solve)
            self._highs = None
        if status == highspy.HighsModelStatus.kIterationLimit:
            status_text = ITERATION_LIMIT
        elif status == highspy.HighsModelStatus.kTimeLimit:
            status_text = TIME_LIMIT
        else:
            status_text = "optimal" if ok else h.modelStatusToString(status).lower()
        res = SolveResult(
            status=status_text,
            ok=ok,
            objective=float(info.objective_function_value + data.get("offset", 0.0)) if ok else float("nan"),
            solve_time_s=t2 - t1,
            setup_time_s=t1 - t0,
            iterations=int(info.simplex_iteration_count + info.ipm_iteration_count),
            method=method,
        )
        if ok:
            self._solved_once = True
            solution = h.getSolution()
            res.values = self._unpack(np.asarray(solution.col_value))
            if self.keep_duals:  # equality rows are never singletons: rows 0..z-1 are kept in place
                res.row_duals = np.asarray(solution.row_dual)[: self._z]
                res.col_duals = np.asarray(solution.col_dual)
            if seed_warm and h.getInfo().basis_validity == 1:
                self._highs = h
        return res

    def _solve_clarabel(self, data, t0, direct_solve_method: str, limit: float) -> SolveResult:
        import clarabel

        A = self._A_csc
        P = sp.csc_matrix((self._n, self._n))
        cones = [clarabel.ZeroConeT(self._z), clarabel.NonnegativeConeT(A.shape[0] - self._z)]
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.direct_solve_method = direct_solve_method
        st.time_limit = limit
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = self.settings.tolerance
        t1 = time.perf_counter()
        solver = clarabel.DefaultSolver(P, data["c"], A, data["b"], cones, st)
        sol = solver.solve()
        t2 = time.perf_counter()
        status = str(sol.status)
        ok = status in ("Solved", "SolverStatus.Solved")
        res = SolveResult(
            status="optimal" if ok else status.lower(),
            ok=ok,
            objective=float(sol.obj_val + data.get("offset", 0.0)) if ok else float("nan"),
            solve_time_s=t2 - t1,
            setup_time_s=t1 - t0,
            iterations=int(sol.iterations),
            method=f"clarabel ({direct_solve_method})",
        )
        if ok:
            res.values = self._unpack(np.asarray(sol.x))
        return res

    def _solve_cvxpy(self, route, t0, limit: float) -> SolveResult:
        prob = self.cpb.problem
        if route == "cvxpy-highs":
            opts = {"solver": IPM, "run_crossover": "off", "time_limit": limit,
                    "ipm_iteration_limit": int(self.settings.ipm_iteration_limit)}
            prob.solve(solver=cp.HIGHS, highs_options=opts)
        else:
            prob.solve(solver=cp.CLARABEL, time_limit=limit)
        t1 = time.perf_counter()
        ok = prob.status == cp.OPTIMAL
        stats = prob.solver_stats
        res = SolveResult(
            status="optimal" if ok else str(prob.status),
            ok=ok,
            objective=float(prob.value) if ok else float("nan"),
            solve_time_s=float(stats.solve_time or (t1 - t0)),
            setup_time_s=max(0.0, (t1 - t0) - float(stats.solve_time or 0.0)),
            iterations=int(stats.num_iters or 0),
            method=route,
        )
        if ok:
            res.values = {
                name: np.asarray(var.value) if var.size else np.zeros(var.shape) for name, var in self.cpb.vars.items()
            }
        return res
