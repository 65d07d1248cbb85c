"""``python -m studies.publish``: the reference set under ``results/``, regenerated from
the current code, and the check that it still describes that code.

```bash
python -m studies.publish                          # every reference study (full profile)
python -m studies.publish --only safety-headline   # one folder
python -m studies.publish --quick --out /tmp/pub   # smoke profile (a few minutes)
python -m studies.publish --check                  # which folders are stale (runs nothing)
```

The reference set is seven folders, each made by the study's own entry point
(:mod:`studies.publish.catalog`): ``shootout-course`` (``studies.solver_shootout``),
``suite-standard`` (``studies.suite``), ``safety-headline`` (``studies.safety``),
``peers-versus`` (``studies.peers.versus``), ``benchmarks`` (the ``studies.bench_*``
scripts), ``scaling-course`` (``studies.scaling``) and ``gpi-refinement-course``
(``studies.gpi_refinement``). Each folder's ``manifest.json`` records how it was made
and, per controller, the digest of its resolved settings (:mod:`studies.publish.manifest`);
:func:`stale_folders` compares those with what today's code resolves
(:mod:`studies.publish.currency`), which is what the currency test runs in CI. After the
studies, ``docs/results.md`` is written from the folders
(:mod:`studies.report.results_page`).

The package's modules, in the order data flows: :mod:`~studies.publish.reference` (what
a reference study is), :mod:`~studies.publish.digests` (resolved settings without
building), :mod:`~studies.publish.runs`, :mod:`~studies.publish.peers` and
:mod:`~studies.publish.benchmarks` (making the folders, with
:mod:`~studies.publish.capture`), :mod:`~studies.publish.catalog`,
:mod:`~studies.publish.manifest`, :mod:`~studies.publish.currency` and
:mod:`~studies.publish.cli`.
"""

from studies.publish.catalog import NAMES, REFERENCE_STUDIES, by_name
from studies.publish.cli import build_parser, check_out, check_tree, main, selected
from studies.publish.currency import folder_problems, stale_folders
from studies.publish.digests import Entry, digest, entry_digest, resolved_settings
from studies.publish.reference import Context, Made, PublishError, ReferenceStudy, RowTable

__all__ = [
    "NAMES",
    "REFERENCE_STUDIES",
    "Context",
    "Entry",
    "Made",
    "PublishError",
    "ReferenceStudy",
    "RowTable",
    "build_parser",
    "by_name",
    "check_out",
    "check_tree",
    "digest",
    "entry_digest",
    "folder_problems",
    "main",
    "resolved_settings",
    "selected",
    "stale_folders",
]
