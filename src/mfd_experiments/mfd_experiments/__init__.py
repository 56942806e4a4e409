"""The case-study experiment (paper Section IV): `mfd-experiment` and `mfd-report`.

Modules: `run` (one run), `executors` (many, in processes or on Dask),
`progress` (the bars), `outputs` (files, metrics table, recomputation from
trajectories, provenance), `figures` (PNG figures), `cli` (the two
commands); `closed_loop` and `lp_model` run a coordinator on the plant or on
the LP's own model.  Usage: docs/experiments.md.
"""

from mfd_experiments.cli import compare_rows, main, recompute_rows, report_main
from mfd_experiments.executors import run_all
from mfd_experiments.outputs import metrics_from_trajectory
from mfd_experiments.run import RunSpec, execute_run

__all__ = [
    "RunSpec",
    "compare_rows",
    "execute_run",
    "main",
    "metrics_from_trajectory",
    "recompute_rows",
    "report_main",
    "run_all",
]
