"""Benchmarks (`sphsim bench ...`). Gravity part: ``bench_gravity`` and the ``gravity`` command.

``sphsim bench gravity`` (docs/performance.md): M = 1, G = 1; ``uniform`` is a uniform
sphere of radius R = 1, ``plummer`` a Plummer sphere with a = 1 (Plummer 1911) truncated at
r = 10 a (M = 1 inside the truncation); Plummer-equivalent softening 1e-3 unless given.
Times the whole evaluation (tree build + walk) after one warm-up evaluation, and measures
the force error against exact direct summation on 2000 random targets:
``rms_rel_error = sqrt(<|a - a_direct|^2> / <|a_direct|^2>)`` and ``p99_rel_error`` the
99th percentile of ``|a - a_direct| / |a_direct|``. ``compare="pytreegrav"`` runs
pytreegrav.Accel (optional bench extra, imported lazily) on the same particles, with its
softening convention matched: pytreegrav's softening is the support radius of the M4
spline, i.e. ``2.8 eps`` (the same kernel as GADGET-2's spline softening).
"""
from __future__ import annotations

import time

import numpy as np
import typer

from sphsim.physics.gravity import gravity_direct, gravity_tree, theta_warning
from sphsim.physics.tree import build_tree

bench_app = typer.Typer(help="Benchmarks: gravity (tree vs direct, optional pytreegrav).",
                        no_args_is_help=True)

PLUMMER_RMAX = 10.0


def sample_plummer(n: int, rng, a: float = 1.0, rmax: float = PLUMMER_RMAX) -> np.ndarray:
    """Plummer sphere positions, M(<r) = r^3 / (r^2 + a^2)^(3/2), truncated at rmax."""
    mmax = rmax ** 3 / (rmax ** 2 + a ** 2) ** 1.5
    x = rng.uniform(0.0, mmax, n)
    r = a / np.sqrt(x ** (-2.0 / 3.0) - 1.0)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * r[:, None]


def sample_uniform_sphere(n: int, rng, R: float = 1.0) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * (R * rng.uniform(size=n) ** (1.0 / 3.0))[:, None]


def _errors(a, ad):
    err = np.linalg.norm(a - ad, axis=1)
    amag = np.linalg.norm(ad, axis=1)
    rms = float(np.sqrt((err ** 2).mean() / (amag ** 2).mean()))
    p99 = float(np.percentile(err / np.where(amag > 0, amag, np.inf), 99))
    return rms, p99


def _time(fn, min_total=1.0, max_rep=5):
    """Median wall time of repeated calls after one warm-up call (JIT compile / caches)."""
    fn()
    times = []
    total = 0.0
    out = None
    while len(times) < max_rep and (not times or total < min_total or len(times) < 3):
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        times.append(dt)
        total += dt
    return float(np.median(times)), out


def _time_pairs(fa, fb, min_pairs=5, min_total=2.0, max_pairs=9):
    """Wall times of alternating calls fa, fb, fa, fb, ... after one warm-up call of each:
    ``(times_a, times_b, last_a, last_b)``."""
    ra = fa()
    rb = fb()
    ta, tb = [], []
    while len(ta) < max_pairs and (len(ta) < min_pairs or sum(ta) + sum(tb) < min_total):
        t0 = time.perf_counter()
        ra = fa()
        ta.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        rb = fb()
        tb.append(time.perf_counter() - t0)
    return ta, tb, ra, rb


def machine_info() -> dict:
    """CPU model (lscpu / /proc/cpuinfo), core count and the 1-min load average."""
    import os
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return {"cpu": model, "cores": os.cpu_count(), "load_avg_1min": load}


def bench_neighbours(n: int, ndim: int = 3, periodic: bool = False, n_neighbours: float = 57.0,
                     seed: int = 0) -> dict:
    """Neighbour queries on a uniform random box (side 1) of n particles with support radii
    H for ``n_neighbours`` mean neighbours (+-10%): ``neighbours_gather`` at radius 1.2 H
    (as the density solver uses) and ``neighbours_symmetric`` (hydro), the grouped walks
    against the per-particle reference walks kept in ``sphsim.physics.tree`` (same lists).
    Median wall seconds; also process CPU seconds (robust on a loaded machine)."""
    from sphsim.physics import tree as T
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 1.0, (n, 3))
    if ndim == 2:
        pos[:, 2] = 0.0
    vol = 4.0 / 3.0 * np.pi if ndim == 3 else np.pi
    h = (n_neighbours / (vol * n)) ** (1.0 / ndim) * rng.uniform(0.9, 1.1, n)
    box = np.array([1.0, 1.0, 1.0 if ndim == 3 else 0.0]) if periodic else np.zeros(3)
    tree = T.build_tree(pos, np.ones(n), ndim)
    r = 1.2 * h

    def old_gather():
        return T._gather_all(tree.spos, tree.order, tree.next, tree.leaf, tree.start,
                             tree.count, tree.bmin, tree.bmax, box, pos, r)

    def old_sym():
        T.tree_set_hmax(tree, h)
        return T._sym_all(tree.spos, tree.sh, tree.hmax, tree.order, tree.next, tree.leaf,
                          tree.start, tree.count, tree.bmin, tree.bmax, box)

    fns = {"gather_old": old_gather, "gather": lambda: T.neighbours_gather(tree, pos, pos, r, box),
           "symmetric_old": old_sym, "symmetric": lambda: T.neighbours_symmetric(tree, pos, h, box)}
    out = {"n": n, "ndim": ndim, "periodic": periodic}
    res = {}
    for k, fn in fns.items():
        c0 = time.process_time()
        secs, res[k] = _time(fn, min_total=0.0, max_rep=3)
        out[k + "_s"] = secs
        out[k + "_cpu_s"] = (time.process_time() - c0) / 4.0  # warm-up + 3 timed calls
    for k in ("gather", "symmetric"):
        a, b = res[k], res[k + "_old"]
        out[k + "_same_as_old"] = bool(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]))
        out[k + "_mean_neighbours"] = float(a[0][-1] / n)
    return out


