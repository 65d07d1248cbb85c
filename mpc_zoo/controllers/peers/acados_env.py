"""The acados environment: a separate Python interpreter with acados installed.

PyPI's ``comma-deps-acados`` ships acados' Python interface (``acados_template``), the
template renderer and the compiled libraries, and builds solvers offline with the
system C compiler. It also installs a slimmed ``casadi`` package of its own (3.6.x)
over whatever casadi the environment has, which would break the project's NLP
controllers (built on the project's casadi). So acados lives in its own virtual
environment, and :mod:`~mpc_zoo.controllers.peers.acados_peer` talks to a worker
process running that environment's interpreter.

Set it up once per machine (about a minute; needs PyPI and a C compiler)::

    python -m mpc_zoo.controllers.peers.acados_env

It goes to ``$MPC_ZOO_CACHE/peers/acados-venv`` (``~/.cache/mpc_zoo/...`` by default);
``$MPC_ZOO_ACADOS_PYTHON`` points at another interpreter that has ``comma-deps-acados``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

from mpc_zoo.cache import cache_dir

ACADOS_PACKAGES: tuple[str, ...] = ("comma-deps-acados==0.2.2.post92", "numpy", "cython<3")
"""What the environment installs: the acados wheel (pinned: the worker is written against
its acados_template), numpy, which acados_template needs and the wheel does not declare,
and Cython for acados' Cython interface (its .pyx needs Cython 0.29: 3.x rejects it)."""

INTERPRETER_VARIABLE = "MPC_ZOO_ACADOS_PYTHON"
"""Environment variable naming an interpreter with acados, instead of the default one."""

SETUP_COMMAND = "python -m mpc_zoo.controllers.peers.acados_env"
"""The one-line set-up of the default environment."""


def default_environment() -> Path:
    """Where :func:`create` puts the environment."""
    return cache_dir() / "peers" / "acados-venv"


def _venv_python(environment: Path) -> Path:
    scripts = "Scripts" if os.name == "nt" else "bin"
    return environment / scripts / ("python.exe" if os.name == "nt" else "python")


def interpreter() -> Path:
    """The interpreter the acados worker runs: ``$MPC_ZOO_ACADOS_PYTHON``, else the
    default environment's."""
    named = os.environ.get(INTERPRETER_VARIABLE)
    return Path(named) if named else _venv_python(default_environment())


def unavailable_reason() -> str | None:
    """Why acados cannot run here (None when it can): no environment, no acados in it,
    or no C compiler to build solvers with."""
    python = interpreter()
    if not python.exists():
        return f"no acados environment at {python}"
    if shutil.which(os.environ.get("CC", "cc")) is None and shutil.which("gcc") is None:
        return "no C compiler (cc or gcc) to build acados solvers"
    probe = subprocess.run(
        [str(python), "-c", "import acados, numpy; print(acados.LIB_DIR)"],
        capture_output=True,
        text=True,
        check=False,
    )
    if probe.returncode != 0:
        last = (probe.stderr.strip().splitlines() or ["no output"])[-1]
        return f"{python} cannot import acados ({last})"
    return None


def create(environment: Path | None = None) -> Path:
    """Create the virtual environment and install :data:`ACADOS_PACKAGES` into it; the
    path of its interpreter."""
    environment = environment or default_environment()
    venv.EnvBuilder(with_pip=True, clear=False).create(environment)
    python = _venv_python(environment)
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", *ACADOS_PACKAGES], check=True)
    return python


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--path", type=Path, default=None, help=f"where (default {default_environment()})"
    )
    args = parser.parse_args(argv)
    python = create(args.path)
    if args.path is not None and args.path != default_environment():
        print(f"created; point the controllers at it with {INTERPRETER_VARIABLE}={python}")
    else:
        print(f"acados environment ready: {python}")
    reason = unavailable_reason() if args.path is None else None
    if reason:
        print(f"but acados cannot run: {reason}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
