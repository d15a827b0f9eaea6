"""Morton-ordered Barnes-Hut tree (octree in 3D, quadtree in 2D) and neighbour queries.

Build (Barnes & Hut 1986; Warren & Salmon 1993 for the Morton/hashed construction):

1. the bounding cube of the particles is recomputed on every build;
2. each particle gets a Morton (Z-order) key of ``LEVELS = 21`` levels, ``ndim`` bits per
   level (63-bit keys in 3D), computed in parallel; particles are sorted by key
   (stable sort, so ties stay in ascending particle index);
3. the tree is cut top-down from the sorted keys: a node is the contiguous range of sorted
   particles sharing a key prefix; a node with ``<= leaf_size`` particles is a leaf
   (bucket). Chains of single-child cells are collapsed (the node takes the smallest cell
   that still holds all its particles), so a particle at 1e8 cloud radii does not create
   a long chain of empty-sibling nodes. When the 21 key levels are exhausted and a node
   still holds more than ``leaf_size`` distinct points, the keys of that segment are
   recomputed relative to its own cell and it is sorted again (so arbitrarily large
   dynamic range is resolved); exact duplicates (zero extent) simply stay in one leaf,
   and a hard cap ``MAX_DEPTH`` on the total depth guarantees termination;
4. nodes are stored in depth-first pre-order: the first child of an internal node ``i``
   is ``i + 1``, ``next[i]`` is the node after its whole subtree, so walks are stackless;
5. moments (mass, centre of mass, second moments about the centre of mass, traceless
   quadrupole ``Q_ab = sum m (3 x_a x_b - r^2 delta_ab)``, tight bounding box) are computed
   for all leaves in parallel, then level by level (deepest first, parallel within a
   level) with the parallel-axis theorem.

Refit (``refit_tree``; individual time steps between rebuilds: GADGET-2, Springel 2005,
likewise updates its tree between full constructions instead of rebuilding it every
step): the particles
moved, the topology and order stay; one serial pass recomputes the sorted positions and,
children before parents, every node's box and moments with the build's own per-node
operations, and enlarges a node's cell (``half`` about the same ``centre``) until it holds
the node's box, so the gravity opening test stays conservative.

All node quantities refer to particles in *sorted* order; ``order[k]`` is the original
index of sorted particle ``k``. Positions are (N, 3) float64, 2D runs have z = 0.

Neighbour queries return CSR lists (offsets int64 of length M + 1, idx int64 original
particle indices, ascending within each query). Group walk (Barnes 1990 style, as in
the gravity walk): queries are taken in Morton order in groups of <= ``GROUP_MAX`` whose
box side stays below twice their largest radius; one stackless walk per group collects
the particles within reach of the group box (gap < max(R_group, H_j) for the symmetric
query), packed once in ascending original index, so every query's list comes out sorted
with one branch-free pass over the candidates (no per-list sort). Single pass: each
``prange`` chunk appends into its own slice of an output buffer (a chunk that runs out
stops and resumes in a further wave with a doubled buffer); the lists are then copied
into CSR order. Each list depends only on its query, so results are identical for any
number of threads and equal to the per-particle walks ``_gather_all`` / ``_sym_all``
(kept as references; ``_sym_walk`` is also used by hydro's active-subset query).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange, get_num_threads

from .parallel import SMALL_ELEMENTWISE, one_thread

LEVELS = 21          # Morton levels per key (21 * 3 = 63 bits)
MAX_DEPTH = 200      # hard cap on total tree depth (termination guarantee)


class Tree(NamedTuple):
    """Flat tree arrays (node arrays have length ``n_nodes``).

    order   : (N,) int64, sorted slot k holds original particle order[k]
    spos    : (N, 3) sorted positions;  smass : (N,) sorted masses
    sh      : (N,) sorted hsml / support radius (zeros if not given)
    start, count : first sorted particle and number of particles of each node
    next    : index of the node following the subtree of each node (n_nodes for the end)
    parent  : parent node (-1 for the root);  depth : node depth
    leaf    : bool, node is a leaf (bucket);  leaves : indices of leaf nodes
    centre, half : geometric cell (centre (3) and half side length)
    bmin, bmax : tight bounding box of the node's particles
    mass, com  : node mass and centre of mass (geometric box centre if massless)
    quad    : (n_nodes, 6) traceless quadrupole about com, order xx, yy, zz, xy, xz, yz
    hmax    : max of ``sh`` over the node's particles (see ``tree_set_hmax``)
    levels  : list of node-index arrays per depth (for parallel bottom-up passes)
    ndim    : 2 or 3
    """

    order: np.ndarray
    spos: np.ndarray
    smass: np.ndarray
    sh: np.ndarray
    start: np.ndarray
    count: np.ndarray
    next: np.ndarray
    parent: np.ndarray
    depth: np.ndarray
    leaf: np.ndarray
    leaves: np.ndarray
    centre: np.ndarray
    half: np.ndarray
    bmin: np.ndarray
    bmax: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    quad: np.ndarray
    second: np.ndarray
    hmax: np.ndarray
    level_nodes: np.ndarray
    level_offsets: np.ndarray
    ndim: int

    @property
    def n_nodes(self) -> int:
        return self.start.shape[0]

    @property
    def n(self) -> int:
        return self.order.shape[0]


# ----------------------------------------------------------------------------- keys
@njit(cache=True, inline="always")
def _spread2(v):
    # interleave the low 21 bits of v with one zero bit between (2D Morton)
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x0000FFFF0000FFFF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF00FF00FF)
    v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    v = (v | (v << np.uint64(2))) & np.uint64(0x3333333333333333)
    v = (v | (v << np.uint64(1))) & np.uint64(0x5555555555555555)
    return v


@njit(cache=True, inline="always")
def _spread3(v):
    # interleave the low 21 bits of v with two zero bits between (3D Morton)
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


@njit(cache=True, inline="always")
def _quantise(x, lo, inv):
    f = (x - lo) * inv
    if not (f > 0.0):
        return np.uint64(0)
    if f >= 2097151.0:
        return np.uint64(2097151)
    return np.uint64(int(f))


@njit(cache=True, parallel=True)
def _morton_keys(pos, ndim, centre, half):
    """Morton keys relative to the cube (centre, half); x is the most significant axis."""
    n = pos.shape[0]
    keys = np.empty(n, dtype=np.uint64)
    lo0 = centre[0] - half
    lo1 = centre[1] - half
    lo2 = centre[2] - half
    inv = (1 << LEVELS) / (2.0 * half) if half > 0 else 0.0
    for i in prange(n):
        a = _quantise(pos[i, 0], lo0, inv)
        b = _quantise(pos[i, 1], lo1, inv)
        if ndim == 3:
            c = _quantise(pos[i, 2], lo2, inv)
            keys[i] = (_spread3(a) << np.uint64(2)) | (_spread3(b) << np.uint64(1)) | _spread3(c)
        else:
            keys[i] = (_spread2(a) << np.uint64(1)) | _spread2(b)
    return keys


def query_keys(q, tree: "Tree"):
    """Morton keys of query points ``q`` (M, 3) on the tree's root cell; one thread below
    ``SMALL_ELEMENTWISE`` points (physics.parallel: 3000 points took 60 us on 2 threads,
    21 us on one)."""
    with one_thread(q.shape[0] < SMALL_ELEMENTWISE):
        return _morton_keys(q, tree.ndim, tree.centre[0], float(tree.half[0]))


@njit(cache=True)
def _keys_serial(pos, s, e, ndim, centre, half, keys):
    lo0 = centre[0] - half
    lo1 = centre[1] - half
    lo2 = centre[2] - half
    inv = (1 << LEVELS) / (2.0 * half) if half > 0 else 0.0
    for i in range(s, e):
        a = _quantise(pos[i, 0], lo0, inv)
        b = _quantise(pos[i, 1], lo1, inv)
        if ndim == 3:
            c = _quantise(pos[i, 2], lo2, inv)
            keys[i] = (_spread3(a) << np.uint64(2)) | (_spread3(b) << np.uint64(1)) | _spread3(c)
        else:
            keys[i] = (_spread2(a) << np.uint64(1)) | _spread2(b)


@njit(cache=True, parallel=True)
def _bounds(pos):
    n = pos.shape[0]
    nchunk = 64 if n > 64 * 1024 else 1
    lo = np.full((nchunk, 3), np.inf)
    hi = np.full((nchunk, 3), -np.inf)
    bad = np.zeros(nchunk, dtype=np.int64)
    step = (n + nchunk - 1) // nchunk
    for c in prange(nchunk):
        for i in range(c * step, min(n, (c + 1) * step)):
            for d in range(3):
                x = pos[i, d]
                if not np.isfinite(x):
                    bad[c] += 1
                if x < lo[c, d]:
                    lo[c, d] = x
                if x > hi[c, d]:
                    hi[c, d] = x
    rlo = np.empty(3)
    rhi = np.empty(3)
    for d in range(3):
        rlo[d] = lo[:, d].min()
        rhi[d] = hi[:, d].max()
    return rlo, rhi, bad.sum()


@njit(cache=True, parallel=True)
def _gather_rows(a, order):
    n = order.shape[0]
    out = np.empty((n, a.shape[1]))
    for k in prange(n):
        j = order[k]
        for d in range(a.shape[1]):
            out[k, d] = a[j, d]
    return out


@njit(cache=True, parallel=True)
def _gather(a, order):
    n = order.shape[0]
    out = np.empty(n, dtype=a.dtype)
    for k in prange(n):
        out[k] = a[order[k]]
    return out


# ----------------------------------------------------------------------------- build
@njit(cache=True)
def _build_topology(spos, keys, order, ndim, leaf_size, c0, h0):
    """Top-down cut of the Morton-sorted particles into nodes (DFS pre-order).

    Reorders spos/keys/order in place where a segment has to be re-keyed.
    """
    n = spos.shape[0]
    maxn = 2 * n + 1
    start = np.empty(maxn, dtype=np.int64)
    count = np.empty(maxn, dtype=np.int64)
    parent = np.empty(maxn, dtype=np.int64)
    depth = np.empty(maxn, dtype=np.int64)
    leaf = np.zeros(maxn, dtype=np.bool_)
    centre = np.empty((maxn, 3))
    half = np.empty(maxn)
    nch = 1 << ndim
    mask = np.uint64(nch - 1)
    # stack
    st_s = np.empty(maxn, dtype=np.int64)
    st_e = np.empty(maxn, dtype=np.int64)
    st_lev = np.empty(maxn, dtype=np.int64)
    st_dep = np.empty(maxn, dtype=np.int64)
    st_par = np.empty(maxn, dtype=np.int64)
    st_c = np.empty((maxn, 3))
    st_h = np.empty(maxn)
    sp = 0
    st_s[0] = 0
    st_e[0] = n
    st_lev[0] = 0
    st_dep[0] = 0
    st_par[0] = -1
    st_c[0, 0] = c0[0]
    st_c[0, 1] = c0[1]
    st_c[0, 2] = c0[2]
    st_h[0] = h0
    sp = 1
    nn = 0
    bs = np.empty(nch + 1, dtype=np.int64)
    cc = np.empty(3)
    while sp > 0:
        sp -= 1
        s = st_s[sp]
        e = st_e[sp]
        lev = st_lev[sp]
        dep = st_dep[sp]
        par = st_par[sp]
        cc[0] = st_c[sp, 0]
        cc[1] = st_c[sp, 1]
        cc[2] = st_c[sp, 2]
        hh = st_h[sp]
        isleaf = False
        nonempty = 0
        while True:
            if e - s <= leaf_size or dep >= MAX_DEPTH:
                isleaf = True
                break
            if lev >= LEVELS:
                # keys exhausted: zero extent -> leaf of duplicates, else re-key segment
                ext = 0.0
                for d in range(3):
                    mn = spos[s, d]
                    mx = spos[s, d]
                    for i in range(s + 1, e):
                        x = spos[i, d]
                        if x < mn:
                            mn = x
                        if x > mx:
                            mx = x
                    if mx - mn > ext:
                        ext = mx - mn
                if ext <= 0.0 or hh <= 0.0:
                    isleaf = True
                    break
                _keys_serial(spos, s, e, ndim, cc, hh, keys)
                perm = np.argsort(keys[s:e], kind="mergesort")
                tk = keys[s:e][perm]
                to = order[s:e][perm]
                tp = spos[s:e][perm]
                keys[s:e] = tk
                order[s:e] = to
                spos[s:e] = tp
                lev = 0
            shift = np.uint64((LEVELS - 1 - lev) * ndim)
            # child boundaries (digits are non-decreasing along the segment)
            i = s
            nonempty = 0
            lastd = 0
            for dg in range(nch):
                bs[dg] = i
                while i < e and ((keys[i] >> shift) & mask) == np.uint64(dg):
                    i += 1
                if i > bs[dg]:
                    nonempty += 1
                    lastd = dg
            bs[nch] = e
            if nonempty == 1:
                # collapse: shrink the cell to the only occupied child and continue
                q = hh * 0.5
                for a in range(ndim):
                    bit = (lastd >> (ndim - 1 - a)) & 1
                    cc[a] += q if bit else -q
                hh = q
                lev += 1
                dep += 1
                continue
            break
        me = nn
        nn += 1
        start[me] = s
        count[me] = e - s
        parent[me] = par
        depth[me] = dep
        leaf[me] = isleaf
        centre[me, 0] = cc[0]
        centre[me, 1] = cc[1]
        centre[me, 2] = cc[2]
        half[me] = hh
        if not isleaf:
            q = hh * 0.5
            for dg in range(nch - 1, -1, -1):
                cs = bs[dg]
                ce = bs[dg + 1]
                if ce > cs:
                    st_s[sp] = cs
                    st_e[sp] = ce
                    st_lev[sp] = lev + 1
                    st_dep[sp] = dep + 1
                    st_par[sp] = me
                    for a in range(3):
                        st_c[sp, a] = cc[a]
                    for a in range(ndim):
                        bit = (dg >> (ndim - 1 - a)) & 1
                        st_c[sp, a] += q if bit else -q
                    st_h[sp] = q
                    sp += 1
    # subtree sizes -> next pointers (children have larger indices than parents)
    size = np.ones(nn, dtype=np.int64)
    for i in range(nn - 1, 0, -1):
        size[parent[i]] += size[i]
    nxt = np.empty(nn, dtype=np.int64)
    for i in range(nn):
        nxt[i] = i + size[i]
    return (start[:nn].copy(), count[:nn].copy(), nxt, parent[:nn].copy(), depth[:nn].copy(),
            leaf[:nn].copy(), centre[:nn].copy(), half[:nn].copy())


@njit(cache=True, inline="always")
def _leaf_one(nd, spos, smass, start, count, bmin, bmax, mass, com, second):
    """Moments of leaf nd from its particles: tight box, mass, centre of mass and second
    moments about it (the centre of its box if massless)."""
    s = start[nd]
    e = s + count[nd]
    m = 0.0
    cx = 0.0
    cy = 0.0
    cz = 0.0
    # the box in locals, updated by selects, and the massless case from the locals: with
    # if-statements or with bmin / bmax read back, the serial pass (refit) took 4x longer
    # (74 against 18 us at N = 3000)
    lo0 = spos[s, 0]
    lo1 = spos[s, 1]
    lo2 = spos[s, 2]
    hi0 = lo0
    hi1 = lo1
    hi2 = lo2
    for i in range(s, e):
        mi = smass[i]
        x = spos[i, 0]
        y = spos[i, 1]
        z = spos[i, 2]
        m += mi
        cx += mi * x
        cy += mi * y
        cz += mi * z
        lo0 = x if x < lo0 else lo0
        hi0 = x if x > hi0 else hi0
        lo1 = y if y < lo1 else lo1
        hi1 = y if y > hi1 else hi1
        lo2 = z if z < lo2 else lo2
        hi2 = z if z > hi2 else hi2
    bmin[nd, 0] = lo0
    bmin[nd, 1] = lo1
    bmin[nd, 2] = lo2
    bmax[nd, 0] = hi0
    bmax[nd, 1] = hi1
    bmax[nd, 2] = hi2
    if m > 0.0:
        cx /= m
        cy /= m
        cz /= m
    else:
        cx = 0.5 * (lo0 + hi0)
        cy = 0.5 * (lo1 + hi1)
        cz = 0.5 * (lo2 + hi2)
    sxx = 0.0
    syy = 0.0
    szz = 0.0
    sxy = 0.0
    sxz = 0.0
    syz = 0.0
    for i in range(s, e):
        mi = smass[i]
        dx = spos[i, 0] - cx
        dy = spos[i, 1] - cy
        dz = spos[i, 2] - cz
        sxx += mi * dx * dx
        syy += mi * dy * dy
        szz += mi * dz * dz
        sxy += mi * dx * dy
        sxz += mi * dx * dz
        syz += mi * dy * dz
    mass[nd] = m
    com[nd, 0] = cx
    com[nd, 1] = cy
    com[nd, 2] = cz
    second[nd, 0] = sxx
    second[nd, 1] = syy
    second[nd, 2] = szz
    second[nd, 3] = sxy
    second[nd, 4] = sxz
    second[nd, 5] = syz


@njit(cache=True, parallel=True)
def _leaf_moments(spos, smass, start, count, leaves, bmin, bmax, mass, com, second):
    for li in prange(leaves.shape[0]):
        _leaf_one(leaves[li], spos, smass, start, count, bmin, bmax, mass, com, second)


@njit(cache=True, inline="always")
def _combine(nd, leaf, nxt, bmin, bmax, mass, com, second):
    """Moments of internal node nd from its children (parallel-axis theorem)."""
    if leaf[nd]:
        return
    m = 0.0
    cx = 0.0
    cy = 0.0
    cz = 0.0
    for d in range(3):
        bmin[nd, d] = np.inf
        bmax[nd, d] = -np.inf
    c = nd + 1
    end = nxt[nd]
    while c < end:
        mc = mass[c]
        m += mc
        cx += mc * com[c, 0]
        cy += mc * com[c, 1]
        cz += mc * com[c, 2]
        for d in range(3):
            if bmin[c, d] < bmin[nd, d]:
                bmin[nd, d] = bmin[c, d]
            if bmax[c, d] > bmax[nd, d]:
                bmax[nd, d] = bmax[c, d]
        c = nxt[c]
    if m > 0.0:
        cx /= m
        cy /= m
        cz /= m
    else:
        cx = 0.5 * (bmin[nd, 0] + bmax[nd, 0])
        cy = 0.5 * (bmin[nd, 1] + bmax[nd, 1])
        cz = 0.5 * (bmin[nd, 2] + bmax[nd, 2])
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    s4 = 0.0
    s5 = 0.0
    c = nd + 1
    while c < end:
        mc = mass[c]
        dx = com[c, 0] - cx
        dy = com[c, 1] - cy
        dz = com[c, 2] - cz
        s0 += second[c, 0] + mc * dx * dx
        s1 += second[c, 1] + mc * dy * dy
        s2 += second[c, 2] + mc * dz * dz
        s3 += second[c, 3] + mc * dx * dy
        s4 += second[c, 4] + mc * dx * dz
        s5 += second[c, 5] + mc * dy * dz
        c = nxt[c]
    mass[nd] = m
    com[nd, 0] = cx
    com[nd, 1] = cy
    com[nd, 2] = cz
    second[nd, 0] = s0
    second[nd, 1] = s1
    second[nd, 2] = s2
    second[nd, 3] = s3
    second[nd, 4] = s4
    second[nd, 5] = s5


@njit(cache=True, parallel=True)
def _level_moments(depth, leaf, nxt, bmin, bmax, mass, com, second):
    """Internal-node moments level by level, deepest first, in one call (one compiled call
    instead of one per level: each call costs ~5-10 us at small N).  Returns the nodes in
    stable depth order and the level offsets (a counting sort: the same arrays as
    ``np.argsort(depth, kind='stable')`` and its ``searchsorted`` offsets)."""
    nn = depth.shape[0]
    nlev = 0
    for i in range(nn):
        if depth[i] + 1 > nlev:
            nlev = depth[i] + 1
    off = np.zeros(nlev + 1, dtype=np.int64)
    for i in range(nn):
        off[depth[i] + 1] += 1
    for d in range(nlev):
        off[d + 1] += off[d]
    fill = off[:nlev].copy()
    order = np.empty(nn, dtype=np.int64)
    for i in range(nn):
        d = depth[i]
        order[fill[d]] = i
        fill[d] += 1
    for d in range(nlev - 1, -1, -1):
        for ii in prange(off[d], off[d + 1]):
            _combine(order[ii], leaf, nxt, bmin, bmax, mass, com, second)
    return order, off


@njit(cache=True, parallel=True)
def _quad_from_second(second, quad):
    for i in prange(second.shape[0]):
        _quad_one(i, second, quad)


@njit(cache=True, inline="always")
def _quad_one(i, second, quad):
    """Traceless quadrupole Q_ab = 3 S_ab - tr(S) delta_ab from the second moments S."""
    tr = second[i, 0] + second[i, 1] + second[i, 2]
    quad[i, 0] = 3.0 * second[i, 0] - tr
    quad[i, 1] = 3.0 * second[i, 1] - tr
    quad[i, 2] = 3.0 * second[i, 2] - tr
    quad[i, 3] = 3.0 * second[i, 3]
    quad[i, 4] = 3.0 * second[i, 4]
    quad[i, 5] = 3.0 * second[i, 5]


@njit(cache=True, parallel=True)
def _leaf_max(vals, start, count, leaves, out):
    for li in prange(leaves.shape[0]):
        nd = leaves[li]
        s = start[nd]
        m = 0.0
        for i in range(s, s + count[nd]):
            if vals[i] > m:
                m = vals[i]
        out[nd] = m


@njit(cache=True)
def _propagate_max(parent, leaf, out):
    for i in range(out.shape[0]):
        if not leaf[i]:
            out[i] = 0.0
    for i in range(out.shape[0] - 1, 0, -1):
        p = parent[i]
        if out[i] > out[p]:
            out[p] = out[i]


def node_max(tree: Tree, sorted_vals: np.ndarray) -> np.ndarray:
    """Per-node maximum of a per-particle quantity given in *sorted* order (O(N)); on the
    calling thread below ``SMALL_ELEMENTWISE`` particles."""
    out = np.zeros(tree.n_nodes)
    with one_thread(sorted_vals.shape[0] < SMALL_ELEMENTWISE):
        _leaf_max(sorted_vals, tree.start, tree.count, tree.leaves, out)
    _propagate_max(tree.parent, tree.leaf, out)
    return out


@njit(cache=True)
def _all_finite(a):
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


def check_finite(name: str, a: np.ndarray) -> None:
    """Raise ValueError if ``a`` holds NaN or inf (one compiled pass over a contiguous
    float64 array: no temporaries, ~1 us at N = 3000 against ~8 us for np.isfinite + all,
    which adds up over the ~10 checks of each individual-step substep)."""
    ok = (_all_finite(a.reshape(-1)) if isinstance(a, np.ndarray) and a.dtype == np.float64
          and a.flags.c_contiguous else bool(np.all(np.isfinite(a))))
    if not ok:
        bad = np.flatnonzero(~np.isfinite(np.asarray(a).reshape(len(a), -1)).all(axis=1))
        raise ValueError(
            f"{name} contains NaN or inf (first bad particle index {int(bad[0])}, "
            f"{bad.size} bad in total); fix the initial conditions or reduce the time step")


SERIAL_BELOW = 131072
"""Trees of fewer particles are built on one thread: the build's ~15 parallel kernels
(bounds, keys, gathers, one moment pass per depth level) each cost 15-40 us of thread
wake-up, more than their work at small N; measured (median, random positions, 2 threads
vs 1): N = 3000 0.84 vs 0.50 ms, 1e4 2.8 vs 1.8 ms, 4e4 10.3 vs 8.5 ms, 1e5 ~21 ms both,
3e5 70 vs 78 ms.  Results do not depend on the thread count."""


def build_tree(pos, mass, ndim: int, leaf_size: int = 16, hsml=None) -> Tree:
    """Build the Morton-ordered tree of ``pos`` (N, 3) with masses ``mass`` (N,).

    ``ndim`` = 3 gives an octree, 2 a quadtree (z ignored, must be 0). ``hsml`` (support
    radius H per particle) is optional: it fills ``sh`` and node ``hmax`` for symmetric
    neighbour queries (see ``tree_set_hmax``). Raises ValueError on NaN/inf input.
    Below ``SERIAL_BELOW`` particles the build runs on one thread.
    """
    with one_thread(np.shape(pos)[0] < SERIAL_BELOW):
        return _build_tree(pos, mass, ndim, leaf_size, hsml)


def _build_tree(pos, mass, ndim, leaf_size, hsml) -> Tree:
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"pos must have shape (N, 3), got {pos.shape}")
    n = pos.shape[0]
    if ndim not in (2, 3):
        raise ValueError(f"ndim must be 2 or 3, got {ndim}")
    if n == 0:
        raise ValueError("build_tree needs at least one particle (got N = 0)")
    if leaf_size < 1:
        raise ValueError(f"leaf_size must be >= 1, got {leaf_size}")
    mass = np.ascontiguousarray(np.broadcast_to(np.asarray(mass, dtype=np.float64), (n,)))
    lo, hi, nbad = _bounds(pos)
    if nbad:
        check_finite("positions", pos)
    check_finite("masses", mass)
    c0 = 0.5 * (lo + hi)
    ext = (hi - lo)[:ndim].max()
    h0 = 0.5 * ext * (1.0 + 1e-12) if ext > 0 else 1.0
    if ndim == 2:
        c0[2] = 0.0
    keys = _morton_keys(pos, ndim, c0, h0)
    order = np.argsort(keys, kind="stable").astype(np.int64)
    keys = keys[order]
    spos = _gather_rows(pos, order)
    start, count, nxt, parent, depth, leaf, centre, half = _build_topology(
        spos, keys, order, ndim, int(leaf_size), c0, float(h0))
    nn = start.shape[0]
    smass = _gather(mass, order)
    leaves = np.flatnonzero(leaf).astype(np.int64)
    bmin = np.empty((nn, 3))
    bmax = np.empty((nn, 3))
    nmass = np.empty(nn)
    com = np.empty((nn, 3))
    second = np.empty((nn, 6))
    quad = np.empty((nn, 6))
    _leaf_moments(spos, smass, start, count, leaves, bmin, bmax, nmass, com, second)
    lev_order, lev_off = _level_moments(depth, leaf, nxt, bmin, bmax, nmass, com, second)
    _quad_from_second(second, quad)
    if hsml is None:
        sh = np.zeros(n)
        hmax = np.zeros(nn)
    else:
        hs = np.ascontiguousarray(np.broadcast_to(np.asarray(hsml, dtype=np.float64), (n,)))
        sh = _gather(hs, order)
        hmax = np.zeros(nn)
    tree = Tree(order=order, spos=spos, smass=smass, sh=sh, start=start, count=count,
                next=nxt, parent=parent, depth=depth, leaf=leaf, leaves=leaves,
                centre=centre, half=half, bmin=bmin, bmax=bmax, mass=nmass, com=com,
                quad=quad, second=second, hmax=hmax, level_nodes=lev_order,
                level_offsets=lev_off, ndim=int(ndim))
    if hsml is not None:
        tree.hmax[:] = node_max(tree, sh)
    return tree


def tree_set_hmax(tree: Tree, h) -> Tree:
    """Store per-particle support radii ``h`` (original order) and per-node max (O(N)).

    Updates ``tree.sh`` and ``tree.hmax`` in place and returns the tree.
    """
    h = np.ascontiguousarray(np.broadcast_to(np.asarray(h, dtype=np.float64), (tree.n,)))
    with one_thread(tree.n < SERIAL_BELOW // 4):   # 3000: 0.056 -> 0.021 ms; 1e5: 0.42-0.51 vs 0.58-0.60 ms
        tree.sh[:] = _gather(h, tree.order)
        tree.hmax[:] = node_max(tree, tree.sh)
    return tree


@njit(cache=True)
def _refit(pos, mass, hs, order, start, count, leaf, nxt, centre, half0, ndim, spos, smass,
           sh, bmin, bmax, nmass, com, second, quad, half, hmax):
    """One serial pass of ``refit_tree``: sorted rows, then every node after its children
    (reverse pre-order), leaves by ``_leaf_one`` and internal nodes by ``_combine``, the
    same operations as the build's; returns max(half / half0) over the nodes."""
    n = order.shape[0]
    for k in range(n):
        i = order[k]
        spos[k, 0] = pos[i, 0]
        spos[k, 1] = pos[i, 1]
        spos[k, 2] = pos[i, 2]
        smass[k] = mass[i]
        sh[k] = hs[i]
    grow = 1.0
    for nd in range(start.shape[0] - 1, -1, -1):
        if leaf[nd]:
            _leaf_one(nd, spos, smass, start, count, bmin, bmax, nmass, com, second)
            m = 0.0
            for k in range(start[nd], start[nd] + count[nd]):
                if sh[k] > m:
                    m = sh[k]
            hmax[nd] = m
        else:
            _combine(nd, leaf, nxt, bmin, bmax, nmass, com, second)
            m = 0.0
            c = nd + 1
            while c < nxt[nd]:
                if hmax[c] > m:
                    m = hmax[c]
                c = nxt[c]
            hmax[nd] = m
        _quad_one(nd, second, quad)
        r = half0[nd]
        for d in range(ndim):
            a = bmax[nd, d] - centre[nd, d]
            b = centre[nd, d] - bmin[nd, d]
            if a > r:
                r = a
            if b > r:
                r = b
        half[nd] = r
        if half0[nd] > 0.0 and r > grow * half0[nd]:
            grow = r / half0[nd]
    return grow


