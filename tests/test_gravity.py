"""Tree gravity against direct summation and analytic profiles (issue 3)."""
import math
import os

import numba
import numpy as np
import pytest

from sphsim.bench import sample_plummer, sample_uniform_sphere
from sphsim.physics.gravity import (gravity, gravity_direct, gravity_direct_at, gravity_tree,
                                    gravity_tree_at, theta_warning)
from sphsim.physics.tree import build_tree

N = 20000
EPS = 1e-3


def _set(dist, n=N, seed=0, ndim=3):
    rng = np.random.default_rng(seed)
    if dist == "plummer":
        pos = sample_plummer(n, rng)
    elif dist == "uniform":
        pos = sample_uniform_sphere(n, rng)
    else:  # 2D: Plummer sphere projected onto the z = 0 plane
        r = np.linalg.norm(sample_plummer(n, rng)[:, :2], axis=1)
        ph = rng.uniform(0, 2 * np.pi, n)
        pos = np.stack([r * np.cos(ph), r * np.sin(ph), np.zeros(n)], 1)
    return pos, np.full(n, 1.0 / n)


_REF = {}


def _reference(dist, ndim=3):
    key = (dist, ndim)
    if key not in _REF:
        pos, m = _set(dist)
        sel = np.sort(np.random.default_rng(1).choice(N, 1500, replace=False))
        act = np.zeros(N, bool)
        act[sel] = True
        ad, pd = gravity_direct(pos, m, EPS, 1.0, act)
        _REF[key] = (pos, m, sel, ad[sel], pd[sel])
    return _REF[key]


def _err(dist, theta, multipole, ndim=3):
    pos, m, sel, ad, pd = _reference(dist, ndim)
    tree = build_tree(pos, m, ndim)
    a, p = gravity_tree(tree, pos, m, EPS, 1.0, theta, multipole)
    e = np.linalg.norm(a[sel] - ad, axis=1)
    amag = np.linalg.norm(ad, axis=1)
    return np.sqrt((e ** 2).mean() / (amag ** 2).mean()), np.percentile(e / amag, 99), a, p


@pytest.mark.parametrize("dist", ["plummer", "uniform"])
def test_accuracy_theta07(dist):
    rms, p99, _, _ = _err(dist, 0.7, 2)
    assert rms <= 1e-3 and p99 <= 6e-3, (rms, p99)
    rms1, _, _, _ = _err(dist, 0.7, 1)
    assert rms1 <= 6e-3, rms1
    assert rms1 > rms  # quadrupoles help


def test_accuracy_2d():
    rms, p99, _, _ = _err("disc", 0.7, 2, ndim=2)
    assert rms <= 1e-3 and p99 <= 6e-3, (rms, p99)
    rms1, _, _, _ = _err("disc", 0.7, 1, ndim=2)
    assert rms1 <= 6e-3, rms1


def test_error_monotone_in_theta():
    errs = [_err("plummer", th, 2)[0] for th in (1.2, 1.0, 0.7, 0.5, 0.3)]
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-4


def test_momentum_and_potential_energy():
    pos, m = _set("uniform")
    a, p = gravity(pos, m, EPS, 1.0, theta=0.7)
    f = (m[:, None] * a).sum(0)
    assert np.linalg.norm(f) < 1e-3 * (m * np.linalg.norm(a, axis=1)).sum()
    W = 0.5 * (m * p).sum()
    # uniform sphere -(3/5) G M^2 / R; the N-body estimate converges like N^(-1/3)
    assert W == pytest.approx(-0.6, rel=0.01)
    # tree potential energy equals the direct sum to 1e-4
    _, pd = gravity_direct(pos, m, EPS, 1.0)
    assert 0.5 * (m * pd).sum() == pytest.approx(W, rel=1e-4)


def test_plummer_profiles():
    rng = np.random.default_rng(4)
    pos = sample_plummer(N, rng, rmax=1e3)
    m = np.full(N, 1.0 / N)
    a, p = gravity(pos, m, EPS, 1.0, theta=0.7)
    r = np.linalg.norm(pos, axis=1)
    ar = -(a * pos).sum(1) / r
    edges = np.linspace(0.2, 2.0, 10)
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = (r > lo) & (r < hi)
        rr = r[s]
        assert p[s].mean() == pytest.approx((-1 / np.sqrt(rr ** 2 + 1)).mean(), rel=0.03)
        assert ar[s].mean() == pytest.approx((rr / (rr ** 2 + 1) ** 1.5).mean(), rel=0.05)


