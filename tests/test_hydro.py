"""Grad-h SPH forces: conservation, gradients, viscosity, switches, determinism."""
import hashlib
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from sphsim.physics.density import compute_density
from sphsim.physics.eos import compute_eos
from sphsim.physics.hydro import (alpha_derivative, alpha_update, courant_dt, hydro_forces,
                                  update_alpha)
from sphsim.physics.tree import build_tree

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def lattice(n1, ndim):
    x = (np.arange(n1) + 0.5) / n1
    g = np.meshgrid(*([x] * ndim), indexing="ij")
    pos = np.zeros((n1 ** ndim, 3))
    for k in range(ndim):
        pos[:, k] = g[k].ravel()
    return pos


def setup(pos, mass, ndim, box, nn, kid=0, u=None):
    tree = build_tree(pos, mass, ndim)
    h, rho, om, _ = compute_density(tree, pos, mass, np.zeros(len(mass)), ndim, kid, nn, box)
    u = np.ones(len(mass)) if u is None else u
    P, cs = compute_eos(rho, u, 2, gamma=5 / 3)
    return tree, h, rho, om, P, cs


def random_gas(n, ndim, box, seed):
    rng = np.random.default_rng(seed)
    pos = np.zeros((n, 3))
    pos[:, :ndim] = rng.uniform(0, 1, size=(n, ndim))
    vel = np.zeros((n, 3))
    vel[:, :ndim] = rng.normal(size=(n, ndim))
    mass = rng.uniform(0.5, 1.5, n) / n
    u = rng.uniform(0.5, 2.0, n)
    return pos, vel, mass, u


CASES = [(3, [0, 0, 0], 58), (3, [1, 1, 1], 58), (2, [1, 1, 0], 20)]


@pytest.mark.parametrize("ndim,box,nn", CASES)
@pytest.mark.parametrize("form", [0, 1])
def test_momentum_and_energy_conservation(ndim, box, nn, form):
    box = np.array(box, float)
    pos, vel, mass, u = random_gas(1500 if ndim == 3 else 800, ndim, box, 11 + form)
    tree, h, rho, om, P, cs = setup(pos, mass, ndim, box, nn, u=u)
    alpha = np.random.default_rng(2).uniform(0.1, 1.0, len(mass))
    acc, dudt, vsig, divv, curlv = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha,
                                                ndim, 0, box, visc_form=form, beta=2.0,
                                                balsara=True, conductivity=1.0, u=u)
    scale = np.sum(mass[:, None] * np.abs(acc))
    assert np.all(np.abs(np.sum(mass[:, None] * acc, axis=0)) < 1e-14 * scale)
    if ndim == 2:
        assert np.all(acc[:, 2] == 0.0)
    # total energy rate: sum m v.a + sum m du/dt = 0 (viscous heating + conduction included)
    pw = np.sum(mass[:, None] * vel * acc, axis=1)
    de = np.sum(pw) + np.sum(mass * dudt)
    assert abs(de) < 1e-12 * (np.sum(np.abs(pw)) + np.sum(np.abs(mass * dudt)))
    assert np.all(vsig >= cs) and np.all(np.isfinite(vsig))


def test_uniform_lattice_has_no_force():
    pos = lattice(12, 3)
    m = np.full(len(pos), 1.0 / len(pos))
    box = np.ones(3)
    tree, h, rho, om, P, cs = setup(pos, m, 3, box, 58)
    acc, dudt, *_ = hydro_forces(tree, pos, np.zeros_like(pos), m, h, rho, P, cs, om, 1.0, 3, 0, box)
    assert np.max(np.abs(acc)) < 1e-10 * (P[0] / (rho[0] * h[0]))
    assert np.max(np.abs(dudt)) == 0.0


@pytest.mark.parametrize("kid,nn", [(0, 58), (1, 100), (3, 100)])
def test_pressure_gradient_force(kid, nn):
    """Sinusoidal pressure on a periodic lattice: a = -grad P / rho (rho uniform)."""
    pos = lattice(16, 3)
    n = len(pos)
    m = np.full(n, 1.0 / n)
    box = np.ones(3)
    tree = build_tree(pos, m, 3)
    h, rho, om, _ = compute_density(tree, pos, m, np.zeros(n), 3, kid, nn, box)
    k = 2 * math.pi
    P = 1.0 + 0.01 * np.sin(k * pos[:, 0])
    cs = np.ones(n)
    acc, *_ = hydro_forces(tree, pos, np.zeros_like(pos), m, h, rho, P, cs, om, 0.0, 3, kid, box)
    exact = -0.01 * k * np.cos(k * pos[:, 0]) / rho
    # kernel smoothing at k H ~ 0.9 lowers the amplitude by a few per cent (second order in kH)
    slope = np.polyfit(exact, acc[:, 0], 1)[0]
    assert 0.94 < slope < 1.0
    assert np.max(np.abs(acc[:, 0] - slope * exact)) < 1e-3 * 0.01 * k
    assert np.max(np.abs(acc[:, 1:])) < 1e-10