def refit_tree(tree: Tree, pos, mass, hsml=None, half0=None):
    """The tree of moved particles on the topology of ``tree``: ``(tree', growth)``.

    Keeps the particles' order and the nodes (which particles each holds) and recomputes
    everything that depends on the positions: sorted positions, tight boxes, masses,
    centres of mass, second moments and quadrupoles (the build's own per-node operations,
    so at unchanged positions every array equals a fresh build's), the per-node maximum
    of ``hsml`` and the cell sizes.  A node's particles may have left its geometric cell
    (centre, half): its ``half`` becomes that of the smallest cube about the same centre
    that holds its box, never less than the built one (``half0``, default ``tree.half``),
    so the gravity opening test (cell size / distance, ``gravity._walk_rows``) stays
    conservative; neighbour queries use the exact boxes and give the lists a rebuild
    gives.  ``growth`` = max over nodes of half / half0 tells how far the tree has come
    loose.  The refit tree's gravity differs from a rebuilt one's within the multipole
    error (a different grouping).  Cost O(N), one serial pass: ~60 us at N = 3000 against
    ~160 us for a build (one thread, hot loop; the keys, the sort and the top-down
    topology are skipped)."""
    n = tree.n
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    if pos.shape != (n, 3):
        raise ValueError(f"refit_tree: pos must have shape ({n}, 3), got {pos.shape}")
    check_finite("positions", pos)
    mass = np.ascontiguousarray(np.broadcast_to(np.asarray(mass, dtype=np.float64), (n,)))
    hs = (np.zeros(n) if hsml is None else
          np.ascontiguousarray(np.broadcast_to(np.asarray(hsml, dtype=np.float64), (n,))))
    nn = tree.n_nodes
    spos = np.empty((n, 3))
    smass = np.empty(n)
    sh = np.empty(n)
    bmin = np.empty((nn, 3))
    bmax = np.empty((nn, 3))
    nmass = np.empty(nn)
    com = np.empty((nn, 3))
    second = np.empty((nn, 6))
    quad = np.empty((nn, 6))
    half = np.empty(nn)
    hmax = np.empty(nn)
    grow = _refit(pos, mass, hs, tree.order, tree.start, tree.count, tree.leaf, tree.next,
                  tree.centre, tree.half if half0 is None else half0, int(tree.ndim), spos,
                  smass, sh, bmin, bmax, nmass, com, second, quad, half, hmax)
    return tree._replace(spos=spos, smass=smass, sh=sh, bmin=bmin, bmax=bmax, mass=nmass,
                         com=com, second=second, quad=quad, half=half, hmax=hmax), float(grow)


