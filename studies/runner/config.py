"""What a study is: its scenarios and the frozen :class:`StudyConfig`.

A study is a frozen :class:`StudyConfig` (controllers, seeds, scenario, noise mode,
episode length, per-controller settings, executor); writing files is not part of it.
"""

from __future__ import annotations

import inspect
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mpc_zoo.controllers as controllers
from mpc_zoo.scenarios import Scenario, load_scenario
from mpc_zoo.simulate import NOISE_MODES

EXECUTORS: tuple[str, ...] = ("serial", "process", "dask")
DASK_INSTALL_HINT = "pip install mpc_zoo[dask]"
DEFAULT_OUT_ROOT = "runs"
"""Where a user's studies go unless ``--out`` says otherwise (git-ignored); the
committed reference results under ``results/`` are written only when asked for."""


# -- scenarios ---------------------------------------------------------------------------
# The scenarios are mpc_zoo's (TOML files, mpc_zoo.scenarios); a study names one by its
# built-in name or by the path of a scenario file.
SCENARIOS: dict[str, Scenario] = {
    name: load_scenario(name) for name in ("course", "noise-off", "noise-x2", "noise-x2-known")
}
"""The headline scenarios the studies list; every built-in name and any file also work."""


def scenario(name_or_path: str) -> Scenario:
    """The scenario named (built-in) or stored at a path; a ScenarioError (a ValueError)
    names what is wrong in one line."""
    return load_scenario(name_or_path)


# -- config ------------------------------------------------------------------------------
def freeze_settings(settings: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted((str(k), v) for k, v in settings.items()))


def settings_json(settings: Mapping[str, Any]) -> str:
    """A stable text form of a settings dict (the ``settings`` column)."""
    return json.dumps(dict(sorted(settings.items())), sort_keys=True, default=repr)