def test_tree_at_points_and_active():
    pos, m = _set("plummer", 5000)
    tree = build_tree(pos, m, 3)
    pts = np.array([[0.1, 0.2, -0.3], [3.0, 0, 0], [0, 0, 0], [50, 50, 50]])
    at, pt = gravity_tree_at(tree, pos, m, EPS, pts, 0.01, 1.0, 0.5)
    ad, pd = gravity_direct_at(pos, m, EPS, pts, 0.01, 1.0)
    assert np.allclose(at, ad, rtol=2e-3, atol=2e-4 * np.abs(ad).max())
    assert np.allclose(pt, pd, rtol=1e-3)
    from sphsim.physics import gravity as G
    act = np.zeros(5000, bool)
    act[::7] = True
    few = np.zeros(5000, bool)
    few[[3, 700, 701, 2500, 4999]] = True
    old = G.TUNE["float32"], G.TUNE["tight"]
    try:
        G.TUNE["tight"] = False   # groups of all particles: the interaction lists do not
        for f32 in (False, True):  # depend on the active set
            G.TUNE["float32"] = f32
            a1, p1 = gravity_tree(tree, pos, m, EPS, 1.0, 0.7, active=act)
            a2, p2 = gravity_tree(tree, pos, m, EPS, 1.0, 0.7)
            a3, p3 = gravity_tree(tree, pos, m, EPS, 1.0, 0.7, active=few)
            assert np.all(a1[~act] == 0) and np.all(p1[~act] == 0)
            if not f32:
                # float64 sums: a target's result does not depend on which others are
                # active, nor on the parallel chunking (a handful runs in fewer chunks)
                assert np.array_equal(a1[act], a2[act]) and np.array_equal(p1[act], p2[act])
                assert np.array_equal(a3[few], a2[few]) and np.array_equal(p3[few], p2[few])
            else:
                # float32 sums serve groups with >= 8 active targets; the others are summed
                # in float64: the same interaction lists, results within float32 round-off
                for a, p, sel in ((a1, p1, act), (a3, p3, few)):
                    d = np.linalg.norm(a[sel] - a2[sel], axis=1) / np.linalg.norm(a2[sel], axis=1)
                    assert d.max() < 1e-4 and np.sqrt(np.mean(d ** 2)) < 1e-5
                    assert np.max(np.abs(p[sel] / p2[sel] - 1)) < 1e-5
    finally:
        G.TUNE["float32"], G.TUNE["tight"] = old


@pytest.mark.parametrize("f32", [False, True])
def test_active_targets_in_groups_of_active_particles(f32):
    """The default for an active subset: groups of <= 32 *active* particles with the box of
    those alone, so a sparse active set shares walks as a full one does. Against direct
    summation every subset is at least as accurate as the full evaluation on the same
    particles (within 10%), random ones meet the bar rms 1e-3 / p99 6e-3 (theta 0.7), and
    an all-active mask gives bitwise the full evaluation."""
    from sphsim.physics import gravity as G
    pos, m = _set("plummer", 5000)
    tree = build_tree(pos, m, 3)
    rng = np.random.default_rng(5)
    r = np.linalg.norm(pos, axis=1)
    old = G.TUNE["float32"]
    try:
        G.TUNE["float32"] = f32
        assert G.TUNE["tight"]
        full = gravity_tree(tree, pos, m, EPS, 1.0, 0.7)
        allm = gravity_tree(tree, pos, m, EPS, 1.0, 0.7, active=np.ones(5000, bool))
        assert np.array_equal(full[0], allm[0]) and np.array_equal(full[1], allm[1])
        for sel in (rng.random(5000) < 0.02, rng.random(5000) < 0.3, r < np.median(r) / 3,
                    np.isin(np.arange(5000), [0, 4999])):
            a, p = gravity_tree(tree, pos, m, EPS, 1.0, 0.7, active=sel)
            assert np.all(a[~sel] == 0) and np.all(p[~sel] == 0)
            ad, pd = gravity_direct(pos, m, EPS, 1.0, active=sel)
            e = np.linalg.norm(a[sel] - ad[sel], axis=1) / np.linalg.norm(ad[sel], axis=1)
            ef = np.linalg.norm(full[0][sel] - ad[sel], axis=1) / np.linalg.norm(ad[sel], axis=1)
            rms, rmsf = np.sqrt(np.mean(e ** 2)), np.sqrt(np.mean(ef ** 2))
            assert rms <= 1.1 * rmsf and np.percentile(e, 99) <= 1.1 * np.percentile(ef, 99), (sel.sum(), rms, rmsf)
            assert rms < 2e-3 and np.max(np.abs(p[sel] / pd[sel] - 1)) < 1e-3
            if sel.sum() > 50 and r[sel].max() > np.median(r):   # random subsets
                assert rms < 1e-3 and np.percentile(e, 99) < 6e-3
    finally:
        G.TUNE["float32"] = old


