"""Scenarios: a problem, a noise setting, a name; read from TOML files.

A scenario file (read with the standard library's ``tomllib``)::

    name = "square-3obs"                # required: letters, digits, '_', '.', '-'
    description = "..."                 # optional
    noise_scale = 1.0                   # plant noise relative to problem.sigma (optional)
    noise_mode = "off"                  # optional: overrides the study's noise mode
    tags = ["quick"]                    # optional: labels a study can select by
    [problem]                           # any field of mpc_zoo.Problem; omitted = course value
    dt = 0.5
    obstacles = [ { center = [-2.0, -2.0], radius = 0.5 } ]
    [problem.reference]                 # omitted = the course Lissajous
    kind = "waypoints"                  # lissajous | waypoints | circle | samples
    points = [[-2.0, -1.0], [2.0, -1.0], [2.0, 1.0], [-2.0, 1.0]]
    speed = 0.4
    closed = true

A ``samples`` reference may give ``points_file = "table.csv"`` (relative to the scenario
file; columns ``x, y`` and optionally ``heading``, one row per step, an optional header)
instead of inline ``points``. ``noise_scale`` scales the plant noise only (the
controllers still plan with ``problem.sigma``: a model mismatch); to scale the noise the
controllers know of, scale ``problem.sigma`` itself. Likewise ``[problem]``'s cost
weights (``Q``, ``R``, ``q``, ``gamma``) define every run's evaluation cost, but a
controller plans with them only where its preset leaves them unset (the default preset
sets ``Q``, ``R`` and ``q``): :mod:`mpc_zoo.presets` gives the precedence, and building a
controller warns where a weight of the problem is ignored.

Built-in scenarios live in suites, one folder of TOML files each (``standard`` is this
package's ``standard/`` folder); :func:`load_scenario` finds one by name or reads a path.
A bad file raises :class:`ScenarioError`, one line naming the file, the key and the fault.
Besides each field's own checks, a scenario is refused when its start ``x0`` lies inside
an obstacle (every episode would begin in collision), and a ``waypoints`` or ``samples``
reference needs its ``points`` (or ``points_file``): neither has a default path.
"""

from __future__ import annotations

import csv
import json
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpc_zoo.model import Problem
from mpc_zoo.simulate import NOISE_MODES, Rollout, simulate

if TYPE_CHECKING:
    from mpc_zoo.controllers.base import Controller

SUITES_DIR = Path(__file__).resolve().parent
"""Each sub-folder holding TOML files is a suite named by the folder."""
DEFAULT_SUITE = "standard"
_NAME = re.compile(r"[A-Za-z0-9_.-]+")
_TOP_LEVEL_KEYS = ("name", "description", "noise_scale", "noise_mode", "tags", "problem")
QUICK_TAG = "quick"
"""The tag of the scenarios a suite's smoke run (``studies.suite --quick``) takes."""


class ScenarioError(ValueError):
    """A scenario that cannot be read: the message names the file and the key."""


