"""The bypass of cvxpy's per-call machinery for re-solving the compiled LTV QP.

After the first ``problem.solve`` (which compiles the DPP problem), each step re-solves
through :class:`FastPath`: the same reductions, parameter map and solver calls as
``problem.solve`` on a compiled problem, without its per-call checks and its full
unpacking. For cvxpy's OSQP interface :class:`DirectOSQP` goes one level further and
applies the parameter map as one fixed gather. Both give the solver the same numbers in
the same calls as ``problem.solve``, so the closed loop is the same to the bit
(``tests/test_ltv_cvxpy.py`` checks it against ``fast_path=False``).

What it relies on in cvxpy, beyond the documented ``Problem.get_problem_data`` and
``SolvingChain.solve_via_data``:

* the compiled program ``data[cvxpy.settings.PARAM_PROB]`` (``ParamConicProg`` /
  ``ParamQuadProg``): ``var_id_to_col``, ``x.id``, ``q``, ``lb_tensor``, ``ub_tensor``,
  ``reduced_A`` and ``reduced_P`` (their ``reduced_mat``), ``total_param_size``,
  ``param_id_to_col``, ``param_id_to_size``, ``id_to_param``; the variables stacked in
  its solution vector in Fortran order;
* the chain: every reduction's ``update_parameters``, ``chain.solver.apply`` /
  ``invert`` and its ``VAR_ID``; ``cvxpy.cvxcore.python.canonInterface.get_parameter_vector``;
* for :class:`DirectOSQP`: ``Problem._solver_cache["OSQP"]``, the ``(solver, data,
  results)`` triple cvxpy's OSQP interface (``osqp_qpif.OSQP``) keeps, its
  ``STATUS_MAP``, and the steps of its ``solve_via_data`` warm branch, repeated here
  (update what changed, warm start after an optimal solve, eps 1e-5 and max_iter 10000
  unless given, polishing when refactorising unless given); OSQP's 1.x Python API.

Versions: written against cvxpy 1.9 with OSQP 1.1; the bit-for-bit tests of
``tests/test_ltv_cvxpy.py`` pass on cvxpy 1.8.2 and 1.9.4. cvxpy before 1.8 has no
``update_parameters`` on its reductions (nor the "COO" canonicalisation backend the
controller uses by default), so there the fast path is not set up.

How it falls back: :func:`attach_fast_path` returns None, and the controller keeps
``problem.solve`` at every step, when cvxpy has no cached parameter map, has reduced a
variable away, or its internals are not the ones above (a reduction without
``update_parameters``, an attribute, key or import missing). :meth:`DirectOSQP.attach`
returns None, and :class:`FastPath` keeps cvxpy's own ``apply``, for any solver but
cvxpy's OSQP interface, parametric bounds or linear term, a missing internal, or
gathered arrays that differ from cvxpy's by a single bit.
:func:`forget_solver_state` drops the solver objects cvxpy caches between solves, so the
next ``problem.solve`` starts its solver cold, as on a new problem.
"""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np
from cvxpy.error import SolverError

from mpc_zoo.model import FloatArray

# What a cvxpy with other internals raises in the attach steps below.
_MISSING_INTERNALS = (AttributeError, KeyError, TypeError, ImportError)


def attach_fast_path(
    problem: cp.Problem,
    variables: dict[str, cp.Variable],
    solve_kwargs: dict[str, Any],
    solver_options: dict[str, Any],
    direct: bool,
) -> FastPath | None:
    """The fast path of a problem ``problem.solve(**solve_kwargs)`` has compiled and has
    just solved, with :class:`DirectOSQP` when ``direct`` (that solve was optimal) and it
    applies; None when cvxpy's internals do not allow one."""
    try:
        fast = FastPath.attach(problem, variables, solve_kwargs)
    except _MISSING_INTERNALS:
        return None
    if fast is not None and direct:
        try:
            fast.direct = DirectOSQP.attach(fast, solver_options)
        except _MISSING_INTERNALS:
            fast.direct = None
    return fast


def forget_solver_state(problem: cp.Problem) -> None:
    """Drop the solver objects and last solutions cvxpy keeps for warm starts
    (``Problem._solver_cache``); the compiled parameter map stays."""
    cache = getattr(problem, "_solver_cache", None)
    if isinstance(cache, dict):
        cache.clear()