def test_softening_kernel():
    # two particles: Newtonian beyond h = 2.8 eps, force = -dphi/dr inside, finite at 0
    eps = 0.1
    m = np.array([1.0, 2.0])
    for r in (0.01, 0.1, 0.2, 0.279, 0.3, 1.0):
        a, p = gravity_direct(np.array([[0, 0, 0], [r, 0, 0.0]]), m, eps, 1.0)
        d = 1e-6
        _, pp = gravity_direct(np.array([[0, 0, 0], [r + d, 0, 0.0]]), m, eps, 1.0)
        _, pm = gravity_direct(np.array([[0, 0, 0], [r - d, 0, 0.0]]), m, eps, 1.0)
        assert a[0, 0] == pytest.approx((pp[0] - pm[0]) / (2 * d), rel=1e-5)
        if r >= 0.28:
            assert a[0, 0] == pytest.approx(2.0 / r ** 2) and p[0] == pytest.approx(-2.0 / r)
        else:
            assert 0 < a[0, 0] < 2.0 / r ** 2
        assert a[0, 0] == pytest.approx(-2 * a[1, 0])
    _, p0 = gravity_direct(np.zeros((2, 3)), np.ones(2), eps, 1.0)
    assert p0[0] == pytest.approx(-1.0 / eps)  # Plummer-equivalent: phi(0) = -G m / eps


def test_robustness():
    rng = np.random.default_rng(9)
    # N = 1 and N = 2
    a, p = gravity(np.zeros((1, 3)), np.ones(1), EPS, 1.0)
    assert np.all(a == 0) and np.all(p == 0)
    a, p = gravity(np.array([[0, 0, 0], [1.0, 0, 0]]), np.ones(2), 0.0, 1.0)
    assert np.allclose(a[:, 0], [1.0, -1.0])
    # exact duplicates (with and without softening)
    pos = np.vstack([np.tile([[0.5, 0.5, 0.5]], (500, 1)), rng.normal(size=(500, 3))])
    for eps in (EPS, 0.0):
        a, p = gravity(pos, np.full(1000, 1e-3), eps, 1.0)
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(p))
    # clustered + one particle at 1e8 radius
    pos = rng.normal(size=(4000, 3)) * 1e-6
    pos[:5] = rng.normal(size=(5, 3))
    pos[5] = [1e8, 0, 0]
    m = np.full(4000, 1.0 / 4000)
    a, p = gravity(pos, m, 1e-8, 1.0, theta=0.7)
    ad, pd = gravity_direct(pos, m, 1e-8, 1.0)
    assert np.all(np.isfinite(a))
    err = np.linalg.norm(a - ad, axis=1) / np.linalg.norm(ad, axis=1)
    assert np.sqrt((err ** 2).mean()) < 1e-2
    assert a[5, 0] == pytest.approx(-(1 - 1 / 4000) / 1e16, rel=1e-6)
    # NaN -> ValueError naming the input
    pos = rng.normal(size=(100, 3))
    pos[3, 0] = np.nan
    with pytest.raises(ValueError, match="positions"):
        gravity(pos, np.ones(100), EPS, 1.0)
    with pytest.raises(ValueError, match="positions"):
        gravity_direct(pos, np.ones(100), EPS, 1.0)
    mm = np.ones(100)
    mm[4] = np.inf
    with pytest.raises(ValueError, match="masses"):
        gravity(rng.normal(size=(100, 3)), mm, EPS, 1.0)
    # bad softening: the engine's own float64 arrays (checked in place, not copied) and
    # scalars / other dtypes (broadcast) both raise
    for bad in (np.where(np.arange(100) == 7, np.nan, EPS), np.where(np.arange(100) == 7, -1.0, EPS),
                -1.0, np.inf, np.full(100, -1, dtype=np.int64)):
        with pytest.raises(ValueError, match="softening"):
            gravity(rng.normal(size=(100, 3)), np.ones(100), bad, 1.0)
        with pytest.raises(ValueError, match="softening"):
            gravity_direct(rng.normal(size=(100, 3)), np.ones(100), bad, 1.0)


