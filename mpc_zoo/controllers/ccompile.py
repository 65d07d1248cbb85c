"""C source compiled once per machine into a cached shared library.

Both the NLP's generated functions (:mod:`mpc_zoo.controllers.nlp_codegen`) and the QP's
compiled fill (:mod:`mpc_zoo.controllers.qp.compiled_fill`) go through
:func:`compile_shared`: it finds a C compiler, hashes the source with everything the
library depends on, and compiles into the mpc_zoo cache (:func:`mpc_zoo.cache.cache_dir`)
only when no library of that hash is there. Later builds, in any process, load the cached
file. Workers that start together compile once: the first holds the entry's lock, the
others wait for it and then find the library.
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

from mpc_zoo.cache import cache_dir, exclusive
from mpc_zoo.fileio import replaced_atomically

COMPILE_FLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared")
"""Flags for the shared library; -O2 as CasADi's own jit uses."""

COMPILERS: tuple[str, ...] = ("gcc", "cc", "clang")
"""The compilers looked for on the PATH when ``$CC`` names none, in this order."""

CACHE_FOLDER = "casadi"
"""The cache's folder for the compiled libraries (``<cache>/casadi/<stem>-<hash>.so``)."""

_COMPILE_TIMEOUT_S = 600


class CompileError(RuntimeError):
    """No C compiler, or the compiler failed (the message holds the cause or its output)."""


def find_compiler() -> str | None:
    """The C compiler to use: ``$CC`` if it is set and found, else the first of
    :data:`COMPILERS` on the PATH; None when there is none."""
    for candidate in (os.environ.get("CC"), *COMPILERS):
        if candidate and (path := shutil.which(candidate)) is not None:
            return path
    return None


def require_compiler() -> str:
    """:func:`find_compiler`'s compiler; :class:`CompileError` saying what was looked for
    when there is none."""
    compiler = find_compiler()
    if compiler is None:
        cc = os.environ.get("CC")
        where = f"$CC={cc!r} is not an executable and" if cc else "$CC is not set and"
        raise CompileError(
            f"no C compiler: {where} none of {', '.join(COMPILERS)} is on the PATH "
            "(install one, or set $CC to one)"
        )
    return compiler


@functools.lru_cache(maxsize=8)
def _compiler_identity(compiler: str) -> str:
    try:
        done = subprocess.run(
            [compiler, "--version"], capture_output=True, text=True, timeout=30, check=False
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise CompileError(f"cannot run the C compiler {compiler}: {exc}") from exc
    return f"{compiler}\n{done.stdout}"


def library_path(
    source: str, stem: str, compiler: str, salt: str = "", args: tuple[str, ...] = ()
) -> Path:
    """Where :func:`compile_shared` keeps the library of ``source``: the hash covers the
    source, the compiler (its path and ``--version``), the flags and ``args``, ``salt``
    and the platform."""
    digest = hashlib.sha256(source.encode())
    digest.update(_compiler_identity(compiler).encode())
    digest.update(" ".join((*COMPILE_FLAGS, *args)).encode())
    digest.update(f"{salt} {platform.machine()} {platform.system()}".encode())
    return cache_dir() / CACHE_FOLDER / f"{stem}-{digest.hexdigest()[:20]}.so"


def compile_shared(
    source: str,
    stem: str,
    compiler: str | None = None,
    *,
    salt: str = "",
    args: tuple[str, ...] = (),
) -> tuple[Path, bool]:
    """The shared library compiled from the C ``source`` (cached, see
    :func:`library_path`) and whether it was compiled in this call.

    ``compiler`` defaults to :func:`require_compiler`'s; ``salt`` names what else the code
    depends on (a library's version); ``args`` follow the source and the output on the
    command line (defines, ``-lm``). Raises :class:`CompileError` without a compiler or
    when it fails; a failed compile leaves nothing in the cache."""
    if compiler is None:
        compiler = require_compiler()
    library = library_path(source, stem, compiler, salt, args)
    if library.exists():
        return library, False
    with exclusive(library.with_suffix(".lock")):
        if library.exists():  # another process compiled it while this one waited
            return library, False
        with tempfile.TemporaryDirectory(prefix="mpc_zoo_cc_") as tmp:
            path = Path(tmp) / f"{stem}.c"
            path.write_text(source)
            with replaced_atomically(library) as partial:
                command = [compiler, *COMPILE_FLAGS, str(path), "-o", str(partial), *args]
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
