"""The scenario suite: every controller on every scenario of a suite, scored as
qpbenchmark scores QP solvers over a test set.

```bash
python -m studies.suite                                   # standard suite, seeds 0-4
python -m studies.suite --quick                           # 1 seed, 40 steps, quick-tagged
python -m studies.suite --scenarios course ref-square my.toml --controllers nlp-ipopt rti-osqp
```

For each (controller, scenario) the runs over the seeds give a *success rate* (episodes
with no collision, no failed step and no run failure), the mean aligned error and the
median / p95 step time. The aggregate, per controller:

* its success rate over all its episodes;
* the **shifted geometric mean over scenarios** of its aligned error *relative to the
  best controller on that scenario* (``r = e / e_best``), ``SGM = prod(r + s)^(1/n) - s``
  with shift ``s = ERROR_SHIFT``; the same for the median and the p95 step time with
  ``s = TIME_SHIFT`` (qpbenchmark's shift for its runtime ratios). A scenario where every
  run of the controller failed counts with the worst ratio any controller had there.

A controller that cannot take a scenario by design (GPI's time-periodic MDP on a
reference that never repeats) is *skipped* there with its reason, never counted as a
failure of the method. Everything goes to its own study folder (``<out>/suite-<suite>/``):
the run and step tables, ``per_scenario.csv``, ``aggregate.csv``, ``scenarios.csv``,
``skipped.csv``, a heat map, a sheet of trajectory thumbnails and ``suite.md``.

The package's modules, in the order data flows: :mod:`~studies.suite.plan` (the runs and
the skipped pairs), :mod:`~studies.suite.scoring`, :mod:`~studies.suite.figures`,
:mod:`~studies.suite.report` and :mod:`~studies.suite.cli`.
"""

from studies.suite.cli import (
    COMMAND,
    DEFAULT_SEEDS,
    KIND,
    QUICK_SEEDS,
    QUICK_STEPS,
    build_parser,
    listing,
    main,
    plan_from_args,
    selected_scenarios,
)
from studies.suite.figures import plot_heatmap, plot_thumbnails, representatives
from studies.suite.plan import Skip, SuitePlan, plan_suite, skip_reason
from studies.suite.report import REPORT_FILE, write_outputs, write_report
from studies.suite.scoring import (
    ERROR_SHIFT,
    TIME_SHIFT,
    aggregate_table,
    per_scenario_table,
    scenario_table,
    shifted_geometric_mean,
)

__all__ = [
    "COMMAND",
    "DEFAULT_SEEDS",
    "ERROR_SHIFT",
    "KIND",
    "QUICK_SEEDS",
    "QUICK_STEPS",
    "REPORT_FILE",
    "TIME_SHIFT",
    "Skip",
    "SuitePlan",
    "aggregate_table",
    "build_parser",
    "listing",
    "main",
    "per_scenario_table",
    "plan_from_args",
    "plan_suite",
    "plot_heatmap",
    "plot_thumbnails",
    "representatives",
    "scenario_table",
    "selected_scenarios",
    "shifted_geometric_mean",
    "skip_reason",
    "write_outputs",
    "write_report",
]