def bench_gravity(n: int, theta: float, dist: str = "plummer", compare=None,
                  softening: float = 1e-3, multipole: int = 2, seed: int = 0,
                  n_targets: int = 2000) -> dict:
    """Time one tree-gravity evaluation and measure its error (see module docstring)."""
    if n < 2:
        raise ValueError(f"--n must be >= 2, got {n}")
    if dist not in ("plummer", "uniform"):
        raise ValueError(f"--dist must be 'plummer' or 'uniform', got {dist!r}")
    if compare not in (None, "pytreegrav"):
        raise ValueError(f"--compare must be 'pytreegrav' (or omitted), got {compare!r}")
    rng = np.random.default_rng(seed)
    pos = sample_plummer(n, rng) if dist == "plummer" else sample_uniform_sphere(n, rng)
    m = np.full(n, 1.0 / n)
    eps = np.full(n, float(softening))
    G = 1.0

    def run():
        tree = build_tree(pos, m, 3)
        return gravity_tree(tree, pos, m, eps, G, theta, multipole)

    if compare is None:
        secs, (acc, _) = _time(run)
    sel = np.sort(rng.choice(n, min(n_targets, n), replace=False))
    active = np.zeros(n, dtype=bool)
    active[sel] = True
    ad, _ = gravity_direct(pos, m, eps, G, active)
    out = {"n": n, "theta": theta, "dist": dist, "multipole": multipole, "softening": softening}
    if compare == "pytreegrav":
        try:
            import pytreegrav
        except ImportError as exc:  # pragma: no cover - depends on the optional extra
            raise ValueError("--compare pytreegrav needs the bench extra: "
                             "pip install 'sphsim[bench]' (or pip install pytreegrav)") from exc
        hsoft = 2.8 * eps  # pytreegrav softening = M4 spline support radius

        def run_ptg():
            return pytreegrav.Accel(pos, m, hsoft, G=G, theta=theta, parallel=True,
                                    quadrupole=(multipole == 2))

        # interleaved (sphsim, pytreegrav) pairs, so that a drift of the machine's speed
        # (shared hosts) hits both codes alike; ratio = median of the per-pair ratios
        ts, tp, out_s, pacc = _time_pairs(run, run_ptg)
        acc = out_s[0]
        prms, pp99 = _errors(np.asarray(pacc)[sel], ad[sel])
        out.update({"pytreegrav_seconds_per_eval": float(np.median(tp)),
                    "pytreegrav_rms_rel_error": prms, "pytreegrav_p99_rel_error": pp99,
                    "speed_ratio": float(np.median(np.asarray(tp) / np.asarray(ts))),
                    "pairs": len(ts)})
        secs = float(np.median(ts))
    rms, p99 = _errors(acc[sel], ad[sel])
    out.update({"seconds_per_eval": secs, "rms_rel_error": rms, "p99_rel_error": p99})
    return out


@bench_app.command("gravity")
def gravity_cmd(
    n: int = typer.Option(100000, "--n", help="number of particles"),
    theta: float = typer.Option(0.7, "--theta", help="opening angle"),
    dist: str = typer.Option("plummer", "--dist", help="plummer | uniform"),
    compare: str = typer.Option(None, "--compare", help="pytreegrav (bench extra)"),
    softening: float = typer.Option(1e-3, "--softening", help="Plummer-equivalent softening"),
    multipole: int = typer.Option(2, "--multipole", help="1 monopole, 2 quadrupole"),
    seed: int = typer.Option(0, "--seed"),
):
    """Time one tree-gravity evaluation (tree build included) and its force error."""
    w = theta_warning(theta)
    if w:
        typer.echo(f"warning: {w}", err=True)
    try:
        res = bench_gravity(n, theta, dist, compare, softening, multipole, seed)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    for k in ("seconds_per_eval", "rms_rel_error", "p99_rel_error"):
        typer.echo(f"{k}: {res[k]:.6g}")
    if compare:
        for k in ("seconds_per_eval", "rms_rel_error", "p99_rel_error"):
            typer.echo(f"pytreegrav_{k}: {res['pytreegrav_' + k]:.6g}")
        typer.echo(f"speed_ratio: {res['speed_ratio']:.3g}  (pytreegrav / sphsim, median of "
                   f"{res['pairs']} alternating pairs)")