def test_theta_warning():
    assert theta_warning(0.7) is None
    w = theta_warning(1.8)
    assert "docs/accuracy.md" in w and "40-200%" in w
    # accepted, just less accurate
    pos, m = _set("plummer", 2000)
    a, _ = gravity(pos, m, EPS, 1.0, theta=1.8)
    assert np.all(np.isfinite(a))
    with pytest.raises(ValueError, match="theta"):
        gravity(pos, m, EPS, 1.0, theta=-1.0)


def test_thread_count_independent():
    pos, m = _set("plummer", 8000)
    nt = numba.get_num_threads()
    t = build_tree(pos, m, 3)
    a2, p2 = gravity_tree(t, pos, m, EPS, 1.0, 0.7)
    numba.set_num_threads(1)
    try:
        t1 = build_tree(pos, m, 3)
        a1, p1 = gravity_tree(t1, pos, m, EPS, 1.0, 0.7)
    finally:
        numba.set_num_threads(nt)
    assert np.array_equal(a1, a2) and np.array_equal(p1, p2)


# ----------------------------------------------------------------------------- free-fall collapse
T_FF = math.pi / (2.0 * math.sqrt(2.0))  # = 1.1107 for M = R = G = 1


def _freefall_factor(t, t_ff=T_FF):
    """r(t) / r0 = cos^2(zeta), zeta + sin(2 zeta) / 2 = (pi / 2) t / t_ff: pressure-free
    collapse of a shell enclosing mass M_enc, t_ff = (pi / 2) sqrt(r0^3 / (2 G M_enc))
    (no shell crossing; e.g. Binney & Tremaine 2008, sec. 2.2). For the uniform sphere
    M = R = G = 1 every shell has t_ff = pi / (2 sqrt 2) = 1.1107. Vectorised in t_ff."""
    rhs = 0.5 * math.pi * t / np.asarray(t_ff, dtype=float)
    lo = np.zeros_like(rhs)
    hi = np.full_like(rhs, 0.5 * math.pi)
    for _ in range(60):
        z = 0.5 * (lo + hi)
        below = z + 0.5 * np.sin(2 * z) < rhs
        lo = np.where(below, z, lo)
        hi = np.where(below, hi, z)
    return np.cos(0.5 * (lo + hi)) ** 2


def _lagrangian_radii(r, m, fracs):
    o = np.argsort(r)
    cm = np.cumsum(m[o]) / m.sum()
    return np.array([r[o][min(np.searchsorted(cm, f), len(r) - 1)] for f in fracs])


def _radii(pos, m):
    com = (m[:, None] * pos).sum(0) / m.sum()
    return np.linalg.norm(pos - com, axis=1)


FF_FRACS = (0.05, 0.2, 0.5, 0.9, 0.99, 1.0)


def _freefall(tmp_path, n, t_end, extra=()):
    """Relative errors of the 5, 20, 50, 100 % Lagrangian radii at t_end against (a) the
    uniform-sphere free fall (t_ff = 1.1107 for every shell) and (b) the free fall of each
    particle under its own initial radial force (what the surface layer of a lattice sphere
    must follow; near t_ff the outer radii are very sensitive to it: 1.5% less force ->
    7% larger radius at 0.9 t_ff)."""
    from sphsim.config import load_config
    from sphsim.simulation import Simulation
    cfg = load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "uniform_sphere.yaml"), [
        f"initial_conditions.n_particles={n}", f"time.t_end={t_end}", f"output.snapshot_dt={t_end}",
        "output.checkpoint_wall_s=1e9", *extra])
    assert not cfg["physics"]["hydro"]["enabled"]
    sim = Simulation(cfg, str(tmp_path / "ff"), progress=False, log_stdout=False)
    fr = FF_FRACS
    m = sim.gas.mass.copy()
    r0 = _radii(sim.gas.pos, m)
    # effective enclosed mass of each particle from its exact initial radial force,
    # M_eff = -a_r r^2 / G (the outer lattice layer feels only about half of its own layer,
    # e.g. 4% less than M(<r) / r^2 at N = 2000); constant under homologous collapse
    eps = float(cfg["physics"]["gravity"]["softening"])
    a0, _ = gravity_direct(sim.gas.pos, m, eps, 1.0)
    d = sim.gas.pos - (m[:, None] * sim.gas.pos).sum(0) / m.sum()
    meff = np.maximum(-(a0 * d).sum(1) * r0, 1e-300)
    pred = r0 * _freefall_factor(t_end, 0.5 * math.pi * np.sqrt(r0 ** 3 / (2.0 * meff)))
    L0 = _lagrangian_radii(r0, m, fr)
    res = sim.run()
    assert res.exit_code == 0, res.message
    assert sim.t == pytest.approx(t_end)
    L = _lagrangian_radii(_radii(sim.gas.pos, sim.gas.mass), sim.gas.mass, fr)
    err_uniform = L / (L0 * _freefall_factor(t_end)) - 1.0
    err_shell = L / _lagrangian_radii(pred, m, fr) - 1.0
    return err_uniform, err_shell