@dataclass(frozen=True)
class StudyConfig:
    """Everything that defines a study; writing files is not part of it."""

    controllers: tuple[str, ...] | None = None
    """Registry names; ``None`` means every controller ``available()`` lists, in order."""
    seeds: tuple[int, ...] = tuple(range(10))
    scenario: str = "course"
    noise_mode: str = "crn"
    n_steps: int | None = None
    """Episode length; ``None`` is the problem's full episode (240 steps)."""
    settings: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Per-controller keyword settings passed to ``controllers.make``."""
    preset: str | None = None
    """A named settings preset given to every controller whose family knows it (see
    :func:`takes_preset`); ``None`` keeps each controller's own default."""
    executor: str = "serial"
    jobs: int = 1
    out_dir: Path = Path(DEFAULT_OUT_ROOT)
    """The output root; the study's folder is ``out_dir / name``."""
    name: str = "solver_shootout"
    """The study's folder under ``out_dir`` (and its progress bar's label)."""
    kind: str = "solver_shootout"
    """Which study this is (``solver_shootout``, ``sweep``, ``tracking``): in the manifest."""
    write_steps: bool = True
    run_timeout_s: float | None = None
    """A run taking longer than this is recorded failed (dask executor)."""
    retries: int = 1
    """How often a run whose worker died is tried again before it is recorded failed."""
    dask_scheduler: str | None = None
    """Address of an existing scheduler (``tcp://host:port``); ``None``: a LocalCluster."""
    plugins: tuple[str, ...] = ()
    """Modules of the user's that register controllers (``--plugin``), imported when the
    config is made and by every worker before it builds a controller."""

    def __post_init__(self) -> None:
        plugins = (
            (self.plugins,) if isinstance(self.plugins, str) else tuple(map(str, self.plugins))
        )
        for module in plugins:
            try:
                controllers.load_plugin(module)
            except controllers.PluginError as exc:
                # A ValueError like every other bad field; the message names the module.
                raise ValueError(str(exc)) from None
        object.__setattr__(self, "plugins", tuple(dict.fromkeys(plugins)))
        if self.controllers is not None:
            names = (
                (self.controllers,)
                if isinstance(self.controllers, str)
                else tuple(str(n) for n in self.controllers)
            )
            if not names:
                raise ValueError("controllers must name at least one controller (or be None)")
            object.__setattr__(self, "controllers", names)
        try:
            seeds = tuple(int(s) for s in self.seeds)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"seeds must be integers, got {self.seeds!r}") from exc
        if not seeds:
            raise ValueError("seeds must hold at least one seed")
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be distinct, got {seeds}")
        if min(seeds) < 0:
            raise ValueError(f"seeds must be >= 0, got {seeds}")
        object.__setattr__(self, "seeds", seeds)
        scenario(self.scenario)
        if self.noise_mode not in NOISE_MODES:
            raise ValueError(f"noise_mode must be one of {NOISE_MODES}, got {self.noise_mode!r}")
        if self.n_steps is not None and (int(self.n_steps) != self.n_steps or self.n_steps <= 0):
            raise ValueError(f"n_steps must be a positive integer or None, got {self.n_steps!r}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}, got {self.executor!r}")
        if int(self.jobs) != self.jobs or self.jobs < 1:
            raise ValueError(f"jobs must be a positive integer, got {self.jobs!r}")
        if self.run_timeout_s is not None and not self.run_timeout_s > 0:
            raise ValueError(f"run_timeout_s must be > 0 or None, got {self.run_timeout_s!r}")
        if int(self.retries) != self.retries or self.retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {self.retries!r}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"name must be letters, digits, '_', '.', '-', got {self.name!r}")
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        object.__setattr__(
            self, "settings", {str(k): dict(v) for k, v in dict(self.settings).items()}
        )

    def controller_names(self) -> list[str]:
        """The controllers this study runs, checked against the registry."""
        if self.controllers is None:
            return controllers.available()
        known = set(controllers.registered())
        unknown = [n for n in self.controllers if n not in known]
        if unknown:
            raise ValueError(
                f"unknown controller(s) {unknown}; available: {', '.join(controllers.available())}"
            )
        return list(self.controllers)

    def controller_settings(self, name: str) -> dict[str, Any]:
        """The keyword settings ``name`` is built with (preset first, explicit on top)."""
        merged: dict[str, Any] = {}
        if self.preset is not None and takes_preset(name, self.preset):
            merged["preset"] = self.preset
        merged.update(self.settings.get(name, {}))
        return merged

    def steps(self) -> int:
        return scenario(self.scenario).problem.n_steps if self.n_steps is None else self.n_steps

    @property
    def study_dir(self) -> Path:
        """The folder this study is published in."""
        return self.out_dir / self.name

    def identity(self) -> dict[str, Any]:
        """What makes two studies the same study (the manifest compares it): not how or
        where they execute. The plugin modules are part of it only when there are any,
        so that the manifests of studies without plugins keep their form."""
        identity: dict[str, Any] = {
            "kind": self.kind,
            "controllers": self.controller_names(),
            "seeds": list(self.seeds),
            "scenario": self.scenario,
            "noise_mode": scenario(self.scenario).noise_for(self.noise_mode),
            "n_steps": self.steps(),
            "settings": {n: self.controller_settings(n) for n in self.controller_names()},
            "write_steps": self.write_steps,
        }
        if self.plugins:
            identity["plugins"] = list(self.plugins)
        return identity

    def execution(self) -> dict[str, Any]:
        """How the study executes (recorded in the manifest, never compared)."""
        return {
            "executor": self.executor,
            "jobs": self.jobs,
            "retries": self.retries,
            "run_timeout_s": self.run_timeout_s,
            "dask_scheduler": self.dask_scheduler,
        }


def default_study_name(kind: str, scenario_name: str, noise_mode: str = "crn") -> str:
    """The folder name of a study nobody named: its kind and scenario (and noise mode
    when it is not the default), e.g. ``solver_shootout-course``; a scenario given as a
    file is named by its ``name`` key, not its path."""
    scen = scenario(scenario_name)
    name = f"{kind}-{scen.name}"
    if noise_mode != "crn" and scen.noise_mode is None:
        name += f"-{noise_mode}-noise"
    return name


def preset_names(name: str) -> tuple[str, ...] | None:
    """The presets controller ``name``'s family knows (its factory's ``preset_names``);
    ``None`` when the factory does not say (then only taking ``preset`` is known)."""
    try:
        factory = controllers.spec(name).load()
    except Exception:  # not importable here: the run itself will report why
        return ()
    names = getattr(factory, "preset_names", None)
    return tuple(names) if names is not None else None


def takes_preset(name: str, preset: str) -> bool:
    """Whether a study's ``preset`` goes to controller ``name``: its family knows the
    name, or (for a factory that does not list its presets) it takes ``preset`` at all,
    and building it says whether the name is known."""
    known = preset_names(name)
    if known is None:
        return accepts_setting(name, "preset")
    return preset in known


def accepts_setting(name: str, setting: str) -> bool:
    """Whether the factory of controller ``name`` takes keyword ``setting``."""
    try:
        factory = controllers.spec(name).load()
        params = inspect.signature(factory).parameters
    except Exception:  # not importable here: the run itself will report why
        return False
    return setting in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
