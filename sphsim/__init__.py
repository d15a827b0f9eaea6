"""sphsim: smoothed particle hydrodynamics for astrophysical gas dynamics (Numba)."""

import os as _os

__version__ = "0.1.0"

# Numba's OpenMP threads busy-wait between parallel regions; on a shared or oversubscribed
# machine that costs up to 100x per step (measured: 436 ms vs 28 ms per step at N = 300).
# Passive waiting costs nothing measurable on an idle machine.  A user setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _wide_vectors():
    """Let LLVM use 512-bit vectors on CPUs with AVX-512 (its tuning for Intel server CPUs
    prefers 256-bit ones).  The vectorised loops then do twice the work per instruction;
    the arithmetic per lane is unchanged, so results are bitwise the same (checked on the
    gravity, density and neighbour kernels), and tree gravity at N = 1e5 measured 10-20%
    faster (docs/performance.md).  Skipped when the user sets NUMBA_CPU_NAME or
    NUMBA_CPU_FEATURES, when SPHSIM_VECTOR_WIDTH=256, or when Numba is already imported
    (it reads the setting once)."""
    import sys
    env = _os.environ
    if ("numba" in sys.modules or "NUMBA_CPU_FEATURES" in env or "NUMBA_CPU_NAME" in env
            or env.get("SPHSIM_VECTOR_WIDTH", "") == "256"):
        return
    try:
        from llvmlite import binding as _ll
        feats = _ll.get_host_cpu_features().flatten()
    except Exception:   # no host feature query: keep Numba's default
        return
    if "+avx512f" in feats.split(","):
        env["NUMBA_CPU_FEATURES"] = feats + ",-prefer-256-bit"


_wide_vectors()
