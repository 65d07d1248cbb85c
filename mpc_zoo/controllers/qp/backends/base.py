"""What every QP backend is: the :class:`QPBackend` interface and the gathers it shares.

A backend binds one QP solver to one :class:`~mpc_zoo.controllers.qp.structure.QPStructure`.
At set-up it precomputes a gather index (and a sign) from the triplet values into the
data array of its own CSC matrices, so a solve costs one numpy gather per matrix and no
sparse matrix construction. A backend class also declares what the table of backends
(:mod:`mpc_zoo.controllers.qp.backends`) needs to know about it: its :attr:`~QPBackend.name`,
the modules it :attr:`~QPBackend.requires` (with an :attr:`~QPBackend.install_hint`) and
its :attr:`~QPBackend.default_tol` per controller mode.
"""

from __future__ import annotations

import importlib.util
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mpc_zoo.controllers.qp.structure import FloatArray, IntArray, QPData, QPResult, QPStructure
from mpc_zoo.validation import MAX_QP_ITERATIONS, integer, real


@dataclass(frozen=True)
class Gather:
    """One of a backend's data arrays as a gather from the QP's values: ``dest[k] =
    clip(sign[k] * source[index[k]], lower, upper)``, ``source`` one of P's or A's
    values (triplet order), q, or l and u side by side ("lu": l then u). A compiled fill
    (:mod:`mpc_zoo.controllers.qp.compiled_fill`) writes the backend's arrays with these."""

    source: str
    index: IntArray
    dest: FloatArray
    sign: FloatArray | None = None
    lower: float = -math.inf
    upper: float = math.inf

    def expected(self, data: QPData) -> FloatArray:
        """The gather in numpy (what the backend's own conversion computes)."""
        sources = {
            "P": data.P_vals,
            "A": data.A_vals,
            "q": data.q,
            "lu": np.concatenate([data.l, data.u]),
        }
        values = sources[self.source][self.index]
        if self.sign is not None:
            values = values * self.sign
        return np.minimum(np.maximum(values, self.lower), self.upper)


def csc_gather(
    n_rows: int, n_cols: int, rows: IntArray, cols: IntArray
) -> tuple[IntArray, IntArray, IntArray]:
    """CSC ``(indptr, indices)`` of the triplets and the gather ``order`` such that
    ``data = values[order]``; entries are sorted by column, then row."""
    order = np.lexsort((rows, cols)).astype(np.int64)
    indices = rows[order].astype(np.int64)
    counts = np.bincount(cols, minlength=n_cols)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return indptr, indices, order


def csc(n_rows: int, n_cols: int, rows: IntArray, cols: IntArray) -> tuple[Any, IntArray]:
    """A scipy CSC matrix with the triplets' pattern (data zero) and its gather order."""
    from scipy import sparse

    indptr, indices, order = csc_gather(n_rows, n_cols, rows, cols)
    matrix = sparse.csc_matrix(
        (np.zeros(order.size), indices, indptr), shape=(n_rows, n_cols), copy=False
    )
    matrix.has_sorted_indices = True
    return matrix, order


def inequality_stack(structure: QPStructure) -> tuple[IntArray, IntArray, FloatArray, IntArray]:
    """Rows of ``G z <= h`` from the finite sides of the non-equality rows.

    Returns the triplet source index, the G row and sign of every G entry, and for every
    G row the original row it comes from (its sign is +1 for upper, -1 for lower rows)."""
    eq = structure.equality
    upper_rows = np.flatnonzero(structure.upper_finite & ~eq)
    lower_rows = np.flatnonzero(structure.lower_finite & ~eq)
    g_row_of_upper = np.full(structure.m, -1)
    g_row_of_upper[upper_rows] = np.arange(upper_rows.size)
    g_row_of_lower = np.full(structure.m, -1)
    g_row_of_lower[lower_rows] = upper_rows.size + np.arange(lower_rows.size)
    src_parts, row_parts, sign_parts = [], [], []
    for g_row_of, sign in ((g_row_of_upper, 1.0), (g_row_of_lower, -1.0)):
        k = np.flatnonzero(g_row_of[structure.A_rows] >= 0)
        src_parts.append(k)
        row_parts.append(g_row_of[structure.A_rows[k]])
        sign_parts.append(np.full(k.size, sign))
    source_rows = np.concatenate([upper_rows, lower_rows])
    return (
        np.concatenate(src_parts),
        np.concatenate(row_parts),
        np.concatenate(sign_parts),
        source_rows,
    )


class QPBackend(ABC):
    """A QP solver bound to one :class:`QPStructure`."""

    name: str = "backend"
    """The name controllers pick the backend by (``SQPController(backend=...)``)."""
    requires: ClassVar[tuple[str, ...]] = ()
    """The modules the backend imports; it is installed when all of them are."""
    install_hint: ClassVar[str] = ""
    """How to install :attr:`requires`, shown where the backend is missing."""
    default_tol: ClassVar[dict[str, float]] = {}
    """The QP tolerance per controller mode ("rti", "sqp") where the controller sets none."""

    def __init__(self, structure: QPStructure, tol: float, max_iter: int) -> None:
        # Named as the controllers' settings name them (SQPController's qp_tol, qp_max_iter).
        self.tol = real(tol, "qp_tol", 0.0, low_open=True)
        self.max_iter = integer(max_iter, "qp_max_iter", 1, MAX_QP_ITERATIONS)
        self.structure = structure
        self.warm_x: FloatArray | None = None
        self.warm_y: FloatArray | None = None

    @classmethod
    def installed(cls) -> bool:
        """Whether every module in :attr:`requires` can be imported here."""
        return all(importlib.util.find_spec(module) is not None for module in cls.requires)

    @classmethod
    def create(cls, name: str, structure: QPStructure, **kwargs: Any) -> QPBackend:
        """The backend called ``name`` of this class for ``structure``; ``kwargs`` are
        the constructor's (``tol``, ``max_iter``)."""
        return cls(structure, **kwargs)

    def set_warm_start(self, x: FloatArray | None, y: FloatArray | None = None) -> None:
        """Primal (and dual) guess for the next solve; backends that cannot use it ignore it.
        Zeros for both make the next solve a cold start."""
        self.warm_x = x
        self.warm_y = y

    def reset(self) -> None:
        """Forget everything carried from earlier solves (warm starts, adapted step sizes)."""
        self.warm_x = self.warm_y = None

    def prepare(self, data: QPData) -> None:  # noqa: B027 - optional, empty by default
        """One-off set-up with representative values (factorisation structures, solver
        objects), so that the first control step is timed like every other one."""

    @abstractmethod
    def solve(self, data: QPData) -> QPResult:
        """Solve the QP with these values."""

    def bind(self) -> list[Gather] | None:
        """The gathers that fill this backend's own data arrays from the QP's values, for a
        compiled fill to run; None when the backend has no such arrays (then
        :meth:`solve` converts the values itself). After binding, :meth:`solve_bound`
        solves with whatever those arrays hold."""
        return None

    def solve_bound(self, q: FloatArray) -> QPResult:
        """Solve with the bound arrays as the compiled fill left them and the linear term
        ``q`` (the QP's own, in variable order)."""
        raise NotImplementedError(f"the {self.name} backend has no bound data arrays")