def test_divergence_curl_and_balsara():
    pos = lattice(14, 3) - 0.5
    n = len(pos)
    m = np.full(n, 1.0 / n)
    box = np.zeros(3)
    tree, h, rho, om, P, cs = setup(pos, m, 3, box, 58)
    interior = np.all(np.abs(pos) < 0.2, axis=1)
    # compression v = -s x: div v = -3 s, curl 0, Balsara -> 1
    vel = -0.3 * pos
    acc, dudt, vsig, divv, curlv = hydro_forces(tree, pos, vel, m, h, rho, P, cs, om, 1.0, 3, 0, box)
    assert np.allclose(divv[interior], -0.9, rtol=2e-3)
    assert np.all(curlv[interior] < 1e-10)
    assert np.all(dudt[interior] > 0)                     # compression + viscous heating
    # shear flow v_x = s y: div v = 0, |curl v| = s
    vel = np.zeros_like(pos)
    vel[:, 0] = pos[:, 1]
    Pz = np.zeros(n)                                      # only viscous heating in du/dt
    acc_b, dudt_b, _, divv, curlv = hydro_forces(tree, pos, vel, m, h, rho, Pz, cs, om, 1.0, 3, 0,
                                                 box, balsara=True)
    acc_n, dudt_n, *_ = hydro_forces(tree, pos, vel, m, h, rho, Pz, cs, om, 1.0, 3, 0, box,
                                     balsara=False)
    assert np.all(np.abs(divv[interior]) < 1e-10)
    assert np.allclose(curlv[interior], 1.0, rtol=2e-3)
    # shear heating is suppressed by the Balsara switch (deep interior: all neighbours shear-only)
    deep = np.all(np.abs(pos) < 0.1, axis=1)
    assert np.all(dudt_n[deep] > 0)
    assert np.all(dudt_b[deep] < 1e-6 * dudt_n[deep])


def test_viscosity_heating_positive_and_off_when_alpha_zero():
    pos = lattice(10, 3) - 0.5
    n = len(pos)
    m = np.full(n, 1.0 / n)
    box = np.zeros(3)
    tree, h, rho, om, P, cs = setup(pos, m, 3, box, 58)
    vel = -pos
    Pz = np.zeros(n)
    for form in (0, 1):
        _, dudt, *_ = hydro_forces(tree, pos, vel, m, h, rho, Pz, cs, om, 1.0, 3, 0, box,
                                   visc_form=form, balsara=False)
        assert np.all(dudt >= 0) and np.sum(dudt) > 0
        acc, dudt, *_ = hydro_forces(tree, pos, vel, m, h, rho, Pz, cs, om, 0.0, 3, 0, box,
                                     visc_form=form)
        assert np.all(acc == 0.0) and np.all(dudt == 0.0)


def test_duplicates_give_finite_forces():
    pos = lattice(8, 3)
    pos = np.vstack([pos, pos[:50]])
    n = len(pos)
    m = np.full(n, 1.0 / n)
    box = np.ones(3)
    vel = np.random.default_rng(0).normal(size=(n, 3))
    tree, h, rho, om, P, cs = setup(pos, m, 3, box, 58)
    out = hydro_forces(tree, pos, vel, m, h, rho, P, cs, om, 1.0, 3, 0, box, conductivity=1.0,
                       u=np.ones(n))
    for a in out:
        assert np.all(np.isfinite(a))


def kdk_energy_error(ndim, n1, steps, courant=0.2):
    """Tiny KDK leapfrog (adiabatic, viscosity off) on a periodic box with a velocity field."""
    pos = lattice(n1, ndim)
    n = len(pos)
    box = np.array([1.0, 1.0, 1.0 if ndim == 3 else 0.0])
    m = np.full(n, 1.0 / n)
    vel = np.zeros((n, 3))
    k = 2 * math.pi
    vel[:, 0] = 0.1 * np.sin(k * pos[:, 0]) * np.cos(k * pos[:, 1])
    vel[:, 1] = -0.1 * np.cos(k * pos[:, 0]) * np.sin(k * pos[:, 1])
    vel[:, 0] += 0.05 * np.sin(k * pos[:, 1])
    u = np.full(n, 1.5)
    nn = 58 if ndim == 3 else 20
    h = np.zeros(n)

    def force(pos, vel, u, h):
        tree = build_tree(pos, m, ndim)
        h, rho, om, _ = compute_density(tree, pos, m, h, ndim, 0, nn, box)
        P, cs = compute_eos(rho, u, 2, gamma=5 / 3)
        acc, dudt, vsig, _, _ = hydro_forces(tree, pos, vel, m, h, rho, P, cs, om, 0.0, ndim, 0, box)
        return acc, dudt, vsig, h

    def energy(vel, u):
        return 0.5 * np.sum(m * np.sum(vel ** 2, axis=1)) + np.sum(m * u)

    acc, dudt, vsig, h = force(pos, vel, u, h)
    e0 = energy(vel, u)
    for _ in range(steps):
        dt = courant_dt(h, vsig, courant)
        vel = vel + 0.5 * dt * acc
        u = u + 0.5 * dt * dudt
        pos = (pos + dt * vel) % np.where(box > 0, box, np.inf)
        upred = u + 0.5 * dt * dudt
        vpred = vel + 0.5 * dt * acc
        acc, dudt, vsig, h = force(pos, vpred, upred, h)
        vel = vel + 0.5 * dt * acc
        u = u + 0.5 * dt * dudt
    return abs(energy(vel, u) - e0) / e0, np.max(np.abs(np.sum(m[:, None] * vel, axis=0)))