# ----------------------------------------------------------------------------- queries
@njit(cache=True)
def local_grid(pos, cand, lo, hi, cell, max_dims=64):
    """Bin the particles ``cand`` (positions within [lo, hi]) into a grid of cubes of side
    >= ``cell`` (at most ``max_dims`` per axis): returns ``(start, items, dims, side)`` with
    the particles of cell c in items[start[c]:start[c + 1]] (in ``cand`` order), c =
    (ix * dims[1] + iy) * dims[2] + iz. For neighbour searches of radius <= side among a
    few hundred particles (``grid_range`` gives the cells to visit)."""
    dims = np.ones(3, dtype=np.int64)
    side = cell
    for d in range(3):
        side = max(side, (hi[d] - lo[d]) / max_dims)
    for d in range(3):
        dims[d] = max(1, int((hi[d] - lo[d]) / side) + 1)
    nc = cand.shape[0]
    key = np.empty(nc, dtype=np.int64)
    for c in range(nc):
        j = cand[c]
        k = 0
        for d in range(3):
            q = min(max(int((pos[j, d] - lo[d]) / side), 0), dims[d] - 1)
            k = k * dims[d] + q
        key[c] = k
    ncell = dims[0] * dims[1] * dims[2]
    start = np.zeros(ncell + 1, dtype=np.int64)
    for c in range(nc):
        start[key[c] + 1] += 1
    for k in range(ncell):
        start[k + 1] += start[k]
    fill = start[:ncell].copy()
    items = np.empty(nc, dtype=np.int64)
    for c in range(nc):
        items[fill[key[c]]] = cand[c]
        fill[key[c]] += 1
    return start, items, dims, side