class FastPath:
    """cvxpy's documented route for re-solving a compiled DPP problem, step by step.

    ``problem.solve`` on a problem it has compiled already does: update the parameters of
    the reductions, apply the cached parameter-to-data map (``ParamConicProg``: the
    solver's ``apply`` calls ``apply_parameters``), hand the data to the solver
    (``SolvingChain.solve_via_data``, which warm-starts from the solver it cached), invert
    the whole reduction chain and write every variable's value and the objective's.
    This does the same first three with the same objects, so the solver receives the same
    numbers in the same calls, and then inverts only the solver's reduction and reads the
    two variables the controller needs out of the stacked solution vector
    (``ParamConicProg.split_solution``'s columns), skipping the rest of the unpacking and
    ``problem.solve``'s per-call checks (parameter values, cache keys, DPP).
    """

    def __init__(
        self,
        problem: cp.Problem,
        chain: Any,
        param_prog: Any,
        columns: dict[str, tuple[int, tuple[int, ...]]],
        warm_start: bool,
    ) -> None:
        self.problem = problem
        self.chain = chain
        self.param_prog = param_prog
        self.columns = columns
        self.warm_start = warm_start

    @classmethod
    def attach(
        cls, problem: cp.Problem, variables: dict[str, cp.Variable], solve_kwargs: dict[str, Any]
    ) -> FastPath | None:
        """The fast path of a problem ``problem.solve(**solve_kwargs)`` has compiled (None
        when cvxpy has no cached parameter map for it or reduced one of the variables)."""
        solver = solve_kwargs["solver"]
        warm_start = bool(solve_kwargs["warm_start"])
        canon_backend = solve_kwargs.get("canon_backend")
        data, chain, _ = problem.get_problem_data(solver, canon_backend=canon_backend)
        param_prog = data.get(cp.settings.PARAM_PROB) if isinstance(data, dict) else None
        if param_prog is None:
            return None
        # cvxpy before 1.8 updates parameters by another route: its reductions lack this.
        if not all(hasattr(reduction, "update_parameters") for reduction in chain.reductions):
            return None
        columns = {}
        for key in ("x", "u"):
            var = variables[key]
            col = param_prog.var_id_to_col.get(var.id)
            if col is None:
                return None
            columns[key] = (int(col), var.shape)
        return cls(problem, chain, param_prog, columns, warm_start)

    direct: DirectOSQP | None = None
    """For cvxpy's OSQP interface: the parameter map applied by a fixed gather
    (:class:`DirectOSQP`), set by the controller after the first solve."""

    def solve(
        self, solver_options: dict[str, Any]
    ) -> tuple[FloatArray | None, FloatArray | None, str, int, float | None]:
        """Solve with the parameters' current values and these solver options (a copy
        is handed over, as ``problem.solve`` hands its keyword arguments): the states and
        controls (None without a solution), cvxpy's status, the iterations and the
        solver's own time."""
        chain = self.chain
        for reduction in chain.reductions:
            reduction.update_parameters(self.problem)
        if self.direct is not None:
            status, iterations, reported, stacked = self.direct.solve(solver_options)
            return (*self.split(stacked), status, iterations, reported)
        data, solver_inverse = chain.solver.apply(self.param_prog)
        raw = chain.solve_via_data(self.problem, data, self.warm_start, False, dict(solver_options))
        solution = chain.solver.invert(raw, solver_inverse)
        status = str(solution.status)
        if status in cp.settings.ERROR:
            raise SolverError(f"Solver '{chain.solver.name()}' failed.")
        attr = solution.attr
        reported = attr.get(cp.settings.SOLVE_TIME)
        iterations = int(attr[cp.settings.NUM_ITERS]) if attr.get(cp.settings.NUM_ITERS) else -1
        # The stacked variable of the compiled program, keyed by its id (conic solvers) or
        # by the solver's VAR_ID (cvxpy's QP solvers).
        primal = solution.primal_vars or {}
        stacked = primal.get(self.param_prog.x.id, primal.get(chain.solver.VAR_ID))
        return (*self.split(stacked), status, iterations, reported)

    def split(self, stacked: Any) -> tuple[FloatArray | None, FloatArray | None]:
        """The states and controls out of the stacked solution vector (None, None
        without one): ``ParamConicProg.split_solution``'s columns and Fortran order."""
        if stacked is None:
            return None, None
        vector = np.asarray(stacked).ravel()
        values = []
        for col, shape in self.columns.values():
            size = int(np.prod(shape))
            values.append(np.reshape(vector[col : col + size], shape, order="F"))
        return values[0], values[1]


