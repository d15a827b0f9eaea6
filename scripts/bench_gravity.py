"""Tables for docs/performance.md: tree gravity vs pytreegrav, neighbour queries, JIT start.

usage:
  NUMBA_NUM_THREADS=2 python scripts/bench_gravity.py --n 10000 100000 1000000 --theta 0.5 0.7 1.0 1.8
  NUMBA_NUM_THREADS=2 python scripts/bench_gravity.py --neighbours --n 100000
  NUMBA_NUM_THREADS=2 python scripts/bench_gravity.py --jit      # cold (empty cache) vs warm start

Gravity rows: sphsim and pytreegrav on the same particles in one process, called in
alternation (>= 5 pairs after a warm-up of each; medians; speed ratio = median of the
per-pair ratios; sphsim time includes the tree build); errors against direct
summation on 2000 random targets. The machine (CPU, cores, load average) is printed first.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

from sphsim.bench import bench_gravity, bench_neighbours, machine_info

ap = argparse.ArgumentParser()
ap.add_argument("--n", type=int, nargs="+", default=[10000, 100000])
ap.add_argument("--theta", type=float, nargs="+", default=[0.5, 0.7, 1.0, 1.8])
ap.add_argument("--dist", default="plummer")
ap.add_argument("--multipole", type=int, default=2)
ap.add_argument("--neighbours", action="store_true", help="neighbour-query table instead")
ap.add_argument("--jit", action="store_true", help="cold vs warm start of gravity + neighbours")
a = ap.parse_args()


def header():
    mi = machine_info()
    print(f"CPU: {mi['cpu']}, {mi['cores']} cores, NUMBA_NUM_THREADS="
          f"{os.environ.get('NUMBA_NUM_THREADS', 'default')}, load average {mi['load_avg_1min']:.1f}",
          flush=True)


JIT_SNIPPET = """
import time; t0 = time.perf_counter()
import numpy as np
from sphsim.physics.tree import build_tree, neighbours_gather, neighbours_symmetric
from sphsim.physics.gravity import gravity_tree
p = np.random.default_rng(0).normal(size=(2000, 3)); m = np.ones(2000)
t = build_tree(p, m, 3); gravity_tree(t, p, m, 1e-3, 1.0, 0.7)
neighbours_gather(t, p, p, np.full(2000, 0.2)); neighbours_symmetric(t, p, np.full(2000, 0.2))
print(time.perf_counter() - t0)
"""

header()
if a.jit:
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        for label in ("cold (empty cache)", "warm (cached)"):
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", JIT_SNIPPET], env=env, capture_output=True,
                                 text=True, check=True).stdout.strip()
            print(f"| {label} | {time.perf_counter() - t0:.1f} s process | {float(out):.1f} s import+compile/load+run |",
                  flush=True)
elif a.neighbours:
    print("| N | box | gather old s (cpu) | gather new s (cpu) | speed-up (cpu) | symmetric old s (cpu) "
          "| symmetric new s (cpu) | speed-up (cpu) | same lists |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in a.n:
        for per in (False, True):
            r = bench_neighbours(n, periodic=per)
            g, s = "gather", "symmetric"
            print(f"| {n} | {'periodic' if per else 'open'} "
                  f"| {r[g + '_old_s']:.3g} ({r[g + '_old_cpu_s']:.3g}) | {r[g + '_s']:.3g} ({r[g + '_cpu_s']:.3g}) "
                  f"| {r[g + '_old_s'] / r[g + '_s']:.1f} ({r[g + '_old_cpu_s'] / r[g + '_cpu_s']:.1f}) "
                  f"| {r[s + '_old_s']:.3g} ({r[s + '_old_cpu_s']:.3g}) | {r[s + '_s']:.3g} ({r[s + '_cpu_s']:.3g}) "
                  f"| {r[s + '_old_s'] / r[s + '_s']:.1f} ({r[s + '_old_cpu_s'] / r[s + '_cpu_s']:.1f}) "
                  f"| {r[g + '_same_as_old'] and r[s + '_same_as_old']} |", flush=True)
else:
    print("| N | theta | sphsim s | sphsim rms | sphsim p99 | pytreegrav s | pytreegrav rms | pytreegrav p99 | speed ratio |")
    print("|---|---|---|---|---|---|---|---|---|")
    for n in a.n:
        for th in a.theta:
            r = bench_gravity(n, th, a.dist, "pytreegrav", multipole=a.multipole)
            print(f"| {n} | {th} | {r['seconds_per_eval']:.3g} | {r['rms_rel_error']:.2e} | {r['p99_rel_error']:.2e} "
                  f"| {r['pytreegrav_seconds_per_eval']:.3g} | {r['pytreegrav_rms_rel_error']:.2e} | {r['pytreegrav_p99_rel_error']:.2e} "
                  f"| {r['speed_ratio']:.2f} |", flush=True)
    header()
