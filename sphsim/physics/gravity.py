"""Self-gravity: Barnes-Hut tree walk (monopole + quadrupole) and exact direct summation.

Softening (Springel 2005, MNRAS 364, 1105, eq. 4; GADGET-2): the potential of a point
mass m is ``phi = G m W2(u) / h`` with ``h = 2.8 eps`` (``eps`` the Plummer-equivalent
softening length), ``u = r / h`` and

    W2 = 16/3 u^2 - 48/5 u^4 + 32/5 u^5 - 14/5                       0 <= u < 1/2
    W2 = 1/(15 u) + 32/3 u^2 - 16 u^3 + 48/5 u^4 - 32/15 u^5 - 16/5  1/2 <= u < 1
    W2 = -1/u                                                         u >= 1

i.e. exactly Newtonian for r >= h. A pair (i, j) uses ``eps_ij = max(eps_i, eps_j)``.
Coincident particles (r = 0) exert no force on each other; with eps = 0 their (infinite)
mutual potential is skipped.

Tree walk (Barnes & Hut 1986, with group walks as in Barnes 1990): targets are taken in
groups of Morton-consecutive leaves holding <= ``TUNE['group']`` = 32 particles in total
(<= N / 64 for small N; single leaves below N = 128);
one interaction list is built per group and evaluated for all its particles (targets in
the SIMD-friendly inner loops). For an active subset (individual time steps) a group
holds <= 32 active particles and its box is theirs alone (``TUNE['tight']``). A node is
accepted as a multipole if

    d > s l / theta + delta        and the node's box and the target group's box are
                                   further apart than 2.8 max(eps_group, eps_node)

where ``d`` is the distance from the node's centre of mass to the target group's tight
bounding box, ``l`` the side of the node's geometric cell, ``s = 1`` in 3D (pytreegrav's
criterion, but measured from the group box, hence 1.4-2.5x smaller errors than pytreegrav
at equal theta), 1.25 in 2D; ``s = 2/sqrt(3)`` for single-point walks (``gravity_tree_at``)
(theta = 0.7 meets rms 1e-3 / p99 6e-3 with quadrupoles) and ``delta`` the distance of
the centre of mass from the cell centre (the Barnes-Hut safeguard, as in pytreegrav and
GADGET's extra box test: a target inside or next to a node's box always opens it).
Accepted nodes contribute (Hernquist 1987, eqs. 2-3 with traceless Q_ab =
sum m (3 x_a x_b - r^2 delta_ab), x = target - com)

    phi = -G M / r - G (x.Q.x) / (2 r^5)
    a   = -G M x / r^3 + G [ Q.x / r^5 - 5 (x.Q.x) x / (2 r^7) ].

2D runs use the same 1/r^2 law in the z = 0 plane. Walk and sums are in a fixed order,
so results are identical for any number of threads; a particle's interaction list does
not depend on which other particles are active (nor, with float64 sums, its result).

Engine notes (docs/performance.md): the walk reads one packed row per node
(``_walk_rows``: box, com, the opening radius l/theta + delta precomputed per call); the
sums use fused multiply-adds (``fastmath={"contract"}`` only, no reassociation); groups
run in interleaved chunks with dynamic scheduling (chunk size 1), so nothing in the
parallel function may be an array expression (it would be scheduled element by element).
Group walks with >= 8 active targets sum the accepted cells and the Newtonian particle
pairs in float32 (``_interact_g32``: twice the SIMD lanes), with lengths relative to the
group box's corner in units of a power of two >= its span, the expansion written with
unit vectors, and partial sums flushed into float64 every 32 terms; nodes and pairs
closer to the box than span / 16 (where those coordinates would lose > 1e-5 of the
distance), softened pairs, and any group whose float32 sums overflow are summed in
float64. The float32 results differ from float64 by ~1e-6 rms (tested), 100x below the
tree's own error at theta = 0.3; ``TUNE['float32'] = False`` gives the float64 sums
everywhere (bitwise the code before float32 sums). Groups with fewer active targets
(individual time steps) are summed in float64: padded float32 lanes cost more there.
"""
from __future__ import annotations

import math

import numpy as np
import numba
from numba import njit, prange, get_num_threads

from .parallel import SMALL_ELEMENTWISE, one_thread
from .tree import Tree, build_tree, check_finite, node_max, _gather, grid_range, local_grid, reach_candidates

# the only fast-math flag used: fused multiply-add contraction (fewer roundings, ~7% faster
# on the gravity sums; no reassociation, so the summation order and the bitwise
# independence of thread count and active set are kept)
CONTRACT = {"contract"}

H_FACTOR = 2.8  # spline support h = 2.8 eps (Springel 2005)
BLOCK32 = 32  # float32 terms summed before each flush into the float64 totals (_flush32)

THETA_WARN = 1.0
# target group size (particles per shared walk), the largest opened node summed directly
# instead of descended (measured at N = 1e5, docs/performance.md), and float32 sums of the
# Newtonian interactions in groups with >= 8 active targets (``_interact_g32``; False: float64)
TUNE = {"group": 32, "pp_max": 8, "float32": True, "tight": True}
# cell size used in the opening test = OPEN_SCALE x geometric side; theta = 0.7 meets
# rms <= 1e-3, p99 <= 6e-3 with quadrupoles (docs/accuracy.md). Group walks: 1 (the group
# box makes the test conservative); single-point walks (gravity_tree_at): 2/sqrt(3)
OPEN_SCALE = 1.0
OPEN_SCALE_POINTS = 1.1547005383792515
OPEN_SCALE_2D = 1.25  # 2D: in-plane cancellations make relative errors larger


def theta_warning(theta: float):
    """Warning text for an opening angle above 1 (None when theta <= 1)."""
    if theta is None or theta <= THETA_WARN:
        return None
    return (f"physics.gravity.theta = {theta:g} > 1: force errors of tens of percent on single "
            "particles are expected (measured: at theta >= 1.4 single-particle errors reach "
            "40-200% even with quadrupoles); see docs/accuracy.md. Use theta <= 0.7 for "
            "quantitative work.")


def _check_theta(theta, multipole):
    if not (np.isfinite(theta) and theta > 0):
        raise ValueError(f"theta must be a finite number > 0 (try 0.7), got {theta}")
    if multipole not in (1, 2):
        raise ValueError(f"multipole must be 1 (monopole) or 2 (quadrupole), got {multipole}")


@njit(cache=True)
def _eps_ok(e):
    for i in range(e.shape[0]):
        if not (np.isfinite(e[i]) and e[i] >= 0.0):
            return False
    return True


def _check_eps(eps, n, name="eps"):
    if isinstance(eps, np.ndarray) and eps.dtype == np.float64 and eps.shape == (n,) and eps.flags.c_contiguous:
        e = eps   # the engine's own arrays: no copy, one compiled check
    else:
        e = np.ascontiguousarray(np.broadcast_to(np.asarray(eps, dtype=np.float64), (n,)))
    if not _eps_ok(e):
        raise ValueError(f"{name} (softening) must be finite and >= 0")
    return e


# ----------------------------------------------------------------------------- kernels
@njit(cache=True, inline="always")
def _pair(r2, h):
    """Spline-softened (fac, w): acc += m * fac * (x_j - x_i), pot += m * w (G = 1)."""
    if r2 <= 0.0:
        if h > 0.0:
            return 0.0, -2.8 / h
        return 0.0, 0.0
    if r2 >= h * h:
        rinv = 1.0 / np.sqrt(r2)
        return rinv * rinv * rinv, -rinv
    r = np.sqrt(r2)
    hinv = 1.0 / h
    u = r * hinv
    h3 = hinv * hinv * hinv
    if u < 0.5:
        u2 = u * u
        fac = h3 * (32.0 / 3.0 + u2 * (32.0 * u - 38.4))
        w = hinv * (-2.8 + u2 * (16.0 / 3.0 + u2 * (6.4 * u - 9.6)))
    else:
        u2 = u * u
        fac = h3 * (64.0 / 3.0 - 48.0 * u + 38.4 * u2 - 32.0 / 3.0 * u2 * u
                    - 1.0 / 15.0 / (u2 * u))
        w = hinv * (-3.2 + 1.0 / 15.0 / u + u2 * (32.0 / 3.0 + u * (-16.0 + u * (9.6 - 32.0 / 15.0 * u))))
    return fac, w