def test_freefall_factor():
    assert _freefall_factor(0.0) == pytest.approx(1.0)
    assert _freefall_factor(T_FF * (1 - 1e-9)) < 1e-3
    # small t: r = 1 - t^2 / 2 (a = -G M / r^2 = -1)
    assert _freefall_factor(0.01) == pytest.approx(1 - 0.5e-4, abs=1e-8)


def test_freefall_collapse_fast(tmp_path):
    """2000 particles on concentric shells (configs/uniform_sphere.yaml) to t = 0.8 (radii
    shrink to ~0.63): the 5 ... 100 % Lagrangian radii within 1% of the uniform free fall
    (measured <= 0.78%, at 5%) and within 0.2% of the per-particle free fall (measured
    <= 0.05%). The same run from a close-packed lattice ball lags at the surface (100%:
    +4.5%, from the tangent lattice planes, see placement.shells_ball) while following
    each particle's own initial force (<= 0.3%): the solver is right, the ICs differ."""
    eu, es = _freefall(tmp_path, 2000, 0.8)
    assert np.all(np.abs(eu) < 0.01) and np.all(np.abs(es) < 0.002), (eu, es)
    eu, es = _freefall(tmp_path / "lat", 2000, 0.8, ["initial_conditions.placement=close_packed"])
    assert eu[-1] > 0.03 and np.all(np.abs(es) < 0.01), (eu, es)


@pytest.mark.slow
def test_freefall_collapse_30k(tmp_path):
    """Issue 3: 3e4 particles on concentric shells, t = 1.0 (0.9 t_ff; radii ~0.35 of their
    start): 5, 20, 50, 90, 99, 100 % Lagrangian radii within 2% of the analytic uniform free
    fall (t_ff = 1.1107) -- measured +1.78, -0.06, -0.10, -0.02, +0.09, +0.55 % (seed 1;
    +1.63 % at 5% with seed 2) -- and within 1% of each particle's free fall under its own
    initial force (measured <= 0.53%). The 5% radius is the least accurate: it falls inside
    a shell whose particles, equal in radius at t = 0, spread by a few per cent by t = 1."""
    eu, es = _freefall(tmp_path, 30000, 1.0)
    assert np.all(np.abs(eu) < 0.02) and np.all(np.abs(es) < 0.01), (eu, es)


def _f32_vs_f64(pos, m, eps, theta, ndim=3):
    """Tree gravity with the float32 multipole / far-particle sums against the same walk
    summed in float64 (``TUNE['float32'] = False``, bitwise the pre-float32 code)."""
    from sphsim.physics import gravity as G
    tree = build_tree(pos, m, ndim)
    a32, p32 = gravity_tree(tree, pos, m, eps, 1.0, theta)
    old = G.TUNE["float32"]
    G.TUNE["float32"] = False
    try:
        a64, p64 = gravity_tree(tree, pos, m, eps, 1.0, theta)
    finally:
        G.TUNE["float32"] = old
    d = np.linalg.norm(a32 - a64, axis=1) / np.linalg.norm(a64, axis=1)
    return np.sqrt(np.mean(d ** 2)), d.max(), np.max(np.abs(p32 - p64) / np.abs(p64))


@pytest.mark.parametrize("case", ["plummer 0.3", "plummer 0.7", "2d 0.7", "cluster + far",
                                  "overflow"])
