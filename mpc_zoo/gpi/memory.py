"""Peak-memory tracing of the GPI build and solve, per phase (tracemalloc)."""

from __future__ import annotations

import tracemalloc


class MemoryTrace:
    """Peak traced memory (tracemalloc, bytes) above the level at creation, per phase:
    :meth:`phase_peak` returns the peak since the previous call and restarts. Starts
    tracing if it is off (and :meth:`close` stops it then); if it is on, the peaks of an
    enclosing measurement restart too, so measure enclosing blocks with a phase of their
    own (as ``studies.bench_gpi`` does)."""

    def __init__(self) -> None:
        self._own = not tracemalloc.is_tracing()
        if self._own:
            tracemalloc.start()
        self._base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()

    def phase_peak(self) -> float:
        peak = tracemalloc.get_traced_memory()[1] - self._base
        tracemalloc.reset_peak()
        return float(max(peak, 0))

    def close(self) -> None:
        if self._own:
            tracemalloc.stop()