@pytest.mark.parametrize("ndim,n1", [(2, 30), (3, 10)])
def test_adiabatic_inviscid_run_conserves_energy(ndim, n1):
    err, p = kdk_energy_error(ndim, n1, steps=60)
    assert err < 1e-3
    assert p < 1e-13


def test_alpha_switch_and_courant():
    a = np.array([0.1, 0.5, 1.0, 0.1])
    divv = np.array([0.0, 0.0, 0.0, -50.0])
    h = np.ones(4)
    cs = np.ones(4)
    d = alpha_derivative(a, divv, h, cs, 0.1, 1.0)
    assert d[0] == 0.0 and d[1] < 0 and d[3] > 0
    assert d[1] == pytest.approx(-(0.5 - 0.1) * 2 * 0.1)       # tau = H / (2 * 0.1 * cs)
    a2 = alpha_update(a, divv, h, cs, 1e3, 0.1, 1.0)
    assert np.all((a2 >= 0.1) & (a2 <= 1.0))
    assert a2[1] == pytest.approx(0.1, abs=1e-2) and a2[3] > 0.9
    assert update_alpha is alpha_update
    assert courant_dt(np.array([1.0, 2.0]), np.array([2.0, 1.0]), 0.3) == pytest.approx(0.3 * 0.5 / 2)
    assert courant_dt(np.ones(2), np.zeros(2), 0.3) == np.inf


SCRIPT = r"""
import hashlib, numpy as np
from sphsim.physics.tree import build_tree
from sphsim.physics.density import compute_density
from sphsim.physics.hydro import hydro_forces
rng = np.random.default_rng(5); n = 3000
pos = rng.uniform(0, 1, (n, 3)); vel = rng.normal(size=(n, 3)); m = np.full(n, 1.0 / n)
box = np.ones(3); t = build_tree(pos, m, 3)
h, rho, om, nn = compute_density(t, pos, m, np.zeros(n), 3, 0, 58, box)
P = rho.copy(); cs = np.ones(n)
out = hydro_forces(t, pos, vel, m, h, rho, P, cs, om, 1.0, 3, 0, box, conductivity=0.5, u=np.ones(n))
hs = hashlib.sha256()
for a in (h, rho, om) + tuple(out): hs.update(np.ascontiguousarray(a).tobytes())
print(hs.hexdigest())
"""


def test_bitwise_independent_of_thread_count():
    outs = []
    for nt in ("1", "2"):
        env = dict(os.environ, NUMBA_NUM_THREADS=nt)
        r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                           env=env, cwd=ROOT, timeout=600)
        assert r.returncode == 0, r.stderr
        outs.append(r.stdout.strip().splitlines()[-1])
    assert outs[0] == outs[1]


@pytest.mark.parametrize("ndim,box,nn", [(3, [1, 1, 1], 58), (2, [0, 0, 0], 20)])
@pytest.mark.parametrize("balsara", [True, False])
def test_active_mask_bitwise_identical(ndim, box, nn, balsara):
    """Individual time steps: active particles' forces equal the all-active call bit for bit;
    every inactive entry is 0."""
    box = np.array(box, float)
    pos, vel, mass, u = random_gas(1200 if ndim == 3 else 700, ndim, box, 5)
    tree, h, rho, om, P, cs = setup(pos, mass, ndim, box, nn, u=u)
    alpha = np.random.default_rng(3).uniform(0.1, 1.0, len(mass))
    kw = dict(visc_form=0, beta=2.0, balsara=balsara, conductivity=1.0, u=u)
    full = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha, ndim, 0, box, **kw)
    act = np.random.default_rng(4).uniform(size=len(mass)) < 0.2
    part = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha, ndim, 0, box,
                        active=act, **kw)
    for f, p in zip(full, part):
        assert np.array_equal(f[act], p[act])
        assert np.all(p[~act] == 0.0)
    assert np.any(full[0][act] != 0.0)
    none = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha, ndim, 0, box,
                        active=np.zeros(len(mass), bool), **kw)
    assert all(np.all(a == 0.0) for a in none)
    with pytest.raises(ValueError, match="active"):
        hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha, ndim, 0, box,
                     active=np.flatnonzero(act), **kw)