def test_float32_sums_keep_float64_accuracy(case):
    # float32 round-off (~1e-6 rms, measured) must stay far below the tree's own error
    # (>= 1e-4 rms at theta >= 0.3), also where the dynamic range is extreme: a 1e-6
    # cluster seen from a group spanning 1e8 (nodes near the box go to float64; without
    # that the potential was off by 1.3e-2), and a particle at 1e30, whose 1/r^2 overflows
    # float32 (the group falls back to float64)
    rng = np.random.default_rng(4)
    kind, theta = case.split(" ", 1)[0], 0.7
    if kind in ("plummer", "2d"):
        theta = float(case.split()[1])
        pos, m = _set("plummer" if kind == "plummer" else "2d", 20000)
        eps, ndim = EPS, (3 if kind == "plummer" else 2)
    else:
        pos = rng.normal(size=(4000, 3)) * (1e-6 if kind == "cluster" else 1.0)
        pos[:5] = rng.normal(size=(5, 3))
        pos[5] = [1e8 if kind == "cluster" else 1e30, 0, 0]
        m, eps, ndim = np.full(4000, 1.0 / 4000), 0.0, 3
    rms, mx, pot = _f32_vs_f64(pos, m, eps, theta, ndim)
    assert rms < 1e-5 and pot < 1e-4
    assert mx < (3e-4 if ndim == 2 else 1e-4)


# ----------------------------------------------------------------- known-answer identities
def _w2_potential(r, h):
    """phi / (G m) = W2(u) / h, u = r / h (Springel 2005 eq. 4, the module docstring)."""
    u = r / h
    w1 = 16 / 3 * u ** 2 - 48 / 5 * u ** 4 + 32 / 5 * u ** 5 - 14 / 5
    with np.errstate(divide="ignore"):
        w2 = (1 / (15 * u) + 32 / 3 * u ** 2 - 16 * u ** 3 + 48 / 5 * u ** 4 - 32 / 15 * u ** 5
              - 16 / 5)
        w3 = -1 / u
    return np.where(u < 0.5, w1, np.where(u < 1.0, w2, w3)) / h


def test_pair_softening_is_the_larger_of_the_two():
    """eps_ij = max(eps_i, eps_j): two particles with eps = (0.1, 0.01) at r = 0.1 (inside
    the spline support 2.8 x 0.1, outside 2.8 x 0.01) feel exactly what eps = (0.1, 0.1)
    gives, phi_0 = G m_1 W2(0.1 / 0.28) / 0.28, in the direct sum, the tree and the
    point walks; and 12 particles with mixed softenings (one tree leaf: the float32 group
    pass) have the potentials of the documented pair sum with eps_ij = max."""
    pos = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    m = np.array([0.7, 1.3])
    mixed, same = np.array([0.1, 0.01]), np.array([0.1, 0.1])
    exact = _w2_potential(0.1, 0.28) * m[::-1]
    ad, pd = gravity_direct(pos, m, mixed, 1.0)
    a2, p2 = gravity_direct(pos, m, same, 1.0)
    assert np.array_equal(ad, a2) and np.array_equal(pd, p2)
    np.testing.assert_allclose(pd, exact, rtol=1e-13)
    at, pt = gravity_tree(build_tree(pos, m, 3), pos, m, mixed, 1.0, 0.7)
    np.testing.assert_allclose(pt, exact, rtol=1e-13)
    np.testing.assert_allclose(at, ad, rtol=1e-13, atol=0)
    for te, pe in ((mixed[1:], mixed[:1]), (same[1:], mixed[:1]), (mixed[1:] * 10, mixed[:1] / 10)):
        tr = build_tree(pos[1:], m[1:], 3)
        ap, pp = gravity_tree_at(tr, pos[1:], m[1:], te, pos[:1], pe, 1.0, 0.7)
        aq, pq = gravity_direct_at(pos[1:], m[1:], te, pos[:1], pe, 1.0)
        np.testing.assert_allclose(pp, exact[:1], rtol=1e-13)
        np.testing.assert_allclose(pq, exact[:1], rtol=1e-13)
        np.testing.assert_allclose(ap, ad[:1], rtol=1e-13)
    rng = np.random.default_rng(3)
    n = 12
    pos = rng.normal(size=(n, 3))
    pos *= (0.1 * rng.uniform(0, 1, n) ** (1 / 3) / np.linalg.norm(pos, axis=1))[:, None]
    m = rng.uniform(0.5, 1.5, n)
    eps = rng.uniform(0.002, 0.06, n)
    r = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    h = 2.8 * np.maximum(eps[:, None], eps[None, :])
    off = ~np.eye(n, dtype=bool)
    ref = np.sum(np.where(off, m[None, :] * _w2_potential(np.where(off, r, 1.0), h), 0.0), axis=1)
    # pairs softened with the larger eps but Newtonian with the smaller: max and min differ
    assert np.sum(off & (r < h) & (r > 2.8 * np.minimum(eps[:, None], eps[None, :]))) >= 10
    ad, pd = gravity_direct(pos, m, eps, 1.0)
    np.testing.assert_allclose(pd, ref, rtol=1e-12)
    at, pt = gravity_tree(build_tree(pos, m, 3), pos, m, eps, 1.0, 0.7)
    np.testing.assert_allclose(pt, ref, rtol=1e-5)
    np.testing.assert_allclose(at, ad, rtol=0, atol=1e-5 * np.abs(ad).max())


