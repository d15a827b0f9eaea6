"""Benchmark sphsim's column-density projection against sarracen (bench extra).

    python scripts/bench_render.py [--n 100000 1000000] [--res 512] [--repeat 3]

Makes a Plummer sphere (M = a = 1, G = 1) with H = 2 * 1.2 * (m / rho)^(1/3) from the
analytic density (about 58 neighbours inside H), projects it along z onto a res x res grid
covering [-2, 2]^2 with sphsim.render.interpolate.project and with sarracen's
interpolate_3d_proj (cubic spline, h = H / 2, normalize=False), and prints the time per
projection (best of --repeat after a warm-up call; wall and CPU seconds summed over
threads, the latter robust on a shared machine) and the median relative difference of the two images
over pixels where both are > 0. sarracen is imported lazily: it is a bench-only extra.
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def plummer(n, seed=1):
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 1, n)
    r = 1.0 / np.sqrt(X ** (-2.0 / 3.0) - 1.0)
    keep = r < 20
    r = r[keep]
    n = r.size
    mu = rng.uniform(-1, 1, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - mu ** 2)
    pos = np.stack([r * s * np.cos(phi), r * s * np.sin(phi), r * mu], axis=1)
    m = np.full(n, 1.0 / n)
    rho = 3.0 / (4 * np.pi) * (1 + r ** 2) ** -2.5
    H = 2 * 1.2 * (m / rho) ** (1.0 / 3.0)
    return pos, m, rho, H


def timeit(fn, repeat):
    """(best wall seconds, best CPU seconds summed over threads, result) after a warm-up."""
    fn()
    best, cpu = np.inf, np.inf
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return best, cpu, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-sarracen", action="store_true")
    args = ap.parse_args()
    import numba
    from sphsim.render.interpolate import project
    print(f"threads: {numba.get_num_threads()}  resolution: {args.res}x{args.res}")
    L = 2.0
    for n in args.n:
        pos, m, rho, H = plummer(n)
        t_ours, c_ours, (img, ext) = timeit(lambda: project(pos[:, 0], pos[:, 1], H, m, (-L, L, -L, L), args.res), args.repeat)
        dx = (ext[1] - ext[0]) / img.shape[1]
        inside = (np.abs(pos[:, 0]) < L) & (np.abs(pos[:, 1]) < L)
        line = f"n={n:>8d}  sphsim {t_ours:8.4f} s (cpu {c_ours:8.4f} s)"
        line += f"  mass(image)/mass(centres in field) = {img.sum() * dx * dx / m[inside].sum():.5f}"
        if not args.no_sarracen:
            import pandas as pd
            import sarracen
            df = pd.DataFrame({"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2], "h": H / 2, "rho": rho, "m": m})
            sdf = sarracen.SarracenDataFrame(df, params={"hfact": 1.2})
            sdf.kernel = sarracen.kernels.CubicSplineKernel()
            run = lambda: sarracen.interpolate.interpolate_3d_proj(sdf, "rho", x_pixels=args.res, y_pixels=args.res, xlim=(-L, L),
                                              ylim=(-L, L), normalize=False, backend="cpu")
            t_s, c_s, simg = timeit(run, args.repeat)
            both = (img > 0) & (simg > 0)
            rel = np.abs(img[both] - simg[both]) / simg[both]
            line += f"  sarracen {t_s:8.4f} s (cpu {c_s:8.4f} s)  speedup {t_s / t_ours:5.2f}x (cpu {c_s / c_ours:5.2f}x)  median |rel diff| {np.median(rel):.2e}"
            line += f"  p90 {np.percentile(rel, 90):.2e}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