@pytest.mark.parametrize("ndim,box,nn,kid", [(3, [1, 1, 1], 58, 0), (3, [0, 0, 0], 58, 1), (2, [1, 1, 0], 20, 0)])
def test_packed_pair_loop_equals_the_generic_one(ndim, box, nn, kid):
    """The default scheme (signal-velocity viscosity, no conductivity) runs a packed,
    vectorised copy of the pair loop whose sums are added in fixed lanes: it must give the
    generic loop's numbers to round-off, vsig bit for bit (kernels, periodic and open
    boxes, 2D), and the same bits for 1 and 16 chunks."""
    from sphsim.physics import hydro as H
    from sphsim.physics.kernels import kernel_norm
    from sphsim.physics.tree import neighbours_symmetric
    box = np.array(box, float)
    pos, vel, mass, u = random_gas(1000 if ndim == 3 else 700, ndim, box, 6)
    tree, h, rho, om, P, cs = setup(pos, mass, ndim, box, nn, u=u)
    n = len(mass)
    alpha = np.random.default_rng(3).uniform(0.1, 1.0, n)
    fbal = np.random.default_rng(5).uniform(0.0, 1.0, n)
    offs, nbr = neighbours_symmetric(tree, pos, h, box)
    invh = 1.0 / h
    fac = kernel_norm(ndim, kid) * invh ** (ndim + 1)
    A, B = P / (om * rho * rho), 1.0 / (om * rho)
    targets = np.arange(n, dtype=np.int64)
    out = []
    for packed in (False, True):
        acc, dudt, vsig = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
        if packed:
            pk = H._pack(pos, vel, invh, fac, cs, A, B, mass, alpha, fbal)
            H._forces_packed(targets, pk, offs, nbr, np.zeros(n + 1, dtype=np.int64),
                             np.zeros(0, dtype=np.int64), ndim, kid, box, 2.0, acc, dudt, vsig, 16, np.zeros(0), False)
            a1, d1, v1 = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
            H._forces_packed(targets, pk, offs, nbr, np.zeros(n + 1, dtype=np.int64),
                             np.zeros(0, dtype=np.int64), ndim, kid, box, 2.0, a1, d1, v1, 1, np.zeros(0), False)
            assert np.array_equal(a1, acc) and np.array_equal(d1, dudt) and np.array_equal(v1, vsig)
        else:
            H._forces(targets, pos, vel, mass, h, invh, fac, rho, P, cs, om, A, B, alpha, fbal, u,
                      offs, nbr, ndim, kid, box, 0, 2.0, 0.0, acc, dudt, vsig)
        out.append((acc, dudt, vsig))
    (a0, d0, v0), (a1, d1, v1) = out
    assert np.array_equal(v0, v1)
    for x, y in ((a0, a1), (d0, d1)):   # each sum's round-off: relative to its terms' size
        scale = np.abs(x).max()
        assert np.abs(x - y).max() <= 1e-12 * scale and not np.array_equal(x, np.zeros_like(x))
    assert np.any(out[0][0] != 0.0) and np.any(out[0][1] != 0.0)
    dc = []
    for packed in (False, True):
        d, c, f = np.zeros(n), np.zeros(n), np.ones(n)
        if packed:
            H._divcurl_packed(targets, pk, rho, om, cs, offs, nbr, ndim, kid, box, d, c, f, h,
                              np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=np.int64), 16)
        else:
            H._divcurl(targets, pos, vel, mass, invh, fac, rho, om, cs, offs, nbr, ndim, kid, box, d, c, f)
        dc.append((d, c, f))
    for a, b in zip(*dc):
        assert np.abs(a - b).max() <= 1e-12 * np.abs(a).max()
    assert np.any(dc[0][1] != 0.0)


@pytest.mark.parametrize("nn,lo,hi", [(120, 0.96, 1.03), (50, 0.0, 0.8)])
def test_pressure_gradient_on_stretched_lattice(nn, lo, hi):
    """A cubic lattice stretched 2.08x along x (the Sod rarefaction's expansion from rho 1 to
    0.48) with a long-wavelength pressure wave P = 1 + 0.01 sin(k x): a_x = -dP/dx / rho.
    With 120 neighbours (cubic spline) the kernel spans 1.9 x-spacings and the SPH gradient is
    within 3%; with 50 (1.4 spacings) it is ~45% low -- the cause of the wrong Sod star state
    with 50 neighbours (configs/sod.yaml uses 120)."""
    nx, ny = 48, 12
    ax_, a_ = 2.08, 1.0
    g = np.meshgrid((np.arange(nx) + 0.5) * ax_, (np.arange(ny) + 0.5) * a_,
                    (np.arange(ny) + 0.5) * a_, indexing="ij")
    pos = np.stack([c.ravel() for c in g], axis=1)
    box = np.array([nx * ax_, ny * a_, ny * a_])
    m = np.full(pos.shape[0], ax_ * a_ * a_)   # rho = 1
    tree = build_tree(pos, m, 3)
    h, rho, om, _ = compute_density(tree, pos, m, np.zeros(len(m)), 3, 0, nn, box)
    k = 2 * np.pi / box[0]
    P = 1.0 + 0.01 * np.sin(k * pos[:, 0])
    cs = np.ones(len(m))
    acc, *_ = hydro_forces(tree, pos, np.zeros_like(pos), m, h, rho, P, cs, om, 0.0, 3, 0, box)
    exact = -0.01 * k * np.cos(k * pos[:, 0]) / rho
    ratio = np.sum(acc[:, 0] * exact) / np.sum(exact * exact)
    assert lo < ratio < hi, ratio
    assert np.max(np.abs(acc[:, 1:])) < 1e-3 * np.max(np.abs(exact))