def _parameter_vector(param_prog: Any) -> FloatArray:
    """The compiled program's parameter vector (its last entry the constant 1), as
    ``ParamConicProg.apply_parameters`` forms it."""
    from cvxpy.cvxcore.python import canonInterface

    return np.asarray(
        canonInterface.get_parameter_vector(
            param_prog.total_param_size,
            param_prog.param_id_to_col,
            param_prog.param_id_to_size,
            lambda idx: np.array(param_prog.id_to_param[idx].value),
        )
    )


class DirectOSQP:
    """cvxpy's OSQP re-solve with the parameter map applied as one fixed gather.

    cvxpy's ``apply`` multiplies the compiled (reduced) tensors by the parameter vector,
    wraps the values in sparse matrices, splits them into equality and inequality rows
    (negating the latter) and its OSQP interface stacks them again, takes P's upper
    triangle and compares every array with the last solve's: about 1 ms of scipy
    bookkeeping here, for a pattern that never changes. This does the same two products
    (``reduced_mat @ parameter_vector``, the same calls, so the same numbers) and then a
    gather with signs that it derived once by passing codes (1, 2, 3, ...) instead of
    values through cvxpy's own ``apply`` and the same stacking, so every entry lands where
    cvxpy puts it. The OSQP object is cvxpy's (from its solver cache) and is driven by the
    same calls in the same order as ``OSQP.solve_via_data`` on a warm start: update
    what changed, warm start from the last solution when it was optimal, the same
    settings, solve. :meth:`attach` checks the gathered arrays against cvxpy's own, bit for
    bit, and returns None (cvxpy's path stays) when they differ or the problem is not
    one it knows (another solver, parametric bounds or linear term).
    """

    def __init__(self, fast: FastPath, maps: dict[str, tuple[Any, Any]], q: FloatArray) -> None:
        self.fast = fast
        self.maps = maps
        self.q = q
        solver, old_data, results = fast.problem._solver_cache["OSQP"]
        self.solver = solver
        self.results = results
        self.old = {
            "q": np.asarray(old_data["q"]),
            "l": np.asarray(old_data["l"]),
            "u": np.asarray(old_data["u"]),
            "P": np.asarray(old_data[cp.settings.P].data),
            "A": np.asarray(old_data["Ax"].data),
        }
        from cvxpy.reductions.solvers.qp_solvers.osqp_qpif import OSQP as CvxpyOSQP

        self.status_map = CvxpyOSQP.STATUS_MAP

    @classmethod
    def attach(cls, fast: FastPath, solver_options: dict[str, Any]) -> DirectOSQP | None:
        from cvxpy.reductions.solvers.qp_solvers.osqp_qpif import OSQP as CvxpyOSQP

        prog = fast.param_prog
        if (
            type(fast.chain.solver) is not CvxpyOSQP
            or "OSQP" not in fast.problem._solver_cache
            or getattr(prog, "lb_tensor", None) is not None
            or getattr(prog, "ub_tensor", None) is not None
            or prog.q[:, :-1].nnz != 0
            or prog.reduced_A.reduced_mat is None
            or prog.reduced_P.reduced_mat is None
        ):
            return None
        pvec = _parameter_vector(prog)
        if pvec[-1] != 1.0:
            return None
        actual = _osqp_arrays(fast)
        coded = _osqp_arrays(fast, coded=True)
        maps: dict[str, tuple[Any, Any]] = {}
        for key, values in coded.items():
            source = "P" if key in ("P", "P_triu") else "A"
            code = np.asarray(values)
            finite = np.isfinite(code)
            index = np.where(finite, np.abs(code) - 1, 0).astype(np.intp)
            sign = np.where(finite, np.sign(code), code)  # -inf rows stay -inf
            maps[key] = (source, (index, sign, finite))
        direct = cls(fast, maps, np.asarray(actual["q"]))
        gathered = direct.arrays(pvec)
        for key, want in actual.items():
            if not np.array_equal(np.asarray(want), gathered[key]):
                return None
        return direct

    def arrays(self, pvec: FloatArray) -> dict[str, FloatArray]:
        """OSQP's data for this parameter vector: P (all of it and its upper triangle),
        A, q, l, u."""
        prog = self.fast.param_prog
        values = {"A": prog.reduced_A.reduced_mat @ pvec, "P": prog.reduced_P.reduced_mat @ pvec}
        out = {"q": self.q}
        for key, (source, (index, sign, finite)) in self.maps.items():
            if key == "q":
                continue
            gathered = values[source][index] * sign
            out[key] = np.where(finite, gathered, sign) if not finite.all() else gathered
        return out

    def solve(self, solver_options: dict[str, Any]) -> tuple[str, int, float | None, Any]:
        """``OSQP.solve_via_data``'s warm branch and ``OSQP.invert``'s status, on the
        gathered arrays: cvxpy's status, iterations, the solver's time, the stacked x."""
        data = self.arrays(_parameter_vector(self.fast.param_prog))
        old = self.old
        new_args: dict[str, FloatArray] = {}
        for key in ("q", "l", "u"):
            if np.any(data[key] != old[key]):
                new_args[key] = data[key]
        factorizing = False
        if data["P"].shape != old["P"].shape or np.any(data["P"] != old["P"]):
            new_args["Px"] = data["P_triu"]
            factorizing = True
        if data["A"].shape != old["A"].shape or np.any(data["A"] != old["A"]):
            new_args["Ax"] = data["A"]
            factorizing = True
        solver = self.solver
        if new_args:
            solver.update(**new_args)
        if self.status_map.get(self.results.info.status_val, cp.settings.SOLVER_ERROR) == (
            cp.settings.OPTIMAL
        ):
            solver.warm_start(self.results.x, self.results.y)
        opts = dict(solver_options)
        opts["eps_abs"] = opts.get("eps_abs", 1e-5)
        opts["eps_rel"] = opts.get("eps_rel", 1e-5)
        opts["max_iter"] = opts.get("max_iter", 10000)
        opts["polishing"] = opts.get("polishing", factorizing)
        solver.update_settings(verbose=False, **opts)
        results = solver.solve(raise_error=False)
        self.results = results
        self.old = {key: data[key] for key in ("q", "l", "u", "P", "A")}
        status = self.status_map.get(results.info.status_val, cp.settings.SOLVER_ERROR)
        if status in cp.settings.ERROR:
            raise SolverError("Solver 'OSQP' failed.")
        reported = float(results.info.run_time)
        if status not in cp.settings.SOLUTION_PRESENT:
            return str(status), -1, reported, None
        return str(status), int(results.info.iter), reported, np.array(results.x)


