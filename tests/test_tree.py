"""Tree build and neighbour queries against brute force."""
import numpy as np
import pytest

from sphsim.physics.tree import build_tree, neighbours_gather, neighbours_symmetric, tree_set_hmax


def _brute_gather(pos, q, r, box):
    out = []
    for i in range(q.shape[0]):
        d = pos - q[i]
        for a in range(3):
            if box[a] > 0:
                d[:, a] -= box[a] * np.floor(d[:, a] / box[a] + 0.5)
        out.append(np.flatnonzero(np.einsum("ij,ij->i", d, d) < r[i] ** 2))
    return out


def _cloud(n, ndim, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n, 3))
    if ndim == 2:
        pos[:, 2] = 0.0
    return pos


@pytest.mark.parametrize("ndim", [2, 3])
def test_tree_structure_and_moments(ndim):
    n = 5000
    pos = _cloud(n, ndim)
    rng = np.random.default_rng(3)
    m = rng.uniform(0.5, 1.5, n)
    t = build_tree(pos, m, ndim, leaf_size=8)
    assert np.array_equal(np.sort(t.order), np.arange(n))
    assert np.array_equal(t.spos, pos[t.order])
    assert np.all(t.count[t.leaf] <= 8)
    # leaves tile the sorted range exactly once, in order
    ls = t.leaves
    assert t.start[ls[0]] == 0 and np.all(t.start[ls[1:]] == t.start[ls[:-1]] + t.count[ls[:-1]])
    assert t.count[ls].sum() == n
    # every node's moments equal the direct sums over its particle range
    for nd in np.random.default_rng(1).integers(0, t.n_nodes, 50).tolist() + [0]:
        s, c = t.start[nd], t.count[nd]
        p, mm = t.spos[s:s + c], t.smass[s:s + c]
        com = (mm[:, None] * p).sum(0) / mm.sum()
        assert np.isclose(t.mass[nd], mm.sum())
        assert np.allclose(t.com[nd], com, atol=1e-12)
        d = p - com
        r2 = (d * d).sum(1)
        qxx = (mm * (3 * d[:, 0] ** 2 - r2)).sum()
        qxy = (mm * 3 * d[:, 0] * d[:, 1]).sum()
        assert np.isclose(t.quad[nd, 0], qxx, atol=1e-9 * abs(mm.sum()))
        assert np.isclose(t.quad[nd, 3], qxy, atol=1e-9 * abs(mm.sum()))
        assert np.all(t.bmin[nd] == p.min(0)) and np.all(t.bmax[nd] == p.max(0))
    if ndim == 2:
        assert np.all(t.quad[:, 4] == 0) and np.all(t.quad[:, 5] == 0)
    # the level order the moments were combined in: nodes by depth, stable
    lev = np.argsort(t.depth, kind="stable")
    assert np.array_equal(t.level_nodes, lev)
    assert np.array_equal(t.level_offsets, np.searchsorted(t.depth[lev], np.arange(t.depth.max() + 2)))


@pytest.mark.parametrize("ndim", [2, 3])
@pytest.mark.parametrize("periodic", [False, True])
def test_gather_matches_brute_force(ndim, periodic):
    rng = np.random.default_rng(5)
    n = 3000
    pos = rng.uniform(0, 1, (n, 3))
    if ndim == 2:
        pos[:, 2] = 0
    box = np.array([1.0, 1.0, 1.0 if ndim == 3 else 0.0]) if periodic else np.zeros(3)
    t = build_tree(pos, np.ones(n), ndim)
    q = rng.uniform(-0.1, 1.1, (200, 3))
    if ndim == 2:
        q[:, 2] = 0
    r = rng.uniform(0.0, 0.25, 200)
    off, idx = neighbours_gather(t, pos, q, r, box)
    assert off.dtype == np.int64 and idx.dtype == np.int64 and off.shape == (201,)
    ref = _brute_gather(pos, q, r, box)
    for i in range(200):
        assert np.array_equal(idx[off[i]:off[i + 1]], ref[i])