@njit(cache=True)
def reach_candidates(pos, idx, reach, everything=False):
    """The particles within the bounding box of ``pos[idx]`` grown by max(reach) (all of them
    with ``everything``, e.g. in a periodic box): returns ``(cand, lo, hi, rmax)``, with
    [lo, hi] that grown box, for ``local_grid``."""
    n = pos.shape[0]
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    rmax = 0.0
    for a in range(idx.shape[0]):
        i = idx[a]
        rmax = max(rmax, reach[a])
        for d in range(3):
            lo[d] = min(lo[d], pos[i, d])
            hi[d] = max(hi[d], pos[i, d])
    for d in range(3):
        lo[d] -= rmax
        hi[d] += rmax
    cand = np.empty(n, dtype=np.int64)
    nc = 0
    for j in range(n):
        if everything or (pos[j, 0] >= lo[0] and pos[j, 0] <= hi[0] and pos[j, 1] >= lo[1]
                          and pos[j, 1] <= hi[1] and pos[j, 2] >= lo[2] and pos[j, 2] <= hi[2]):
            cand[nc] = j
            nc += 1
    return cand[:nc], lo, hi, rmax


@njit(cache=True, inline="always")
def grid_range(x, r, lo, dims, side, d):
    """First and last cell index along axis d of the grid of ``local_grid`` that a sphere of
    radius r about coordinate x touches."""
    a = min(max(int((x - r - lo[d]) / side), 0), dims[d] - 1)
    b = min(max(int((x + r - lo[d]) / side), 0), dims[d] - 1)
    return a, b


@njit(cache=True, inline="always")
def _box_dist2(q0, q1, q2, bmin, bmax, nd, box):
    """Squared distance from q to the node's bounding box (minimum image where periodic)."""
    d2 = 0.0
    for d in range(3):
        q = q0 if d == 0 else (q1 if d == 1 else q2)
        lo = bmin[nd, d]
        hi = bmax[nd, d]
        L = box[d]
        if L > 0.0:
            c = 0.5 * (lo + hi)
            w = 0.5 * (hi - lo)
            dc = q - c
            dc -= L * np.floor(dc / L + 0.5)
            t = abs(dc) - w
            if t > 0.0:
                d2 += t * t
        else:
            if q < lo:
                d2 += (lo - q) * (lo - q)
            elif q > hi:
                d2 += (q - hi) * (q - hi)
    return d2


@njit(cache=True, inline="always")
def _mi(dx, L):
    if L > 0.0:
        return dx - L * np.floor(dx / L + 0.5)
    return dx


@njit(cache=True)
def _gather_walk(q0, q1, q2, r, spos, order, nxt, leaf, start, count, bmin, bmax, box,
                 out, pos0):
    """Count (out is None-like: pos0 < 0) or fill neighbours of q within r."""
    r2 = r * r
    nn = nxt.shape[0]
    nd = 0
    k = 0
    while nd < nn:
        if _box_dist2(q0, q1, q2, bmin, bmax, nd, box) >= r2:
            nd = nxt[nd]
            continue
        if leaf[nd]:
            s = start[nd]
            for j in range(s, s + count[nd]):
                dx = _mi(spos[j, 0] - q0, box[0])
                dy = _mi(spos[j, 1] - q1, box[1])
                dz = _mi(spos[j, 2] - q2, box[2])
                if dx * dx + dy * dy + dz * dz < r2:
                    if pos0 >= 0:
                        out[pos0 + k] = order[j]
                    k += 1
            nd = nxt[nd]
        else:
            nd += 1
    return k


@njit(cache=True, parallel=True)
def _gather_all(spos, order, nxt, leaf, start, count, bmin, bmax, box, qpos, radius):
    m = qpos.shape[0]
    cnt = np.empty(m, dtype=np.int64)
    dummy = np.empty(0, dtype=np.int64)
    for i in prange(m):
        cnt[i] = _gather_walk(qpos[i, 0], qpos[i, 1], qpos[i, 2], radius[i], spos, order,
                              nxt, leaf, start, count, bmin, bmax, box, dummy, -1)
    off = np.empty(m + 1, dtype=np.int64)
    off[0] = 0
    for i in range(m):
        off[i + 1] = off[i] + cnt[i]
    idx = np.empty(off[m], dtype=np.int64)
    for i in prange(m):
        _gather_walk(qpos[i, 0], qpos[i, 1], qpos[i, 2], radius[i], spos, order,
                     nxt, leaf, start, count, bmin, bmax, box, idx, off[i])
        idx[off[i]:off[i + 1]] = np.sort(idx[off[i]:off[i + 1]])
    return off, idx