def test_gravity_scales_exactly_with_G():
    """Every path multiplies the G = 1 sums by G: with G = 39.48 (AU, yr, M_sun) the tree,
    point-walk and direct accelerations and potentials are 39.48 x those with G = 1
    (relative 1e-13; the tree's float32 group pass and multipoles included)."""
    rng = np.random.default_rng(12)
    n = 3000
    pos = sample_plummer(n, rng)
    m = np.full(n, 1.0 / n)
    eps = rng.uniform(1e-3, 2e-2, n)
    tree = build_tree(pos, m, 3)
    pts = np.array([[0.1, 0.2, -0.3], [3.0, 0.0, 0.0], [20.0, -5.0, 1.0]])
    Gs = 39.48
    for f in (lambda G: gravity_tree(tree, pos, m, eps, G, 0.7),
              lambda G: gravity_direct(pos, m, eps, G),
              lambda G: gravity_tree_at(tree, pos, m, eps, pts, 0.01, G, 0.7),
              lambda G: gravity_direct_at(pos, m, eps, pts, 0.01, G)):
        a1, p1 = f(1.0)
        aG, pG = f(Gs)
        assert np.abs(p1).min() > 0 and np.abs(a1).max() > 0
        np.testing.assert_allclose(aG, Gs * a1, rtol=1e-13, atol=0)
        np.testing.assert_allclose(pG, Gs * p1, rtol=1e-13, atol=0)


def _opening_jump(accel, theta_c):
    """accel(theta) on both sides of theta_c: constant on [theta_c (1 - 1e-3), theta_c
    (1 - 1e-6)] and on [theta_c (1 + 1e-6), theta_c (1 + 1e-3)], different across."""
    lo = [accel(theta_c * (1 - d)) for d in (1e-3, 1e-6)]
    hi = [accel(theta_c * (1 + d)) for d in (1e-6, 1e-3)]
    assert np.array_equal(lo[0], lo[1]) and np.array_equal(hi[0], hi[1])
    jump = np.linalg.norm(hi[0] - lo[0]) / np.linalg.norm(lo[0])
    assert jump > 1e-6, jump
    return lo[0], hi[0]


def _cluster(lo, n=10, seed=5):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, 1.0, (n, 3)), rng.uniform(0.5, 1.5, n)


def test_opening_criterion_switches_at_the_documented_theta():
    """A node is accepted iff d > s l / theta + delta (module docstring; d: com to the
    target's box, l = 2 half the cell side, delta = |com - cell centre|, s = 1 for group
    walks).  A target at the origin and a 10-particle cluster in [0.55, 1]^3 (one node below
    the root, leaf_size 1): its force jumps exactly at theta_c = s l / (d - delta) of that
    node, and is constant just below and just above (no other node switches there)."""
    cpos, cm = _cluster(0.55)
    pos = np.vstack([np.zeros((1, 3)), cpos])
    m = np.concatenate([[1.0], cm])
    tree = build_tree(pos, m, 3, leaf_size=1)
    nd = int(np.flatnonzero(tree.count == len(cm))[0])   # the cluster's node, a child of the root
    d = np.linalg.norm(tree.com[nd] - pos[0])
    delta = np.linalg.norm(tree.com[nd] - tree.centre[nd])
    theta_c = 1.0 * 2 * tree.half[nd] / (d - delta)
    assert 0.2 < theta_c < 0.9
    exact = gravity_direct(pos, m, 0.0, 1.0)[0][0]
    lo, hi = _opening_jump(lambda th: gravity_tree(tree, pos, m, 0.0, 1.0, th)[0][0], theta_c)
    # opened (theta < theta_c): the node's children, closer to the exact sum
    assert np.linalg.norm(lo - exact) < np.linalg.norm(hi - exact)


