"""Speed/accuracy table: sphsim tree gravity vs pytreegrav (docs/performance.md).

usage: NUMBA_NUM_THREADS=2 python scripts/bench_gravity.py --n 10000 100000 --theta 0.5 0.7 1.0 1.8
"""
import argparse
import time

from sphsim.bench import bench_gravity

ap = argparse.ArgumentParser()
ap.add_argument("--n", type=int, nargs="+", default=[10000, 100000])
ap.add_argument("--theta", type=float, nargs="+", default=[0.5, 0.7, 1.0, 1.8])
ap.add_argument("--dist", default="plummer")
ap.add_argument("--multipole", type=int, default=2)
a = ap.parse_args()
print("| N | theta | sphsim s | sphsim rms | sphsim p99 | pytreegrav s | pytreegrav rms | pytreegrav p99 | speed ratio |")
print("|---|---|---|---|---|---|---|---|---|")
for n in a.n:
    for th in a.theta:
        r = bench_gravity(n, th, a.dist, "pytreegrav", multipole=a.multipole)
        print(f"| {n} | {th} | {r['seconds_per_eval']:.3g} | {r['rms_rel_error']:.2e} | {r['p99_rel_error']:.2e} "
              f"| {r['pytreegrav_seconds_per_eval']:.3g} | {r['pytreegrav_rms_rel_error']:.2e} | {r['pytreegrav_p99_rel_error']:.2e} "
              f"| {r['pytreegrav_seconds_per_eval'] / r['seconds_per_eval']:.2f} |", flush=True)