@njit(cache=True)
def _sym_walk(q0, q1, q2, hi, sh, hmax, spos, order, nxt, leaf, start, count, bmin, bmax,
              box, out, pos0):
    nn = nxt.shape[0]
    nd = 0
    k = 0
    while nd < nn:
        r = hi if hi > hmax[nd] else hmax[nd]
        if _box_dist2(q0, q1, q2, bmin, bmax, nd, box) >= r * r:
            nd = nxt[nd]
            continue
        if leaf[nd]:
            s = start[nd]
            for j in range(s, s + count[nd]):
                dx = _mi(spos[j, 0] - q0, box[0])
                dy = _mi(spos[j, 1] - q1, box[1])
                dz = _mi(spos[j, 2] - q2, box[2])
                rj = hi if hi > sh[j] else sh[j]
                if dx * dx + dy * dy + dz * dz < rj * rj:
                    if pos0 >= 0:
                        out[pos0 + k] = order[j]
                    k += 1
            nd = nxt[nd]
        else:
            nd += 1
    return k


@njit(cache=True, parallel=True)
def _sym_all(spos, sh, hmax, order, nxt, leaf, start, count, bmin, bmax, box):
    n = spos.shape[0]
    cnt = np.empty(n, dtype=np.int64)
    dummy = np.empty(0, dtype=np.int64)
    for k in prange(n):
        cnt[order[k]] = _sym_walk(spos[k, 0], spos[k, 1], spos[k, 2], sh[k], sh, hmax, spos,
                                  order, nxt, leaf, start, count, bmin, bmax, box, dummy, -1)
    off = np.empty(n + 1, dtype=np.int64)
    off[0] = 0
    for i in range(n):
        off[i + 1] = off[i] + cnt[i]
    idx = np.empty(off[n], dtype=np.int64)
    for k in prange(n):
        i = order[k]
        _sym_walk(spos[k, 0], spos[k, 1], spos[k, 2], sh[k], sh, hmax, spos, order, nxt,
                  leaf, start, count, bmin, bmax, box, idx, off[i])
        idx[off[i]:off[i + 1]] = np.sort(idx[off[i]:off[i + 1]])
    return off, idx


def _box_arr(box):
    if box is None:
        return np.zeros(3)
    b = np.zeros(3)
    bb = np.asarray(box, dtype=np.float64).ravel()
    b[: bb.size] = bb
    if np.any(~np.isfinite(b)) or np.any(b < 0):
        raise ValueError(f"box must hold 3 finite periods >= 0 (0 = not periodic), got {box}")
    return b


@njit(cache=True, inline="always")
def _gap(alo, ahi, blo, bhi, L):
    """Separation along one axis of intervals [alo, ahi] and [blo, bhi] (>= 0; minimum
    image of the centres where periodic, L > 0)."""
    if L > 0.0:
        dc = 0.5 * (alo + ahi) - 0.5 * (blo + bhi)
        dc -= L * np.floor(dc / L + 0.5)
        t = abs(dc) - 0.5 * (ahi - alo) - 0.5 * (bhi - blo)
    else:
        t = alo - bhi
        t2 = blo - ahi
        if t2 > t:
            t = t2
    return t if t > 0.0 else 0.0


@njit(cache=True, inline="always")
def group_box(gs, ge, qpos, qr):
    """Bounding box (lo0, lo1, lo2, hi0, hi1, hi2) of queries gs..ge-1 and their largest radius."""
    lo0 = qpos[gs, 0]
    lo1 = qpos[gs, 1]
    lo2 = qpos[gs, 2]
    hi0 = lo0
    hi1 = lo1
    hi2 = lo2
    R = 0.0
    for k in range(gs, ge):
        x = qpos[k, 0]
        lo0 = min(lo0, x)
        hi0 = max(hi0, x)
        x = qpos[k, 1]
        lo1 = min(lo1, x)
        hi1 = max(hi1, x)
        x = qpos[k, 2]
        lo2 = min(lo2, x)
        hi2 = max(hi2, x)
        R = max(R, qr[k])
    return lo0, lo1, lo2, hi0, hi1, hi2, R


@njit(cache=True, error_model="numpy")
def group_walk(lo0, lo1, lo2, hi0, hi1, hi2, R, spos, sh, nh, order, nxt, leaf, start, count,
               bmin, bmax, box, slack, cj, co):
    """One tree walk for a group of queries with bounding box [lo, hi] and largest radius R:
    the sorted slots cj[:nc] (and original indices co[:nc]) of every particle within
    max(R, sh_j) + slack of the box (node test: max(R, nh_node)), in tree order.  Returns nc,
    or -2 - n (n > the buffers' length: the candidates so far plus the next leaf) if the
    candidate buffers are too small."""
    L0 = box[0]
    L1 = box[1]
    L2 = box[2]
    periodic = L0 > 0.0 or L1 > 0.0 or L2 > 0.0
    nn = nxt.shape[0]
    nd = 0
    nc = 0
    while nd < nn:
        Rn = R if R > nh[nd] else nh[nd]
        Rn += slack
        t = _gap(bmin[nd, 0], bmax[nd, 0], lo0, hi0, L0)
        d2 = t * t
        t = _gap(bmin[nd, 1], bmax[nd, 1], lo1, hi1, L1)
        d2 += t * t
        t = _gap(bmin[nd, 2], bmax[nd, 2], lo2, hi2, L2)
        d2 += t * t
        if d2 >= Rn * Rn:
            nd = nxt[nd]
            continue
        if leaf[nd]:
            s = start[nd]
            e = s + count[nd]
            if nc + count[nd] > cj.shape[0]:
                return -2 - nc - count[nd]  # candidate buffers too small
            inside = False
            if not periodic:
                # the leaf's far corner within R + slack of the box: every particle of it
                # passes its own test (the box is tight and each gap is monotone in x)
                t = max(max(lo0 - bmin[nd, 0], bmax[nd, 0] - hi0), 0.0)
                f2 = t * t
                t = max(max(lo1 - bmin[nd, 1], bmax[nd, 1] - hi1), 0.0)
                f2 += t * t
                t = max(max(lo2 - bmin[nd, 2], bmax[nd, 2] - hi2), 0.0)
                f2 += t * t
                Rs = R + slack
                inside = f2 < Rs * Rs
            if inside:
                for j in range(s, e):
                    cj[nc] = j
                    co[nc] = order[j]
                    nc += 1
            else:
                for j in range(s, e):   # without branches: store, then advance if inside
                    Rj = R if R > sh[j] else sh[j]
                    Rj += slack
                    t = _gap(spos[j, 0], spos[j, 0], lo0, hi0, L0)
                    d2 = t * t
                    t = _gap(spos[j, 1], spos[j, 1], lo1, hi1, L1)
                    d2 += t * t
                    t = _gap(spos[j, 2], spos[j, 2], lo2, hi2, L2)
                    d2 += t * t
                    cj[nc] = j
                    co[nc] = order[j]
                    nc += d2 < Rj * Rj
            nd = nxt[nd]
        else:
            nd += 1
    return nc


@njit(cache=True)
def sort_candidates(co, cj, nc):
    """Sort the pairs (co[k], cj[k]), k < nc, by co (distinct original indices) in place.
    Insertion sort while the input is nearly sorted (the tree order is close to the
    identity after each Morton reorder: O(nc + inversions)); np.argsort once more than
    4 nc elements have been moved.  Both give the one ascending order."""
    moves = 0
    budget = 4 * nc + 64
    for k in range(1, nc):
        v = co[k]
        if v >= co[k - 1]:
            continue
        w = cj[k]
        m = k - 1
        while m >= 0 and co[m] > v:
            co[m + 1] = co[m]
            cj[m + 1] = cj[m]
            m -= 1
        co[m + 1] = v
        cj[m + 1] = w
        moves += k - m
        if moves > budget:
            perm = np.argsort(co[:nc])
            c2 = co[:nc][perm]
            j2 = cj[:nc][perm]
            co[:nc] = c2
            cj[:nc] = j2
            return


