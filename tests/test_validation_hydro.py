"""End-to-end hydro validation through `sphsim run` (issue 4): Sod, Sedov, polytrope.

Fast variants run in the default suite; full-resolution runs are @pytest.mark.slow
(`pytest -m slow tests/test_validation_hydro.py`), they also write docs/validation/*.png.
"""
import glob
import math
import os

import numpy as np
import pytest

from sphsim.analytic import exact_riemann, polytrope_density, sedov_radius, sod_profile
from sphsim.io.snapshot import read_snapshot

from conftest import ROOT, run_cli

DOCS = os.path.join(ROOT, "docs", "validation")
SOD_SHOCK = 0.3689       # x0 + 0.3689 at t = 0.2 for gamma = 5/3


def _run(cfg, out, *sets, timeout=3000):
    args = ["run", os.path.join(ROOT, "configs", cfg), "--out", str(out), "--overwrite", "--quiet"]
    for s in sets:
        args += ["--set", s]
    r = run_cli(*args, timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    return sorted(glob.glob(os.path.join(str(out), "snapshots", "snapshot_*.hdf5")))


def sod_metrics(snap):
    """L1 (SPLASH normalisation), shock position and plateau density in |x| < 0.5."""
    g = snap.gas
    x = g.pos[:, 0]
    sel = np.abs(x) < 0.5
    rho_ex, _, _ = sod_profile(x[sel], snap.time)
    l1 = np.sum(np.abs(g.rho[sel] - rho_ex)) / (sel.sum() * g.rho[sel].max())
    # binned density profile; shock = last bin right of the contact above the mid value
    edges = np.linspace(0.0, 0.5, 101)
    c = 0.5 * (edges[1:] + edges[:-1])
    idx = np.digitize(x, edges) - 1
    ok = (idx >= 0) & (idx < 100)
    prof = np.bincount(idx[ok], weights=g.rho[ok], minlength=100) / np.maximum(
        np.bincount(idx[ok], minlength=100), 1)
    s = exact_riemann(1.0, 0.0, 1.0, 0.125, 0.0, 0.1, gamma=5 / 3)
    mid = 0.5 * (s.rho_star_R + 0.125)
    above = np.nonzero((prof > mid) & (c > 0.2))[0]
    k = above[-1]
    # linear interpolation of the crossing between bins k and k+1
    xs = c[k] + (prof[k] - mid) / (prof[k] - prof[k + 1]) * (c[k + 1] - c[k])
    t = snap.time
    pl = (x > s.u_star * t + 0.35 * (SOD_SHOCK - s.u_star * t)) & (x < SOD_SHOCK - 0.03)
    plateau = float(np.median(g.rho[pl]))
    # left star state (between the rarefaction tail and the contact): the quantity that was
    # 15% high with 50 neighbours on the 3D cubic lattice (kernel too short along x)
    c_star = math.sqrt(5 / 3 * s.p_star / s.rho_star_L)
    tail, contact = (s.u_star - c_star) * t, s.u_star * t
    ls = (x > tail + 0.25 * (contact - tail)) & (x < contact - 0.25 * (contact - tail))
    star_left = float(np.median(g.rho[ls]))
    return dict(l1=l1, shock=xs, plateau=plateau, plateau_exact=s.rho_star_R,
                star_left=star_left, star_left_exact=s.rho_star_L, n=int(sel.sum()))


def test_sod_fast():
    """Default suite: the 2D tube (5400 particles, 50 neighbours; in 2D the kernel spans
    4 spacings, 2.8 along x after the rarefaction's 2x stretch).  Exact: shock 0.3689,
    plateau 0.2298, left star 0.4797.  Measured: shock 0.368, plateau 0.224, L1 0.011."""
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        snaps = _run("sod.yaml", d, "dimensions=2", "initial_conditions.n_particles=5400",
                     "initial_conditions.cross_section=0.24", "physics.hydro.n_neighbours=50",
                     "output.snapshot_dt=0.2")
        snap = read_snapshot(snaps[-1])
        assert snap.time == pytest.approx(0.2)
        check_sod_fast(sod_metrics(snap))


def check_sod_fast(m):
    """The 2D fast tube's bars: shock within 2%, plateau 4%, left star state 3%, L1 < 0.02."""
    assert abs(m["shock"] - SOD_SHOCK) < 0.02 * SOD_SHOCK, m
    assert abs(m["plateau"] / m["plateau_exact"] - 1) < 0.04, m
    assert abs(m["star_left"] / m["star_left_exact"] - 1) < 0.03, m
    assert m["l1"] < 0.02, m


def _plot_sod(snaps_by_n, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(13, 4))
    xx = np.linspace(-0.5, 0.5, 2000)
    ex = sod_profile(xx, 0.2)
    for (n, snap), col in zip(snaps_by_n, ("C1", "C0")):
        g = snap.gas
        sel = np.abs(g.pos[:, 0]) < 0.5
        vals = (g.rho, g.vel[:, 0], g.P)
        for a, v in zip(ax, vals):
            a.plot(g.pos[sel, 0], v[sel], ".", ms=1, color=col, label=f"SPH N={n}")
    for a, v, name in zip(ax, ex, ("density", "velocity", "pressure")):
        a.plot(xx, v, "k-", lw=1, label="exact (Toro)")
        a.set_xlabel("x")
        a.set_title(name)
    ax[0].legend(markerscale=8)
    fig.suptitle("Sod shock tube, gamma = 5/3, t = 0.2 (3D periodic tube)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# 3D, configs/sod.yaml (120 neighbours): k = 7 right-side cells across the cross-section W in
# both runs, so the x spacing is W / 7 and halves from the first to the second (= default) run
SOD_RUNS = ((11025, 0.28), (22050, 0.14))


@pytest.mark.slow
def test_sod_two_resolutions(tmp_path):
    res = []
    for n, w in SOD_RUNS:
        snaps = _run("sod.yaml", tmp_path / f"n{n}", f"initial_conditions.n_particles={n}",
                     f"initial_conditions.cross_section={w}", "output.snapshot_dt=0.2")
        snap = read_snapshot(snaps[-1])
        res.append((n, snap, sod_metrics(snap)))
    os.makedirs(DOCS, exist_ok=True)
    _plot_sod([(n, s) for n, s, _ in res], os.path.join(DOCS, "sod.png"))
    (n1, _, m1), (n2, _, m2) = res
    # observed order in the particle spacing along x (W / 7)
    order = math.log(m1["l1"] / m2["l1"]) / math.log(SOD_RUNS[0][1] / SOD_RUNS[1][1])
    with open(os.path.join(DOCS, "sod.txt"), "w") as f:
        for (n, w), (_, _, m) in zip(SOD_RUNS, res):
            f.write(f"N={n} W={w} dx_right={w / 7:.4f} L1={m['l1']:.5f} shock={m['shock']:.4f} "
                    f"(exact {SOD_SHOCK}) plateau={m['plateau']:.4f} (exact {m['plateau_exact']:.5f}) "
                    f"left_star={m['star_left']:.4f} (exact {m['star_left_exact']:.5f})\n")
        f.write(f"L1 convergence order (in particle spacing) = {order:.2f}\n")
    assert abs(m2["shock"] - SOD_SHOCK) < 0.02 * SOD_SHOCK, m2
    assert abs(m2["plateau"] / m2["plateau_exact"] - 1) < 0.03, m2
    assert abs(m2["star_left"] / m2["star_left_exact"] - 1) < 0.03, m2
    assert m2["l1"] < m1["l1"]
    assert 0.5 < order < 1.6


def sedov_shock_radius(snap):
    """Radius of the density peak of the radially binned profile."""
    g = snap.gas
    r = np.linalg.norm(g.pos, axis=1)
    edges = np.linspace(0, 0.5, 101)
    idx = np.digitize(r, edges) - 1
    ok = (idx >= 0) & (idx < 100)
    prof = np.bincount(idx[ok], weights=g.rho[ok], minlength=100) / np.maximum(
        np.bincount(idx[ok], minlength=100), 1)
    k = int(np.argmax(prof))
    return 0.5 * (edges[k] + edges[k + 1])


def _energy(snap):
    g = snap.gas
    return float(np.sum(g.mass * (0.5 * np.sum(g.vel ** 2, axis=1) + g.u)))


def _check_sedov(snaps, tol_r, min_time):
    e0 = _energy(read_snapshot(snaps[0]))
    checked = 0
    out = []
    for p in snaps[1:]:
        s = read_snapshot(p)
        if s.time < min_time:
            continue
        rs = sedov_shock_radius(s)
        rex = float(sedov_radius(s.time))
        out.append((s.time, rs, rex, abs(_energy(s) - e0) / e0))
        checked += 1
    return out


def test_sedov_fast(tmp_path):
    snaps = _run("sedov.yaml", tmp_path, "initial_conditions.n_particles=4000", "time.t_end=0.03",
                 "output.snapshot_dt=0.015")
    res = _check_sedov(snaps, 0.1, 0.01)
    assert len(res) >= 2
    for t, rs, rex, de in res:
        assert abs(rs / rex - 1) < 0.12, res
        assert de < 1e-3, res


@pytest.mark.slow
def test_sedov_full(tmp_path):
    snaps = _run("sedov.yaml", tmp_path, "output.snapshot_dt=0.0125")
    res = _check_sedov(snaps, 0.05, 0.02)
    with open(os.path.join(DOCS, "sedov.txt"), "w") as f:
        for t, rs, rex, de in res:
            f.write(f"t={t:.4f} r_shock={rs:.4f} exact={rex:.4f} rel_energy_error={de:.2e}\n")
    assert len(res) >= 3
    for t, rs, rex, de in res:
        assert abs(rs / rex - 1) < 0.05, res
        assert de < 1e-3, res


def polytrope_rms(snap):
    g = snap.gas
    r = np.linalg.norm(g.pos - np.average(g.pos, axis=0, weights=g.mass), axis=1)
    inner = r < 0.8
    ex = polytrope_density(r[inner], 1.0)
    return float(np.sqrt(np.mean((g.rho[inner] / ex - 1.0) ** 2)))


@pytest.mark.slow
def test_polytrope_ten_sound_crossings(tmp_path):
    # sound crossing time t_sc = int_0^R dr / c_s, c_s^2 = gamma K rho (n = 1, K = 2/pi)
    r = np.linspace(0, 1, 100001)[:-1]
    t_sc = float(np.trapezoid(1 / np.sqrt(2 * (2 / np.pi) * polytrope_density(r, 1.0)), r))
    snaps = _run("polytrope.yaml", tmp_path, f"time.t_end={10 * t_sc:.4f}",
                 f"output.snapshot_dt={t_sc:.4f}")
    s = read_snapshot(snaps[-1])
    assert s.time == pytest.approx(10 * t_sc, rel=1e-6)
    rms = polytrope_rms(s)
    ek = 0.5 * np.sum(s.gas.mass * np.sum(s.gas.vel ** 2, axis=1))
    import csv
    with open(os.path.join(str(tmp_path), "diagnostics.csv")) as f:
        rows = list(csv.DictReader(f))
    epot = abs(float(rows[-1]["e_pot"]))
    with open(os.path.join(DOCS, "polytrope.txt"), "w") as f:
        f.write(f"t={s.time:.3f} (10 t_sc, t_sc={t_sc:.4f}) rms_density_error={rms:.4f} "
                f"ekin/|epot|={ek / epot:.2e}\n")
    assert rms < 0.04
    assert ek / epot < 1e-4
