"""The generated solver of one LTV controller, loaded from its cache entry
(:func:`~mpc_zoo.controllers.ltv.codegen.cached_entry`): the packed parameter's values
in, the states, the controls and the solver's status out.

The generated module keeps the solver's workspace in static C data: one workspace per
problem in a process (pybind11 refuses a second copy of the same types), shared by the
controllers of that problem. So that one controller never warm starts from another's
iterate, :class:`GeneratedSolver` restarts it cold (``mpc_zoo_cold_start``, added to the
binding by :mod:`~mpc_zoo.controllers.ltv.codegen`) at every reset and whenever another
controller solved last.
"""

from __future__ import annotations

import importlib.util
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from mpc_zoo.controllers.ltv.codegen import CodegenError, Entry, entry_prefix
from mpc_zoo.model import FloatArray

_MODULES: dict[Path, ModuleType] = {}
_LAST_OWNER: dict[Path, int] = {}
_LOCK = threading.Lock()


def _module(library: Path, digest: str) -> ModuleType:
    """The extension module of ``library``, loaded once per process."""
    with _LOCK:
        module = _MODULES.get(library)
        if module is None:
            spec = importlib.util.spec_from_file_location(
                f"_mpc_zoo_cpg_{digest}.cpg_module", library
            )
            if spec is None or spec.loader is None:
                raise CodegenError(f"cannot load the generated solver {library}")
            try:
                module = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(module)
            except ImportError as exc:
                raise CodegenError(f"cannot load the generated solver {library}: {exc}") from exc
            _MODULES[library] = module
        return module


@dataclass
class Solution:
    """One solve of the generated solver."""

    states: FloatArray
    controls: FloatArray
    solved: bool
    """The solver reached its tolerances (OSQP's status ``solved``)."""
    status: str
    """The solver's own status text."""
    iterations: int
    own_time: float
    """Seconds of the generated ``cpg_solve`` (the parameter map and OSQP), on the
    binding's clock."""


class GeneratedSolver:
    """The generated solver of one controller: the packed parameter in, the states and
    controls out, restarted cold at :meth:`cold_start` and whenever another controller
    of the same problem solved last (they share the module's static workspace)."""

    def __init__(self, entry: Entry, horizon: int, rho: float) -> None:
        start = time.perf_counter()
        self.entry = entry
        self.module = _module(entry.library, entry.digest)
        prefix = entry_prefix(entry.digest) + "_"
        self._params = getattr(self.module, f"{prefix}cpg_params")()
        self._updated = getattr(self.module, f"{prefix}cpg_updated")()
        self._updated.step_data = True
        self._shapes = {"x": (horizon + 1, 3), "u": (horizon, 2)}
        self._rho = rho
        self._cold = True
        self.load_time = time.perf_counter() - start

    def cold_start(self) -> None:
        """Start the next solve from the solver's initial rho and zero iterates."""
        self._cold = True

    def solve(self, data: FloatArray) -> Solution:
        """Solve with the packed parameter's values ``data``."""
        library = self.entry.library
        with _LOCK:
            if self._cold or _LAST_OWNER.get(library) != id(self):
                if self.module.mpc_zoo_cold_start(self._rho) != 0:
                    raise CodegenError("the generated OSQP refused its initial rho")
                self._cold = False
            _LAST_OWNER[library] = id(self)
            self._params.step_data = data.tolist()
            result = self.module.solve(self._updated, self._params)
        info = result.cpg_info
        prim = result.cpg_prim
        return Solution(
            states=np.reshape(prim.x, self._shapes["x"], order="F"),
            controls=np.reshape(prim.u, self._shapes["u"], order="F"),
            solved=info.status == "solved",
            status=str(info.status),
            iterations=int(info.iter),
            own_time=float(info.time),
        )
