"""The compiled QP fill (mpc_zoo.controllers.qp.compiled_fill): the numpy fill's numbers, bit
for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpc_zoo.controllers import ccompile
from mpc_zoo.controllers.base import ControllerError
from mpc_zoo.controllers.qp import compiled_fill
from mpc_zoo.controllers.qp.backends import BACKENDS, installed_backends
from mpc_zoo.controllers.sqp import SQPController
from mpc_zoo.model import Problem
from mpc_zoo.simulate import simulate

needs_compiler = pytest.mark.skipif(
    ccompile.find_compiler() is None, reason="the compiled fill needs a C compiler"
)
PLAIN = "tuned-sigma"
"""Fixed stage margins: the compiled fill's first set of obstacle rows."""
PRESETS = (PLAIN, "tuned-gradient", "tuned")
"""The sets of obstacle rows the C code implements: fixed margins, the default's
previous default's heading-aware rows with base rows, ray rows, slack caps and the bound
on v_0, and the default's, which add x_1's entry rows."""
NATIVE = [b for b in ("osqp", "clarabel") if b in installed_backends()]


def _controls(controller: SQPController, seed: int, n_steps: int) -> np.ndarray:
    rollout = simulate(controller, seed=seed, n_steps=n_steps)
    return np.array([result.control for result in rollout.results])


@needs_compiler
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("backend", NATIVE)
@pytest.mark.parametrize("mode", ["rti", "sqp"])
def test_compiled_and_numpy_fills_give_the_same_closed_loop_bit_for_bit(backend, mode, preset):
    n_steps = 60 if mode == "rti" else 25
    compiled = SQPController(Problem(), preset=preset, mode=mode, backend=backend, fill="compiled")
    plain = SQPController(Problem(), preset=preset, mode=mode, backend=backend, fill="numpy")
    assert compiled.setup.compiled_fill is True
    assert plain.setup.compiled_fill is False
    for seed in (0, 7):
        np.testing.assert_array_equal(
            _controls(compiled, seed, n_steps), _controls(plain, seed, n_steps)
        )


@needs_compiler
@pytest.mark.parametrize("backend", NATIVE)
def test_without_obstacles_the_default_rows_are_compiled_and_give_the_numpy_loop(backend):
    # no obstacle rows at all: the map bounds, the dynamics and x_1's bound on v_0
    empty = dataclasses.replace(Problem(), obstacles=())
    compiled = SQPController(empty, mode="rti", backend=backend, fill="compiled")
    plain = SQPController(empty, mode="rti", backend=backend, fill="numpy")
    assert compiled.setup.compiled_fill is True
    for seed in (0, 7):
        rollouts = [simulate(c, problem=empty, seed=seed, n_steps=60) for c in (compiled, plain)]
        controls = [np.array([r.control for r in rollout.results]) for rollout in rollouts]
        np.testing.assert_array_equal(controls[0], controls[1])


@needs_compiler
def test_the_compiled_rollout_is_the_problems_rollout():
    ctrl = SQPController(Problem(), preset=PLAIN, fill="compiled")
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(0.0, [1.0, 1.0, 3.0])
        controls = rng.uniform([0.0, -1.0], [1.0, 1.0], (ctrl.settings.horizon, 2))
        np.testing.assert_array_equal(ctrl.rollout(x, controls), ctrl.cec.rollout(x, controls))


@needs_compiler
def test_a_fill_whose_numbers_differ_by_an_ulp_is_refused(tmp_path, monkeypatch):
    # Plain multiply-adds where numpy's matmul fuses them: the dynamics offsets move by an
    # ulp now and then, which the bit-for-bit check must catch.
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    unfused = compiled_fill.C_SOURCE.replace(
        "ax = fma(Aj[3 * r + 2], xb[2], ax);", "ax += Aj[3 * r + 2] * xb[2];"
    )
    assert unfused != compiled_fill.C_SOURCE
    monkeypatch.setattr(compiled_fill, "C_SOURCE", unfused)
    assert SQPController(Problem(), preset=PLAIN, fill="auto").setup.compiled_fill is False
    with pytest.raises(ControllerError, match="fill='compiled' is not available"):
        SQPController(Problem(), preset=PLAIN, fill="compiled")