@njit(cache=True, error_model="numpy")
def _nb_group(gs, ge, qpos, qr, qrow, spos, sh, nh, order, nxt, leaf, start, count, bmin,
              bmax, box, sym, slack, periodic, out, o0, cap, qstart, qcnt, base,
              cj, co, px, py, pz, ph, po, ok):
    """Neighbour lists of the queries gs..ge-1 (one group): one tree walk for the group,
    candidates packed in ascending original index, then one pass per query with
    branch-free appends into out[o0 : o0 + cap]. Returns the number of slots used, or -1
    if the group does not fit (nothing is recorded then)."""
    lo0, lo1, lo2, hi0, hi1, hi2, R = group_box(gs, ge, qpos, qr)
    L0 = box[0]
    L1 = box[1]
    L2 = box[2]
    nc = group_walk(lo0, lo1, lo2, hi0, hi1, hi2, R, spos, sh, nh, order, nxt, leaf, start,
                    count, bmin, bmax, box, slack, cj, co)
    if nc <= -2:
        return nc
    # pack candidates in ascending original index (then every list comes out sorted)
    sort_candidates(co, cj, nc)
    for k in range(nc):
        j = cj[k]
        px[k] = spos[j, 0]
        py[k] = spos[j, 1]
        pz[k] = spos[j, 2]
        ph[k] = sh[j] if sym else 0.0
        po[k] = order[j]
    used = 0
    for k in range(gs, ge):
        if used + nc > cap:
            return -1
        q0 = qpos[k, 0]
        q1 = qpos[k, 1]
        q2 = qpos[k, 2]
        ri = qr[k]
        w = o0 + used
        m = 0
        if periodic:
            for c in range(nc):
                dx = px[c] - q0
                dx -= L0 * np.floor(dx / L0 + 0.5) if L0 > 0.0 else 0.0
                dy = py[c] - q1
                dy -= L1 * np.floor(dy / L1 + 0.5) if L1 > 0.0 else 0.0
                dz = pz[c] - q2
                dz -= L2 * np.floor(dz / L2 + 0.5) if L2 > 0.0 else 0.0
                rr = ri if ri > ph[c] else ph[c]
                ok[c] = dx * dx + dy * dy + dz * dz < rr * rr
        else:
            for c in range(nc):
                dx = px[c] - q0
                dy = py[c] - q1
                dz = pz[c] - q2
                rr = ri if ri > ph[c] else ph[c]
                ok[c] = dx * dx + dy * dy + dz * dz < rr * rr
        for c in range(nc):
            out[w + m] = po[c]
            m += ok[c]
        r = qrow[k]
        qstart[r] = base + w
        qcnt[r] = m
        used += m
    return used


@njit(cache=True, inline="always")
def wave_next(c, p, B, nchunk, ng):
    """(group, position) that chunk c handles next from position p on: chunk c owns the
    blocks of B consecutive groups c, c + nchunk, c + 2 nchunk, ...; group -1 when done."""
    while True:
        blk = c + (p // B) * nchunk
        g = blk * B + p % B
        if blk * B >= ng:
            return -1, p
        if g >= ng or g >= (blk + 1) * B:
            p = (p // B + 1) * B
            continue
        return g, p


@njit(cache=True, parallel=True)
def _nb_wave(nchunk, B, gof, qpos, qr, qrow, spos, sh, nh, order, nxt, leaf, start, count,
             bmin, bmax, box, sym, slack, out, cap, base, gnext, ccap, qstart, qcnt):
    """One wave: chunk c handles blocks of B groups c, c + nchunk, ... from position
    gnext[c] on, appending into out[c * cap : (c + 1) * cap]; stops when full."""
    ng = gof.shape[0] - 1
    periodic = box[0] > 0.0 or box[1] > 0.0 or box[2] > 0.0
    for c in prange(nchunk):
        if gnext[c] < 0:
            continue
        n = max(ccap[c], 64)
        cj = np.empty(n, dtype=np.int64)
        co = np.empty(n, dtype=np.int64)
        px = np.empty(n)
        py = np.empty(n)
        pz = np.empty(n)
        ph = np.empty(n)
        po = np.empty(n, dtype=np.int64)
        ok = np.empty(n, dtype=np.int64)
        used = 0
        p = gnext[c]
        while True:
            g, p = wave_next(c, p, B, nchunk, ng)
            if g < 0:
                gnext[c] = -1
                break
            u = _nb_group(gof[g], gof[g + 1], qpos, qr, qrow, spos, sh, nh, order, nxt, leaf,
                          start, count, bmin, bmax, box, sym, slack, periodic, out,
                          c * cap + used, cap - used, qstart, qcnt, base,
                          cj, co, px, py, pz, ph, po, ok)
            if u <= -2:
                n = max(2 * n, -u)
                cj = np.empty(n, dtype=np.int64)
                co = np.empty(n, dtype=np.int64)
                px = np.empty(n)
                py = np.empty(n)
                pz = np.empty(n)
                ph = np.empty(n)
                po = np.empty(n, dtype=np.int64)
                ok = np.empty(n, dtype=np.int64)
                continue
            if u < 0:
                gnext[c] = p
                break
            used += u
            p += 1
        ccap[c] = n


@njit(cache=True, parallel=True)
def _nb_assemble(flat, qstart, qcnt):
    m = qcnt.shape[0]
    off = np.empty(m + 1, dtype=np.int64)
    off[0] = 0
    for i in range(m):
        off[i + 1] = off[i] + qcnt[i]
    idx = np.empty(off[m], dtype=np.int64)
    for i in prange(m):
        s = qstart[i]
        o = off[i]
        for k in range(qcnt[i]):
            idx[o + k] = flat[s + k]
    return off, idx


@njit(cache=True)
def _query_groups(q, r, gmax):
    """Consecutive (Morton-sorted) queries into groups of <= gmax whose box side stays
    below twice their largest radius."""
    m = q.shape[0]
    gof = np.empty(m + 1, dtype=np.int64)
    gof[0] = 0
    ng = 0
    s = 0
    lo = q[0].copy()
    hi = q[0].copy()
    R = r[0]
    for k in range(1, m):
        Rn = max(R, r[k])
        ext = 0.0
        for d in range(3):
            e = max(hi[d], q[k, d]) - min(lo[d], q[k, d])
            ext = max(ext, e)
        if k - s >= gmax or ext > 2.0 * Rn:
            ng += 1
            gof[ng] = k
            s = k
            for d in range(3):
                lo[d] = q[k, d]
                hi[d] = q[k, d]
            R = r[k]
        else:
            for d in range(3):
                lo[d] = min(lo[d], q[k, d])
                hi[d] = max(hi[d], q[k, d])
            R = Rn
    ng += 1
    gof[ng] = m
    return gof[: ng + 1].copy()


GROUP_MAX = 32  # queries per group walk (measured best of 8-64 at N = 1e5)
_EST = {"gather": 128.0, "sym": 96.0, "within": 80.0, "sym_density": 96.0}


def query_slack(tree: Tree, qpos, boxa) -> float:
    """Absolute slack added to walk radii (covers round-off of the box gaps): 1e-12 times
    the largest |coordinate| of the root box and the queries, or the largest period."""
    return 1e-12 * _abs_scale(tree.bmin[0], tree.bmax[0], qpos, boxa)


@njit(cache=True)
def _abs_scale(lo, hi, qpos, boxa):
    """max(|lo|, |hi|, |qpos|, boxa) over all entries (one pass; 4 numpy reductions took
    ~10 us at the few queries of an individual-step substep)."""
    s = 0.0
    for k in range(lo.shape[0]):
        s = max(s, abs(lo[k]), abs(hi[k]))
    for i in range(qpos.shape[0]):
        for k in range(qpos.shape[1]):
            s = max(s, abs(qpos[i, k]))
    for k in range(boxa.shape[0]):
        s = max(s, boxa[k])
    return s


def run_waves(wave, ngroups, m, nrows, kind):
    """Drive a grouped query kernel in waves.  ``wave(nchunk, B, buf, cap, base, gnext, ccap,
    qstart, qcnt)`` (a parallel Numba function with its other arguments bound) appends each
    group's rows to its chunk's slice of ``buf`` until the slice is full; waves repeat with
    a doubled slice until every chunk is done.  Returns the CSR ``(offsets, idx)`` of the
    ``nrows`` rows (row r = the entries recorded at qstart[r], qcnt[r])."""
    nthreads = get_num_threads()
    # Chunk c takes blocks of B consecutive groups c, c + nchunk, ...; prange hands each
    # thread a contiguous run of chunks.  Blocks of 4 keep a chunk's walks close in the tree
    # (N = 1e5 Evrard density: 169 against 172 ms with B = 1), but with few blocks per chunk
    # the threads' shares differ by a whole block and by where the costly groups fall: the
    # protostar at full N (96-150 groups) took 13-26% longer in density on 2 threads.
    # Results do not depend on B (rows are assembled by query).
    B = 4 if ngroups >= 512 * nthreads else 1
    nblk = (ngroups + B - 1) // B
    nchunk = max(1, min(nblk, 8 * nthreads))
    cap = int(_EST[kind] * m / nchunk) + 4096
    gnext = np.zeros(nchunk, dtype=np.int64)
    ccap = np.full(nchunk, 1024, dtype=np.int64)
    qstart = np.zeros(nrows, dtype=np.int64)
    qcnt = np.zeros(nrows, dtype=np.int64)
    bufs = []
    base = 0
    while True:
        buf = np.empty(nchunk * cap, dtype=np.int64)
        wave(nchunk, B, buf, cap, base, gnext, ccap, qstart, qcnt)
        bufs.append(buf)
        base += buf.shape[0]
        if np.all(gnext < 0):
            break
        cap *= 2
    flat = bufs[0] if len(bufs) == 1 else np.concatenate(bufs)
    off, idx = _nb_assemble(flat, qstart, qcnt)
    if m:
        _EST[kind] = max(8.0, 1.25 * idx.shape[0] / m)
    return off, idx


def _nb_run(tree: Tree, gof, qpos, qr, qrow, sym, nh, boxa, nrows, kind):
    slack = query_slack(tree, qpos, boxa)

    def wave(nchunk, B, buf, cap, base, gnext, ccap, qstart, qcnt):
        _nb_wave(nchunk, B, gof, qpos, qr, qrow, tree.spos, tree.sh, nh, tree.order, tree.next,
                 tree.leaf, tree.start, tree.count, tree.bmin, tree.bmax, boxa, sym, slack,
                 buf, cap, base, gnext, ccap, qstart, qcnt)
    return run_waves(wave, gof.shape[0] - 1, qpos.shape[0], nrows, kind)


def neighbours_gather(tree: Tree, pos, query_pos, radius, box=None):
    """All particles j with |x_j - q_i| < radius[i] for each query point q_i.

    ``pos`` must be the positions the tree was built from (the tree's sorted copy is used).
    ``box`` (3,) periodic period per axis, 0 = open; minimum-image distances where > 0.
    Returns CSR ``(offsets (M+1,) int64, idx int64)``; idx ascending within each query.
    Queries are Morton-sorted and grouped (``_query_groups``); one tree walk per group.
    """
    if pos is not None and np.shape(pos)[0] != tree.n:
        raise ValueError("pos does not match the tree (rebuild the tree after moving particles)")
    q = np.ascontiguousarray(query_pos, dtype=np.float64).reshape(-1, 3)
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, dtype=np.float64), (q.shape[0],)))
    check_finite("query_pos", q)
    check_finite("radius", r)
    boxa = _box_arr(box)
    m = q.shape[0]
    if m == 0:
        return np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    keys = query_keys(q, tree)
    perm = np.argsort(keys, kind="stable").astype(np.int64)
    qs = np.ascontiguousarray(q[perm])
    rs = np.ascontiguousarray(np.abs(r[perm]))
    gof = _query_groups(qs, rs, GROUP_MAX)
    nh = np.zeros(tree.n_nodes)
    return _nb_run(tree, gof, qs, rs, perm, False, nh, boxa, m, "gather")


