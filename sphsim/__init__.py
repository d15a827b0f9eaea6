"""sphsim: smoothed particle hydrodynamics for astrophysical gas dynamics (Numba)."""

import os as _os

__version__ = "0.1.0"

# Numba's OpenMP threads busy-wait between parallel regions; on a shared or oversubscribed
# machine that costs up to 100x per step (measured: 436 ms vs 28 ms per step at N = 300).
# Passive waiting costs nothing measurable on an idle machine.  A user setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
