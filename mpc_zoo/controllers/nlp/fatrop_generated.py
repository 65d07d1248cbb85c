"""``nlp-fatrop-c``: ``nlp-fatrop``'s NLP solved by FATROP from C that CasADi generates.

The controller is :class:`~mpc_zoo.controllers.nlp.controller.NLPController` with FATROP
(same transcription, plugin options, iteration limit, warm start, retry and fallback);
only the solver call differs: the ``nlpsol`` is generated to C, compiled once per problem
into the cache (:mod:`~mpc_zoo.controllers.nlp.fatrop_codegen`) and called through
ctypes on the same bound arrays. A new problem (a rebind) generates again and loads the
cached library when one of the same source exists.

Measured with ``python -m studies.bench_fatrop_codegen`` (3 episodes each, a loaded 2-core
machine): median step 0.82x the same run's ``nlp-fatrop`` (p95 0.77x), the solver call
0.81x, the same iterations and controls bit for bit; the first build compiles for about
10 s, later ones load the cached library.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from mpc_zoo import cec
from mpc_zoo.controllers.base import ControllerError
from mpc_zoo.controllers.nlp import fatrop_codegen
from mpc_zoo.controllers.nlp.controller import NLPController
from mpc_zoo.controllers.nlp.fatrop_codegen import CompileError, GeneratedFatrop
from mpc_zoo.controllers.nlp.solver import BuiltNLP, build_nlp
from mpc_zoo.controllers.setup import NLPSetup
from mpc_zoo.model import Problem

NAME = "nlp-fatrop-c"


class GeneratedFatropController(NLPController):
    """Receding-horizon CEC as the full NLP, on FATROP's generated and compiled solver.

    Parameters
    ----------
    problem, preset, solver_options, max_iter, **cec_overrides:
        As :class:`~mpc_zoo.controllers.nlp.controller.NLPController`'s with
        ``solver="fatrop"``; :attr:`options` holds them with ``jit=True`` (the solver is
        always compiled C). A ControllerError where the toolchain is missing (with what
        is missing), a :class:`~mpc_zoo.controllers.ccompile.CompileError` where the
        generated code does not compile.
    """

    name: ClassVar[str] = NAME

    def __init__(
        self,
        problem: Problem | None = None,
        preset: str | cec.CECSettings = cec.DEFAULT_PRESET,
        solver_options: dict[str, Any] | None = None,
        max_iter: int = 100,
        **cec_overrides: Any,
    ) -> None:
        missing = fatrop_codegen.toolchain_problem()
        if missing is not None:
            raise ControllerError(f"{NAME} cannot be built here: {missing}")
        super().__init__(
            problem,
            preset,
            solver="fatrop",
            rebuild_each_step=False,
            solver_options=solver_options,
            max_iter=max_iter,
            jit=True,
            **cec_overrides,
        )
        self.name = NAME  # type: ignore[misc]
        self.registry_name = NAME

    def _build(self) -> None:
        start = time.perf_counter()
        options = self._plugin_options(warm=True)
        try:
            # The plugin's nlpsol on the SX functions: the code is generated from it.
            built = build_nlp(self.cec, "fatrop", options, None, self.extra_terminal_term())
        except RuntimeError as exc:  # CasADi rejects an unknown plugin option here
            raise ValueError(
                f"could not build the fatrop NLP with solver_options="
                f"{self.options.solver_options}: {exc}"
            ) from exc
        self._built = built
        if self.options.solver_options:
            # FATROP checks option names only when it solves; the plugin raises on a bad
            # one, where the generated code would not: check them before generating.
            super()._probe_options()
        compiler = self._compiler
        assert compiler is not None  # jit=True found one or raised
        plugin = built.call
        compile_start = time.perf_counter()
        try:
            library, fresh = fatrop_codegen.compiled_library(plugin.function, compiler)
        except CompileError as exc:
            raise CompileError(f"building {NAME}'s generated FATROP solver failed: {exc}") from exc
        compile_time = time.perf_counter() - compile_start if fresh else 0.0
        n_p = plugin.p.size
        call = GeneratedFatrop(plugin.function, built.layout.n_w, n_p, built.layout.n_g, library)
        for name in ("lbx", "ubx", "lbg", "ubg"):  # the fixed bounds build_nlp wrote
            getattr(call, name)[:] = getattr(plugin, name)
        self._built = BuiltNLP(
            layout=built.layout,
            call=call,
            build_time=time.perf_counter() - start,
            compiled=True,
            compile_time=compile_time,
        )
        self.setup = NLPSetup(
            setup_time=self._built.build_time,
            n_variables=built.layout.n_w,
            n_g=built.layout.n_g,
            compiled=True,
            compile_time=compile_time,
        )

    def _probe_options(self) -> None:
        """Done by :meth:`_build`, on the plugin, before the code is generated."""

    @property
    def generated(self) -> GeneratedFatrop:
        """The generated solver in use (the plugin stays callable on its arrays)."""
        assert self._built is not None and isinstance(self._built.call, GeneratedFatrop)
        return self._built.call
