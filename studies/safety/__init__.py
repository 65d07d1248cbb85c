"""Safety study: collision risk over many episodes, with exact confidence bounds.

Each controller runs N episodes (fresh seeds) in every scenario and noise mode asked
for; the report gives, per controller, the collision steps, the episodes with a
collision, the per-step and per-episode collision probability with exact one-sided
Clopper-Pearson upper bounds, the expected collision steps (the exact per-step
probability summed, a far steadier estimate than the count), the smallest clearance and
its distribution near zero (a figure), the steps outside the map and the tracking error
paid::

    python -m studies.safety                                  # 1000 episodes, crn + course
    python -m studies.safety --controllers nlp-fatrop rti-osqp --episodes 300 \\
        --variant risk:margin_rule=risk --jobs 2              # the default rule vs a variant

``--variant LABEL:KEY=VALUE,...`` runs every controller a second time as
``CONTROLLER@LABEL`` with those settings on top, on the same seeds, so the report can
set each variant's risk and error beside its base (:mod:`studies.variants`).

The study lives in its own folder ``<out>/<name>/`` (default ``runs/safety``): one run
table per scenario and noise mode (``<scenario>-<mode>-noise/runs.csv``), ``summary.csv``,
``safety.md`` and ``clearance.png``. Exit codes: 0 done, 1 every run failed, 2 bad
arguments, 130 interrupted.

The package's modules, in the order data flows: :mod:`~studies.safety.plan` (the parts
and the runs carried from earlier studies), :mod:`~studies.safety.summary` (the numbers),
:mod:`~studies.safety.figure`, :mod:`~studies.safety.report` and
:mod:`~studies.safety.study` (the command line's steps).
"""

from studies.safety.plan import SafetyPlan, build_plan, part_name, part_title
from studies.safety.study import SafetyResult, SafetyStudy, main
from studies.safety.summary import SAFETY_COLUMNS, safety_summary
from studies.variants import (
    VARIANT_SEPARATOR,
    Variant,
    base_of,
    parse_variant,
    register_variant,
    variant_of,
)

__all__ = [
    "SAFETY_COLUMNS",
    "VARIANT_SEPARATOR",
    "SafetyPlan",
    "SafetyResult",
    "SafetyStudy",
    "Variant",
    "base_of",
    "build_plan",
    "main",
    "parse_variant",
    "part_name",
    "part_title",
    "register_variant",
    "safety_summary",
    "variant_of",
]