@pytest.mark.parametrize("ndim,box,nn,stretch", [c + (False,) for c in CASES] + [(3, [0, 0, 0], 58, True)])
def test_gather_rows_with_one_sided_extras_equal_the_symmetric_rows(ndim, box, nn, stretch):
    """hydro_forces(gather_rows=...) (the global step's path): div v / curl v over the
    density solver's gather rows, flagging one-sided pairs, and forces over each gather row
    plus its extra row must give the pairs of the symmetric rows: the same vsig (a max)
    and forces / du/dt equal to round-off; a lost or doubled pair would differ by far more.
    The last case has a strongly varying h (many one-sided pairs)."""
    from sphsim.physics.density import compute_density as cd
    from sphsim.physics.tree import extra_rows, neighbours_gather, neighbours_symmetric
    box = np.array(box, float)
    pos, vel, mass, u = random_gas(1500 if ndim == 3 else 800, ndim, box, 21)
    if stretch:
        pos[:, :3] = np.random.default_rng(4).normal(size=(len(mass), 3)) * np.linspace(0.2, 2, len(mass))[:, None]
    tree, h, rho, om, P, cs = setup(pos, mass, ndim, box, nn, u=u)
    alpha = np.random.default_rng(2).uniform(0.1, 1.0, len(mass))
    lists = []   # a second solve from the converged h: one gather round serves everyone
    h, rho, om, _ = cd(tree, pos, mass, h, ndim, 0, nn, box, lists_out=lists)
    P, cs = compute_eos(rho, u, 2, gamma=5 / 3)
    assert lists
    gofs, gidx = lists[0]
    go2, gi2 = neighbours_gather(tree, pos, pos, h, box)
    assert np.array_equal(gofs, go2) and np.array_equal(gidx, gi2)
    sym = neighbours_symmetric(tree, pos, h, box)
    ref = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha, ndim, 0, box, neighbours=sym)
    new = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, alpha, ndim, 0, box,
                       gather_rows=(gofs, gidx))
    scale = np.abs(ref[0]).max()
    assert np.allclose(new[0], ref[0], rtol=0, atol=1e-12 * scale)
    assert np.allclose(new[1], ref[1], rtol=0, atol=1e-12 * np.abs(ref[1]).max())
    assert np.array_equal(new[2], ref[2])
    assert np.allclose(new[3], ref[3], rtol=1e-12, atol=1e-12 * np.abs(ref[3]).max())
    # the row sets: gather row + extra row = symmetric row, for every particle
    from sphsim.physics import hydro as Hm
    n = len(mass)
    flags = np.empty(gidx.shape[0], dtype=np.uint8)
    nflag = np.zeros(n, dtype=np.int64)
    pk = Hm._pack(pos, vel, 1 / h, np.ones(n), cs, np.ones(n), np.ones(n), mass, alpha, np.ones(n))
    Hm._divcurl_packed(np.arange(n, dtype=np.int64), pk, rho, om, cs, gofs, gidx, ndim, 0, box,
                       np.zeros(n), np.zeros(n), np.ones(n), h, flags, nflag, 16)
    eo, ei = extra_rows(gofs, gidx, flags, nflag)
    assert ei.shape[0] > 0
    for i in range(n):
        row = np.sort(np.concatenate([gidx[gofs[i]:gofs[i + 1]], ei[eo[i]:eo[i + 1]]]))
        assert np.array_equal(row, sym[1][sym[0][i]:sym[0][i + 1]])


@pytest.mark.parametrize("ndim,box,nn,frac", [(3, [0, 0, 0], 58, 0.3), (3, [1, 1, 1], 58, 0.6),
                                              (2, [1, 1, 0], 20, 0.4), (3, [0, 0, 0], 58, 1.0)])
