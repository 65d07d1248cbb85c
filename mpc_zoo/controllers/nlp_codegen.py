"""The NLP's functions compiled to C once per machine and reused by every later build.

By default ``nlpsol`` evaluates the objective, the constraints and their derivatives in
CasADi's SX virtual machine. Compiled C is faster (FATROP's step on the course NLP:
0.55 -> 0.47 ms), but CasADi's own ``jit`` option compiles again at every build, about
2 s with gcc here, which every worker of a study would pay again for every run.

Here the C code CasADi generates for the NLP's functions (what
``Function.generate_dependencies`` writes) is hashed, compiled once into the mpc_zoo
cache (:func:`mpc_zoo.cache.cache_dir`) and loaded from there by every later build, in
about a millisecond. The hash covers the generated source, the compiler and its flags,
so a changed problem, setting or compiler gets a library of its own, never a stale one.
The hash also covers the CasADi version and the platform.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.fileio import replaced_atomically

COMPILE_FLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared")
"""Flags for the shared library; -O2 as CasADi's own jit uses."""

_SOURCE_NAME = "mpc_zoo_nlp"  # fixed, so that the same NLP always gives the same source
_COMPILE_TIMEOUT_S = 600


class CompileError(RuntimeError):
    """The C compiler failed on the generated NLP code (the message holds its output)."""


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if set, else ``gcc`` or ``cc`` on the PATH."""
    for candidate in (os.environ.get("CC"), "gcc", "cc"):
        if candidate and (path := shutil.which(candidate)) is not None:
            return path
    return None


@functools.lru_cache(maxsize=8)
def _compiler_identity(compiler: str) -> str:
    try:
        done = subprocess.run(
            [compiler, "--version"], capture_output=True, text=True, timeout=30, check=False
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise CompileError(f"cannot run the C compiler {compiler}: {exc}") from exc
    return f"{compiler}\n{done.stdout}"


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
        return compile_source(source.read_text(), _SOURCE_NAME, compiler, f"casadi {version}")


def compile_source(
    source: str, stem: str, compiler: str, salt: str = "", libraries: tuple[str, ...] = ()
) -> tuple[Path, bool]:
    """The shared library compiled from the C ``source``, cached as
    ``<cache>/casadi/<stem>-<hash>.so``: the hash covers the source, the compiler, its
    flags, ``salt`` (e.g. a library version the code depends on), the linked
    ``libraries`` and the platform. Returns the path and whether it was compiled now."""
    digest = hashlib.sha256(source.encode())
    digest.update(_compiler_identity(compiler).encode())
    digest.update(" ".join((*COMPILE_FLAGS, *libraries)).encode())
    digest.update(f"{salt} {platform.machine()} {platform.system()}".encode())
    library = cache_dir() / "casadi" / f"{stem}-{digest.hexdigest()[:20]}.so"
    if library.exists():
        return library, False
    with exclusive(library.with_suffix(".lock")):
        if library.exists():  # another process compiled it while we waited
            return library, False
        with tempfile.TemporaryDirectory(prefix="mpc_zoo_cc_") as tmp:
            path = Path(tmp) / f"{stem}.c"
            path.write_text(source)
            with replaced_atomically(library) as partial:
                command = [compiler, *COMPILE_FLAGS, str(path), "-o", str(partial), *libraries]
                try:
                    done = subprocess.run(
                        command,
                        capture_output=True,
                        text=True,
                        timeout=_COMPILE_TIMEOUT_S,
                        check=False,
                    )
                except (OSError, subprocess.SubprocessError) as exc:
                    raise CompileError(f"{' '.join(command)} could not run: {exc}") from exc
                if done.returncode != 0 or not partial.exists():
                    raise CompileError(
                        f"{' '.join(command)} failed ({done.returncode}): {done.stderr[-800:]}"
                    )
    return library, True