@pytest.mark.parametrize("ndim", [2, 3])
def test_symmetric_matches_brute_force(ndim):
    rng = np.random.default_rng(7)
    n = 2000
    pos = _cloud(n, ndim, 7)
    h = rng.uniform(0.05, 0.4, n) * (1 + 3 * (rng.uniform(size=n) < 0.02))
    t = build_tree(pos, np.ones(n), ndim)
    off, idx = neighbours_symmetric(t, pos, h, np.zeros(3))
    for i in range(n):
        d = np.linalg.norm(pos - pos[i], axis=1)
        ref = np.flatnonzero(d < np.maximum(h, h[i]))
        assert np.array_equal(idx[off[i]:off[i + 1]], ref)
    # periodic symmetric in a unit box
    pos = rng.uniform(0, 1, (n, 3))
    if ndim == 2:
        pos[:, 2] = 0
    box = np.array([1.0, 1.0, 1.0 if ndim == 3 else 0.0])
    t = build_tree(pos, np.ones(n), ndim)
    off, idx = neighbours_symmetric(t, pos, h, box)
    for i in range(0, n, 7):
        d = pos - pos[i]
        d -= box * np.floor(d / np.where(box > 0, box, 1) + 0.5) * (box > 0)
        ref = np.flatnonzero(np.linalg.norm(d, axis=1) < np.maximum(h, h[i]))
        assert np.array_equal(idx[off[i]:off[i + 1]], ref)


def test_tree_set_hmax():
    pos = _cloud(1000, 3)
    t = build_tree(pos, np.ones(1000), 3, hsml=np.full(1000, 0.1))
    assert np.allclose(t.hmax, 0.1)
    h = np.linspace(0.01, 1.0, 1000)
    tree_set_hmax(t, h)
    assert t.hmax[0] == 1.0
    for nd in range(t.n_nodes):
        s, c = t.start[nd], t.count[nd]
        assert t.hmax[nd] == h[t.order[s:s + c]].max()


@pytest.mark.parametrize("ndim", [2, 3])
def test_refit_at_the_same_positions_equals_a_fresh_build(ndim):
    """Refitting a tree to the positions it was built on gives every array bitwise the same
    (the refit runs the build's own per-node operations, serially, children first)."""
    from sphsim.physics.tree import refit_tree
    pos = _cloud(4000, ndim, 21)
    rng = np.random.default_rng(22)
    m, h = rng.uniform(0.5, 1.5, 4000), rng.uniform(0.05, 0.3, 4000)
    t = build_tree(pos, m, ndim, hsml=h)
    r, grow = refit_tree(t, pos, m, hsml=h)
    assert grow == 1.0
    for f in t._fields:
        a, b = getattr(t, f), getattr(r, f)
        assert (np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b), f