@njit(cache=True)
def _walk(g0, g1, g2, G0, G1, G2, geps, self_leaf, theta, nxt, leaf, bmin, bmax, com,
          epsmax, centre, half, cells, leafs):
    """Interaction lists of a target box [g, G]: accepted nodes and opened leaves."""
    nn = nxt.shape[0]
    nc = 0
    nl = 0
    nd = 0
    itheta = 1.0 / theta
    # room for every node (see _walk_g: no array reassignment inside the loop)
    if cells.shape[0] < nn:
        cells = np.empty(nn, dtype=np.int64)
    if leafs.shape[0] < nn:
        leafs = np.empty(nn, dtype=np.int64)
    while nd < nn:
        if nd != self_leaf:
            # node box vs target box separation
            s2 = 0.0
            t = bmin[nd, 0] - G0
            if t > 0.0:
                s2 += t * t
            t = g0 - bmax[nd, 0]
            if t > 0.0:
                s2 += t * t
            t = bmin[nd, 1] - G1
            if t > 0.0:
                s2 += t * t
            t = g1 - bmax[nd, 1]
            if t > 0.0:
                s2 += t * t
            t = bmin[nd, 2] - G2
            if t > 0.0:
                s2 += t * t
            t = g2 - bmax[nd, 2]
            if t > 0.0:
                s2 += t * t
            e = geps if geps > epsmax[nd] else epsmax[nd]
            hs = 2.8 * e
            if s2 > 0.0 and s2 > hs * hs:
                # distance d from com to the target box; geometric cell side l and
                # offset delta of the com from the cell centre (as pytreegrav)
                d2 = 0.0
                dl2 = 0.0
                for a in range(3):
                    c = com[nd, a]
                    lo = g0 if a == 0 else (g1 if a == 1 else g2)
                    hi = G0 if a == 0 else (G1 if a == 1 else G2)
                    if c < lo:
                        d2 += (lo - c) * (lo - c)
                    elif c > hi:
                        d2 += (c - hi) * (c - hi)
                    dc = c - centre[nd, a]
                    dl2 += dc * dc
                lim = 2.0 * half[nd] * itheta + np.sqrt(dl2)
                lim2 = lim * lim
                if d2 > lim2:
                    cells[nc] = nd
                    nc += 1
                    nd = nxt[nd]
                    continue
        if leaf[nd]:
            leafs[nl] = nd
            nl += 1
            nd = nxt[nd]
        else:
            nd += 1
    return cells, nc, leafs, nl


@njit(cache=True, error_model="numpy")
def _interact(tx, ty, tz, teps, tid, nt, cells, nc, leafs, nl, spos, smass, seps, start,
              count, mass, com, quad, multipole, ax, ay, az, ph):
    """Accumulate (G = 1) accelerations/potentials of nt targets from the lists."""
    _cells64(tx, ty, tz, nt, cells, nc, mass, com, quad, multipole, ax, ay, az, ph, True)
    for k in range(nl):
        nd = leafs[k]
        s = start[nd]
        for j in range(s, s + count[nd]):
            sx = spos[j, 0]
            sy = spos[j, 1]
            sz = spos[j, 2]
            m = smass[j]
            ej = seps[j]
            for t in range(nt):
                if tid[t] == j:
                    continue
                dx = sx - tx[t]
                dy = sy - ty[t]
                dz = sz - tz[t]
                r2 = dx * dx + dy * dy + dz * dz
                e = teps[t] if teps[t] > ej else ej
                fac, w = _pair(r2, 2.8 * e)
                ax[t] += m * fac * dx
                ay[t] += m * fac * dy
                az[t] += m * fac * dz
                ph[t] += m * w


@njit(cache=True, parallel=True)
def _walk_rows(bmin, bmax, com, centre, half, epsmax, itheta):
    """The node data a group walk reads, one 11-double row per node (bmin, bmax, com, the
    opening radius lim = 2 half / theta + |com - centre| and 2.8 epsmax), so a visited
    node costs one or two cache lines instead of one per array, and no square root."""
    nn = bmin.shape[0]
    wk = np.empty((nn, 11))
    for nd in prange(nn):
        dl2 = 0.0
        for a in range(3):
            wk[nd, a] = bmin[nd, a]
            wk[nd, 3 + a] = bmax[nd, a]
            wk[nd, 6 + a] = com[nd, a]
            dc = com[nd, a] - centre[nd, a]
            dl2 += dc * dc
        wk[nd, 9] = 2.0 * half[nd] * itheta + np.sqrt(dl2)
        wk[nd, 10] = 2.8 * epsmax[nd]
    return wk


@njit(cache=True, error_model="numpy")
def _walk_g(g0, g1, g2, G0, G1, G2, geps, pp_max, nxt, leaf, count, wk, cells, leafs, lim2):
    """Interaction lists of a target box [g, G] (node data from ``_walk_rows``): accepted
    nodes (multipoles) and particle nodes (leaves, or any opened node holding <= pp_max
    particles: summed directly).

    Storage classes (the lists themselves do not depend on lim2): a cell whose centre of
    mass lies within sqrt(lim2) of the box is stored as -(nd + 1) (summed in float64); a
    particle node beyond every pair's spline support is stored as -(nd + 1) (Newtonian,
    summed in float32) unless it lies within sqrt(lim2) of the box (then stored as nd,
    summed in float64 with the masks, which do not fire)."""
    nn = nxt.shape[0]
    nc = 0
    nl = 0
    nd = 0
    hg = 2.8 * geps
    # room for every node in either list (a node enters at most one list, once): no
    # capacity test and no array reassignment inside the walk (a reassigned array costs
    # reference-count updates at every step of the loop: measured 1.8x slower walks, 3.7x
    # with large softening lengths, than these preallocated lists)
    if cells.shape[0] < nn:
        cells = np.empty(nn, dtype=np.int64)
    if leafs.shape[0] < nn:
        leafs = np.empty(nn, dtype=np.int64)
    while nd < nn:
        s2 = 0.0
        t = wk[nd, 0] - G0
        t = t if t > g0 - wk[nd, 3] else g0 - wk[nd, 3]
        s2 += t * t if t > 0.0 else 0.0
        t = wk[nd, 1] - G1
        t = t if t > g1 - wk[nd, 4] else g1 - wk[nd, 4]
        s2 += t * t if t > 0.0 else 0.0
        t = wk[nd, 2] - G2
        t = t if t > g2 - wk[nd, 5] else g2 - wk[nd, 5]
        s2 += t * t if t > 0.0 else 0.0
        hs = hg if hg > wk[nd, 10] else wk[nd, 10]
        far = s2 > 0.0 and s2 > hs * hs
        if far:
            d2 = 0.0
            c = wk[nd, 6]
            if c < g0:
                d2 += (g0 - c) * (g0 - c)
            elif c > G0:
                d2 += (c - G0) * (c - G0)
            c = wk[nd, 7]
            if c < g1:
                d2 += (g1 - c) * (g1 - c)
            elif c > G1:
                d2 += (c - G1) * (c - G1)
            c = wk[nd, 8]
            if c < g2:
                d2 += (g2 - c) * (g2 - c)
            elif c > G2:
                d2 += (c - G2) * (c - G2)
            lim = wk[nd, 9]
            if d2 > lim * lim:
                cells[nc] = nd if d2 >= lim2 else -(nd + 1)
                nc += 1
                nd = nxt[nd]
                continue
        if leaf[nd] or count[nd] <= pp_max:
            leafs[nl] = -(nd + 1) if (far and s2 >= lim2) else nd
            nl += 1
            nd = nxt[nd]
        else:
            nd += 1
    return cells, nc, leafs, nl


