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
    fn()  # warm-up (JIT compile / caches)
    best = np.inf
    total = 0.0
    rep = 0
    out = None
    while rep < max_rep and (rep == 0 or total < min_total):
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        best = min(best, dt)
        total += dt
        rep += 1
    return best, out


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

    secs, (acc, _) = _time(run)
    sel = np.sort(rng.choice(n, min(n_targets, n), replace=False))
    active = np.zeros(n, dtype=bool)
    active[sel] = True
    ad, _ = gravity_direct(pos, m, eps, G, active)
    rms, p99 = _errors(acc[sel], ad[sel])
    out = {"n": n, "theta": theta, "dist": dist, "multipole": multipole, "softening": softening,
           "seconds_per_eval": secs, "rms_rel_error": rms, "p99_rel_error": p99}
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

        psecs, pacc = _time(run_ptg)
        prms, pp99 = _errors(np.asarray(pacc)[sel], ad[sel])
        out.update({"pytreegrav_seconds_per_eval": psecs, "pytreegrav_rms_rel_error": prms,
                    "pytreegrav_p99_rel_error": pp99})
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
