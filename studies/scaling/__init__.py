"""Scaling study: how each method's cost grows with the horizon T and with the obstacles.

    python -m studies.scaling                   # the CEC solvers, T 5-60, 0-12 obstacles
    python -m studies.scaling --quick           # smoke run: 3 controllers, a few cells
    python -m studies.scaling --controllers rti-osqp nlp-fatrop --horizons 10,20,40,80

Every controller runs an episode per seed in every cell of two axes: the horizon T
(``--horizons``, on the scenario as it is) and the obstacle count n (``--obstacles``, at
``--obstacle-horizon``, the scenario's obstacles replaced by n placed deterministically
along the reference: :func:`~studies.scaling.plan.placed_obstacles`). Per cell the
report gives the median and 95th-percentile step time, the median solve time (the
solver call's span), the solver's own reported time where it reports one, and the
iterations; per method and axis, the exponent b of ``step_time ~ a * x^b`` fitted in
log-log over the runs (x = T, or 1 + n), with its standard error, and a sentence per
method family made from those numbers.

The study's folder ``<out>/<name>/`` (default ``runs/scaling-<scenario>``) holds
``runs.csv`` (with the tag columns ``axis``, ``horizon``, ``n_obstacles``),
``scaling.csv`` (the cells), ``exponents.csv``, ``scaling-horizon.png``/``.pdf``,
``scaling-obstacles.png``/``.pdf``, ``report.md`` and its tables under ``tables/`` (CSV
and LaTeX). It runs on the runner's executors, resumes with ``--resume`` and records a
failed run as a row.

The package's modules, in the order data flows: :mod:`~studies.scaling.plan` (the grids,
the obstacles, the runs), :mod:`~studies.scaling.fit` (the cells and the exponents),
:mod:`~studies.scaling.report` (the files) and :mod:`~studies.scaling.study` (the
command line's steps).
"""

from studies.scaling.fit import PowerFit, cell_table, fit_power, fit_table, growth_words
from studies.scaling.plan import ScalingPlan, placed_obstacles, plan_from_args
from studies.scaling.study import ScalingStudy, main

__all__ = [
    "PowerFit",
    "ScalingPlan",
    "ScalingStudy",
    "cell_table",
    "fit_power",
    "fit_table",
    "growth_words",
    "main",
    "placed_obstacles",
    "plan_from_args",
]