@needs_compiler
@pytest.mark.parametrize("preset", ["tuned-gradient", "tuned"])
def test_the_default_rows_are_the_numpy_rows_around_and_inside_the_obstacles(preset):
    # states all around both obstacles (inside their margins, and inside them), perturbed
    # nominals, some given and some rolled out: x_1's ray rows, the base rows, the slack
    # caps, the bound on v_0 and the entry rows take every branch
    from mpc_zoo import cec as cec_module
    from mpc_zoo.cec import Nominal

    ctrl = SQPController(Problem(), preset=preset, fill="compiled")
    qp, fill, cec = ctrl._qp, ctrl._compiled, ctrl.cec
    assert fill is not None
    rng = np.random.default_rng(5)
    entering = 0
    for k in range(400):
        centre = cec.obstacle_centers[k % 2]
        angle, distance = rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.2)
        x = np.r_[centre + distance * np.array([np.cos(angle), np.sin(angle)]), rng.uniform(-9, 9)]
        if k % 4 == 3:  # inside the margin, heading into the obstacle
            outward = np.array([np.cos(angle), np.sin(angle)])
            x[:2] = centre + (0.5 + rng.uniform(0.01, 0.15)) * outward
            x[2] = angle + np.pi + rng.uniform(-0.5, 0.5)
        entries = cec_module.ray_entries(x, cec.obstacle_centers, cec.obstacle_radii)
        entering += bool(np.isfinite(entries[k % 2]))
        t = int(rng.integers(0, 500))
        guess = cec.feasible_guess(t, x)
        controls = guess.controls + rng.normal(0.0, 0.3, guess.controls.shape)
        states = cec.rollout(x, controls)
        given = k % 3 == 1
        if given:
            states = states + rng.normal(0.0, 0.1, states.shape)
        fill.fill(t, x, states if given else None, controls)
        got = [a.copy() for a in (qp.P_vals, qp.A_vals, qp.q, qp.l, qp.u)]
        data = qp.fill(cec.linearise(t, x, Nominal(states, controls, "given")))
        for want, value in zip(
            (data.P_vals, data.A_vals, data.q, data.l, data.u), got, strict=True
        ):
            np.testing.assert_array_equal(value, want)
    assert entering >= 100


@needs_compiler
def test_default_rows_whose_numbers_differ_by_an_ulp_are_refused(tmp_path, monkeypatch):
    # numpy's (m, 2) @ (2,) fuses its second product here; the plain sum moves the slack
    # caps and the ray rows by an ulp now and then
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    unfused = compiled_fill.C_SOURCE.replace(
        "return fma(a0, x0, a1 * x1);", "return a0 * x0 + a1 * x1;"
    )
    assert unfused != compiled_fill.C_SOURCE
    monkeypatch.setattr(compiled_fill, "C_SOURCE", unfused)
    assert SQPController(Problem(), preset=PLAIN, fill="auto").setup.compiled_fill is True
    assert SQPController(Problem(), fill="auto").setup.compiled_fill is False


def test_where_the_compiled_fill_does_not_apply_auto_keeps_numpy():
    # The heading room held at the nominal heading (tuned-risk) and the hard rows without
    # the gradient (tuned-safe) are not in the C code; neither are qpsolvers' backends.
    for preset in ("tuned-risk", "tuned-safe"):
        ctrl = SQPController(Problem(), preset=preset, fill="auto")
        assert ctrl.setup.compiled_fill is False
    if ccompile.find_compiler() is not None:
        for preset in PRESETS:
            ctrl = SQPController(Problem(), preset=preset, fill="auto")
            assert ctrl.setup.compiled_fill is True
    others = [b for b in installed_backends() if b not in BACKENDS]  # the qpsolvers-routed ones
    if others:
        ctrl = SQPController(Problem(), backend=others[0], fill="auto")
        assert ctrl.setup.compiled_fill is False
        with pytest.raises(ControllerError, match="not available"):
            SQPController(Problem(), backend=others[0], fill="compiled")
    with pytest.raises(ValueError, match="fill must be one of"):
        SQPController(Problem(), fill="fortran")


def test_without_a_compiler_auto_falls_back_to_numpy(monkeypatch):
    monkeypatch.setattr(ccompile, "find_compiler", lambda: None)
    ctrl = SQPController(Problem(), fill="auto")
    assert ctrl.setup.compiled_fill is False
    assert ctrl.step(0, ctrl.problem.x0_array).status == "ok"


def test_without_a_toolchain_compiling_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty folder: no compiler on it
    assert ccompile.find_compiler() is None
    with pytest.raises(ccompile.CompileError, match=r"no C compiler: \$CC is not set"):
        ccompile.compile_shared("int answer = 42;\n", "mpc_zoo_test")
    monkeypatch.setenv("CC", "no-such-cc")
    with pytest.raises(ccompile.CompileError, match="'no-such-cc' is not an executable"):
        ccompile.require_compiler()


@needs_compiler
def test_a_library_is_compiled_once_into_the_cache_and_found_again(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_ZOO_CACHE", str(tmp_path))
    source = "int mpc_zoo_answer(void) { return 42; }\n"
    path, fresh = ccompile.compile_shared(source, "mpc_zoo_test")
    assert fresh and path.exists() and path.parent == tmp_path / ccompile.CACHE_FOLDER
    assert ccompile.compile_shared(source, "mpc_zoo_test") == (path, False)
    other, fresh = ccompile.compile_shared(source, "mpc_zoo_test", args=("-DUNUSED=1",))
    assert fresh and other != path  # other arguments, a library of their own
    with pytest.raises(ccompile.CompileError, match="failed"):
        ccompile.compile_shared("this is not C\n", "mpc_zoo_test")
    assert not list((tmp_path / ccompile.CACHE_FOLDER).glob("*.tmp"))
