"""Thread-count control for small work.

Numba's parallel kernels run on an OpenMP thread pool; with ``OMP_WAIT_POLICY=PASSIVE``
(set by ``sphsim/__init__``, with a ~0.1 ms spin first unless ``SPHSIM_SPIN=0``) a parallel
call after a longer pause wakes the sleeping worker, which costs 15-90 us, more than the
work of an element-wise pass over a few thousand particles (at N = 3000, 2 threads vs 1:
a kick 48 vs 6.5 us, a drift 51 vs 10 us, the step criteria 63 vs 31 us;
docs/performance.md).  Callers run such calls on the calling thread only.  Results
never depend on the thread count (no reductions across threads), so this changes no result.
"""
from __future__ import annotations

import threading

from numba import get_num_threads, set_num_threads

SMALL_ELEMENTWISE = 16384
"""Element-wise passes over fewer particles than this run on one thread."""


class one_thread:
    """Context: Numba's parallel kernels run on the calling thread only (thread-local).
    Nested uses inside an active one cost nothing (no Numba call: ``set_num_threads`` and
    ``get_num_threads`` take ~5-10 us each, and a one-thread substep enters ~25 of these)."""

    def __init__(self, on: bool):
        self.on = on

    def __enter__(self):
        self.set = self.on and not getattr(_serial, "on", False)
        if self.set:
            self.k = get_num_threads()
            set_num_threads(1)
            _serial.on = True

    def __exit__(self, *exc):
        if self.set:
            _serial.on = False
            set_num_threads(self.k)
        return False


_serial = threading.local()


SMALL_SUBSTEP = 100
"""Individual time steps: a substep with fewer active particles than this runs on one
thread.  A third of the protostar run's substeps have fewer than 50 active particles;
their walks are too short to pay for waking the pool's worker.  Since the element-wise
passes run on one thread below ``SMALL_ELEMENTWISE`` anyway, only the density, hydro and
gravity walks are left to a substep's two threads, and they pay from ~100 active on: the
protostar's 9500 -> 12000 yr segment (2 threads) took 8.7-9.0 s at 500, 8.3-8.5 s at 300,
7.9-8.5 s at 30-150 and 8.1-8.5 s at 1 (docs/performance.md)."""
