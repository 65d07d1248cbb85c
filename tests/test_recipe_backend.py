"""CONTRIBUTING's "add a QP backend" recipe, followed with a throwaway backend.

The recipe: one module with a :class:`~mpc_zoo.controllers.qp.backends.QPBackend`
subclass, one line in the table of backends
(:func:`~mpc_zoo.controllers.qp.backends.register_backend`, or the table itself) and one
:class:`~mpc_zoo.controllers.ControllerSpec`. The throwaway here delegates every solve to
the Clarabel backend, so it is the ``rti-clarabel`` controller under another name.
"""

from __future__ import annotations

import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import mpc_zoo.controllers as controllers
from mpc_zoo.controllers import ControllerSpec, Status
from mpc_zoo.controllers.qp import backends
from mpc_zoo.controllers.qp.backends import installed_backends, make_backend, register_backend
from mpc_zoo.simulate import simulate

pytest.importorskip("clarabel")

NAME = "throwaway"

# The backend's module, as a contributor would write it: its name, what it requires, its
# default tolerance per mode, and solve (here Clarabel's, under another name).
MODULE = textwrap.dedent(
    '''
    """A throwaway QP backend: Clarabel's solves under another name."""

    from __future__ import annotations

    from typing import ClassVar

    from mpc_zoo.controllers.qp.backends.base import QPBackend
    from mpc_zoo.controllers.qp.backends.clarabel import ClarabelBackend
    from mpc_zoo.controllers.qp.structure import QPData, QPResult, QPStructure


    class ThrowawayBackend(QPBackend):
        name = "throwaway"
        requires: ClassVar[tuple[str, ...]] = ("clarabel",)
        install_hint: ClassVar[str] = "pip install clarabel"
        default_tol: ClassVar[dict[str, float]] = {"rti": 1e-7, "sqp": 1e-9}

        def __init__(self, structure: QPStructure, tol: float = 1e-7, max_iter: int = 200):
            super().__init__(structure, tol, max_iter)
            self._inner = ClarabelBackend(structure, tol=tol, max_iter=max_iter)
            self.solves = 0

        def prepare(self, data: QPData) -> None:
            self._inner.prepare(data)

        def solve(self, data: QPData) -> QPResult:
            self.solves += 1
            return self._inner.solve(data)
    '''
)


@pytest.fixture
def throwaway(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[type]:
    """The throwaway backend's module written into a package on ``sys.path``, its class
    in the table of backends and ``rti-throwaway`` in the registry, for one test."""
    package = tmp_path / "throwaway_qp"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "backend.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    from throwaway_qp.backend import ThrowawayBackend

    # the table's one new line, in a copy of the table that the test's end throws away
    monkeypatch.setattr(backends, "BACKENDS", dict(backends.BACKENDS))
    register_backend(ThrowawayBackend)
    controllers.register(
        ControllerSpec(
            name=f"rti-{NAME}",
            factory="mpc_zoo.controllers.sqp:SQPController",
            description="real-time iteration on the throwaway backend (Clarabel underneath)",
            family="sqp",
            requires=("clarabel",),
            settings={"mode": "rti", "backend": NAME},
            install_hint="pip install clarabel",
        ),
        overwrite=True,
    )
    try:
        yield ThrowawayBackend
    finally:
        controllers.unregister(f"rti-{NAME}", missing_ok=True)
        sys.modules.pop("throwaway_qp.backend", None)
        sys.modules.pop("throwaway_qp", None)


def test_a_backend_added_by_the_recipe_builds_and_steps_on_the_course(throwaway: type) -> None:
    assert NAME in installed_backends()
    ctrl = controllers.make(f"rti-{NAME}")
    backend = ctrl._backend
    assert isinstance(backend, throwaway)
    assert ctrl.qp_tol == throwaway.default_tol["rti"]
    # no bound arrays: the numpy fill, with the backend's own solve
    assert ctrl.setup.compiled_fill is False
    rollout = simulate(ctrl, seed=0, n_steps=5)
    assert [r.status for r in rollout.results] == [Status.OK] * 5
    assert backend.solves == 5
    # Clarabel underneath: the same controls as rti-clarabel on the numpy fill
    reference = simulate(controllers.make("rti-clarabel", fill="numpy"), seed=0, n_steps=5)
    np.testing.assert_array_equal(rollout.controls, reference.controls)


def test_a_taken_name_is_refused_unless_overwritten(throwaway: type) -> None:
    class Other(throwaway):
        pass

    with pytest.raises(ValueError, match="registered already"):
        register_backend(Other)


def test_an_unknown_backend_lists_the_installed_ones() -> None:
    installed = installed_backends()
    for build in (
        lambda: make_backend("no-such-qp-solver", structure=None),
        lambda: controllers.make("rti-osqp", backend="no-such-qp-solver"),
    ):
        with pytest.raises(ValueError) as caught:
            build()
        message = str(caught.value)
        assert "unknown or uninstalled QP backend 'no-such-qp-solver'" in message
        assert f"installed: {', '.join(installed)}" in message
