"""The toolkits users would pick instead of mpc_zoo's own solvers, as controllers.

Each peer writes the CEC problem of :mod:`mpc_zoo.cec` the way its own documentation
recommends, fed with the numbers of :class:`~mpc_zoo.controllers.peers.common.PeerFormulation`
(the same cost, weights, margins, slack penalty, map bounds and horizon as the project's
NLP), so that the shootout compares solvers, not problems:

- :mod:`~mpc_zoo.controllers.peers.rockit_peer`: rockit, discrete dynamics, called each
  step through its parametric ``ocp.to_function`` (IPOPT or FATROP);
- :mod:`~mpc_zoo.controllers.peers.dompc_peer`: do-mpc's ``Model`` and ``MPC`` with IPOPT,
  the reference as time-varying parameters and the obstacles as soft ``set_nl_cons``;
- :mod:`~mpc_zoo.controllers.peers.acados_peer`: acados SQP_RTI or SQP with
  PARTIAL_CONDENSING_HPIPM and a NONLINEAR_LS (Gauss-Newton) cost, run in its own
  interpreter (:mod:`~mpc_zoo.controllers.peers.acados_env`) because its wheel ships a
  casadi of its own.

Where a toolkit cannot express the exact problem, the controller's docstring and
``docs/peers.md`` say how its formulation differs.
"""
