"""The cvxpy LTV problem as generated C: cvxpygen writes it, CMake builds it once per
problem into the mpc_zoo cache, every later build loads it from there
(:mod:`~mpc_zoo.controllers.ltv.generated`).

:func:`cached_entry` keys an entry by a digest of everything that changes the generated
code (:func:`entry_digest`): the problem's whole expression tree with its constants (so
the horizon, the obstacle count, the weights, the bounds and the packed parameter's
layout), the solver and the settings baked into its workspace, the versions of
cvxpygen, cvxpy, OSQP and pybind11, the Python ABI, the platform and the compilers. An
entry is the compiled extension module and a manifest, under
``<cache>/cvxpygen/<solver>-<digest>/``; it is built in a private folder beside it and
renamed into place complete, under the entry's lock, so workers that start together
build it once and a failed build leaves nothing behind.

cvxpygen's own build (``pip install --target`` of the generated project) ignores the
compiler's exit code; here it is run with its output captured and its status checked,
without the package index, and a failure is a :class:`CodegenError` with the output's
tail. Two additions go into the generated code before it is compiled:

* the warm start of cvxpy's OSQP interface, which ``ltv-osqp`` re-solves with: after a
  solved step, the next solve starts from that solution with ``z = A x`` on the new
  data (OSQP's generated code would otherwise continue from its last iterate, ``z``
  of the old data, and stop elsewhere within its tolerance);
* ``mpc_zoo_cold_start(rho)`` in the binding: the generated data put back into the
  workspace (OSQP rescales all of its data whenever the matrices change, so this makes
  the state after a cold start the same whatever was solved before), the initial rho,
  zero iterates.

:func:`toolchain_problem` says, before anything is generated, what is missing to build.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
import warnings
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.atoms.atom import Atom

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.controllers.ccompile import CompileError, require_compiler

CODEGEN_SOLVERS: tuple[str, ...] = ("OSQP",)
"""The solvers whose generated code the controller runs. cvxpygen also writes Clarabel's,
but that build needs Eigen3 and the Rust toolchain with network access to fetch
Clarabel's crates."""
CACHE_FOLDER = "cvxpygen"
"""The cache's folder for the generated solvers (``<cache>/cvxpygen/<solver>-<digest>/``)."""
RECIPE = "mpc_zoo-cvxpygen-2"
"""The version of this build recipe (the injected binding, the entry's layout): part of
the digest, so a changed recipe never reads an entry of the old one."""
CXX_COMPILERS: tuple[str, ...] = ("g++", "c++", "clang++")
"""The C++ compilers (for the pybind11 binding) looked for when ``$CXX`` names none."""
PACKAGES: tuple[str, ...] = ("cvxpygen", "pybind11", "scikit_build_core", "pip")
"""The Python packages the build needs (the ``codegen`` extra)."""
INSTALL_HINT = 'pip install -e ".[codegen]"'
"""How to install :data:`PACKAGES`."""
BUILD_TIMEOUT_S = 1800
"""The longest the compile of one entry may take (a few minutes on a loaded 2-core
machine: the workspace is a large C file)."""
_MANIFEST = "manifest.json"
_BINDING_ANCHOR = "PYBIND11_MODULE(cpg_module, m) {"
_SOLVE_ANCHOR = "  osqp_solve(&solver);\n"
_SOLVE_INCLUDE = '#include "cpg_workspace.h"\n'
_WARM_START_SOURCE = """\
  // Added by mpc_zoo: as cvxpy's OSQP interface re-solves, the iterates start
  // from the last solution when it was solved, with z = A x on the new data.
  if (PREFIXmpc_zoo_warm) osqp_warm_start(&solver, sol_x, sol_y);
  osqp_solve(&solver);
  PREFIXmpc_zoo_warm = (solver.info->status_val == OSQP_SOLVED);
"""
_COLD_START_SOURCE = """
// Added by mpc_zoo: a cold start that leaves the solver in one state whatever it solved
// before. OSQP rescales all of its data whenever the matrices change, so the data are
// first put back to the generated values (kept at the first call, before any solve), then
// rho to its initial value and the iterates to zero.
#include <vector>
extern "C" int PREFIXmpc_zoo_warm;
static bool mpc_zoo_kept = false;
static std::vector<double> mpc_zoo_P, mpc_zoo_A, mpc_zoo_q, mpc_zoo_l, mpc_zoo_u;
static int mpc_zoo_cold_start(double rho) {
    cpg_csc* P = PREFIXCanon_Params.P;
    cpg_csc* A = PREFIXCanon_Params.A;
    OSQPInt m, n;
    osqp_get_dimensions(&solver, &m, &n);
    if (!mpc_zoo_kept) {
        mpc_zoo_P.assign(P->x, P->x + P->nnz);
        mpc_zoo_A.assign(A->x, A->x + A->nnz);
        mpc_zoo_q.assign(PREFIXCanon_Params.q, PREFIXCanon_Params.q + n);
        mpc_zoo_l.assign(PREFIXCanon_Params.l, PREFIXCanon_Params.l + m);
        mpc_zoo_u.assign(PREFIXCanon_Params.u, PREFIXCanon_Params.u + m);
        mpc_zoo_kept = true;
    }
    int flag = (int) osqp_update_data_mat(
        &solver, mpc_zoo_P.data(), OSQP_NULL, P->nnz, mpc_zoo_A.data(), OSQP_NULL, A->nnz);
    flag |= (int) osqp_update_data_vec(
        &solver, mpc_zoo_q.data(), mpc_zoo_l.data(), mpc_zoo_u.data());
    flag |= (int) osqp_update_rho(&solver, rho);
    osqp_cold_start(&solver);
    PREFIXmpc_zoo_warm = 0;
    return flag;
}

"""