@njit(cache=True, inline="always")
def _flush32(t32, ax, ay, az, ph, nt, iS2, iS):
    """Add the float32 partial sums t32[3:7] of the targets to their float64 totals and
    reset them (every BLOCK32 terms: a float32 sum of n same-signed terms drifts by ~n 6e-8)."""
    for t in range(nt):
        ax[t] += np.float64(t32[3, t]) * iS2
        ay[t] += np.float64(t32[4, t]) * iS2
        az[t] += np.float64(t32[5, t]) * iS2
        ph[t] += np.float64(t32[6, t]) * iS
        t32[3, t] = 0.0
        t32[4, t] = 0.0
        t32[5, t] = 0.0
        t32[6, t] = 0.0


@njit(cache=True, error_model="numpy", fastmath=CONTRACT)
def _cells32(tx, ty, tz, nt, cells, nc, mass, com, quad, multipole, ox, oy, oz, S, cbuf, t32,
             leafs, nl, start, count, spos, smass, ax, ay, az, ph):
    """Multipole sums of the accepted cells in float32 (SIMD lanes twice as wide as float64):
    lengths relative to the group's corner (ox, oy, oz) in units of S (a power of two, so
    the scaling is exact); unit vectors n = x / r keep every term of order M / r^2
    (Hernquist 1987, eqs. 2-3 rewritten: a = -M n / r^2 + [Q.n - 5/2 (n.Q.n) n] / r^4,
    phi = -M / r - (n.Q.n) / (2 r^3)). Each float32 term carries a relative round-off of
    ~1e-7, four orders below the multipole truncation error at theta <= 1.
    The particle nodes beyond every pair's spline support (negative entries of leafs:
    exactly Newtonian, a = m x / r^3) are summed here too, packed after the cells.
    Cells stored negative (within 1/16 of the group's span of its box, where the float32
    coordinates relative to the corner would lose more than ~1e-5 of the distance) are
    left to ``_cells64``. Sets the targets' scaled float32 coordinates t32[0:3] (lanes
    padded to a multiple of 8); sums in t32[3:7], added to ax..ph (float64, G = 1) every
    BLOCK32 terms; returns (cbuf, nt8)."""
    iS = 1.0 / S
    iS2 = iS * iS
    x32 = t32[0]
    y32 = t32[1]
    z32 = t32[2]
    bx = t32[3]
    by = t32[4]
    bz = t32[5]
    bp = t32[6]
    nfar = 0
    for k in range(nl):
        if leafs[k] < 0:
            nfar += count[-leafs[k] - 1]
    if cbuf.shape[0] < nc + nfar:
        cbuf = np.empty((max(nc + nfar, 2 * cbuf.shape[0]), 10), dtype=np.float32)
    # lanes padded to a multiple of 8 with copies of the first target (results unused),
    # so the whole target loop runs in full 8-wide vectors (a scalar remainder of up to 7
    # targets of a 29-target group took back most of the float32 gain)
    nt8 = min((nt + 7) // 8 * 8, x32.shape[0])
    for t in range(nt8):
        s_ = t if t < nt else 0
        x32[t] = np.float32((tx[s_] - ox) * iS)
        y32[t] = np.float32((ty[s_] - oy) * iS)
        z32[t] = np.float32((tz[s_] - oz) * iS)
        bx[t] = np.float32(0.0)
        by[t] = np.float32(0.0)
        bz[t] = np.float32(0.0)
        bp[t] = np.float32(0.0)
    c32 = 0
    for k in range(nc):
        nd = cells[k]
        if nd < 0:   # close to the group box: float64 (``_cells64``)
            continue
        cbuf[c32, 0] = np.float32((com[nd, 0] - ox) * iS)
        cbuf[c32, 1] = np.float32((com[nd, 1] - oy) * iS)
        cbuf[c32, 2] = np.float32((com[nd, 2] - oz) * iS)
        cbuf[c32, 3] = np.float32(mass[nd])
        for q in range(6):
            cbuf[c32, 4 + q] = np.float32(quad[nd, q] * iS2)
        c32 += 1
    r_ = c32
    for k in range(nl):
        if leafs[k] < 0:
            nd = -leafs[k] - 1
            for j in range(start[nd], start[nd] + count[nd]):
                cbuf[r_, 0] = np.float32((spos[j, 0] - ox) * iS)
                cbuf[r_, 1] = np.float32((spos[j, 1] - oy) * iS)
                cbuf[r_, 2] = np.float32((spos[j, 2] - oz) * iS)
                cbuf[r_, 3] = np.float32(smass[j])
                r_ += 1
    one = np.float32(1.0)
    c25 = np.float32(2.5)
    c05 = np.float32(0.5)
    for k in range(c32):
        cx = cbuf[k, 0]
        cy = cbuf[k, 1]
        cz = cbuf[k, 2]
        m = cbuf[k, 3]
        if multipole >= 2:
            qxx = cbuf[k, 4]
            qyy = cbuf[k, 5]
            qzz = cbuf[k, 6]
            qxy = cbuf[k, 7]
            qxz = cbuf[k, 8]
            qyz = cbuf[k, 9]
            for t in range(nt8):
                dx = x32[t] - cx
                dy = y32[t] - cy
                dz = z32[t] - cz
                r2 = dx * dx + dy * dy + dz * dz
                rinv = one / np.sqrt(r2)
                nx = dx * rinv
                ny = dy * rinv
                nz = dz * rinv
                rinv2 = rinv * rinv
                qx = qxx * nx + qxy * ny + qxz * nz
                qy = qxy * nx + qyy * ny + qyz * nz
                qz = qxz * nx + qyz * ny + qzz * nz
                nqn = nx * qx + ny * qy + nz * qz
                qr2 = rinv2 * rinv2
                f = -m * rinv2 - c25 * nqn * qr2
                bx[t] += f * nx + qx * qr2
                by[t] += f * ny + qy * qr2
                bz[t] += f * nz + qz * qr2
                bp[t] -= m * rinv + c05 * nqn * rinv2 * rinv
            if (k + 1) % BLOCK32 == 0:
                _flush32(t32, ax, ay, az, ph, nt, iS2, iS)
        else:
            for t in range(nt8):
                dx = x32[t] - cx
                dy = y32[t] - cy
                dz = z32[t] - cz
                r2 = dx * dx + dy * dy + dz * dz
                rinv = one / np.sqrt(r2)
                f = -m * rinv * rinv * rinv
                bx[t] += f * dx
                by[t] += f * dy
                bz[t] += f * dz
                bp[t] -= m * rinv
            if (k + 1) % BLOCK32 == 0:
                _flush32(t32, ax, ay, az, ph, nt, iS2, iS)
    _flush32(t32, ax, ay, az, ph, nt, iS2, iS)
    for k in range(c32, c32 + nfar):
        sx = cbuf[k, 0]
        sy = cbuf[k, 1]
        sz = cbuf[k, 2]
        m = cbuf[k, 3]
        for t in range(nt8):
            dx = sx - x32[t]
            dy = sy - y32[t]
            dz = sz - z32[t]
            r2 = dx * dx + dy * dy + dz * dz
            rinv = one / np.sqrt(r2)
            fac = m * (rinv * rinv * rinv)
            bx[t] += fac * dx
            by[t] += fac * dy
            bz[t] += fac * dz
            bp[t] -= m * rinv
        if (k - c32 + 1) % BLOCK32 == 0:
            _flush32(t32, ax, ay, az, ph, nt, iS2, iS)
    _flush32(t32, ax, ay, az, ph, nt, iS2, iS)
    return cbuf, nt8


@njit(cache=True, error_model="numpy", fastmath=CONTRACT)
def _cells64(tx, ty, tz, nt, cells, nc, mass, com, quad, multipole, ax, ay, az, ph, every):
    """Cell sums in float64 (the formulas of the module docstring), added to ax..ph: every
    cell (``every``: ``_interact_g``, after zeroing) or only the cells stored
    negative (close to the group box)."""
    if every:
        for t in range(nt):
            ax[t] = 0.0
            ay[t] = 0.0
            az[t] = 0.0
            ph[t] = 0.0
    for k in range(nc):
        nd = cells[k]
        if nd < 0:
            nd = -nd - 1
        elif not every:
            continue
        cx = com[nd, 0]
        cy = com[nd, 1]
        cz = com[nd, 2]
        m = mass[nd]
        qxx = quad[nd, 0]
        qyy = quad[nd, 1]
        qzz = quad[nd, 2]
        qxy = quad[nd, 3]
        qxz = quad[nd, 4]
        qyz = quad[nd, 5]
        if multipole < 2:
            qxx = 0.0
            qyy = 0.0
            qzz = 0.0
            qxy = 0.0
            qxz = 0.0
            qyz = 0.0
        for t in range(nt):
            dx = tx[t] - cx
            dy = ty[t] - cy
            dz = tz[t] - cz
            r2 = dx * dx + dy * dy + dz * dz
            rinv2 = 1.0 / r2
            rinv = np.sqrt(rinv2)
            rinv3 = rinv * rinv2
            rinv5 = rinv3 * rinv2
            qx = qxx * dx + qxy * dy + qxz * dz
            qy = qxy * dx + qyy * dy + qyz * dz
            qz = qxz * dx + qyz * dy + qzz * dz
            xqx = dx * qx + dy * qy + dz * qz
            f = -m * rinv3 - 2.5 * xqx * rinv5 * rinv2
            ax[t] += f * dx + qx * rinv5
            ay[t] += f * dy + qy * rinv5
            az[t] += f * dz + qz * rinv5
            ph[t] -= m * rinv + 0.5 * xqx * rinv5


@njit(cache=True, error_model="numpy", fastmath=CONTRACT)
def _interact_g(tx, ty, tz, te, tid, nt, cells, nc, leafs, nl, spos, smass, seps, start,
                count, mass, com, quad, multipole, ax, ay, az, ph, sbuf):
    """Accumulate (G = 1) accelerations/potentials of nt targets from the lists.

    All in float64 (``TUNE['float32'] = False``, and the fallback of ``_interact_g32``).
    Inner loops run over targets (independent accumulators, SIMD-friendly, branch-free):
    cells as monopole + quadrupole; particles exactly Newtonian with pairs closer than the spline support h = 2.8 max(eps_i, eps_j)
    (and the self pair) masked out and counted, then added with the spline kernel
    (``_pair``) in a scalar pass only for the particle nodes that have such pairs."""
    _cells64(tx, ty, tz, nt, cells, nc, mass, com, quad, multipole, ax, ay, az, ph, True)
    # particle nodes (a negative entry -(nd + 1): every pair Newtonian): pack sources contiguously
    ns = 0
    for k in range(nl):
        nd = leafs[k]
        ns += count[nd if nd >= 0 else -nd - 1]
    if sbuf.shape[0] < ns:
        sbuf = np.empty((max(ns, 2 * sbuf.shape[0]), 5))
    ns = 0
    for k in range(nl):
        nd = leafs[k]
        nd = nd if nd >= 0 else -nd - 1
        s = start[nd]
        for j in range(s, s + count[nd]):
            sbuf[ns, 0] = spos[j, 0]
            sbuf[ns, 1] = spos[j, 1]
            sbuf[ns, 2] = spos[j, 2]
            sbuf[ns, 3] = smass[j]
            sbuf[ns, 4] = seps[j]
            ns += 1
    t0 = tid[0]
    t1 = tid[nt - 1]
    ns = 0
    for k in range(nl):
        nd = leafs[k]
        if nd < 0:
            nd = -nd - 1
            for jj in range(ns, ns + count[nd]):
                sx = sbuf[jj, 0]
                sy = sbuf[jj, 1]
                sz = sbuf[jj, 2]
                m = sbuf[jj, 3]
                for t in range(nt):
                    dx = sx - tx[t]
                    dy = sy - ty[t]
                    dz = sz - tz[t]
                    r2 = dx * dx + dy * dy + dz * dz
                    rinv = 1.0 / np.sqrt(r2)
                    fac = m * (rinv * rinv * rinv)
                    ax[t] += fac * dx
                    ay[t] += fac * dy
                    az[t] += fac * dz
                    ph[t] -= m * rinv
            ns += count[nd]
            continue
        s = start[nd]
        e = s + count[nd]
        nsoft = 0
        for jj in range(ns, ns + count[nd]):
            sx = sbuf[jj, 0]
            sy = sbuf[jj, 1]
            sz = sbuf[jj, 2]
            m = sbuf[jj, 3]
            ej = sbuf[jj, 4]
            for t in range(nt):
                dx = sx - tx[t]
                dy = sy - ty[t]
                dz = sz - tz[t]
                r2 = dx * dx + dy * dy + dz * dz
                ee = te[t] if te[t] > ej else ej
                hh = 2.8 * ee
                newt = r2 > hh * hh
                rinv = 1.0 / np.sqrt(r2 if newt else 1.0)
                rinv = rinv if newt else 0.0
                fac = m * (rinv * rinv * rinv)
                ax[t] += fac * dx
                ay[t] += fac * dy
                az[t] += fac * dz
                ph[t] -= m * rinv
                nsoft += 0 if newt else 1
        ns += count[nd]
        # self pairs (targets inside this node) are always masked
        if s <= t1 and t0 < e:
            for t in range(nt):
                if s <= tid[t] and tid[t] < e:
                    nsoft -= 1
        if nsoft > 0:
            for j in range(s, e):
                sx = spos[j, 0]
                sy = spos[j, 1]
                sz = spos[j, 2]
                m = smass[j]
                ej = seps[j]
                for t in range(nt):
                    if tid[t] == j:
                        continue
                    dx = sx - tx[t]
                    dy = sy - ty[t]
                    dz = sz - tz[t]
                    r2 = dx * dx + dy * dy + dz * dz
                    ee = te[t] if te[t] > ej else ej
                    hh = 2.8 * ee
                    if r2 > hh * hh:
                        continue
                    fac, w = _pair(r2, hh)
                    ax[t] += m * fac * dx
                    ay[t] += m * fac * dy
                    az[t] += m * fac * dz
                    ph[t] += m * w
    return sbuf


@njit(cache=True, error_model="numpy", fastmath=CONTRACT)
def _interact_g32(tx, ty, tz, te, tid, nt, cells, nc, leafs, nl, spos, smass, seps, start,
                  count, mass, com, quad, multipole, ax, ay, az, ph, cbuf, sb32, fl, ox, oy,
                  oz, S, lim2, t32):
    """``_interact_g`` with float32 sums (``TUNE['float32']``): cells and unsoftened
    particle nodes in ``_cells32``; the other particle nodes (stored nd >= 0) in a float32
    SIMD pass over targets that masks out, and flags, every pair that is softened
    (r < 2.8 max(eps_i, eps_j)), closer than sqrt(lim2) (float32 coordinates too coarse)
    or the self pair; the flagged pairs are then summed in float64 (``_pair``) by a scalar
    pass. A pair is counted once either way, and ``_pair`` is exactly Newtonian for r >= h,
    so the float32 classification of boundary pairs does not matter. Cells stored negative
    (near the box) are summed in float64 (``_cells64``). Returns (cbuf, sb32, fl); the
    caller checks the results for overflow."""
    for t in range(nt):
        ax[t] = 0.0
        ay[t] = 0.0
        az[t] = 0.0
        ph[t] = 0.0
    cbuf, nt8 = _cells32(tx, ty, tz, nt, cells, nc, mass, com, quad, multipole, ox, oy, oz, S,
                         cbuf, t32, leafs, nl, start, count, spos, smass, ax, ay, az, ph)
    _cells64(tx, ty, tz, nt, cells, nc, mass, com, quad, multipole, ax, ay, az, ph, False)
    iS = 1.0 / S
    x32 = t32[0]
    y32 = t32[1]
    z32 = t32[2]
    bx = t32[3]
    by = t32[4]
    bz = t32[5]
    bp = t32[6]
    h32 = t32[7]
    for t in range(nt8):
        h32[t] = np.float32(2.8 * te[t if t < nt else 0] * iS)
    ns = 0
    cmax = 0
    for k in range(nl):
        if leafs[k] >= 0:
            ns += count[leafs[k]]
            cmax = max(cmax, count[leafs[k]])
    if sb32.shape[0] < ns:
        sb32 = np.empty((max(ns, 2 * sb32.shape[0]), 5), dtype=np.float32)
    if fl.shape[0] < cmax * nt8:
        fl = np.empty(max(cmax * nt8, 2 * fl.shape[0]), dtype=np.uint8)
    ns = 0
    for k in range(nl):
        nd = leafs[k]
        if nd < 0:
            continue
        for j in range(start[nd], start[nd] + count[nd]):
            sb32[ns, 0] = np.float32((spos[j, 0] - ox) * iS)
            sb32[ns, 1] = np.float32((spos[j, 1] - oy) * iS)
            sb32[ns, 2] = np.float32((spos[j, 2] - oz) * iS)
            sb32[ns, 3] = np.float32(smass[j])
            sb32[ns, 4] = np.float32(2.8 * seps[j] * iS)
            ns += 1
    one = np.float32(1.0)
    zero = np.float32(0.0)
    l2 = np.float32(max(lim2 * iS * iS, 1e-6))
    ns = 0
    for k in range(nl):
        nd = leafs[k]
        if nd < 0:
            continue
        c = count[nd]
        nf = 0
        for jj in range(c):
            sx = sb32[ns + jj, 0]
            sy = sb32[ns + jj, 1]
            sz = sb32[ns + jj, 2]
            m = sb32[ns + jj, 3]
            hj = sb32[ns + jj, 4]
            base = jj * nt8
            for t in range(nt8):
                dx = sx - x32[t]
                dy = sy - y32[t]
                dz = sz - z32[t]
                r2 = dx * dx + dy * dy + dz * dz
                hh = h32[t] if h32[t] > hj else hj
                good = (r2 > hh * hh) & (r2 >= l2)
                rinv = one / np.sqrt(r2 if good else one)
                rinv = rinv if good else zero
                fac = m * (rinv * rinv * rinv)
                bx[t] += fac * dx
                by[t] += fac * dy
                bz[t] += fac * dz
                bp[t] -= m * rinv
                fl[base + t] = 0 if good else 1
                nf += 1 if (t < nt and not good) else 0
        ns += c
        _flush32(t32, ax, ay, az, ph, nt, iS * iS, iS)
        # flagged pairs of the real targets (not the padded lanes), less the self pairs
        # (always flagged: r = 0)
        s0 = start[nd]
        for t in range(nt):
            if s0 <= tid[t] and tid[t] < s0 + c:
                nf -= 1
        if nf == 0:
            continue
        for jj in range(c):
            j = s0 + jj
            sx = spos[j, 0]
            sy = spos[j, 1]
            sz = spos[j, 2]
            m = smass[j]
            ej = seps[j]
            base = jj * nt8
            for t in range(nt):
                if fl[base + t] == 0 or tid[t] == j:
                    continue
                dx = sx - tx[t]
                dy = sy - ty[t]
                dz = sz - tz[t]
                r2 = dx * dx + dy * dy + dz * dz
                ee = te[t] if te[t] > ej else ej
                fac, w = _pair(r2, 2.8 * ee)
                ax[t] += m * fac * dx
                ay[t] += m * fac * dy
                az[t] += m * fac * dz
                ph[t] += m * w
    return cbuf, sb32, fl


@njit(cache=True)
def _tree_chunk(c, nchunk, gof, gsel, acc, pot, spos, smass, seps, active_s, start, count,
                nxt, leaf, wk, mass, com, quad, multipole, G, pp_max, f32, tight):
    """Target groups gsel[k] for the k of chunk c: a contiguous run of the groups with
    active targets, in Morton order, so consecutive walks share most of their node data
    in cache (interleaved chunks, c, c + nchunk, ..., measured ~25% slower at N = 1e5: the
    cells' multipoles came from L3). Own buffers; writes only its particles' slots.
    A group is a run of Morton-consecutive particles gof[g]:gof[g+1]; its box is the tight
    box of all its particles, or with ``tight`` of its active ones."""
    m = gsel.shape[0]
    k0 = c * m // nchunk
    k1 = (c + 1) * m // nchunk
    cells = np.empty(nxt.shape[0], dtype=np.int64)   # room for every node (see _walk_g)
    leafs = np.empty(nxt.shape[0], dtype=np.int64)
    cbuf = np.empty((1024, 10), dtype=np.float32)
    sbuf = np.empty((2048, 5))
    cap = 16
    for k in range(k0, k1):
        g = gsel[k]
        cap = max(cap, gof[g + 1] - gof[g])
    tx = np.empty(cap)
    ty = np.empty(cap)
    tz = np.empty(cap)
    te = np.empty(cap)
    tid = np.empty(cap, dtype=np.int64)
    ax = np.empty(cap)
    ay = np.empty(cap)
    az = np.empty(cap)
    ph = np.empty(cap)
    t32 = np.empty((8, (cap + 7) // 8 * 8), dtype=np.float32)
    sb32 = np.empty((2048, 5), dtype=np.float32)
    fl = np.empty(16 * ((cap + 7) // 8 * 8), dtype=np.uint8)
    for k in range(k0, k1):
        g = gsel[k]
        nt = np.int64(0)   # not the literal 0: that types the calls below twice
        g0 = np.inf
        g1 = np.inf
        g2 = np.inf
        G0 = -np.inf
        G1 = -np.inf
        G2 = -np.inf
        geps = 0.0
        for i in range(gof[g], gof[g + 1]):
            # group box and eps over all its particles (so the interaction list does not
            # depend on which others are active), or with ``tight`` its active ones
            if tight and not active_s[i]:
                continue
            x = spos[i, 0]
            y = spos[i, 1]
            z = spos[i, 2]
            g0 = min(g0, x)
            g1 = min(g1, y)
            g2 = min(g2, z)
            G0 = max(G0, x)
            G1 = max(G1, y)
            G2 = max(G2, z)
            geps = max(geps, seps[i])
            if active_s[i]:
                tx[nt] = x
                ty[nt] = y
                tz[nt] = z
                te[nt] = seps[i]
                tid[nt] = i
                nt += 1
        if nt == 0:
            continue
        # float32 sums: lengths from the group box's corner in units of a power of two
        # >= its span (all of the group's particles: independent of the active set); nodes
        # and pairs closer to the box than span / 16 are summed in float64 instead
        span = max(G0 - g0, G1 - g1, G2 - g2)
        S = 2.0 ** math.ceil(math.log2(span)) if span > 0.0 else 1.0
        ok = False
        if f32 and nt >= 8:   # (fewer active targets: the padded float32 lanes cost more)
            lim2 = (span / 16.0) ** 2
            cells, nc, leafs, nl = _walk_g(g0, g1, g2, G0, G1, G2, geps, pp_max, nxt, leaf,
                                           count, wk, cells, leafs, lim2)
            cbuf, sb32, fl = _interact_g32(tx, ty, tz, te, tid, nt, cells, nc, leafs, nl,
                                           spos, smass, seps, start, count, mass, com, quad,
                                           multipole, ax, ay, az, ph, cbuf, sb32, fl, g0, g1,
                                           g2, S, lim2, t32)
            ok = True
            for t in range(nt):
                if not (np.isfinite(ax[t]) and np.isfinite(ay[t]) and np.isfinite(az[t])
                        and np.isfinite(ph[t])):
                    ok = False   # float32 overflow (extreme dynamic range): redo in float64
        if not ok:
            cells, nc, leafs, nl = _walk_g(g0, g1, g2, G0, G1, G2, geps, pp_max, nxt, leaf,
                                           count, wk, cells, leafs, np.inf)
            sbuf = _interact_g(tx, ty, tz, te, tid, nt, cells, nc, leafs, nl, spos, smass,
                               seps, start, count, mass, com, quad, multipole, ax, ay, az, ph,
                               sbuf)
        for t in range(nt):
            i = tid[t]
            acc[i, 0] = G * ax[t]
            acc[i, 1] = G * ay[t]
            acc[i, 2] = G * az[t]
            pot[i] = G * ph[t]


@njit(cache=True)
def _target_groups(start, count, leaves, gmax, act_s):
    """Runs of consecutive leaves holding <= gmax particles in total (a bigger leaf is a
    group of its own), or, with a non-empty ``act_s`` (per tree slot), <= gmax *active*
    particles (inactive ones ride along); returns particle offsets (ngroups + 1)."""
    nl = leaves.shape[0]
    gof = np.empty(nl + 1, dtype=np.int64)
    ng = 0
    gof[0] = 0
    cur = 0
    weigh = act_s.shape[0] > 0
    for k in range(nl):
        s = start[leaves[k]]
        c = count[leaves[k]]
        if weigh:
            c = 0
            for i in range(s, s + count[leaves[k]]):
                c += act_s[i]
        if cur > 0 and cur + c > gmax:
            ng += 1
            gof[ng] = s
            cur = 0
        cur += c
    ng += 1
    gof[ng] = start[leaves[nl - 1]] + count[leaves[nl - 1]]
    return gof[: ng + 1].copy()


@njit(cache=True, parallel=True)
def _tree_self(gof, gsel, spos, smass, seps, active_s, start, count, nxt, leaf, wk, mass,
               com, quad, multipole, G, nchunk, pp_max, f32, tight, acc, pot):
    """The groups gsel in nchunk contiguous chunks (a group's result does not depend on its
    chunk).
    acc, pot: zeroed outputs, allocated by the caller: this runs with a parallel chunk
    size of 1, under which an array expression here (np.zeros) would become a parfor
    scheduled one element at a time (measured: 1.6 ms of overhead at N = 1649)."""
    for c in prange(nchunk):
        # np.int64(c): the parfor body types c as uint64, which would compile _tree_chunk
        # and everything it calls a second time (with the int64 counters in _tree_chunk:
        # 32.6 -> 22.2 s of cold compile of tree gravity)
        _tree_chunk(np.int64(c), nchunk, gof, gsel, acc, pot, spos, smass, seps, active_s, start, count,
                    nxt, leaf, wk, mass, com, quad, multipole, G, pp_max, f32, tight)


@njit(cache=True, parallel=True)
def _tree_points(points, peps, spos, smass, seps, start, count, nxt, leaf, bmin, bmax,
                 centre, half, mass, com, quad, epsmax, theta, multipole, G):
    m = points.shape[0]
    acc = np.zeros((m, 3))
    pot = np.zeros(m)
    nch = min(m, 64)   # the lists' room (every node) is allocated once per chunk
    for c in prange(nch):
        cells = np.empty(nxt.shape[0], dtype=np.int64)
        leafs = np.empty(nxt.shape[0], dtype=np.int64)
        tx = np.empty(1)
        ty = np.empty(1)
        tz = np.empty(1)
        te = np.empty(1)
        tid = np.full(1, -1, dtype=np.int64)
        ax = np.empty(1)
        ay = np.empty(1)
        az = np.empty(1)
        ph = np.empty(1)
        for i in range(c * m // nch, (c + 1) * m // nch):
            tx[0] = points[i, 0]
            ty[0] = points[i, 1]
            tz[0] = points[i, 2]
            te[0] = peps[i]
            cells, nc, leafs, nl = _walk(tx[0], ty[0], tz[0], tx[0], ty[0], tz[0], te[0], -1,
                                         theta, nxt, leaf, bmin, bmax, com, epsmax, centre,
                                         half, cells, leafs)
            _interact(tx, ty, tz, te, tid, 1, cells, nc, leafs, nl, spos, smass, seps, start,
                      count, mass, com, quad, multipole, ax, ay, az, ph)
            acc[i, 0] = G * ax[0]
            acc[i, 1] = G * ay[0]
            acc[i, 2] = G * az[0]
            pot[i] = G * ph[0]
    return acc, pot


@njit(cache=True, parallel=True, error_model="numpy")
def _direct(pos, mass, eps, tpos, teps, tself, G):
    """Exact softened sum over all sources for each target (skip source tself[i])."""
    m = tpos.shape[0]
    n = pos.shape[0]
    acc = np.zeros((m, 3))
    pot = np.zeros(m)
    for i in prange(m):
        x = tpos[i, 0]
        y = tpos[i, 1]
        z = tpos[i, 2]
        ei = teps[i]
        me = tself[i]
        ax = 0.0
        ay = 0.0
        az = 0.0
        ph = 0.0
        for j in range(n):
            if j == me:
                continue
            dx = pos[j, 0] - x
            dy = pos[j, 1] - y
            dz = pos[j, 2] - z
            r2 = dx * dx + dy * dy + dz * dz
            e = ei if ei > eps[j] else eps[j]
            fac, w = _pair(r2, 2.8 * e)
            ax += mass[j] * fac * dx
            ay += mass[j] * fac * dy
            az += mass[j] * fac * dz
            ph += mass[j] * w
        acc[i, 0] = G * ax
        acc[i, 1] = G * ay
        acc[i, 2] = G * az
        pot[i] = G * ph
    return acc, pot


@njit(cache=True, inline="always")
def _dw_deps(r2, h):
    """d w / d eps of the spline-softened pair potential w(r, h) of ``_pair`` (G = 1, per
    unit source mass), h = 2.8 eps: with u = r / h and w = f(u) / h,

        d w / d h = -(f + u f') / h^2
                  = -(-14/5 + 16 u^2 - 48 u^4 + 192/5 u^5) / h^2          u < 1/2
                  = -(-16/5 + 32 u^2 - 64 u^3 + 48 u^4 - 64/5 u^5) / h^2  1/2 <= u < 1
                  = 0                                                     u >= 1,

    continuous at u = 1/2 and 0 at u = 1; d w / d eps = 2.8 d w / d h (> 0: a larger
    softening makes the potential shallower)."""
    hinv = 1.0 / h
    u = np.sqrt(r2) * hinv
    if u >= 1.0:
        return 0.0
    u2 = u * u
    if u < 0.5:
        g = -2.8 + u2 * (16.0 + u2 * (-48.0 + 38.4 * u))
    else:
        g = -3.2 + u2 * (32.0 + u * (-64.0 + u * (48.0 - 12.8 * u)))
    return -H_FACTOR * g * hinv * hinv


@njit(cache=True, parallel=True)
def _softening_xi(targets, offs, nbr, pos, mass, eps, floor, spos, smass, seps, G, xi):
    """xi[a] = d/d eps_i of sum_j m_j phi(r_ij, max(eps_i, eps_j)) for i = targets[a], over
    the j of row a (which must hold every j with r_ij < 2.8 eps_i) and the sinks: only the
    pairs whose softening is eps_i (eps_j < eps_i) depend on it. 0 for particles at the
    softening floor (their eps does not follow H: chi = 0)."""
    for a in prange(targets.shape[0]):
        i = targets[a]
        ei = eps[i]
        if not ei > floor:
            xi[a] = 0.0
            continue
        h = H_FACTOR * ei
        s = 0.0
        for p in range(offs[a], offs[a + 1]):
            j = nbr[p]
            if j == i or not (eps[j] < ei):
                continue
            dx = pos[j, 0] - pos[i, 0]
            dy = pos[j, 1] - pos[i, 1]
            dz = pos[j, 2] - pos[i, 2]
            s += mass[j] * _dw_deps(dx * dx + dy * dy + dz * dz, h)
        for k in range(spos.shape[0]):
            if seps[k] < ei:
                dx = spos[k, 0] - pos[i, 0]
                dy = spos[k, 1] - pos[i, 1]
                dz = spos[k, 2] - pos[i, 2]
                s += smass[k] * _dw_deps(dx * dx + dy * dy + dz * dz, h)
        xi[a] = G * s


def softening_grad_h(targets, offs, nbr, pos, mass, h, rho, omega, eps, floor, ndim,
                     spos, smass, seps, G):
    """The coefficient Z_i of the force term that adaptive softening needs to conserve
    energy (Price & Monaghan 2007, MNRAS 374, 1347, sec. 2.3-2.4), for i = targets[a].

    With eps_i = max(floor, H_i / 2.8) and the pair softening max(eps_i, eps_j), the
    potential energy E = sum_pairs m_i m_j phi(r_ij, max(eps_i, eps_j)) depends on the
    positions through the smoothing lengths too. With xi_i = dE/d eps_i / m_i
    (``_softening_xi``), chi_i = d eps_i / d rho_i = -H_i / (2.8 ndim rho_i) where
    eps_i = H_i / 2.8 (0 at the floor) and the grad-h derivative
    d rho_i / d x_k = (1 / Omega_i) sum_j m_j grad_i W_ij(H_i) (delta_ik - delta_jk), the
    force -dE/dx_k / m_k has the extra term

        a_k = -sum_j m_j [Z_k grad_k W_kj(H_k) + Z_j grad_k W_kj(H_j)],
        Z_i = xi_i chi_i / Omega_i,

    which has the form of the SPH pressure term with P_i / (Omega_i rho_i^2) -> Z_i (PM07
    eq. 27 with their symmetrised softening replaced by our max rule); ``hydro_forces``
    (``grav_z``) adds it. Z < 0: the term pulls. Returns Z (len(targets))."""
    t = np.ascontiguousarray(targets, dtype=np.int64)
    xi = np.zeros(t.shape[0])
    if t.shape[0]:
        with one_thread(t.shape[0] < 256):
            _softening_xi(t, np.ascontiguousarray(offs, dtype=np.int64), np.ascontiguousarray(nbr, dtype=np.int64),
                          pos, mass, eps, float(floor), np.ascontiguousarray(spos, dtype=np.float64).reshape(-1, 3),
                          np.ascontiguousarray(smass, dtype=np.float64), np.ascontiguousarray(seps, dtype=np.float64),
                          float(G), xi)
    ht = h[t]
    adaptive = ht / H_FACTOR > floor
    with np.errstate(divide="ignore", invalid="ignore"):
        chi = np.where(adaptive, -ht / (H_FACTOR * ndim * rho[t]), 0.0)
        z = np.where(adaptive, xi * chi / omega[t], 0.0)
    return z


@njit(cache=True, parallel=True)
def _eps_change_energy(xidx, pos, mass, eps0, eps1, spos, smass, seps):
    """Potential-energy change (G = 1) when the softenings of the particles xidx change from
    eps0 to eps1 (the others keep theirs: eps1 = eps0 there), pair softening max(eps_i,
    eps_j): sum over the pairs with at least one end in xidx, each once, and the pairs with
    the sinks. Only pairs whose softening changed and that lie within 2.8 times it
    contribute. Per-particle sums in parallel, added in a fixed order."""
    n = pos.shape[0]
    inx = np.zeros(n, dtype=np.bool_)
    # a pair (i, j) changes only if eps_j < max(eps0_i, eps1_i), so within 2.8 times that:
    # the candidates j lie in the box of xidx grown by the largest such range
    reach = np.empty(xidx.shape[0])
    for a in range(xidx.shape[0]):
        i = xidx[a]
        inx[i] = True
        reach[a] = H_FACTOR * max(eps0[i], eps1[i])
    cand, lo, hi, rmax = reach_candidates(pos, xidx, reach)
    start, items, dims, side = local_grid(pos, cand, lo, hi, rmax)
    part = np.zeros(xidx.shape[0])
    for a in prange(xidx.shape[0]):
        i = xidx[a]
        s = 0.0
        ri = H_FACTOR * max(eps0[i], eps1[i])
        x0, x1 = grid_range(pos[i, 0], ri, lo, dims, side, 0)
        y0, y1 = grid_range(pos[i, 1], ri, lo, dims, side, 1)
        z0, z1 = grid_range(pos[i, 2], ri, lo, dims, side, 2)
        for cx in range(x0, x1 + 1):
            for cy in range(y0, y1 + 1):
                for cz in range(z0, z1 + 1):
                    cc = (cx * dims[1] + cy) * dims[2] + cz
                    for p in range(start[cc], start[cc + 1]):
                        j = items[p]
                        if j == i:
                            continue
                        if inx[j]:   # a pair inside xidx: once, from the end with the larger reach
                            rj = H_FACTOR * max(eps0[j], eps1[j])
                            if rj > ri or (rj == ri and j < i):
                                continue
                        e0 = max(eps0[i], eps0[j])
                        e1 = max(eps1[i], eps1[j])
                        if e0 == e1:
                            continue
                        dx = pos[j, 0] - pos[i, 0]
                        dy = pos[j, 1] - pos[i, 1]
                        dz = pos[j, 2] - pos[i, 2]
                        r2 = dx * dx + dy * dy + dz * dz
                        hm = H_FACTOR * max(e0, e1)
                        if r2 >= hm * hm:
                            continue
                        s += mass[j] * (_pair(r2, H_FACTOR * e1)[1] - _pair(r2, H_FACTOR * e0)[1])
        for k in range(spos.shape[0]):
            e0 = max(eps0[i], seps[k])
            e1 = max(eps1[i], seps[k])
            if e0 == e1:
                continue
            dx = spos[k, 0] - pos[i, 0]
            dy = spos[k, 1] - pos[i, 1]
            dz = spos[k, 2] - pos[i, 2]
            r2 = dx * dx + dy * dy + dz * dz
            s += smass[k] * (_pair(r2, H_FACTOR * e1)[1] - _pair(r2, H_FACTOR * e0)[1])
        part[a] = mass[i] * s
    tot = 0.0
    for a in range(xidx.shape[0]):   # in a fixed order: the same sum on any thread count
        tot += part[a]
    return tot


def softening_change_energy(idx, pos, mass, eps0, eps1, spos, smass, seps, G):
    """E_pot(eps1) - E_pot(eps0) for softenings that differ only at the particles ``idx``
    (direct pair sums, with the sinks; see ``_eps_change_energy``)."""
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    if idx.shape[0] == 0:
        return 0.0
    return float(G) * _eps_change_energy(idx, np.ascontiguousarray(pos, dtype=np.float64),
                                         np.ascontiguousarray(mass, dtype=np.float64),
                                         np.ascontiguousarray(eps0, dtype=np.float64),
                                         np.ascontiguousarray(eps1, dtype=np.float64),
                                         np.ascontiguousarray(spos, dtype=np.float64).reshape(-1, 3),
                                         np.ascontiguousarray(smass, dtype=np.float64),
                                         np.ascontiguousarray(seps, dtype=np.float64))


@njit(cache=True, parallel=True)
def _scatter_back(acc_s, pot_s, order):
    n = order.shape[0]
    acc = np.empty((n, 3))
    pot = np.empty(n)
    for k in prange(n):
        i = order[k]
        acc[i, 0] = acc_s[k, 0]
        acc[i, 1] = acc_s[k, 1]
        acc[i, 2] = acc_s[k, 2]
        pot[i] = pot_s[k]
    return acc, pot


# ----------------------------------------------------------------------------- API
def _check_pos_mass(pos, mass):
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"pos must have shape (N, 3), got {pos.shape}")
    mass = np.ascontiguousarray(np.broadcast_to(np.asarray(mass, dtype=np.float64), (pos.shape[0],)))
    check_finite("positions", pos)
    check_finite("masses", mass)
    return pos, mass


def _active_mask(active, n):
    a = np.asarray(active, dtype=np.bool_)
    if a.shape != (n,):
        raise ValueError(f"active must be a boolean mask of length {n}")
    return a


_EPS_LAST = []


def _sorted_eps(tree: Tree, e):
    """Softenings in the tree's order and their maximum per node. The last tree's are kept:
    the self-gravity and the sinks' walk in the same tree ask for them twice a force
    evaluation (a new Tree object, or other values, recompute them)."""
    last = _EPS_LAST[0] if _EPS_LAST else None
    if last is not None and last[0] is tree and np.array_equal(last[1], e):
        return last[2], last[3]
    seps = _gather(e, tree.order)
    epsmax = node_max(tree, seps)
    _EPS_LAST[:] = [(tree, e.copy(), seps, epsmax)]
    return seps, epsmax


def gravity_tree(tree: Tree, pos, mass, eps, G: float, theta: float, multipole: int = 2,
                 active=None):
    """Tree self-gravity ``(acc (N, 3), pot (N,))`` of the particles the tree was built on.

    ``eps``: per-particle (or scalar) Plummer-equivalent softening; ``active``: optional
    boolean mask of targets to compute (others get zeros). Self-interaction excluded.
    """
    _check_theta(theta, multipole)
    n = tree.n
    if pos is not None and np.shape(pos)[0] != n:
        raise ValueError("pos does not match the tree (rebuild the tree after moving particles)")
    e = _check_eps(eps, n)
    seps, epsmax = _sorted_eps(tree, e)
    theta = float(theta) / (OPEN_SCALE if tree.ndim == 3 else OPEN_SCALE_2D)
    # groups of up to 32 particles, at most N / 64: a bigger group at small N opens more
    # nodes (smaller errors, and the errors depend less on theta), but the float32 pair pass
    # over the opened leaves costs less than the walks it saves (Plummer spheres, 1 thread,
    # N = 1200 / 2500: 3.6 / 8.5 ms with 18 / 32 per group against 6.9 / 11.9 ms with the
    # former cap of N / 256; rms errors 6.3e-4 / 7.2e-4 against 9.7e-4 / 1.2e-3)
    gmax = max(1, min(int(TUNE["group"]), n // 64))
    act_s = (np.ones(n, dtype=np.bool_) if active is None
             else _gather(_active_mask(active, n), tree.order))
    # an active subset (individual time steps): groups of <= gmax active particles with the
    # box of those alone (TUNE['tight']), so a sparse subset shares walks as a full set
    # does; protostar state, one thread: 46% active 9.5 -> 8.2 ms, 5% 4.3 -> 1.8 ms, with
    # smaller errors (tighter boxes). Otherwise a target's list does not depend on the set.
    tight = active is not None and bool(TUNE["tight"])
    gof = _target_groups(tree.start, tree.count, tree.leaves, gmax,
                         act_s if tight else np.zeros(0, dtype=np.bool_))
    wk = _walk_rows(tree.bmin, tree.bmax, tree.com, tree.centre, tree.half, epsmax,
                    1.0 / float(theta))
    acc_s = np.zeros((n, 3))
    pot_s = np.zeros(n)
    # 32 chunks per thread for balance, but no more than ~1 per 8 active targets: each
    # chunk costs ~5 us to schedule (small active sets of individual time steps)
    nth = int(get_num_threads())
    nact = n if active is None else int(np.count_nonzero(act_s))
    if active is None:
        gsel = np.arange(gof.shape[0] - 1, dtype=np.int64)
    else:   # the groups with active targets
        gsel = np.flatnonzero(np.logical_or.reduceat(act_s, gof[:-1])).astype(np.int64)
    nchunk = max(1, min(gsel.shape[0], 32 * nth, max(2 * nth, nact // 8)))
    old = numba.set_parallel_chunksize(1)  # dynamic scheduling: threads stay balanced
    try:
        _tree_self(gof, gsel, tree.spos, tree.smass, seps, act_s, tree.start, tree.count, tree.next,
                   tree.leaf, wk, tree.mass, tree.com, tree.quad, int(multipole), float(G),
                   nchunk, int(TUNE["pp_max"]), bool(TUNE["float32"]), tight, acc_s, pot_s)
    finally:
        numba.set_parallel_chunksize(old)
    return _scatter_back(acc_s, pot_s, tree.order)


def gravity_tree_at(tree: Tree, pos, mass, eps, points, eps_points, G: float, theta: float,
                    multipole: int = 2):
    """Tree gravity ``(acc (M, 3), pot (M,))`` of the tree's particles at arbitrary points
    (e.g. sinks); pair softening max(eps_j, eps_point)."""
    # a few points (the sinks) in a small tree: one thread (physics.parallel; 902 calls
    # at N ~ 3000 took 0.97 ms each on 2 threads, mostly waiting for the woken worker)
    with one_thread(tree.n < 4 * SMALL_ELEMENTWISE and np.shape(points)[0] < 64):
        return _gravity_tree_at(tree, pos, mass, eps, points, eps_points, G, theta, multipole)


def _gravity_tree_at(tree, pos, mass, eps, points, eps_points, G, theta, multipole):
    _check_theta(theta, multipole)
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    check_finite("points", pts)
    pe = _check_eps(eps_points, pts.shape[0], "eps_points")
    seps, epsmax = _sorted_eps(tree, _check_eps(eps, tree.n))
    if pts.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0)
    theta = float(theta) / (OPEN_SCALE_POINTS if tree.ndim == 3 else OPEN_SCALE_2D)
    return _tree_points(pts, pe, tree.spos, tree.smass, seps, tree.start, tree.count,
                        tree.next, tree.leaf, tree.bmin, tree.bmax, tree.centre, tree.half,
                        tree.mass, tree.com,
                        tree.quad, epsmax, float(theta), int(multipole), float(G))


def gravity_direct(pos, mass, eps, G: float, active=None):
    """Exact O(N^2) softened self-gravity ``(acc (N, 3), pot (N,))``, self excluded."""
    pos, mass = _check_pos_mass(pos, mass)
    n = pos.shape[0]
    e = _check_eps(eps, n)
    idx = (np.arange(n, dtype=np.int64) if active is None
           else np.flatnonzero(_active_mask(active, n)).astype(np.int64))
    with one_thread(n * idx.shape[0] < 4 * SMALL_ELEMENTWISE):   # e.g. the sinks on each other
        acc_t, pot_t = _direct(pos, mass, e, pos[idx], e[idx], idx, float(G))
    acc = np.zeros((n, 3))
    pot = np.zeros(n)
    acc[idx] = acc_t
    pot[idx] = pot_t
    return acc, pot


def gravity_direct_at(pos, mass, eps, points, eps_points, G: float):
    """Exact softened gravity of the particles at arbitrary points ``(acc, pot)``."""
    pos, mass = _check_pos_mass(pos, mass)
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    check_finite("points", pts)
    e = _check_eps(eps, pos.shape[0])
    pe = _check_eps(eps_points, pts.shape[0], "eps_points")
    with one_thread(pos.shape[0] * pts.shape[0] < 4 * SMALL_ELEMENTWISE):
        return _direct(pos, mass, e, pts, pe, np.full(pts.shape[0], -1, dtype=np.int64), float(G))


def gravity(pos, mass, eps, G: float, ndim: int = 3, theta: float = 0.7, multipole: int = 2,
            method: str = "tree", active=None, leaf_size: int = 16):
    """Convenience: build a tree and evaluate (``method`` 'tree' or 'direct')."""
    if method == "direct":
        return gravity_direct(pos, mass, eps, G, active)
    if method != "tree":
        raise ValueError(f"physics.gravity.method must be 'tree' or 'direct', got {method!r}")
    tree = build_tree(pos, mass, ndim, leaf_size=leaf_size)
    return gravity_tree(tree, pos, mass, eps, G, theta, multipole, active)
