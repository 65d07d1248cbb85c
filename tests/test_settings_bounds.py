"""Settings have bounds, booleans are not numbers, NaN and infinity are named, every
message names its field; the weights' precedence warns where a problem's weight is
ignored."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo import cec, gpi, validation
from mpc_zoo.model import Problem, Samples
from mpc_zoo.presets import IgnoredWeightsWarning, ignored_problem_weights
from studies.cli import UsageError, parse_seeds, parse_value, seeds_from_arg

REPO = Path(__file__).resolve().parents[1]
NAN, INF = float("nan"), float("inf")


def _installed(name: str) -> bool:
    return name in controllers.available(include_benchmark=True)


needs_osqp = pytest.mark.skipif(not _installed("rti-osqp"), reason="osqp is not installed")
needs_casadi = pytest.mark.skipif(not _installed("nlp-ipopt"), reason="casadi is not installed")
needs_cvxpy = pytest.mark.skipif(not _installed("ltv-osqp"), reason="cvxpy is not installed")


# -- the helpers --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("value", "message"),
    [
        (True, "n must be an integer, got bool True"),
        ("ten", "n must be an integer, got str 'ten'"),
        (2.5, "n must be an integer, got float 2.5"),
        (NAN, "n must be finite, got nan"),
        (0, "n must be an integer in [1, 9], got 0"),
        (np.int64(10), "n must be an integer in [1, 9], got 10"),
        (None, "n must be an integer, got NoneType None"),
    ],
)
def test_integer_names_the_fault(value: Any, message: str) -> None:
    with pytest.raises(ValueError) as info:
        validation.integer(value, "n", 1, 9)
    assert str(info.value) == message


def test_integer_accepts_whole_numbers() -> None:
    assert validation.integer(5, "n", 1, 9) == 5
    assert validation.integer(5.0, "n", 1, 9) == 5
    assert type(validation.integer(np.int32(5), "n", 1)) is int


@pytest.mark.parametrize(
    ("value", "kwargs", "message"),
    [
        (False, {}, "x must be a number, got bool False"),
        ("0.1", {}, "x must be a number, got str '0.1'"),
        (NAN, {}, "x must be finite, got nan"),
        (-INF, {}, "x must be finite, got -inf"),
        (0.0, {"low": 0.0, "low_open": True}, "x must be > 0.0, got 0.0"),
        (-1, {"low": 0.0}, "x must be >= 0.0, got -1"),
        (2, {"low": 0.0, "high": 1.0, "low_open": True}, "x must be in (0.0, 1.0], got 2"),
    ],
)
def test_real_names_the_fault(value: Any, kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        validation.real(value, "x", **kwargs)
    assert str(info.value) == message


def test_flag_takes_only_true_and_false() -> None:
    assert validation.flag(np.bool_(True), "f") is True
    with pytest.raises(ValueError, match=r"^f must be True or False, got int 1$"):
        validation.flag(1, "f")


# -- CEC settings ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"horizon": 100_000}, "horizon must be an integer in [1, 200], got 100000"),
        ({"horizon": 0}, "horizon must be an integer in [1, 200], got 0"),
        ({"horizon": True}, "horizon must be an integer, got bool True"),
        ({"horizon": "ten"}, "horizon must be an integer, got str 'ten'"),
        ({"horizon": NAN}, "horizon must be finite, got nan"),
        ({"margin_growth_steps": 10**9}, "margin_growth_steps must be an integer in [1, 200]"),
        ({"q": NAN}, "q must be finite, got nan"),
        ({"gamma": INF}, "gamma must be finite, got inf"),
        ({"gamma": 1.5}, "gamma must be in (0.0, 1.0], got 1.5"),
        ({"terminal_weight": "5"}, "terminal_weight must be a number, got str '5'"),
        ({"slack_penalty": True}, "slack_penalty must be a number, got bool True"),
        ({"collision_risk": NAN}, "collision_risk must be finite, got nan"),
        ({"margin": -INF}, "margin must be finite, got -inf"),
        ({"heading_room": 1}, "heading_room must be True or False, got int 1"),
        ({"Q": True}, "Q must be a 2x2 matrix, got booleans True"),
    ],
)
def test_cec_settings_refuse_with_the_bound(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        cec.resolve_settings("tuned", **changes)
    assert str(info.value).startswith(message)


def test_the_presets_pass_their_own_checks_unchanged() -> None:
    for name, settings in cec.PRESETS.items():
        assert settings.replace() == settings, name
        assert type(settings.horizon) is int and type(settings.margin_growth_steps) is int


@needs_osqp
def test_make_refuses_a_huge_horizon_before_building() -> None:
    with pytest.raises(ValueError, match=r"^horizon must be an integer in \[1, 200\], got 100000$"):
        controllers.make("rti-osqp", horizon=100_000)


@needs_osqp
@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"horizon": True}, "horizon must be an integer, got bool True"),
        ({"qp_tol": NAN}, "qp_tol must be finite, got nan"),
        ({"qp_tol": INF}, "qp_tol must be finite, got inf"),
        ({"qp_max_iter": 10**9}, "qp_max_iter must be an integer in [1, 1000000], got"),
        ({"qp_max_iter": True}, "qp_max_iter must be an integer, got bool True"),
        ({"max_sqp_iter": 10**6}, "max_sqp_iter must be an integer in [1, 10000], got"),
        ({"tol": "small"}, "tol must be a number, got str 'small'"),
    ],
)
def test_sqp_parameters_name_the_field(settings: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        controllers.make("rti-osqp", **settings)
    assert str(info.value).startswith(message)


@needs_casadi
@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"horizon": "ten"}, "horizon must be an integer, got str 'ten'"),
        ({"max_iter": 10**6}, "max_iter must be an integer in [1, 10000], got 1000000"),
        ({"max_iter": True}, "max_iter must be an integer, got bool True"),
        (
            {"solver_options": {"max_iter": 10**9}},
            "solver_options['max_iter'] must be an integer in [1, 10000]",
        ),
        ({"rebuild_each_step": "no"}, "rebuild_each_step must be True or False, got str 'no'"),
    ],
)
def test_nlp_parameters_name_the_field(settings: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        controllers.make("nlp-ipopt", **settings)
    assert str(info.value).startswith(message)


@needs_cvxpy
def test_ltv_solver_iteration_caps_are_bounded() -> None:
    with pytest.raises(ValueError, match=r"^solver_options\['max_iters'\] must be an integer in"):
        controllers.make("ltv-osqp", solver_options={"max_iters": 10**9})


# -- GPI settings ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_x": 400, "n_y": 400, "n_theta": 200}, "GPI state grid n_x * n_y * n_theta"),
        ({"n_t": 10**6}, "GPI state grid n_t * n_x * n_y * n_theta = 1000000 * 7 * 7 * 6"),
        ({"n_v": 100, "n_omega": 100}, "GPI control grid n_v * n_omega = 100 * 100"),
        ({"n_x": True}, "n_x must be an integer, got bool True"),
        ({"n_x": 5.0}, "n_x must be an integer, got float 5.0"),
        ({"max_iterations": 10**6}, "max_iterations must be an integer in [1, 10000]"),
        ({"max_eval_sweeps": 10**6}, "max_eval_sweeps must be an integer in [1, 10000]"),
        ({"margin_growth_steps": 10**9}, "margin_growth_steps must be an integer in [1, 200]"),
        ({"tol": NAN}, "tol must be finite, got nan"),
        ({"position_range": True}, "position_range must be a number, got bool True"),
        ({"gamma": NAN}, "gamma must be finite, got nan"),
    ],
)
def test_gpi_settings_refuse_with_the_bound(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        gpi.resolve_settings("tiny", **changes)
    assert str(info.value).startswith(message)


def test_a_long_periodic_reference_is_refused_before_the_mdp_is_built() -> None:
    angles = np.linspace(0.0, 2.0 * math.pi, 200_000, endpoint=False)
    points = np.column_stack([np.cos(angles), np.sin(angles)])
    reference = Samples(points=points, periodic=True)  # type: ignore[arg-type]
    problem = Problem(reference=reference)
    with pytest.raises(ValueError, match=r"^GPI state grid n_t \* n_x \* n_y \* n_theta = 200000"):
        gpi.bind(problem, gpi.resolve_settings("seed"))


def test_the_gpi_presets_are_within_the_bounds() -> None:
    problem = Problem()
    for name in gpi.PRESETS:
        gpi.bind(problem, gpi.PRESETS[name])


# -- the problem ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_steps": 10**7}, "n_steps must be an integer in [1, 100000], got 10000000"),
        ({"n_steps": True}, "n_steps must be an integer, got bool True"),
        ({"dt": True}, "dt must be a number, got bool True"),
        ({"gamma": NAN}, "gamma must be finite, got nan"),
        ({"q": "1"}, "q must be a number, got str '1'"),
        ({"x0": (True, False, True)}, "x0 must be 3 numbers, got booleans"),
    ],
)
def test_problem_fields_refuse_with_the_bound(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        Problem(**changes)
    assert str(info.value).startswith(message)


# -- the command line -----------------------------------------------------------------------
def test_nan_and_infinity_on_the_command_line_are_floats() -> None:
    assert math.isnan(parse_value("nan")) and math.isnan(parse_value("NaN"))
    assert parse_value("inf") == INF and parse_value("-inf") == -INF
    assert parse_value("+Infinity") == INF
    assert parse_value("osqp") == "osqp" and parse_value("None") is None


def test_a_seed_range_is_bounded_before_it_is_made() -> None:
    assert len(parse_seeds(f"0-{validation.MAX_EPISODES - 1}")) == validation.MAX_EPISODES
    with pytest.raises(UsageError, match=r"^--seeds 0-1000000000: at most 100000 seeds"):
        seeds_from_arg("0-1000000000")


def _shootout(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "studies.solver_shootout", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
        check=False,
    )


@needs_osqp
def test_a_huge_horizon_on_the_command_line_is_one_line_and_exit_2(tmp_path: Path) -> None:
    out = tmp_path / "out"
    done = _shootout(
        "--set", "rti-osqp:horizon=100000", "--controllers", "rti-osqp", "--quick",
        "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "horizon must be an integer in [1, 200], got 100000" in lines[0]
    assert not out.exists()


@needs_osqp
@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("rti-osqp:qp_tol=nan", "qp_tol must be finite, got nan"),
        ("rti-osqp:horizon=True", "horizon must be an integer, got bool True"),
    ],
)
def test_nan_and_booleans_on_the_command_line_are_named(
    assignment: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from studies import solver_shootout

    argv = ["--set", assignment, "--controllers", "rti-osqp", "--quick", "--out", str(tmp_path)]
    with pytest.raises(SystemExit) as info:
        solver_shootout.main(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err


# -- the weights' precedence ----------------------------------------------------------------
WEIGHTED = Problem(Q=((5.0, 0.0), (0.0, 5.0)), R=((2.0, 0.0), (0.0, 2.0)), gamma=0.9)


def test_a_preset_that_replaces_problem_weights_is_named() -> None:
    tuned = cec.PRESETS["tuned"]
    # tuned sets Q, R and q; it leaves gamma to the problem, so gamma is not ignored
    assert ignored_problem_weights(WEIGHTED, tuned) == ("Q", "R")
    assert ignored_problem_weights(WEIGHTED, tuned, explicit=("Q",)) == ("R",)
    assert ignored_problem_weights(WEIGHTED, cec.PRESETS["seed"]) == ()
    assert ignored_problem_weights(Problem(), tuned) == ()  # the course's own weights
    assert ignored_problem_weights(WEIGHTED, gpi.PRESETS["tuned"]) == ("Q", "R")


@needs_osqp
def test_building_a_controller_warns_where_the_problem_weights_are_ignored() -> None:
    with pytest.warns(IgnoredWeightsWarning) as record:
        ctrl = controllers.make("rti-osqp", problem=WEIGHTED)
    message = str(record[0].message)
    assert "rti-osqp ignores the problem's Q, R: its preset 'tuned' sets its own" in message
    assert "pass Q=None, R=None" in message
    # the warning changes nothing: the preset's weights are the ones planned with
    np.testing.assert_array_equal(ctrl.cec.weights.Q, np.array(cec.PRESETS["tuned"].Q))  # type: ignore[attr-defined]
    assert ctrl.cec.weights.gamma == 0.9  # type: ignore[attr-defined]


@needs_osqp
@pytest.mark.parametrize(
    ("settings", "planned_Q"),
    [
        ({"Q": None, "R": None}, 5.0),  # explicit None: the problem's
        ({"preset": "seed"}, 5.0),  # a preset without weights: the problem's
        ({"Q": ((3.0, 0.0), (0.0, 3.0)), "R": ((1.0, 0.0), (0.0, 1.0))}, 3.0),  # explicit
    ],
)
def test_explicit_weights_or_a_weightless_preset_build_without_a_warning(
    settings: dict[str, Any], planned_Q: float
) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", IgnoredWeightsWarning)
        ctrl = controllers.make("rti-osqp", problem=WEIGHTED, **settings)
    assert ctrl.cec.weights.Q[0, 0] == planned_Q  # type: ignore[attr-defined]


@needs_osqp
def test_the_course_problem_builds_without_a_warning() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", IgnoredWeightsWarning)
        controllers.make("rti-osqp", problem=Problem())
        controllers.make("rti-osqp")
