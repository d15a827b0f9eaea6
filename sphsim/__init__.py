"""sphsim: smoothed particle hydrodynamics for astrophysical gas dynamics (Numba)."""

import os as _os

__version__ = "0.1.0"


def _thread_wait():
    """How Numba's OpenMP worker waits between parallel regions (libgomp reads these once).

    By default libgomp spins ~3 ms before sleeping; on a shared or oversubscribed machine
    that cost up to 100x per step (436 ms vs 28 ms per step at N = 300), so the worker
    sleeps (``OMP_WAIT_POLICY=PASSIVE``).  Waking a sleeping worker costs 45-90 us per
    region on the 2-vCPU test host, and an individual-time-step substep enters ~40 regions,
    so the worker first spins ~0.1 ms (``GOMP_SPINCOUNT=10000``; libgomp counts ~1e5
    spins per ms), which covers the gaps between a step's regions: idle machine, protostar
    demo on 2 threads 27.6 -> 24.6 s (individual steps), 67.1 -> 62.5 s (global); two such
    runs at once on 2 cores 32 -> 41 s each (docs/performance.md).  ``SPHSIM_SPIN=0``
    keeps the worker purely passive; an ``OMP_WAIT_POLICY`` or ``GOMP_SPINCOUNT`` set by the
    user wins.  Results never depend on either."""
    env = _os.environ
    user = "OMP_WAIT_POLICY" in env or "GOMP_SPINCOUNT" in env
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if not user and env.get("SPHSIM_SPIN", "") != "0":
        env["GOMP_SPINCOUNT"] = "10000"


_thread_wait()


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


def _reuse_freed_memory():
    """Keep freed memory for reuse instead of returning it to the kernel (glibc only).

    A step allocates and frees large arrays (neighbour rows, wave buffers, force arrays:
    ~70 MB per step at N = 1e5).  glibc serves blocks above 32 MB (and, until its dynamic
    threshold has grown, above 128 kB) with fresh mmaps and unmaps them on free, so every
    step pays the kernel's page faults and zeroing again: 2.1e5 fewer minor faults and 0.55
    CPU-s less system time over a 12-step Evrard 1e5 bench with the settings below (a
    40 MB array allocated, filled and freed: 4.1 ms -> 2.2 ms), docs/performance.md.
    Results are unchanged (memory contents are never read before being written).  The
    process keeps up to 512 MB of freed heap.  Skipped when SPHSIM_MALLOC=system, when any
    MALLOC_* variable is set (the user's glibc tuning wins) or when glibc is not the C
    library."""
    import sys
    env = _os.environ
    if (not sys.platform.startswith("linux") or env.get("SPHSIM_MALLOC", "") == "system"
            or any(k.startswith("MALLOC_") for k in env)):
        return
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):   # musl or another C library: nothing to tune
        return
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_MAX = -1, -2, -4
    mallopt(M_TRIM_THRESHOLD, 512 << 20)   # return the heap's top to the kernel only above 512 MB
    mallopt(M_TOP_PAD, 64 << 20)           # grow the heap in 64 MB steps
    mallopt(M_MMAP_MAX, 0)                 # large blocks from the heap too (reused after free)


_reuse_freed_memory()