def test_point_walk_opening_criterion_switches_at_the_documented_theta():
    """Single-point walks (gravity_tree_at, s = 2/sqrt(3)): the root of a 10-particle tree
    seen from the origin is accepted iff d > s l / theta + delta, so the result jumps
    exactly at theta_c = s l / (d - delta) and is constant on either side."""
    cpos, cm = _cluster(0.8)
    tree = build_tree(cpos, cm, 3, leaf_size=1)
    pt = np.zeros((1, 3))
    d = np.linalg.norm(tree.com[0] - pt[0])
    delta = np.linalg.norm(tree.com[0] - tree.centre[0])
    theta_c = 2 / math.sqrt(3) * 2 * tree.half[0] / (d - delta)
    assert 0.1 < theta_c < 0.9
    exact = gravity_direct_at(cpos, cm, 0.0, pt, 0.0, 1.0)[0][0]
    lo, hi = _opening_jump(lambda th: gravity_tree_at(tree, cpos, cm, 0.0, pt, 0.0, 1.0, th)[0][0],
                           theta_c)
    assert np.linalg.norm(lo - exact) < np.linalg.norm(hi - exact)


@pytest.mark.parametrize("ndim,floor", [(3, 0.02), (3, 0.25), (2, 0.1)])   # all adaptive; some at the floor
def test_adaptive_softening_force_is_the_gradient_of_the_potential_energy(ndim, floor):
    """With eps_i = max(floor, H_i / 2.8) the potential energy depends on the positions
    through H too; the Price & Monaghan (2007) term (gravity.softening_grad_h, added by
    hydro_forces) makes the force exactly -grad E_pot / m. Checked against central finite
    differences of E_pot (direct sums, density re-solved to 1e-13, pressure ~0, a sink in
    the cloud; 2D too): measured max relative error 1.8e-7 / 1.7e-7 / 8.3e-8 (finite-difference
    noise) with the term, 0.15 / 0.039 / 0.16 without it (softening_correction: false)."""
    from sphsim.config import resolve
    from sphsim.forces import ForceCalculator
    from sphsim.state import ParticleState, SinkState
    n = 300
    rng = np.random.default_rng(3)
    pos = rng.normal(size=(n, 3)) * np.where(rng.uniform(size=(n, 1)) < 0.3, 0.2, 1.0)
    if ndim == 2:
        pos[:, 2] = 0.0
    m = rng.uniform(0.5, 1.5, n) / n
    sinks = SinkState.empty(0)
    sinks.append(np.zeros(3), np.zeros(3), 0.3, 9999, 0.05)
    err = {}
    for corr in (True, False):
        cfg = resolve({"scenario": "uniform_sphere", "units": "code", "dimensions": ndim, "physics": {
            "gravity": {"method": "direct", "softening": floor, "adaptive_softening": True,
                        "softening_correction": corr},
            "hydro": {"h_tolerance": 1e-13}, "eos": {"type": "isothermal", "cs": 1e-8},
            "viscosity": {"alpha": 0.0, "beta": 0.0, "switch": "none"}}})
        fc = ForceCalculator(cfg, 1.0, np.zeros(3))
        assert fc.soft_corr == corr

        def state(p, h=None):
            g = ParticleState.from_arrays(p, np.zeros((n, 3)), m, u=np.ones(n), h=h)
            g.alpha[:] = 0.0
            return g

        g0 = state(pos)
        fc.compute(g0, sinks)
        frac = np.mean(g0.h / 2.8 > floor)
        assert (frac == 1.0) if floor == 0.02 else (0.5 < frac < 0.9)
        assert fc.ndim == ndim

        def energy(p):
            g = state(p, g0.h.copy())
            fc.compute(g, sinks)
            return fc.potential_energy(g, sinks)

        d, e = 1e-6, []
        for k in rng.choice(n, 8, replace=False):
            for ax in range(ndim):
                pp, pm = pos.copy(), pos.copy()
                pp[k, ax] += d
                pm[k, ax] -= d
                fd = -(energy(pp) - energy(pm)) / (2 * d) / m[k]
                e.append(abs(fd - g0.acc[k, ax]) / np.linalg.norm(g0.acc[k]))
        err[corr] = max(e)
    assert err[True] < 2e-6
    assert err[False] > 1e-2