@pytest.mark.parametrize("ndim", [2, 3])
def test_refit_after_a_drift_has_exact_moments_queries_and_bounded_gravity_errors(ndim):
    """After the particles moved (by ~ their spacing, some much further) a refit tree has
    each node's exact box, mass, centre of mass, quadrupole and hmax over its (unchanged)
    particle range; its cells hold their boxes and never shrink; neighbour queries give the
    fresh tree's lists exactly; tree gravity stays within the fresh tree's error level."""
    from sphsim.physics.tree import refit_tree
    from sphsim.physics.gravity import gravity_direct, gravity_tree
    n = 3000
    pos0 = _cloud(n, ndim, 31)
    rng = np.random.default_rng(32)
    m, h = rng.uniform(0.5, 1.5, n), rng.uniform(0.05, 0.3, n)
    t0 = build_tree(pos0, m, ndim, hsml=h)
    step = 0.05 * rng.normal(size=(n, 3))
    step[rng.uniform(size=n) < 0.01] *= 20.0        # a few fast ones leave their cells
    pos = pos0 + step
    if ndim == 2:
        pos[:, 2] = 0.0
    t, grow = refit_tree(t0, pos, m, hsml=h)
    assert np.array_equal(t.order, t0.order) and np.array_equal(t.spos, pos[t.order])
    assert np.array_equal(t.sh, h[t.order])
    assert grow > 1.5    # the fast ones really did leave their cells
    worst = 1.0
    for nd in range(t.n_nodes):
        s, c = t.start[nd], t.count[nd]
        p, mm = t.spos[s:s + c], t.smass[s:s + c]
        assert np.all(t.bmin[nd] == p.min(0)) and np.all(t.bmax[nd] == p.max(0))
        assert t.hmax[nd] == t.sh[s:s + c].max()
        assert np.isclose(t.mass[nd], mm.sum(), rtol=1e-13)
        com = (mm[:, None] * p).sum(0) / mm.sum()
        assert np.allclose(t.com[nd], com, rtol=0, atol=1e-12 * (1 + np.abs(com).max()))
        d = p - com
        r2 = (d * d).sum(1)
        q = np.array([(mm * (3 * d[:, 0] ** 2 - r2)).sum(), (mm * 3 * d[:, 0] * d[:, 1]).sum()])
        assert np.allclose(t.quad[nd, [0, 3]], q, rtol=1e-9, atol=1e-11 * mm.sum() * (1 + r2.max()))
        # the cell about the built centre holds the box, and is never smaller than built
        assert t.half[nd] >= t0.half[nd]
        assert np.all(np.abs(p[:, :ndim] - t.centre[nd, :ndim]) <= t.half[nd])
        worst = max(worst, t.half[nd] / t0.half[nd])
    assert grow == worst
    # neighbour queries: the lists of a fresh build at the new positions, exactly
    f = build_tree(pos, m, ndim, hsml=h)
    a, b = neighbours_symmetric(t, pos, h, None), neighbours_symmetric(f, pos, h, None)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    qp, qr = pos[::7], 1.5 * h[::7]
    a, b = neighbours_gather(t, pos, qp, qr), neighbours_gather(f, pos, qp, qr)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    # gravity: relative force errors against direct summation, refit vs fresh tree
    eps = np.full(n, 0.02)
    ad, _ = gravity_direct(pos, m, eps, 1.0)
    def rms(tree):
        at, _ = gravity_tree(tree, pos, m, eps, 1.0, 0.7)
        e = np.linalg.norm(at - ad, axis=1) / np.linalg.norm(ad, axis=1)
        return np.sqrt(np.mean(e ** 2)), e.max()
    (rr, rmax), (fr, fmax) = rms(t), rms(f)
    assert rr < 2.0 * fr + 1e-4 and rmax < 0.02, (rr, fr, rmax, fmax)
    # a refit of the refit against the built cells: the same tree as one refit
    t2, g2 = refit_tree(t, pos, m, hsml=h, half0=t0.half)
    assert g2 == grow and np.array_equal(t2.half, t.half) and np.array_equal(t2.quad, t.quad)


def test_robust_inputs():
    # N = 1
    t = build_tree(np.zeros((1, 3)), np.ones(1), 3)
    off, idx = neighbours_symmetric(t, np.zeros((1, 3)), np.ones(1), None)
    assert list(off) == [0, 1] and list(idx) == [0]
    # exact duplicates: one leaf, finite depth
    pos = np.tile([[0.3, -0.2, 0.1]], (1000, 1))
    t = build_tree(pos, np.ones(1000), 3, leaf_size=4)
    assert t.depth.max() < 250
    off, idx = neighbours_gather(t, pos, pos[:3], np.full(3, 1e-3))
    assert np.array_equal(idx[off[0]:off[1]], np.arange(1000))
    # clustered + one particle at 1e8 radius
    rng = np.random.default_rng(2)
    pos = rng.normal(size=(3000, 3)) * 1e-6
    pos[0] = [1e8, 0, 0]
    pos[1:5] = rng.normal(size=(4, 3))
    t = build_tree(pos, np.ones(3000), 3)
    assert np.all(t.count[t.leaf] <= 16)
    q = pos[5:15]
    off, idx = neighbours_gather(t, pos, q, np.full(10, 1e-6))
    ref = _brute_gather(pos, q, np.full(10, 1e-6), np.zeros(3))
    for i in range(10):
        assert np.array_equal(idx[off[i]:off[i + 1]], ref[i])
    # NaN input
    pos = rng.normal(size=(100, 3))
    pos[17, 1] = np.nan
    with pytest.raises(ValueError, match="positions"):
        build_tree(pos, np.ones(100), 3)


def test_deterministic_repeat():
    pos = _cloud(4000, 3, 11)
    h = np.full(4000, 0.2)
    t = build_tree(pos, np.ones(4000), 3)
    a = neighbours_symmetric(t, pos, h, None)
    b = neighbours_symmetric(build_tree(pos, np.ones(4000), 3), pos, h, None)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


