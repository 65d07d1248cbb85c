"""The NLP's functions compiled to C once per machine and reused by every later build.

By default ``nlpsol`` evaluates the objective, the constraints and their derivatives in
CasADi's SX virtual machine. Compiled C is faster (FATROP's step on the course NLP:
0.55 -> 0.47 ms), but CasADi's own ``jit`` option compiles again at every build, about
2 s with gcc here, which every worker of a study would pay again for every run.

Here the C code CasADi generates for the NLP's functions (what
``Function.generate_dependencies`` writes) goes through
:func:`mpc_zoo.controllers.ccompile.compile_shared`: hashed, compiled once into the mpc_zoo
cache and loaded from there by every later build, in about a millisecond. The hash covers
the generated source, the compiler and its flags, so a changed problem, setting or
compiler gets a library of its own, never a stale one. The hash also covers the CasADi
version and the platform. :func:`find_compiler` and :class:`CompileError` are the compile
helper's, named here for the NLP controller.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from mpc_zoo.controllers.ccompile import CompileError, compile_shared, find_compiler

__all__ = ["CompileError", "compiled_library", "find_compiler"]

_SOURCE_NAME = "mpc_zoo_nlp"  # fixed, so that the same NLP always gives the same source


def _generate_source(solver: Any, directory: Path) -> Path:
    """Write the C code of ``solver``'s NLP functions (the oracle and every function the
    solver derived from it) into ``directory``; the same file as
    ``solver.generate_dependencies``, which can only write to the working directory."""
    import casadi as ca

    generator = ca.CodeGenerator(f"{_SOURCE_NAME}.c")
    generator.add(solver.oracle())
    for name in solver.get_function():
        generator.add(solver.get_function(name))
    return Path(generator.generate(str(directory) + os.sep))


def compiled_library(solver: Any, compiler: str) -> tuple[Path, bool]:
    """The shared library with the compiled NLP functions of the ``nlpsol`` ``solver``,
    for ``casadi.nlpsol(name, plugin, str(path), options)``; compiled now if the cache
    does not hold it yet. Returns the path and whether it was compiled in this call."""
    import casadi as ca

    with tempfile.TemporaryDirectory(prefix="mpc_zoo_nlp_") as tmp:
        source = _generate_source(solver, Path(tmp))
        version = getattr(ca, "__version__", "")
        return compile_shared(source.read_text(), _SOURCE_NAME, compiler, salt=f"casadi {version}")