def _osqp_arrays(fast: FastPath, coded: bool = False) -> dict[str, Any]:
    """The arrays cvxpy's OSQP interface hands to OSQP, built by cvxpy's own ``apply``
    and its interface's stacking; with ``coded`` the compiled tensors are swapped, for
    this one call, for ones that give each value's 1-based position instead of it."""
    import scipy.sparse as sp

    prog = fast.param_prog
    swapped = []
    if coded:
        for reduced in (prog.reduced_A, prog.reduced_P):
            rows = reduced.reduced_mat.shape[0]
            cols = reduced.reduced_mat.shape[1]
            codes = sp.csr_matrix(
                (np.arange(1.0, rows + 1.0), (np.arange(rows), np.full(rows, cols - 1))),
                shape=(rows, cols),
            )
            swapped.append((reduced, reduced.reduced_mat))
            reduced.reduced_mat = codes
    try:
        data, _ = fast.chain.solver.apply(prog)
    finally:
        for reduced, original in swapped:
            reduced.reduced_mat = original
    P = data[cp.settings.P]
    A = sp.vstack([data[cp.settings.A], data[cp.settings.F]]).tocsc()
    b, g = data[cp.settings.B], data[cp.settings.G]
    P_csc = sp.csc_matrix((P.data, P.indices, P.indptr), shape=P.shape)
    return {
        "q": data[cp.settings.Q],
        "l": np.concatenate([b, -np.inf * np.ones(g.shape)]),
        "u": np.concatenate((b, g)),
        "P": P_csc.data,
        "P_triu": sp.csc_array(sp.triu(P_csc, format="csc")).data,
        "A": sp.csc_matrix((A.data, A.indices, A.indptr), shape=A.shape).data,
    }