def neighbours_symmetric(tree: Tree, pos, h, box=None):
    """For each particle i all j (i included) with r_ij < max(h_i, h_j).

    ``h`` is the support radius per particle (original order); node maxima are refreshed
    here (``tree_set_hmax``). Returns CSR ``(offsets (N+1,), idx)`` indexed by original
    particle index, idx ascending within each list. Groups of Morton-consecutive
    particles share one tree walk (node test: box gap < max(H_group, hmax_node)).
    """
    if pos is not None and np.shape(pos)[0] != tree.n:
        raise ValueError("pos does not match the tree (rebuild the tree after moving particles)")
    h = np.asarray(h, dtype=np.float64)
    check_finite("h", np.broadcast_to(h, (tree.n,)))
    tree_set_hmax(tree, h)
    boxa = _box_arr(box)
    gof = _query_groups(tree.spos, tree.sh, GROUP_MAX)
    return _nb_run(tree, gof, tree.spos, tree.sh, tree.order, True, tree.hmax, boxa, tree.n, "sym")


def neighbours_symmetric_subset(tree: Tree, h, targets, box=None):
    """``neighbours_symmetric`` rows for the particles ``targets`` (original indices) only.

    Returns ``(rows, offsets, idx)``: ``rows`` = the same particles in tree (Morton) order,
    row a (idx ascending, i included) lists every j with r_ij < max(h_i, h_j) for
    particle rows[a].  The same grouped walk as the full query, run over the subset's
    groups only, so the cost scales with the subset (individual time steps) and each row
    equals the full query's row for that particle.
    """
    h = np.asarray(h, dtype=np.float64)
    check_finite("h", np.broadcast_to(h, (tree.n,)))
    tree_set_hmax(tree, h)
    boxa = _box_arr(box)
    inv = np.empty(tree.n, dtype=np.int64)
    inv[tree.order] = np.arange(tree.n, dtype=np.int64)
    slots = np.ascontiguousarray(np.sort(inv[np.asarray(targets, dtype=np.int64)]))
    m = slots.shape[0]
    rows = np.ascontiguousarray(tree.order[slots])
    if m == 0:
        return rows, np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    qs = np.ascontiguousarray(tree.spos[slots])
    rs = np.ascontiguousarray(tree.sh[slots])
    gof = _query_groups(qs, rs, GROUP_MAX)
    off, idx = _nb_run(tree, gof, qs, rs, np.arange(m, dtype=np.int64), True, tree.hmax, boxa,
                       m, "sym")
    return rows, off, idx



# ------------------------------------------------------------------ symmetric rows from gather lists
@njit(cache=True, inline="always")
def _d2(pos, i, j, box, periodic):
    """|x_j - x_i|^2 with the arithmetic of the tree queries (minimum image as in _nb_group)."""
    dx = pos[j, 0] - pos[i, 0]
    dy = pos[j, 1] - pos[i, 1]
    dz = pos[j, 2] - pos[i, 2]
    if periodic:
        dx -= box[0] * np.floor(dx / box[0] + 0.5) if box[0] > 0.0 else 0.0
        dy -= box[1] * np.floor(dy / box[1] + 0.5) if box[1] > 0.0 else 0.0
        dz -= box[2] * np.floor(dz / box[2] + 0.5) if box[2] > 0.0 else 0.0
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, parallel=True)
def _within_count(pos, h, targets, coffs, cidx, box, periodic, cnt):
    """Row a (particle targets[a]): how many candidates lie within h of it."""
    for a in prange(targets.shape[0]):
        i = targets[a]
        hi2 = h[i] * h[i]
        c = 0
        for k in range(coffs[a], coffs[a + 1]):
            if _d2(pos, i, cidx[k], box, periodic) < hi2:
                c += 1
        cnt[a] = c


@njit(cache=True, parallel=True)
def _within_fill(pos, h, targets, coffs, cidx, box, periodic, goffs, gidx):
    for a in prange(targets.shape[0]):
        i = targets[a]
        hi2 = h[i] * h[i]
        w = goffs[a]
        for k in range(coffs[a], coffs[a + 1]):
            j = cidx[k]
            if _d2(pos, i, j, box, periodic) < hi2:
                gidx[w] = j
                w += 1


def within_from_candidates(pos, h, targets, cand_offs, cand_idx, box=None):
    """``neighbours_gather(tree, pos, pos[targets], h[targets])`` rows (all j with
    r_ij < h_i, ascending) from candidate lists that contain them (row a belongs to
    particle targets[a]), e.g. the density solver's gather at 1.2 h."""
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    targets = np.ascontiguousarray(targets, dtype=np.int64)
    boxa = _box_arr(box)
    periodic = bool(np.any(boxa > 0.0))
    coffs = np.asarray(cand_offs, dtype=np.int64)
    cidx = np.asarray(cand_idx, dtype=np.int64)
    m = targets.shape[0]
    cnt = np.empty(m, dtype=np.int64)
    _within_count(pos, h, targets, coffs, cidx, boxa, periodic, cnt)
    goffs = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(cnt, out=goffs[1:])
    gidx = np.empty(int(goffs[-1]), dtype=np.int64)
    _within_fill(pos, h, targets, coffs, cidx, boxa, periodic, goffs, gidx)
    return goffs, gidx


@njit(cache=True, parallel=True)
def _transpose(goffs, gidx, n, nchunk):
    """CSR transpose: row j lists every i with j in row i, ascending.  The rows i are cut
    into nchunk contiguous ranges counted and filled in parallel; within row j, range c's
    entries come before range c + 1's, so the result is the serial one for any nchunk."""
    cnt = np.zeros((nchunk, n), dtype=np.int64)
    for c in prange(nchunk):
        i0 = c * n // nchunk
        i1 = (c + 1) * n // nchunk
        for k in range(goffs[i0], goffs[i1]):
            cnt[c, gidx[k]] += 1
    toffs = np.empty(n + 1, dtype=np.int64)
    run = 0
    for j in range(n):
        toffs[j] = run
        for c in range(nchunk):
            t = cnt[c, j]
            cnt[c, j] = run    # now: where range c's entries of row j start
            run += t
    toffs[n] = run
    tidx = np.empty(run, dtype=np.int64)
    for c in prange(nchunk):
        i0 = c * n // nchunk
        i1 = (c + 1) * n // nchunk
        for i in range(i0, i1):
            for k in range(goffs[i], goffs[i + 1]):
                j = gidx[k]
                tidx[cnt[c, j]] = i
                cnt[c, j] += 1
    return toffs, tidx


@njit(cache=True, parallel=True)
def _union_rows(goffs, gidx, toffs, tidx, out_offs, out, count_only):
    """Row i = sorted union of gather row i and transposed row i (both ascending)."""
    n = goffs.shape[0] - 1
    for i in prange(n):
        a = goffs[i]
        ae = goffs[i + 1]
        b = toffs[i]
        be = toffs[i + 1]
        w = out_offs[i]
        m = 0
        while a < ae or b < be:
            if b >= be or (a < ae and gidx[a] < tidx[b]):
                v = gidx[a]
                a += 1
            elif a >= ae or tidx[b] < gidx[a]:
                v = tidx[b]
                b += 1
            else:
                v = gidx[a]
                a += 1
                b += 1
            if not count_only:
                out[w + m] = v
            m += 1
        if count_only:
            out[i] = m


def symmetric_from_candidates(pos, h, cand_offs, cand_idx, box=None):
    """``neighbours_symmetric`` rows (all j, i included, with r_ij < max(h_i, h_j); ascending
    index) built from per-particle candidate lists that contain every j with r_ij < h_i
    (e.g. the density solver's gather at 1.2 h): j is in row i iff r_ij < h_i (row i of the
    filtered candidates) or r_ij < h_j (row j, transposed).  Same rows as the tree query,
    without a second tree walk (shared neighbour search, issue 11)."""
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    n = h.shape[0]
    goffs, gidx = within_from_candidates(pos, h, np.arange(n, dtype=np.int64), cand_offs, cand_idx, box)
    return symmetric_from_gather(goffs, gidx)