class CodegenError(RuntimeError):
    """cvxpygen could not generate the problem's code, or its build failed (the message
    holds the cause or the build output's tail)."""


# -- what the build needs --------------------------------------------------------------
def find_cxx_compiler() -> str | None:
    """``$CXX`` if it is set and found, else the first of :data:`CXX_COMPILERS` on the
    PATH; None when there is none."""
    for candidate in (os.environ.get("CXX"), *CXX_COMPILERS):
        if candidate and (path := shutil.which(candidate)) is not None:
            return path
    return None


def find_cmake() -> str | None:
    """The ``cmake`` on the PATH, else the one the ``cmake`` package ships; None without."""
    found = shutil.which("cmake")
    if found is not None:
        return found
    if importlib.util.find_spec("cmake") is not None:
        import cmake  # the PyPI package: its binary lives in its data folder

        path = Path(getattr(cmake, "CMAKE_BIN_DIR", "")) / "cmake"
        return str(path) if path.exists() else None
    return None


def toolchain_problem() -> str | None:
    """What is missing to generate and build a solver here, in one line; None when
    nothing is."""
    missing = [name for name in PACKAGES if importlib.util.find_spec(name) is None]
    if missing:
        return f"missing Python packages {', '.join(missing)} (install with `{INSTALL_HINT}`)"
    try:
        require_compiler()
    except CompileError as exc:
        return str(exc)
    if find_cxx_compiler() is None:
        where = "$CXX is not an executable and" if os.environ.get("CXX") else "$CXX is not set and"
        return (
            f"no C++ compiler for the generated binding: {where} none of "
            f"{', '.join(CXX_COMPILERS)} is on the PATH"
        )
    if find_cmake() is None:
        return "no cmake: not on the PATH and the cmake package is not installed"
    return None


# -- the entry's digest ----------------------------------------------------------------
def _describe(value: Any, out: list[bytes]) -> None:
    """Every number and name of ``value`` (a piece of an expression's data) into ``out``."""
    if isinstance(value, np.ndarray):
        out.append(f"ndarray{value.dtype.str}{value.shape}".encode())
        out.append(np.ascontiguousarray(value).tobytes())
    elif sp.issparse(value):
        coo = sp.coo_array(value)
        coo.sum_duplicates()
        out.append(f"sparse{coo.shape}".encode())
        for part in (coo.row, coo.col, coo.data):
            out.append(np.ascontiguousarray(part).tobytes())
    elif isinstance(value, list | tuple):
        out.append(f"{type(value).__name__}{len(value)}(".encode())
        for item in value:
            _describe(item, out)
        out.append(b")")
    elif isinstance(value, dict):
        out.append(f"dict{len(value)}(".encode())
        for key in sorted(value, key=str):
            out.append(str(key).encode())
            _describe(value[key], out)
        out.append(b")")
    else:  # slices, numbers, strings, None, booleans: their repr is exact
        out.append(repr(value).encode())


