"""The study runner: a study config in, tables out.

The package's modules are the runner's rooms, in the order data flows through them:

* :mod:`~studies.runner.config`: what a study is (:class:`StudyConfig`, the scenarios);
* :mod:`~studies.runner.tasks`: one run (:class:`RunTask` in, :class:`RunOutcome` out,
  :func:`run_one`, which never raises);
* :mod:`~studies.runner.executors`: where runs execute (serial, process pool, dask);
* :mod:`~studies.runner.schema`: the declared columns and dtypes of the run and step
  tables, checked on every write and read;
* :mod:`~studies.runner.checks`: what is checked before the first run (settings, the
  dask scheduler);
* :mod:`~studies.runner.store`: the tables on disk (:class:`RunStore`), appended as runs
  finish, read back (damage reported and redone) for ``--resume``;
* :mod:`~studies.runner.folder`: each study in its own folder with a manifest, published
  only when it has finished (:class:`StudyFolder`);
* :mod:`~studies.runner.study`: :func:`run_study`, tying the above together;
* :mod:`~studies.runner.reuse`: runs carried over from an earlier study, checked to
  reproduce (``--reuse``);
* :mod:`~studies.runner.summary`: one row per controller over the seeds.

Everything public is re-exported here: ``from studies.runner import run_study``.
"""

from mpc_zoo.scenarios import Scenario
from studies.runner.checks import (
    SchedulerUnreachable,
    SettingsError,
    check_scheduler,
    check_settings,
)
from studies.runner.config import (
    DASK_INSTALL_HINT,
    DEFAULT_OUT_ROOT,
    EXECUTORS,
    SCENARIOS,
    StudyConfig,
    accepts_setting,
    default_study_name,
    freeze_settings,
    preset_names,
    scenario,
    settings_json,
    takes_preset,
)
from studies.runner.executors import (
    OutcomeCallback,
    dask_available,
    dask_client,
    execute,
    execute_dask,
    execute_process,
    execute_serial,
    import_distributed,
)
from studies.runner.folder import StudyFolder, StudyFolderError, check_writable
from studies.runner.reuse import (
    REPRODUCED_COLUMNS,
    CarriedRunsDiffer,
    carried_runs,
    check_carried,
)
from studies.runner.schema import (
    OPTIONAL_STEP_COLUMNS,
    RUN_FAILED,
    RUN_KEY,
    RUN_OK,
    RUN_SCHEMA,
    STATUS_CATEGORIES,
    STEP_SCHEMA,
    SchemaError,
    check_schema,
    coerce,
    empty_table,
    run_schema,
    step_schema,
)
from studies.runner.store import RunStore, StoreIntegrityError, has_parquet
from studies.runner.study import StudyResult, comparable_runs, run_study, run_tasks
from studies.runner.summary import SUMMARY_COLUMNS, summarise
from studies.runner.tasks import (
    RunOutcome,
    RunTask,
    cell_task,
    failed_outcome,
    run_one,
    study_tasks,
)

__all__ = [
    "DASK_INSTALL_HINT",
    "DEFAULT_OUT_ROOT",
    "EXECUTORS",
    "OPTIONAL_STEP_COLUMNS",
    "REPRODUCED_COLUMNS",
    "RUN_FAILED",
    "RUN_KEY",
    "RUN_OK",
    "RUN_SCHEMA",
    "SCENARIOS",
    "STATUS_CATEGORIES",
    "STEP_SCHEMA",
    "SUMMARY_COLUMNS",
    "CarriedRunsDiffer",
    "OutcomeCallback",
    "RunOutcome",
    "RunStore",
    "RunTask",
    "Scenario",
    "SchedulerUnreachable",
    "SchemaError",
    "SettingsError",
    "StoreIntegrityError",
    "StudyConfig",
    "StudyFolder",
    "StudyFolderError",
    "StudyResult",
    "accepts_setting",
    "carried_runs",
    "cell_task",
    "check_carried",
    "check_scheduler",
    "check_schema",
    "check_settings",
    "check_writable",
    "coerce",
    "comparable_runs",
    "dask_available",
    "dask_client",
    "default_study_name",
    "empty_table",
    "execute",
    "execute_dask",
    "execute_process",
    "execute_serial",
    "failed_outcome",
    "freeze_settings",
    "has_parquet",
    "import_distributed",
    "preset_names",
    "run_one",
    "run_schema",
    "run_study",
    "run_tasks",
    "scenario",
    "settings_json",
    "step_schema",
    "study_tasks",
    "summarise",
    "takes_preset",
]