def symmetric_from_gather(goffs, gidx):
    """``neighbours_symmetric`` rows from the gather rows of every particle (row i: all j,
    ascending, with r_ij < h_i; e.g. the lists ``density.compute_density`` returns): row i
    of the result is the sorted union of gather row i and the transpose's row i."""
    goffs = np.asarray(goffs, dtype=np.int64)
    gidx = np.asarray(gidx, dtype=np.int64)
    n = goffs.shape[0] - 1
    toffs, tidx = _transpose(goffs, gidx, n, max(1, min(get_num_threads(), n)))
    ucnt = np.empty(n, dtype=np.int64)
    _union_rows(goffs, gidx, toffs, tidx, goffs, ucnt, True)
    uoffs = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(ucnt, out=uoffs[1:])
    uidx = np.empty(int(uoffs[-1]), dtype=np.int64)
    _union_rows(goffs, gidx, toffs, tidx, uoffs, uidx, False)
    return uoffs, uidx


@njit(cache=True, parallel=True)
def _extra_pairs(goffs, gidx, flags, foffs, ej, ei):
    """The flagged entries as pairs (j, i) = (row that needs i, i), in row-i order."""
    n = goffs.shape[0] - 1
    for i in prange(n):
        w = foffs[i]
        if foffs[i + 1] == w:
            continue
        for k in range(goffs[i], goffs[i + 1]):
            if flags[k]:
                ej[w] = gidx[k]
                ei[w] = i
                w += 1


@njit(cache=True)
def _extra_csr(ej, ei, n):
    """Counting sort of the pairs (j, i) by row j, stable (ascending i within a row)."""
    eoffs = np.zeros(n + 1, dtype=np.int64)
    for t in range(ej.shape[0]):
        eoffs[ej[t] + 1] += 1
    for j in range(n):
        eoffs[j + 1] += eoffs[j]
    cur = eoffs[:n].copy()
    eidx = np.empty(ej.shape[0], dtype=np.int64)
    for t in range(ej.shape[0]):
        j = ej[t]
        eidx[cur[j]] = ei[t]
        cur[j] += 1
    return eoffs, eidx


def extra_rows(goffs, gidx, flags, nflag):
    """The one-sided neighbours that gather rows lack: row j lists every i (ascending)
    with j in gather row i (r_ij < h_i) but i not in gather row j (r_ij >= h_j), from the
    flags of the gather entries (``hydro._divcurl_packed`` sets them while it walks the
    gather rows).  Gather row i followed by extra row i is the symmetric row i (every j
    with r_ij < max(h_i, h_j)): the sets of ``symmetric_from_gather`` (tested), another
    order within a row, without its CSR transpose and merge (only the ~5% of entries
    that are one-sided move)."""
    n = goffs.shape[0] - 1
    foffs = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(nflag, out=foffs[1:])
    ej = np.empty(int(foffs[-1]), dtype=np.int64)
    ei = np.empty(int(foffs[-1]), dtype=np.int64)
    _extra_pairs(goffs, gidx, flags, foffs, ej, ei)
    return _extra_csr(ej, ei, n)


@njit(cache=True, parallel=True)
def _active_flags(goffs, gidx, active, rowof, pos, h, box, flags):
    """flags[k] = 1 for entry k = particle i of gather row b (particle j = active[b]) when
    i is active, i != j and j is not in i's own gather row: r2 >= h_i^2, with r2 computed
    as ``density._dens_group`` does for query i (x_j - x_i, floor minimum image), so it is
    bitwise the decision that built row i."""
    m = active.shape[0]
    L0 = box[0]
    L1 = box[1]
    L2 = box[2]
    periodic = L0 > 0.0 or L1 > 0.0 or L2 > 0.0
    for b in prange(m):
        j = active[b]
        xj = pos[j, 0]
        yj = pos[j, 1]
        zj = pos[j, 2]
        for k in range(goffs[b], goffs[b + 1]):
            i = gidx[k]
            dx = xj - pos[i, 0]
            dy = yj - pos[i, 1]
            dz = zj - pos[i, 2]
            if periodic:
                dx -= L0 * np.floor(dx / L0 + 0.5) if L0 > 0.0 else 0.0
                dy -= L1 * np.floor(dy / L1 + 0.5) if L1 > 0.0 else 0.0
                dz -= L2 * np.floor(dz / L2 + 0.5) if L2 > 0.0 else 0.0
            r2 = dx * dx + dy * dy + dz * dz
            hi = h[i]
            flags[k] = (rowof[i] >= 0) & (i != j) & (r2 >= hi * hi)


@njit(cache=True, parallel=True)
def _active_extra(goffs, gidx, xoffs, xidx, active, rowof, flags):
    """Extra rows: row a = xidx's row a, then every flagged (row a needs active[b]) in b
    order (ascending particle index)."""
    m = active.shape[0]
    nf = np.zeros(m + 1, dtype=np.int64)
    for b in prange(m):
        c = 0
        for k in range(goffs[b], goffs[b + 1]):
            c += flags[k]
        nf[b + 1] = c
    for b in range(m):
        nf[b + 1] += nf[b]
    pa = np.empty(nf[m], dtype=np.int64)   # the flagged pairs (row a, particle j), b order
    for b in prange(m):
        w = nf[b]
        j = active[b]
        for k in range(goffs[b], goffs[b + 1]):
            if flags[k]:
                pa[w] = rowof[gidx[k]]
                w += 1
    cnt = np.zeros(m + 1, dtype=np.int64)
    for t in range(pa.shape[0]):
        cnt[pa[t] + 1] += 1
    eoffs = np.empty(m + 1, dtype=np.int64)
    eoffs[0] = 0
    for a in range(m):
        eoffs[a + 1] = eoffs[a] + (xoffs[a + 1] - xoffs[a]) + cnt[a + 1]
    enbr = np.empty(eoffs[m], dtype=np.int64)
    cur = np.empty(m, dtype=np.int64)
    for a in prange(m):
        w = eoffs[a]
        for k in range(xoffs[a], xoffs[a + 1]):
            enbr[w] = xidx[k]
            w += 1
        cur[a] = w
    b = 0
    for t in range(pa.shape[0]):   # stable: ascending j within each row
        while nf[b + 1] <= t:
            b += 1
        a = pa[t]
        enbr[cur[a]] = active[b]
        cur[a] += 1
    return eoffs, enbr


def symmetric_active_rows(gather_rows, extra_inactive, active, pos, h, box=None):
    """The symmetric rows (every j with r_ij < max(h_i, h_j)) of the particles ``active``
    (ascending original indices) as gather row + extra row, without a tree walk.

    ``gather_rows`` = (offsets, idx): row a = every j with r_ij < h_i of i = active[a]
    (``density.compute_density``'s ``lists_out``); ``extra_inactive`` = its ``extra_out``:
    the inactive j with h_i <= r_ij < h_j.  The active j with h_i <= r_ij < h_j are those
    whose own gather row holds i but that are not in row i (found by transposing the
    gather rows; ``pos`` and ``h`` = the positions and the solved support radii the rows
    were built with, ``box`` the period).  Returns ``(eoffs, enbr)``: extra row a = the inactive ones, then the
    active ones, each ascending; gather row a followed by extra row a holds exactly the
    set of ``neighbours_symmetric_subset``'s row for that particle (tested)."""
    goffs, gidx = gather_rows
    xoffs, xidx = extra_inactive
    active = np.ascontiguousarray(active, dtype=np.int64)
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    m = active.shape[0]
    rowof = np.full(pos.shape[0], -1, dtype=np.int64)
    rowof[active] = np.arange(m, dtype=np.int64)
    flags = np.empty(gidx.shape[0], dtype=np.uint8)
    _active_flags(goffs, gidx, active, rowof, pos, h, _box_arr(box), flags)
    return _active_extra(goffs, gidx, xoffs, xidx, active, rowof, flags)


@njit(cache=True, parallel=True)
def _concat_fill(o1, i1, o2, i2, off, out):
    for a in prange(off.shape[0] - 1):
        w = off[a]
        for k in range(o1[a], o1[a + 1]):
            out[w] = i1[k]
            w += 1
        for k in range(o2[a], o2[a + 1]):
            out[w] = i2[k]
            w += 1


def concat_rows(o1, i1, o2, i2):
    """CSR rows a of (o1, i1) followed by rows a of (o2, i2)."""
    o1 = np.asarray(o1, dtype=np.int64)
    o2 = np.asarray(o2, dtype=np.int64)
    off = o1 + o2
    out = np.empty(int(off[-1]), dtype=np.int64)
    _concat_fill(o1, np.asarray(i1, dtype=np.int64), o2, np.asarray(i2, dtype=np.int64), off, out)
    return off, out


@njit(cache=True)
def remap_csr(q, offs, idx, keep, n_old):
    """Gather rows ``(q, offs, idx)`` over ``n_old`` particles -> the same rows over the
    survivors ``keep`` (ascending old indices): rows of removed queries and entries of
    removed particles dropped, the rest renumbered, order kept (one serial pass)."""
    new = np.full(n_old, -1, dtype=np.int64)
    for k in range(keep.shape[0]):
        new[keep[k]] = k
    m = 0
    for a in range(q.shape[0]):
        if new[q[a]] >= 0:
            m += 1
    q2 = np.empty(m, dtype=np.int64)
    offs2 = np.zeros(m + 1, dtype=np.int64)
    idx2 = np.empty(idx.shape[0], dtype=np.int64)
    r = 0
    w = 0
    for a in range(q.shape[0]):
        if new[q[a]] < 0:
            continue
        q2[r] = new[q[a]]
        for p in range(offs[a], offs[a + 1]):
            j = new[idx[p]]
            if j >= 0:
                idx2[w] = j
                w += 1
        r += 1
        offs2[r] = w
    return q2, offs2, idx2[:w].copy()