def test_active_rows_from_the_density_solve_equal_the_symmetric_rows(ndim, box, nn, frac):
    """Individual steps: the active particles' symmetric rows built from the density solve
    (its gather rows, its one-sided inactive neighbours, and the transposed gather rows;
    no second tree walk) hold exactly the rows of ``neighbours_symmetric_subset``, with no
    pair twice, and give the same forces to round-off (vsig, a max, bitwise).  h varies by
    +-10% around the converged values (a step's change) and the first third of the
    particles is clustered, so many pairs are one-sided; frac = 1.0: one inactive
    particle."""
    from sphsim.physics.density import compute_density as cd
    from sphsim.physics.tree import neighbours_symmetric_subset, symmetric_active_rows
    box = np.array(box, float)
    rng = np.random.default_rng(8)
    pos, vel, mass, u = random_gas(2000 if ndim == 3 else 900, ndim, box, 22)
    n = len(mass)
    pos[: n // 3, :ndim] *= 0.3
    tree, h, rho, om, P, cs = setup(pos, mass, ndim, box, nn, u=u)
    h = h * (1.0 + 0.2 * (rng.uniform(size=n) - 0.5))
    act = rng.uniform(size=n) < frac
    act[0] = False
    tree = build_tree(pos, mass, ndim, hsml=h)
    lists, extra = [], []
    h2, rho2, om2, _ = cd(tree, pos, mass, h, ndim, 0, nn, box, active=act, rho=rho, omega=om,
                          lists_out=lists, extra_out=extra)
    assert lists and extra
    ai = np.flatnonzero(act)
    eo, en = symmetric_active_rows(lists[0], extra[0], ai, pos, h2, box)
    go, gi = lists[0]
    rows, ro, ri = neighbours_symmetric_subset(tree, h2, ai, box)
    ref_rows = {int(r): ri[ro[a]:ro[a + 1]] for a, r in enumerate(rows)}
    n_extra = 0
    for a, i in enumerate(ai):
        row = np.concatenate([gi[go[a]:go[a + 1]], en[eo[a]:eo[a + 1]]])
        assert np.array_equal(np.sort(row), ref_rows[int(i)])   # same set, none twice
        n_extra += eo[a + 1] - eo[a]
    assert n_extra > 0.05 * gi.shape[0]
    P2, cs2 = compute_eos(rho2, u, 2, gamma=5 / 3)
    alpha = rng.uniform(0.1, 1.0, n)
    prev = (rng.normal(size=n), np.abs(rng.normal(size=n)))
    kw = dict(visc_form=0, beta=2.0, balsara=True, active=act, balsara_prev=prev)
    ref = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, ndim, 0, box, **kw)
    new = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, ndim, 0, box,
                       active_rows=(go, gi, eo, en), **kw)
    scale = np.abs(ref[0]).max()
    assert np.allclose(new[0], ref[0], rtol=0, atol=1e-12 * scale)
    assert np.allclose(new[1], ref[1], rtol=0, atol=1e-12 * np.abs(ref[1]).max())
    assert np.array_equal(new[2], ref[2])
    assert np.allclose(new[3], ref[3], rtol=1e-12, atol=1e-12 * np.abs(ref[3]).max())
    # only the rows the pairs read packed (the engine's small subsets): bitwise the same
    read = np.zeros(n, dtype=bool)
    read[ai] = True
    read[gi] = True
    read[extra[0][1]] = True
    sub = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, ndim, 0, box,
                       active_rows=(go, gi, eo, en), rows_read=np.flatnonzero(read), **kw)
    for a, b in zip(sub, new):
        assert np.array_equal(a, b)
    # the generic loops (alpha/beta viscosity) take the rows merged
    kw["visc_form"] = 1
    ref = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, ndim, 0, box, **kw)
    new = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, ndim, 0, box,
                       active_rows=(go, gi, eo, en), **kw)
    assert np.allclose(new[0], ref[0], rtol=0, atol=1e-12 * np.abs(ref[0]).max())


def test_packing_only_the_rows_read_leaves_a_compact_subset_bitwise_the_same():
    """Individual steps, a few active particles together: hydro packs the inputs of only the
    particles their pairs read (``rows_read``); the unread rows stay unset and no output
    changes."""
    from sphsim.physics.density import compute_density as cd
    from sphsim.physics.tree import symmetric_active_rows
    box = np.zeros(3)
    rng = np.random.default_rng(4)
    pos, vel, mass, u = random_gas(2000, 3, box, 22)
    n = len(mass)
    tree, h, rho, om, P, cs = setup(pos, mass, 3, box, 40, u=u)
    act = np.zeros(n, dtype=bool)
    act[np.argsort(np.sum((pos - pos[0]) ** 2, axis=1))[:25]] = True
    tree = build_tree(pos, mass, 3, hsml=h)
    lists, extra = [], []
    h2, rho2, om2, _ = cd(tree, pos, mass, h, 3, 0, 40, box, active=act, rho=rho, omega=om,
                          lists_out=lists, extra_out=extra)
    ai = np.flatnonzero(act)
    eo, en = symmetric_active_rows(lists[0], extra[0], ai, pos, h2, box)
    go, gi = lists[0]
    P2, cs2 = compute_eos(rho2, u, 2, gamma=5 / 3)
    alpha = rng.uniform(0.1, 1.0, n)
    prev = (rng.normal(size=n), np.abs(rng.normal(size=n)))
    kw = dict(visc_form=0, beta=2.0, balsara=True, active=act, balsara_prev=prev,
              active_rows=(go, gi, eo, en))
    full = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, 3, 0, box, **kw)
    read = np.zeros(n, dtype=bool)
    read[ai] = True
    read[gi] = True
    read[extra[0][1]] = True
    assert read.sum() < n // 4   # most rows are not read
    sub = hydro_forces(tree, pos, vel, mass, h2, rho2, P2, cs2, om2, alpha, 3, 0, box,
                       rows_read=np.flatnonzero(read), **kw)
    for a, b in zip(sub, full):
        assert np.array_equal(a, b)
    assert np.abs(full[0][ai]).max() > 0


