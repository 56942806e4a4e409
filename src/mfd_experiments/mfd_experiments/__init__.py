"""The case-study experiment (paper Section IV): `mfd-experiment` and `mfd-report`.

Modules: `runs` (one run, many in parallel, progress bars), `outputs` (files,
metrics table, recomputation from trajectories, provenance), `figures` (PNG
figures), `cli` (the two commands).  Usage: docs/experiments.md.
"""

from mfd_experiments.cli import compare_rows, main, recompute_rows, report_main
from mfd_experiments.outputs import metrics_from_trajectory
from mfd_experiments.runs import RunSpec, execute_run, run_all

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