def problem_fingerprint(problem: cp.Problem) -> str:
    """A digest of the whole problem: every node of the objective and the constraints
    (its type, shape and data), every constant's value, every variable's and parameter's
    name, shape and attributes. Variables and parameters are numbered by first
    appearance, so two builds of the same problem agree (cvxpy's ids do not)."""
    out: list[bytes] = []
    numbers: dict[int, int] = {}

    def visit(expr: Any) -> None:
        out.append(f"<{type(expr).__name__}{getattr(expr, 'shape', ())}".encode())
        if isinstance(expr, cp.Variable | cp.Parameter):
            number = numbers.setdefault(expr.id, len(numbers))
            out.append(f"#{number}:{expr.name()}".encode())
            _describe(expr.attributes, out)
        elif isinstance(expr, cp.Constant):
            _describe(expr.value, out)
        elif isinstance(expr, Atom):  # a constraint's data is its id: left out
            # typed as returning None in cvxpy's base class; the atoms return their data
            get_data: Any = expr.get_data
            _describe(get_data(), out)
        for arg in expr.args:
            visit(arg)
        out.append(b">")

    visit(problem.objective)
    for constraint in problem.constraints:
        visit(constraint)
    return hashlib.sha256(b"\0".join(out)).hexdigest()


@cache
def _tool_identity(tool: str) -> str:
    try:
        done = subprocess.run(
            [tool, "--version"], capture_output=True, text=True, timeout=60, check=False
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise CodegenError(f"cannot run {tool}: {exc}") from exc
    return f"{tool}\n{done.stdout}"


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "-"


def entry_digest(problem: cp.Problem, solver: str, settings: dict[str, Any]) -> str:
    """The cache key of the solver generated for ``problem`` with ``solver`` and its
    baked-in ``settings``: everything the generated and compiled code depends on."""
    digest = hashlib.sha256(problem_fingerprint(problem).encode())
    digest.update(f"{RECIPE} {solver} {json.dumps(settings, sort_keys=True)}".encode())
    for package in ("cvxpygen", "cvxpy", "osqp", "pybind11", "scikit-build-core"):
        digest.update(f"{package}={_version(package)}".encode())
    digest.update(
        f"{sys.implementation.cache_tag} {sysconfig.get_config_var('EXT_SUFFIX')}".encode()
    )
    digest.update(f"{platform.machine()} {platform.system()}".encode())
    for tool in (require_compiler(), find_cxx_compiler(), find_cmake()):
        digest.update(_tool_identity(str(tool)).encode())
    return digest.hexdigest()[:20]


# -- building an entry -----------------------------------------------------------------
@dataclass(frozen=True)
class Entry:
    """One cache entry: the compiled module and what its build recorded."""

    folder: Path
    library: Path
    digest: str
    solver: str
    settings: dict[str, Any]
    generate_time: float
    """Seconds cvxpygen took to write the code, when the entry was built."""
    compile_time: float
    """Seconds the compile took, when the entry was built."""
    built_now: bool
    """The entry was generated and compiled in this call (False: it was in the cache)."""


BUILDS_THIS_PROCESS = [0]
"""How many entries this process has generated and compiled (a counter the tests read)."""


def _complete(folder: Path) -> Entry | None:
    manifest = folder / _MANIFEST
    if not manifest.exists():
        return None
    record = json.loads(manifest.read_text())
    library = folder / record["library"]
    if not library.exists():
        return None
    return Entry(
        folder=folder,
        library=library,
        digest=record["digest"],
        solver=record["solver"],
        settings=record["settings"],
        generate_time=float(record["generate_time"]),
        compile_time=float(record["compile_time"]),
        built_now=False,
    )


def cached_entry(problem: cp.Problem, solver: str, settings: dict[str, Any]) -> Entry:
    """The entry of ``problem`` solved by ``solver`` with ``settings``: from the cache,
    or generated and compiled now (:class:`CodegenError` when that fails)."""
    digest = entry_digest(problem, solver, settings)
    folder = cache_dir() / CACHE_FOLDER / f"{solver.lower()}-{digest}"
    found = _complete(folder)
    if found is not None:
        return found
    with exclusive(folder.with_name(folder.name + ".lock")):
        found = _complete(folder)  # another process built it while this one waited
        if found is not None:
            return found
        entry = _build(problem, solver, settings, digest, folder)
    BUILDS_THIS_PROCESS[0] += 1
    return entry


def _build(
    problem: cp.Problem, solver: str, settings: dict[str, Any], digest: str, folder: Path
) -> Entry:
    folder.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    try:
        code = work / "code"
        start = time.perf_counter()
        prefix = entry_prefix(digest)
        _generate(problem, solver, settings, code, prefix=prefix)
        generate_time = time.perf_counter() - start
        _add_mpc_zoo_code(code, prefix + "_")
        start = time.perf_counter()
        built = _compile(code, work / "module")
        compile_time = time.perf_counter() - start
        staged = work / "entry"
        staged.mkdir()
        library = staged / built.name
        shutil.move(str(built), library)
        record = {
            "digest": digest,
            "solver": solver,
            "settings": settings,
            "library": library.name,
            "generate_time": generate_time,
            "compile_time": compile_time,
            "cvxpygen": _version("cvxpygen"),
        }
        (staged / _MANIFEST).write_text(json.dumps(record, indent=1, sort_keys=True))
        if folder.exists():  # a broken leftover (no manifest): the lock is held
            shutil.rmtree(folder)
        os.rename(staged, folder)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    entry = _complete(folder)
    if entry is None:
        raise CodegenError(f"the generated solver's cache entry {folder} is incomplete")
    return Entry(**{**entry.__dict__, "built_now": True})


def entry_prefix(digest: str) -> str:
    """cvxpygen's prefix for the names of an entry's C data and Python types: one per
    entry, so that pybind11 takes the types of two entries in one process."""
    return f"z{digest[:12]}"


def _generate(
    problem: cp.Problem, solver: str, settings: dict[str, Any], code: Path, prefix: str
) -> None:
    """cvxpygen's code for ``problem`` into ``code``, its progress lines swallowed."""
    from cvxpygen import cpg

    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            # cvxpygen canonicalises on cvxpy's SCIPY backend and says so in a warning.
            warnings.simplefilter("ignore", UserWarning)
            cpg.generate_code(
                problem,
                code_dir=str(code),
                solver=solver,
                solver_opts=settings,
                prefix=prefix,
                wrapper=False,
            )
    except Exception as exc:  # any failure of the generator is this one error
        raise CodegenError(
            f"cvxpygen could not generate {solver} code for the LTV problem: "
            f"{type(exc).__name__}: {exc}"
        ) from exc


def _add_mpc_zoo_code(code: Path, prefix: str) -> None:
    """The warm start of :data:`_WARM_START_SOURCE` into the generated ``cpg_solve`` and
    :data:`_COLD_START_SOURCE` into the pybind11 binding as ``mpc_zoo_cold_start``
    (``prefix``: cvxpygen's, on the names of its C data)."""
    solve = code / "c" / "src" / "cpg_solve.c"
    binding = code / "cpp" / "src" / "cpg_module.cpp"
    edits = (
        (solve, _SOLVE_INCLUDE, _SOLVE_INCLUDE + "\nint PREFIXmpc_zoo_warm = 0;\n"),
        (solve, _SOLVE_ANCHOR, _WARM_START_SOURCE),
        (
            binding,
            _BINDING_ANCHOR,
            _COLD_START_SOURCE
            + _BINDING_ANCHOR
            + '\n    m.def("mpc_zoo_cold_start", &mpc_zoo_cold_start);\n',
        ),
    )
    for path, anchor, replacement in edits:
        source = path.read_text()
        if source.count(anchor) != 1:
            raise CodegenError(
                f"cvxpygen {_version('cvxpygen')}'s {path.name} has no single "
                f"{anchor.strip()!r} line to add mpc_zoo's warm and cold starts to"
            )
        path.write_text(source.replace(anchor, replacement.replace("PREFIX", prefix)))


def _compile(code: Path, target: Path) -> Path:
    """Build the generated project's extension module into ``target`` (cvxpygen's own
    command, with its status checked); the module's path."""
    command = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "--no-build-isolation",
        "--no-deps",
        "--no-compile",
        "--no-index",
        "--quiet",
        "--target",
        str(target),
        str(code),
    ]
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    cxx = find_cxx_compiler()
    env.setdefault("CC", require_compiler())
    if cxx is not None:
        env.setdefault("CXX", cxx)
    try:
        done = subprocess.run(
            command,
            cwd=code,
            env=env,
            capture_output=True,
            text=True,
            timeout=BUILD_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise CodegenError(f"the generated solver's build could not run: {exc}") from exc
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    built = sorted(target.glob(f"cpg_module*{suffix}"))
    if done.returncode != 0 or len(built) != 1:
        output = (done.stdout + done.stderr).strip()
        raise CodegenError(
            f"building the generated solver failed (exit {done.returncode}): {output[-1500:]}"
        )
    return built[0]