@dataclass(frozen=True)
class Scenario:
    """A named problem and noise setting a study runs on."""

    name: str
    description: str = ""
    problem: Problem = field(default_factory=Problem)
    noise_scale: float = 1.0
    """Scale of the plant noise; the controllers still see ``problem``'s sigma."""
    noise_mode: str | None = None
    """Overrides the study's noise mode when set (``"off"`` for the noise-free scenario)."""
    tags: tuple[str, ...] = ()
    """Labels a study can select scenarios by (``"quick"``: the smoke run's subset)."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise ScenarioError(f"name must be letters, digits, '_', '.', '-', got {self.name!r}")
        if not isinstance(self.description, str):
            raise ScenarioError(f"description must be a string, got {self.description!r}")
        if not isinstance(self.problem, Problem):
            raise ScenarioError(f"problem must be a Problem, got {self.problem!r}")
        covering = self.problem.obstacles_at_start()
        if covering:
            # Every episode would start in collision: a slip in the file, not a scenario.
            index = covering[0]
            obstacle = self.problem.obstacles[index]
            raise ScenarioError(
                f"problem.x0 {self.problem.x0[:2]} lies inside problem.obstacles[{index}] "
                f"(center {obstacle.center}, radius {obstacle.radius:g}); move the start or "
                "the obstacle"
            )
        scale = self.noise_scale
        if isinstance(scale, bool) or not isinstance(scale, int | float):
            raise ScenarioError(f"noise_scale must be a number, got {scale!r}")
        if not math.isfinite(scale) or scale < 0:
            raise ScenarioError(f"noise_scale must be a finite number >= 0, got {scale!r}")
        object.__setattr__(self, "noise_scale", float(scale))
        if self.noise_mode is not None and self.noise_mode not in NOISE_MODES:
            raise ScenarioError(
                f"noise_mode must be one of {', '.join(NOISE_MODES)}, got {self.noise_mode!r}"
            )
        tags = self.tags
        if isinstance(tags, str) or not all(
            isinstance(tag, str) and _NAME.fullmatch(tag) for tag in tags
        ):
            raise ScenarioError(
                f"tags must be a list of words (letters, digits, '_', '.', '-'), got {tags!r}"
            )
        object.__setattr__(self, "tags", tuple(tags))

    def noise_for(self, noise: str) -> str:
        """The noise mode a run of this scenario uses: its own where it sets one, else
        ``noise`` (the study's)."""
        return self.noise_mode or noise

    def episode(self, controller: Controller, seed: int, noise: str = "crn") -> Rollout:
        """One episode of ``controller`` on this scenario's problem, with its noise mode
        (:meth:`noise_for`) and plant noise scale."""
        return simulate(
            controller,
            problem=self.problem,
            seed=seed,
            noise=self.noise_for(noise),
            noise_scale=self.noise_scale,
        )

    @property
    def periodic(self) -> bool:
        """Whether the reference repeats (GPI's time-periodic MDP needs it)."""
        return self.problem.reference_period is not None

    def to_dict(self) -> dict[str, Any]:
        """The TOML schema as a dict (every problem field written out)."""
        data: dict[str, Any] = {"name": self.name}
        if self.description:
            data["description"] = self.description
        data["noise_scale"] = self.noise_scale
        if self.noise_mode is not None:
            data["noise_mode"] = self.noise_mode
        if self.tags:
            data["tags"] = list(self.tags)
        data["problem"] = self.problem.to_dict()
        return data

    def to_toml(self) -> str:
        """The scenario as a TOML file that :func:`load_scenario` reads back equal."""
        return to_toml(self.to_dict())


# -- reading -----------------------------------------------------------------------------
def scenario_from_dict(
    data: Mapping[str, Any], source: str = "scenario", base: Path | None = None
) -> Scenario:
    """A :class:`Scenario` from the schema's dict; errors name ``source`` and the key.

    ``base`` is the folder a ``points_file`` is relative to.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: a scenario must be a table, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_TOP_LEVEL_KEYS))
    if unknown:
        raise ScenarioError(
            f"{source}: unknown key(s) {unknown}; a scenario has {', '.join(_TOP_LEVEL_KEYS)}"
        )
    if "name" not in data:
        raise ScenarioError(f"{source}: key 'name' is required")
    problem_data = data.get("problem", {})
    if not isinstance(problem_data, Mapping):
        raise ScenarioError(f"{source}: [problem] must be a table, got {problem_data!r}")
    problem = _problem(problem_data, source, base)
    try:
        return Scenario(
            name=data["name"],
            description=data.get("description", ""),
            problem=problem,
            noise_scale=data.get("noise_scale", 1.0),
            noise_mode=data.get("noise_mode"),
            tags=data.get("tags", ()),
        )
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None


def _problem(data: Mapping[str, Any], source: str, base: Path | None) -> Problem:
    known = [f.name for f in fields(Problem)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ScenarioError(
            f"{source}: unknown key(s) {unknown} in [problem]; keys: {', '.join(known)}"
        )
    values = dict(data)
    if "reference" in values:
        values["reference"] = _reference(values["reference"], source, base)
    if "obstacles" in values:
        values["obstacles"] = _obstacles(values["obstacles"], source)
    try:
        return Problem(**values)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{source}: [problem] {exc}") from None


def _obstacles(value: Any, source: str) -> list[dict[str, Any]]:
    if not isinstance(value, list):
        raise ScenarioError(f"{source}: problem.obstacles must be a list of tables, got {value!r}")
    obstacles = []
    for index, item in enumerate(value):
        key = f"problem.obstacles[{index}]"
        if not isinstance(item, Mapping):
            raise ScenarioError(f"{source}: {key} must be {{ center = [x, y], radius = r }}")
        unknown = sorted(set(item) - {"center", "radius"})
        missing = sorted({"center", "radius"} - set(item))
        if unknown or missing:
            raise ScenarioError(
                f"{source}: {key} needs exactly 'center' and 'radius'"
                + (f"; unknown {unknown}" if unknown else "")
                + (f"; missing {missing}" if missing else "")
            )
        obstacles.append(dict(item))
    return obstacles


def _reference(value: Any, source: str, base: Path | None) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{source}: [problem.reference] must be a table, got {value!r}")
    reference = dict(value)
    if "points_file" in reference:
        if "points" in reference:
            raise ScenarioError(
                f"{source}: problem.reference has both 'points' and 'points_file'; give one"
            )
        path = Path(str(reference.pop("points_file")))
        if not path.is_absolute() and base is not None:
            path = base / path
        reference["points"] = _read_points(path, source)
    return reference


def _read_points(path: Path, source: str) -> list[list[float]]:
    """Rows of ``x, y[, heading]`` from a CSV file; a first row that is not numbers is a
    header."""
    try:
        with path.open(newline="") as handle:
            rows = [row for row in csv.reader(handle) if row and any(c.strip() for c in row)]
    except OSError as exc:
        raise ScenarioError(
            f"{source}: problem.reference.points_file cannot be read: {exc}"
        ) from None
    points: list[list[float]] = []
    for number, row in enumerate(rows, start=1):
        try:
            points.append([float(cell) for cell in row])
        except ValueError:
            if number == 1:
                continue  # a header
            raise ScenarioError(
                f"{source}: problem.reference.points_file {path.name} line {number} "
                f"is not numbers: {row}"
            ) from None
    return points


def read_scenario_file(path: str | Path) -> Scenario:
    """The scenario in one TOML file."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read the scenario file: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return scenario_from_dict(data, source, path.parent)


# -- the built-in suites -----------------------------------------------------------------
def suites() -> list[str]:
    """The names of the built-in suites (folders of scenario files)."""
    return sorted(p.name for p in SUITES_DIR.iterdir() if p.is_dir() and any(p.glob("*.toml")))


def suite_files(suite: str = DEFAULT_SUITE) -> list[Path]:
    """The scenario files of a built-in suite, sorted by name."""
    folder = SUITES_DIR / suite
    if not _NAME.fullmatch(suite) or not folder.is_dir():
        raise ScenarioError(f"unknown suite {suite!r}; suites: {', '.join(suites())}")
    return sorted(folder.glob("*.toml"))


@cache
def _builtin(path: Path) -> Scenario:
    scenario = read_scenario_file(path)
    if scenario.name != path.stem:
        raise ScenarioError(f"{path}: name {scenario.name!r} differs from the file name")
    return scenario


def suite_scenarios(suite: str = DEFAULT_SUITE) -> list[Scenario]:
    """Every scenario of a built-in suite, sorted by name."""
    return [_builtin(path) for path in suite_files(suite)]


def builtin_names() -> list[str]:
    """The names of every built-in scenario, over all suites."""
    return sorted({path.stem for suite in suites() for path in suite_files(suite)})


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name (any suite), or the scenario file at a path."""
    text = str(name_or_path)
    path = Path(text)
    if isinstance(name_or_path, Path) or text.endswith(".toml") or path.parent != Path("."):
        return read_scenario_file(path)
    for suite in suites():
        candidate = SUITES_DIR / suite / f"{text}.toml"
        if candidate.is_file():
            return _builtin(candidate)
    if path.is_file():
        return read_scenario_file(path)
    raise ScenarioError(
        f"unknown scenario {text!r}: neither a built-in name nor a file "
        f"(built-in: {', '.join(builtin_names())})"
    )


# -- writing -----------------------------------------------------------------------------
def to_toml(data: Mapping[str, Any]) -> str:
    """The scenario schema's dict as TOML: scalars first, then ``[problem]`` and
    ``[problem.reference]``; obstacles as an array of inline tables."""
    lines = [f"{key} = {_value(value)}" for key, value in data.items() if key != "problem"]
    problem = data.get("problem")
    if isinstance(problem, Mapping):
        lines += ["", "[problem]"]
        lines += [
            f"{key} = {_value(value)}" for key, value in problem.items() if key != "reference"
        ]
        reference = problem.get("reference")
        if isinstance(reference, Mapping):
            lines += ["", "[problem.reference]"]
            lines += [f"{key} = {_value(value)}" for key, value in reference.items()]
    return "\n".join(lines) + "\n"


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


__all__ = [
    "DEFAULT_SUITE",
    "QUICK_TAG",
    "SUITES_DIR",
    "Scenario",
    "ScenarioError",
    "builtin_names",
    "load_scenario",
    "read_scenario_file",
    "scenario_from_dict",
    "suite_files",
    "suite_scenarios",
    "suites",
    "to_toml",
]