@pytest.mark.parametrize("ndim", [2, 3])
@pytest.mark.parametrize("periodic", [False, True])
def test_group_walk_equals_per_particle_walk(ndim, periodic):
    """The grouped single-pass queries return exactly the per-particle walks' lists
    (kept as references), for 1 and 2 threads, also when the output buffer overflows
    into further waves, and with particles given in a random (non-Morton) order."""
    import numba
    from sphsim.physics import tree as T
    rng = np.random.default_rng(13)
    n = 6000
    pos = rng.uniform(0, 1, (n, 3))
    if ndim == 2:
        pos[:, 2] = 0
    box = np.array([1.0, 1.0, 1.0 if ndim == 3 else 0.0]) if periodic else np.zeros(3)
    nn = 57 if ndim == 3 else 20
    hbar = (nn / n / (4 / 3 * np.pi)) ** (1 / 3) if ndim == 3 else (nn / n / np.pi) ** 0.5
    h = hbar * rng.uniform(0.7, 1.4, n) * (1 + 2 * (rng.uniform(size=n) < 0.01))
    t = build_tree(pos, np.ones(n), ndim)
    tree_set_hmax(t, h)
    ref_s = T._sym_all(t.spos, t.sh, t.hmax, t.order, t.next, t.leaf, t.start, t.count,
                       t.bmin, t.bmax, box)
    q = np.ascontiguousarray(pos[rng.permutation(n)[:2500]])
    r = 1.2 * h[:2500]
    ref_g = T._gather_all(t.spos, t.order, t.next, t.leaf, t.start, t.count, t.bmin, t.bmax,
                          box, q, r)
    nt = numba.get_num_threads()
    est = dict(T._EST)
    try:
        for threads, e in ((nt, None), (1, None), (nt, 1.0)):
            numba.set_num_threads(threads)
            if e is not None:  # tiny first buffer: forces several waves
                T._EST["gather"] = T._EST["sym"] = e
            g = neighbours_gather(t, pos, q, r, box)
            if e is not None:
                T._EST["gather"] = T._EST["sym"] = e
            s = neighbours_symmetric(t, pos, h, box)
            for a, b in ((g, ref_g), (s, ref_s)):
                assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    finally:
        numba.set_num_threads(nt)
        T._EST.update(est)
    # lists really are non-trivial
    assert 20 < ref_s[0][-1] / n < 200


@pytest.mark.parametrize("box", [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
def test_symmetric_rows_from_density_candidates_equal_the_tree_query(box):
    """Shared neighbour search: hydro's symmetric rows built from the density solver's gather
    (row i filtered to r < H_i, plus its transpose) are the tree query's rows exactly."""
    from sphsim.physics.density import compute_density
    from sphsim.physics.tree import neighbours_symmetric, symmetric_from_candidates
    rng = np.random.default_rng(7)
    n = 4000
    box = np.array(box)
    pos = rng.uniform(0, 1, (n, 3))
    pos[: n // 4] = 0.5 + 0.05 * rng.normal(size=(n // 4, 3)) % 1.0   # a dense clump: mixed H
    mass = np.full(n, 1.0 / n)
    tree = build_tree(pos, mass, 3)
    lists = []
    h, rho, om, nn = compute_density(tree, pos, mass, np.zeros(n), 3, 0, 50, box, lists_out=lists)
    h2, rho2, _, _ = compute_density(tree, pos, mass, h, 3, 0, 50, box, lists_out=lists)
    assert len(lists) == 1 and np.array_equal(h2, compute_density(tree, pos, mass, h, 3, 0, 50, box)[0])
    o1, i1 = neighbours_symmetric(tree, pos, h2, box)
    o2, i2 = symmetric_from_candidates(pos, h2, lists[0][0], lists[0][1], box)
    assert np.array_equal(o1, o2) and np.array_equal(i1, i2)
    assert np.ptp(h2) > 0.3 * h2.mean()     # the rows are genuinely asymmetric-H
    # the limiter's gather rows (r < H_i) for a subset, from the subset's candidates
    from sphsim.physics.tree import neighbours_gather, within_from_candidates
    act = np.random.default_rng(8).uniform(size=n) < 0.1
    sub = []
    compute_density(tree, pos, mass, h2, 3, 0, 50, box, active=act, rho=rho2, lists_out=sub)
    q = np.flatnonzero(act)
    o3, i3 = within_from_candidates(pos, h2, q, sub[0][0], sub[0][1], box)
    o4, i4 = neighbours_gather(tree, pos, pos[q], h2[q], box)
    assert np.array_equal(o3, o4) and np.array_equal(i3, i4) and len(i3) > 20 * len(q)
