"""CEC as the full nonlinear program (multiple shooting), solved by IPOPT or FATROP.

- :mod:`~mpc_zoo.controllers.nlp.transcription`: the CEC problem laid out as one
  parametric CasADi NLP, stage by stage;
- :mod:`~mpc_zoo.controllers.nlp.solver`: its ``nlpsol`` (options, build, compiled
  functions) and the buffered call a step makes;
- :mod:`~mpc_zoo.controllers.nlp.controller`: :class:`NLPController`.
"""

from __future__ import annotations

from mpc_zoo.controllers.nlp.controller import NLPController
from mpc_zoo.controllers.nlp.solver import SOLVERS

__all__ = ["SOLVERS", "NLPController"]
