"""GPI refinement study: what a finer grid buys each way of solving the MDP.

    python -m studies.gpi_refinement                     # 5 grids, 3 methods, seeds 0-19
    python -m studies.gpi_refinement --quick             # smoke run: tiny MDPs
    python -m studies.gpi_refinement --methods continuous --sizes 41x41x24 --seeds 0-99

Each GPI method (the seed's grid policy, its lookahead, and the continuous-value GPI) is
built on each state grid ``n_x x n_y x n_theta`` (``--sizes``), once, before the runs
(:mod:`~studies.gpi_refinement.builds`: the build and solve time and the peak memory,
as they were when the value was solved), then run on the seeds beside the CEC reference
``nlp-ipopt``. Per method and grid the report gives the aligned error, the realised
discounted cost under the shared weights (from t = 0 and averaged over start times),
the problem-weight cost, each paired with the reference on the same seeds, the build,
the memory and the step time, as a table (CSV and LaTeX) and a figure against the grid's
states.

The study's folder ``<out>/<name>/`` (default ``runs/gpi_refinement-<scenario>``) holds
``runs.csv`` (with the tag columns ``method``, ``grid``, ``n_states``), ``builds.csv``,
``refinement.csv``, ``refinement.png``/``.pdf`` and ``report.md`` with its tables under
``tables/``. It runs on the runner's executors, resumes with ``--resume`` and records a
failed run (or build) as a row.

The modules: :mod:`~studies.gpi_refinement.plan` (sizes, methods, runs),
:mod:`~studies.gpi_refinement.builds`, :mod:`~studies.gpi_refinement.report` and
:mod:`~studies.gpi_refinement.study` (the command line's steps).
"""

from studies.gpi_refinement.plan import METHODS, GridSize, RefinementPlan, parse_sizes
from studies.gpi_refinement.report import refinement_table
from studies.gpi_refinement.study import RefinementStudy, main

__all__ = [
    "METHODS",
    "GridSize",
    "RefinementPlan",
    "RefinementStudy",
    "main",
    "parse_sizes",
    "refinement_table",
]