# ----------------------------------------------------------------- known-answer identities
@pytest.mark.parametrize("form", [0, 1])
def test_inviscid_dudt_equals_minus_p_over_rho_div_v(form):
    """Without viscosity (alpha = 0) and conductivity the grad-h energy equation is
    du_i/dt = P_i / (Omega_i rho_i^2) sum_j m_j F_ij(H_i) w_ij, and the module's div v
    estimate is div v_i = -1 / (Omega_i rho_i) sum_j m_j w_ij F_ij(H_i): so exactly
    du_i/dt = -(P_i / rho_i) (div v)_i per particle, to round-off.  The particles are
    perturbed (Omega != 1 by several per cent), so a missing 1/Omega shows; form 0 runs the
    packed pair loop, form 1 the generic one."""
    box = np.ones(3)
    rng = np.random.default_rng(31)
    pos = lattice(8, 3) + rng.uniform(-0.04, 0.04, (512, 3))
    n = len(pos)
    vel = rng.normal(size=(n, 3))
    mass = rng.uniform(0.5, 1.5, n) / n
    u = rng.uniform(0.5, 2.0, n)
    tree, h, rho, om, P, cs = setup(pos, mass, 3, box, 58, u=u)
    assert np.abs(om - 1.0).max() > 0.02
    _, dudt, _, divv, _ = hydro_forces(tree, pos, vel, mass, h, rho, P, cs, om, 0.0, 3, 0, box,
                                       visc_form=form, conductivity=0.0)
    expect = -(P / rho) * divv
    scale = (P / rho) * np.abs(divv).max()
    assert np.abs(divv).min() > 0 and np.abs(dudt).max() > 0
    np.testing.assert_allclose(dudt, expect, rtol=1e-10, atol=1e-12 * scale.max())


def _cubic_dw(r, H):
    """dW/dr of the cubic spline (kernels module docstring: w = 1 - 6q^2 + 6q^3, 2(1-q)^3,
    C = 8/pi in 3D), written out in numpy."""
    q = r / H
    d = np.where(q < 0.5, -12.0 * q + 18.0 * q * q, -6.0 * (1.0 - q) ** 2)
    return np.where(q < 1.0, 8.0 / np.pi * d / H ** 4, 0.0)


def _reference_viscosity(pos, vel, mass, H, rho, cs, om, alpha, beta, form):
    """The module docstring's equations with P = 0 (viscosity only), Balsara switch on,
    evaluated over all pairs in numpy: (acc, dudt, vsig, divv, curlv)."""
    n = len(mass)
    x = pos[:, None, :] - pos[None, :, :]
    v = vel[:, None, :] - vel[None, :, :]
    r = np.sqrt(np.sum(x * x, axis=2))
    off = ~np.eye(n, dtype=bool)
    rs = np.where(off, r, 1.0)
    e = x / rs[:, :, None]
    w = np.where(off, np.sum(v * e, axis=2), 0.0)
    Fi = np.where(off, _cubic_dw(r, H[:, None]), 0.0)          # F_ij(H_i)
    Fj = np.where(off, _cubic_dw(r, H[None, :]), 0.0)          # F_ij(H_j)
    pair = (Fi != 0) | (Fj != 0)
    m = mass[None, :]
    divv = -np.sum(m * w * Fi, axis=1) / (om * rho)
    curl = np.cross(v, e) * (m * Fi)[:, :, None]
    curlv = np.linalg.norm(np.sum(curl, axis=1), axis=1) / (om * rho)
    fb = np.abs(divv) / (np.abs(divv) + curlv + 1e-4 * cs / (0.5 * H))
    cbar = 0.5 * (cs[:, None] + cs[None, :])
    app = w < 0
    abar = 0.5 * (alpha[:, None] + alpha[None, :])
    fbar = 0.5 * (fb[:, None] + fb[None, :])
    if form == 0:
        vs = cbar - beta * w
        qi = np.where(app, -0.5 * rho[:, None] * abar * fbar * vs * w, 0.0)   # q_i^ij
        qj = np.where(app, -0.5 * rho[None, :] * abar * fbar * vs * w, 0.0)   # q_j^ij
        ti = qi / (om[:, None] * rho[:, None] ** 2)
        tj = qj / (om[None, :] * rho[None, :] ** 2)
        g = -m * (ti * Fi + tj * Fj)
        dudt = np.sum(m * ti * Fi * w, axis=1)
    else:
        hb = 0.25 * (H[:, None] + H[None, :])
        mu = hb * w * r / (r * r + 0.01 * hb * hb)
        rhob = 0.5 * (rho[:, None] + rho[None, :])
        Pi = np.where(app, fbar * abar * (-cbar * mu + beta * mu * mu) / rhob, 0.0)
        gb = 0.5 * (Fi + Fj)
        g = -m * Pi * gb
        dudt = 0.5 * np.sum(m * Pi * w * gb, axis=1)
    acc = np.sum(g[:, :, None] * e, axis=1)
    vsig = np.maximum(cs, np.max(np.where(pair, cbar + beta * np.maximum(-w, 0.0), 0.0), axis=1))
    return acc, dudt, vsig, divv, curlv


