"""The peer toolkits set beside the project's controllers: the comparisons that run them.

- :mod:`~studies.peers.versus`: each peer timed beside its project counterpart in one
  run (``python -m studies.peers.versus``), and :data:`~studies.peers.versus.PAIRS`, the
  table of which project controller each peer is compared with;
- :mod:`~studies.peers.agreement`: a peer's plans scored by the shared objective against
  the project NLP's optima on the same states (``python -m studies.peers.agreement``);
- :mod:`~studies.peers.counterparts`: the shootout's peer rows, each with its
  counterpart on the peer's preset.

The peers themselves are controllers of the library (:mod:`mpc_zoo.controllers.peers`).
"""