@pytest.mark.parametrize("form", [0, 1])
def test_viscosity_equals_the_documented_equations(form):
    """P = 0, approaching (converging, noisy) flow: hydro_forces' viscous accelerations,
    heating, div v, |curl v| and vsig equal a plain numpy evaluation of the module
    docstring's equations (signal-velocity form 0: q_i = -1/2 rho_i abar fbar v_sig w with
    v_sig = cbar - beta w; classic form 1: Pi = fbar abar (-cbar mu + beta mu^2) / rhobar) to
    round-off, on 48 particles with arbitrary H, rho, Omega, c_s and alpha."""
    rng = np.random.default_rng(17)
    n = 48
    pos = rng.uniform(-0.5, 0.5, (n, 3))
    vel = -1.5 * pos + 0.3 * rng.normal(size=(n, 3))
    mass = rng.uniform(0.5, 1.5, n) / n
    H = rng.uniform(0.35, 0.6, n)
    rho = rng.uniform(0.5, 2.0, n)
    om = rng.uniform(0.8, 1.2, n)
    cs = rng.uniform(0.5, 1.5, n)
    alpha = rng.uniform(0.1, 1.0, n)
    beta = 2.0
    r = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    offs, nbr = [0], []
    for i in range(n):
        row = np.flatnonzero(r[i] < np.maximum(H[i], H))
        nbr.extend(row)
        offs.append(len(nbr))
    nb = (np.array(offs, dtype=np.int64), np.array(nbr, dtype=np.int64))
    out = hydro_forces(None, pos, vel, mass, H, rho, np.zeros(n), cs, om, alpha, 3, 0, np.zeros(3),
                       visc_form=form, beta=beta, balsara=True, neighbours=nb)
    ref = _reference_viscosity(pos, vel, mass, H, rho, cs, om, alpha, beta, form)
    assert np.abs(ref[0]).max() > 0 and np.abs(ref[1]).max() > 0
    assert np.any(ref[2] > cs + 0.1)                     # the beta |w| term matters
    for name, a, b in zip(("acc", "dudt", "vsig", "divv", "curlv"), out, ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(b).max(), err_msg=name)


@pytest.mark.parametrize("form", [0, 1])
def test_head_on_pair_signal_velocity(form):
    """Two particles approaching head-on with w_ij = -1, c = 1, beta = 2: both return
    vsig = (c_i + c_j)/2 + beta max(-w_ij, 0) = 3 (module docstring)."""
    pos = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    vel = np.array([[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    one = np.ones(2)
    nb = (np.array([0, 2, 4], dtype=np.int64), np.array([0, 1, 0, 1], dtype=np.int64))
    _, _, vsig, _, _ = hydro_forces(None, pos, vel, one, one, one, one, one, one, 1.0, 3, 0,
                                    np.zeros(3), visc_form=form, beta=2.0, neighbours=nb)
    assert vsig.tolist() == [3.0, 3.0]


@pytest.mark.parametrize("form", [0, 1])
def test_unequal_periodic_box_minimum_image(form):
    """A cubic lattice filling a periodic box with unequal sides (1, 0.5, 0.75): uniform P
    gives zero acceleration (to round-off); and with a random velocity and pressure field
    the forces are invariant under shifting every particle by L_z / 2 along z (a periodic
    box has no origin), which fails if any axis uses another axis' period."""
    a = 1.0 / 12
    L = np.array([1.0, 0.5, 0.75])
    nx, ny, nz = (np.rint(L / a)).astype(int)
    g = np.meshgrid((np.arange(nx) + 0.5) * a, (np.arange(ny) + 0.5) * a,
                    (np.arange(nz) + 0.5) * a, indexing="ij")
    pos = np.stack([c.ravel() for c in g], axis=1)
    n = len(pos)
    m = np.full(n, np.prod(L) / n)
    tree, h, rho, om, P, cs = setup(pos, m, 3, L, 58)
    acc, dudt, *_ = hydro_forces(tree, pos, np.zeros_like(pos), m, h, rho, P, cs, om, 1.0, 3, 0, L,
                                 visc_form=form)
    assert np.max(np.abs(acc)) < 1e-10 * (P[0] / (rho[0] * h[0]))
    rng = np.random.default_rng(9)
    vel = rng.normal(size=(n, 3))
    Pr = P * rng.uniform(0.5, 1.5, n)
    res = []
    for shift in (0.0, 0.5 * L[2]):
        p = pos.copy()
        p[:, 2] = (p[:, 2] + shift) % L[2]
        t = build_tree(p, m, 3, hsml=h)
        res.append(hydro_forces(t, p, vel, m, h, rho, Pr, cs, om, 1.0, 3, 0, L, visc_form=form))
    for k in range(4):
        x, y = res[0][k], res[1][k]
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * np.abs(x).max())


def test_alpha_decays_by_e_in_one_decay_time():
    """With div v = 0, d alpha/dt = -(alpha - alpha_min) / tau, tau = H / (2 sigma c_s):
    1000 implicit steps of tau / 1000 take alpha - alpha_min down by (1 + 1e-3)^-1000
    (exactly, the backward-Euler factor) = 1/e to 5e-4."""
    H = np.array([0.2, 1.0, 3.0])
    cs = np.array([1.0, 0.5, 2.0])
    sigma, amin, a0 = 0.1, 0.1, 1.0
    tau = H / (2.0 * sigma * cs)
    alpha = np.full(3, a0)
    for _ in range(1000):
        alpha = alpha_update(alpha, np.zeros(3), H, cs, tau / 1000, alpha_min=amin, alpha_max=1.0,
                             sigma=sigma)
    np.testing.assert_allclose(alpha - amin, (a0 - amin) * (1 + 1e-3) ** -1000, rtol=1e-10)
    np.testing.assert_allclose(alpha, amin + (a0 - amin) / math.e, rtol=1e-3)
