"""Sink particles: creation, accretion and merging, conserving mass, momentum and angular momentum.

Creation (Bate, Bonnell & Price 1995, MNRAS 277, 362, sec. 2.2; the checks as listed by
Federrath et al. 2010, ApJ 713, 269, sec. 2.2). A gas particle ``c`` becomes a sink when

1. ``rho_c > density_threshold`` (checked first, with a cheap early exit);
2. it is not inside an existing sink's accretion sphere: ``|x_c - x_s| >= racc_s + racc``
   for every sink ``s`` (accretion spheres never overlap, Federrath et al. 2010 sec. 2.2);
3. ``(div v)_c < 0`` (converging flow);
4. it sits at the potential minimum of its group ``g = {j : |x_j - x_c| < racc}``:
   ``phi_c <= phi_j`` for all ``j`` in ``g`` (ties broken by the lower id);
5. with ``check_bound`` (Bate et al. 1995, conditions (i)-(iii)), in the group's
   centre-of-mass frame (``r_j = x_j - x_cm``, ``w_j = v_j - v_cm``)

       E_kin   = 1/2 sum m_j |w_j|^2
       E_therm = sum m_j u_j                          (u: specific thermal energy)
       E_grav  = sum_{i<j} m_i m_j G W2(r_ij) / h_ij   (the softened pair potential of
                                                     sphsim.physics.gravity, Springel 2005 eq. 4)
       E_rot   = 1/2 sum m_j |r_j x w_j|^2 / |r_j|^2
       alpha   = E_therm / |E_grav| <= 1/2,  alpha + beta <= 1 (beta = E_rot / |E_grav|),
       E_kin + E_therm + E_grav < 0.

Bate et al.'s remaining creation test, a negative divergence of the acceleration
(``div a < 0``), is not applied: conditions 3-5 are the ones Federrath et al. (2010) found
sufficient, and the bound-state check 5 already rejects groups about to re-expand.

The new sink (radius ``racc``) takes the group's mass ``M = sum m_j``, momentum
``P = sum m_j v_j`` (velocity ``P / M``), centre of mass, and as spin the group's angular
momentum about its centre of mass, ``S = sum m_j r_j x w_j``, so that the total angular
momentum ``sum m x x v + S`` is unchanged (exact up to round-off).

Accretion (Bate et al. 1995, sec. 2.2.1). A gas particle ``i`` with ``r = |x_i - x_s| < racc_s``
is accreted by sink ``s`` when it is bound to it,

       e_is = 1/2 |v_i - v_s|^2 - G M_s / r < 0,

and, in ``strict`` mode, its specific angular momentum about the sink is below that of a
circular orbit at the accretion radius, ``|(x_i - x_s) x (v_i - v_s)| < sqrt(G M_s racc_s)``.
A particle in range of several sinks goes to the one with the most negative ``e_is``.
A sink accreting the set ``A`` becomes

       M' = M + sum_A m_i,   P' = M v + sum_A m_i v_i,   v' = P' / M',
       x' = (M x + sum_A m_i x_i) / M',
       S' = S + M (x - x') x (v - v') + sum_A m_i (x_i - x') x (v_i - v'),

which conserves mass, linear and angular momentum (orbital + spin) to round-off.

The test uses the Newtonian -G M_s / r (Bate et al. 1995), and so does the sinks' gravity
outside their accretion radius: sinks are softened with ``eps = racc / 2.8``
(``ForceCalculator.sink_softening``), whose spline is exactly Newtonian from racc on.

Merging (optional): two sinks closer than both accretion radii and bound to each other,
``1/2 |v_a - v_b|^2 < G (M_a + M_b) / d``, merge into one with the summed mass, momentum,
centre of mass, the larger accretion radius and spin ``S_a + S_b + L_orb`` (orbital angular
momentum about the pair's centre of mass). The merged sink keeps the id of the more
massive one (equal masses: the lower id).

Everything runs in a fixed order (candidates by increasing potential, then id; sinks by
index), so results are deterministic and independent of the number of threads.
Periodic boxes use minimum-image separations; sink positions are wrapped into the box.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .gravity import H_FACTOR, _pair
from .density import ST_DONE, _solve_one
from .kernels import kernel_norm, kernel_shape
from .parallel import SMALL_ELEMENTWISE, one_thread
from .tree import _box_dist2, grid_range, local_grid, reach_candidates


# ----------------------------------------------------------------------------- helpers
@njit(cache=True, inline="always")
def _mi(dx, L):
    if L > 0.0:
        return dx - L * np.floor(dx / L + 0.5)
    return dx


@njit(cache=True)
def _count_above(rho, thr):
    """Number of particles with rho > thr (one pass, no allocation)."""
    k = 0
    for i in range(rho.shape[0]):
        if rho[i] > thr:
            k += 1
    return k


@njit(cache=True)
def _count_above_masked(rho, mask, thr):
    for i in range(rho.shape[0]):
        if mask[i] and rho[i] > thr:
            return True
    return False


@njit(cache=True)
def _inside_any(pos, spos, sracc, box):
    for s in range(spos.shape[0]):
        r2max = sracc[s] * sracc[s]
        for i in range(pos.shape[0]):
            dx = _mi(pos[i, 0] - spos[s, 0], box[0])
            dy = _mi(pos[i, 1] - spos[s, 1], box[1])
            dz = _mi(pos[i, 2] - spos[s, 2], box[2])
            if dx * dx + dy * dy + dz * dz < r2max:
                return True
    return False


@njit(cache=True)
def _any_close_pair(spos, sracc, box):
    """Some pair of sinks closer than both accretion radii (the merge distance test)."""
    ns = spos.shape[0]
    for i in range(ns):
        for j in range(i + 1, ns):
            dx = _mi(spos[j, 0] - spos[i, 0], box[0])
            dy = _mi(spos[j, 1] - spos[i, 1], box[1])
            dz = _mi(spos[j, 2] - spos[i, 2], box[2])
            lim = sracc[i] if sracc[i] < sracc[j] else sracc[j]
            if dx * dx + dy * dy + dz * dz < lim * lim:
                return True
    return False


@njit(cache=True)
def _indices_above(rho, thr, k):
    out = np.empty(k, dtype=np.int64)
    j = 0
    for i in range(rho.shape[0]):
        if rho[i] > thr:
            out[j] = i
            j += 1
    return out


@njit(cache=True, parallel=True)
def _accretion_targets(pos, vel, spos, svel, smass, sracc, G, strict, box):
    """For each gas particle, the index of the sink it is accreted by (-1: none).

    Bound to the sink: 1/2 v_rel^2 - G M / r < 0 inside racc; strict: |r x v_rel|^2 < G M racc.
    Among several sinks the most bound (smallest specific energy; ties: lower index) wins."""
    n = pos.shape[0]
    ns = spos.shape[0]
    tgt = np.full(n, -1, dtype=np.int64)
    for i in prange(n):
        best = 0.0
        for s in range(ns):
            dx = _mi(pos[i, 0] - spos[s, 0], box[0])
            dy = _mi(pos[i, 1] - spos[s, 1], box[1])
            dz = _mi(pos[i, 2] - spos[s, 2], box[2])
            r2 = dx * dx + dy * dy + dz * dz
            ra = sracc[s]
            if r2 >= ra * ra:
                continue
            wx = vel[i, 0] - svel[s, 0]
            wy = vel[i, 1] - svel[s, 1]
            wz = vel[i, 2] - svel[s, 2]
            r = np.sqrt(r2)
            if r > 0.0:
                e = 0.5 * (wx * wx + wy * wy + wz * wz) - G * smass[s] / r
            else:
                e = -np.inf
            if not (e < 0.0):
                continue
            if strict:
                jx = dy * wz - dz * wy
                jy = dz * wx - dx * wz
                jz = dx * wy - dy * wx
                if jx * jx + jy * jy + jz * jz >= G * smass[s] * ra:
                    continue
            if tgt[i] < 0 or e < best:
                best = e
                tgt[i] = s
    return tgt


@njit(cache=True)
def _absorb(spos, svel, smass, sspin, tgt, acc_idx, pos, vel, mass, box):
    """Add the accreted particles acc_idx (ascending) to their sinks tgt[i], in place.

    Sums are taken in particle-index order about the old sink position (minimum image)."""
    ns = spos.shape[0]
    dm = np.zeros(ns)
    mr = np.zeros((ns, 3))   # sum m_i (x_i - x_s)
    mv = np.zeros((ns, 3))   # sum m_i v_i
    for k in range(acc_idx.shape[0]):
        i = acc_idx[k]
        s = tgt[i]
        m = mass[i]
        dm[s] += m
        for d in range(3):
            mr[s, d] += m * _mi(pos[i, d] - spos[s, d], box[d])
            mv[s, d] += m * vel[i, d]
    for s in range(ns):
        if dm[s] == 0.0:
            continue
        M0 = smass[s]
        M1 = M0 + dm[s]
        dX = np.empty(3)
        v1 = np.empty(3)
        for d in range(3):
            dX[d] = mr[s, d] / M1
            v1[d] = (M0 * svel[s, d] + mv[s, d]) / M1
        # angular momentum about the new centre of mass, in its frame
        a0 = -dX[0]
        a1 = -dX[1]
        a2 = -dX[2]
        b0 = svel[s, 0] - v1[0]
        b1 = svel[s, 1] - v1[1]
        b2 = svel[s, 2] - v1[2]
        Lx = M0 * (a1 * b2 - a2 * b1)
        Ly = M0 * (a2 * b0 - a0 * b2)
        Lz = M0 * (a0 * b1 - a1 * b0)
        for k in range(acc_idx.shape[0]):
            i = acc_idx[k]
            if tgt[i] != s:
                continue
            m = mass[i]
            a0 = _mi(pos[i, 0] - spos[s, 0], box[0]) - dX[0]
            a1 = _mi(pos[i, 1] - spos[s, 1], box[1]) - dX[1]
            a2 = _mi(pos[i, 2] - spos[s, 2], box[2]) - dX[2]
            b0 = vel[i, 0] - v1[0]
            b1 = vel[i, 1] - v1[1]
            b2 = vel[i, 2] - v1[2]
            Lx += m * (a1 * b2 - a2 * b1)
            Ly += m * (a2 * b0 - a0 * b2)
            Lz += m * (a0 * b1 - a1 * b0)
        sspin[s, 0] += Lx
        sspin[s, 1] += Ly
        sspin[s, 2] += Lz
        smass[s] = M1
        for d in range(3):
            x = spos[s, d] + dX[d]
            if box[d] > 0.0:
                x -= box[d] * np.floor(x / box[d] + 0.5)
            spos[s, d] = x
            svel[s, d] = v1[d]


@njit(cache=True)
def _group_energies(g, c, pos, vel, mass, uth, eps, G, box):
    """(E_kin, E_therm, E_grav, E_rot) of group g (indices) in its centre-of-mass frame."""
    k = g.shape[0]
    rel = np.empty((k, 3))
    M = 0.0
    cm = np.zeros(3)
    vc = np.zeros(3)
    for a in range(k):
        j = g[a]
        for d in range(3):
            rel[a, d] = _mi(pos[j, d] - pos[c, d], box[d])
            cm[d] += mass[j] * rel[a, d]
            vc[d] += mass[j] * vel[j, d]
        M += mass[j]
    for d in range(3):
        cm[d] /= M
        vc[d] /= M
    ekin = 0.0
    eth = 0.0
    erot = 0.0
    for a in range(k):
        j = g[a]
        r0 = rel[a, 0] - cm[0]
        r1 = rel[a, 1] - cm[1]
        r2 = rel[a, 2] - cm[2]
        w0 = vel[j, 0] - vc[0]
        w1 = vel[j, 1] - vc[1]
        w2 = vel[j, 2] - vc[2]
        ekin += 0.5 * mass[j] * (w0 * w0 + w1 * w1 + w2 * w2)
        eth += mass[j] * uth[j]
        rr = r0 * r0 + r1 * r1 + r2 * r2
        if rr > 0.0:
            l0 = r1 * w2 - r2 * w1
            l1 = r2 * w0 - r0 * w2
            l2 = r0 * w1 - r1 * w0
            erot += 0.5 * mass[j] * (l0 * l0 + l1 * l1 + l2 * l2) / rr
    egrav = 0.0
    for a in range(k):
        i = g[a]
        for b in range(a + 1, k):
            j = g[b]
            dx = rel[a, 0] - rel[b, 0]
            dy = rel[a, 1] - rel[b, 1]
            dz = rel[a, 2] - rel[b, 2]
            e = eps[i] if eps[i] > eps[j] else eps[j]
            fac, w = _pair(dx * dx + dy * dy + dz * dz, H_FACTOR * e)
            egrav += G * mass[i] * mass[j] * w
    return ekin, eth, egrav, erot


@njit(cache=True)
def _viable(cand, pos, divv, spos, sracc, racc, box):
    """The candidates that pass the two cheap creation checks (converging flow, outside every
    existing sink's exclusion sphere racc_s + racc), in their order; ``_select_creations``
    applies the same checks again, so this only saves the group searches."""
    keep = np.zeros(cand.shape[0], dtype=np.bool_)
    for q in range(cand.shape[0]):
        c = cand[q]
        keep[q] = divv[c] < 0.0 and _outside_sinks(pos, c, spos, sracc, racc, box)
    return cand[keep]


@njit(cache=True, inline="always")
def _outside_sinks(pos, c, spos, sracc, racc, box):
    """Particle c is outside every existing sink's exclusion sphere, |x_c - x_s| >= racc_s + racc."""
    for s in range(spos.shape[0]):
        dx = _mi(pos[c, 0] - spos[s, 0], box[0])
        dy = _mi(pos[c, 1] - spos[s, 1], box[1])
        dz = _mi(pos[c, 2] - spos[s, 2], box[2])
        lim = sracc[s] + racc
        if dx * dx + dy * dy + dz * dz < lim * lim:
            return False
    return True


@njit(cache=True)
def _select_creations(cand, off, nb, pos, vel, mass, ids, pot, divv, uth, eps, spos, sracc,
                      racc, G, check_bound, box, taken):
    """Walk the candidates (already in priority order) and pick the ones that form sinks.

    ``taken`` marks particles already accreted this pass (no group may contain them).
    Returns (owner (N,) int64: index of the new sink that takes each particle, -1 = none,
    -2 = taken; the new sinks' (pos, vel, mass, spin) arrays; their number)."""
    n = pos.shape[0]
    owner = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        if taken[i]:
            owner[i] = -2
    nc = cand.shape[0]
    npos = np.zeros((nc, 3))
    nvel = np.zeros((nc, 3))
    nmass = np.zeros(nc)
    nspin = np.zeros((nc, 3))
    nnew = 0
    for q in range(nc):
        c = cand[q]
        if owner[c] != -1 or not (divv[c] < 0.0):
            continue
        if not _outside_sinks(pos, c, spos, sracc, racc, box):   # existing sinks
            continue
        ok = True
        for s in range(nnew):  # sinks made in this pass
            dx = _mi(pos[c, 0] - npos[s, 0], box[0])
            dy = _mi(pos[c, 1] - npos[s, 1], box[1])
            dz = _mi(pos[c, 2] - npos[s, 2], box[2])
            if dx * dx + dy * dy + dz * dz < 4.0 * racc * racc:
                ok = False
                break
        if not ok:
            continue
        g = nb[off[q]:off[q + 1]]
        for a in range(g.shape[0]):
            j = g[a]
            if owner[j] != -1:
                ok = False
                break
            if pot[j] < pot[c] or (pot[j] == pot[c] and ids[j] < ids[c]):
                ok = False
                break
        if not ok:
            continue
        if check_bound:
            ekin, eth, egrav, erot = _group_energies(g, c, pos, vel, mass, uth, eps, G, box)
            if not (egrav < 0.0):
                continue
            alpha = eth / (-egrav)
            beta = erot / (-egrav)
            if not (alpha <= 0.5 and alpha + beta <= 1.0 and ekin + eth + egrav < 0.0):
                continue
        # accept: mass, momentum, centre of mass and spin of the group
        k = g.shape[0]
        M = 0.0
        cm = np.zeros(3)
        P = np.zeros(3)
        for a in range(k):
            j = g[a]
            M += mass[j]
            for d in range(3):
                cm[d] += mass[j] * _mi(pos[j, d] - pos[c, d], box[d])
                P[d] += mass[j] * vel[j, d]
        vc = np.empty(3)
        for d in range(3):
            cm[d] /= M
            vc[d] = P[d] / M
        L = np.zeros(3)
        for a in range(k):
            j = g[a]
            r0 = _mi(pos[j, 0] - pos[c, 0], box[0]) - cm[0]
            r1 = _mi(pos[j, 1] - pos[c, 1], box[1]) - cm[1]
            r2 = _mi(pos[j, 2] - pos[c, 2], box[2]) - cm[2]
            w0 = vel[j, 0] - vc[0]
            w1 = vel[j, 1] - vc[1]
            w2 = vel[j, 2] - vc[2]
            L[0] += mass[j] * (r1 * w2 - r2 * w1)
            L[1] += mass[j] * (r2 * w0 - r0 * w2)
            L[2] += mass[j] * (r0 * w1 - r1 * w0)
            owner[j] = nnew
        for d in range(3):
            x = pos[c, d] + cm[d]
            if box[d] > 0.0:
                x -= box[d] * np.floor(x / box[d] + 0.5)
            npos[nnew, d] = x
            nvel[nnew, d] = vc[d]
            nspin[nnew, d] = L[d]
        nmass[nnew] = M
        nnew += 1
    return owner, npos, nvel, nmass, nspin, nnew


@njit(cache=True)
def _merge(spos, svel, smass, sracc, sspin, sids, G, box):
    """Merge bound pairs closer than both accretion radii, repeatedly, lowest (i, j) first.

    Works in place; returns the boolean 'alive' mask."""
    ns = spos.shape[0]
    alive = np.ones(ns, dtype=np.bool_)
    again = True
    while again:
        again = False
        for i in range(ns):
            if not alive[i]:
                continue
            for j in range(i + 1, ns):
                if not alive[j]:
                    continue
                r = np.empty(3)
                w = np.empty(3)
                for d in range(3):
                    r[d] = _mi(spos[j, d] - spos[i, d], box[d])
                    w[d] = svel[j, d] - svel[i, d]
                d2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
                lim = sracc[i] if sracc[i] < sracc[j] else sracc[j]
                if d2 >= lim * lim:
                    continue
                Mt = smass[i] + smass[j]
                dist = np.sqrt(d2)
                if dist > 0.0 and not (0.5 * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) < G * Mt / dist):
                    continue
                # keep the more massive one (equal: lower id) in slot a, remove b
                if smass[j] > smass[i] or (smass[j] == smass[i] and sids[j] < sids[i]):
                    a, b = j, i
                else:
                    a, b = i, j
                ma = smass[a]
                mb = smass[b]
                rb = np.empty(3)   # x_b - x_a
                for d in range(3):
                    rb[d] = _mi(spos[b, d] - spos[a, d], box[d])
                dX = np.empty(3)
                v1 = np.empty(3)
                for d in range(3):
                    dX[d] = mb * rb[d] / Mt
                    v1[d] = (ma * svel[a, d] + mb * svel[b, d]) / Mt
                L = np.zeros(3)
                for t in range(2):
                    m = ma if t == 0 else mb
                    s = a if t == 0 else b
                    p0 = t * rb[0] - dX[0]
                    p1 = t * rb[1] - dX[1]
                    p2 = t * rb[2] - dX[2]
                    q0 = svel[s, 0] - v1[0]
                    q1 = svel[s, 1] - v1[1]
                    q2 = svel[s, 2] - v1[2]
                    L[0] += m * (p1 * q2 - p2 * q1)
                    L[1] += m * (p2 * q0 - p0 * q2)
                    L[2] += m * (p0 * q1 - p1 * q0)
                for d in range(3):
                    sspin[a, d] = sspin[a, d] + sspin[b, d] + L[d]
                    x = spos[a, d] + dX[d]
                    if box[d] > 0.0:
                        x -= box[d] * np.floor(x / box[d] + 0.5)
                    spos[a, d] = x
                    svel[a, d] = v1[d]
                smass[a] = Mt
                sracc[a] = sracc[a] if sracc[a] > sracc[b] else sracc[b]
                alive[b] = False
                again = True
                if b == i:
                    break
    return alive


@njit(cache=True, inline="always")
def _sep2(pos, i, rpos, r, box):
    """|x_i - x_r|^2, minimum image along the axes with box > 0."""
    d2 = 0.0
    for k in range(3):
        dx = _mi(pos[i, k] - rpos[r, k], box[k])
        d2 += dx * dx
    return d2


@njit(cache=True)
def near_removed(pos, h, rpos, rh, box):
    """For each particle i: is some removed particle r within max(H_i, H_r) (minimum image
    where box > 0), i.e. did r enter i's SPH sums?  O(len(pos) x len(rpos)), for the few
    particles a sink event removes (the engine re-evaluates those neighbours' forces)."""
    n = pos.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for r in range(rpos.shape[0]):
            d2 = _sep2(pos, i, rpos, r, box)
            hh = max(h[i], rh[r])
            if d2 < hh * hh:
                out[i] = True
                break
    return out


@njit(cache=True)
def removed_density(pos, h, rpos, rmass, box, ndim, kid):
    """The density each particle i loses when the particles r leave its kernel sum, at
    fixed support radius H_i (the summand of Price 2012 eq. 10):

        d rho_i = sum_r m_r W(|x_i - x_r|, H_i),   W = C_d w(q) / H^d,  q = r / H;

    0 where no removed particle lies within H_i (minimum image where box > 0).
    O(len(pos) x len(rpos)), for the few particles a sink event removes."""
    n = pos.shape[0]
    out = np.zeros(n)
    c = kernel_norm(ndim, kid)
    for i in range(n):
        H = h[i]
        if not H > 0.0:
            continue
        s = 0.0
        for r in range(rpos.shape[0]):
            d2 = _sep2(pos, i, rpos, r, box)
            if d2 < H * H:
                q = math.sqrt(d2) / H
                if q < 1.0:
                    s += rmass[r] * kernel_shape(q, ndim, kid)
        if s > 0.0:
            out[i] = c * s / H ** ndim
    return out


@njit(cache=True, parallel=True)
def survivor_densities(pos, mass, h, rho, current, gone, idx, etad, ndim, kid, box, tol, hmax,
                       search):
    """H and rho of the particles ``idx`` (into ``pos``) solved at these positions twice: with
    every particle in their sums, and without the particles flagged ``gone`` (a sink event
    between synchronisation points). Candidates within ``search`` H_i (minimum image where
    box > 0; a local grid of the particles near ``idx`` otherwise), each solve as ``density``
    solves (``_solve_one``, from H_i). Where ``current[a]`` (a particle whose h and rho were
    solved at these positions, e.g. active at this substep) the first solve is its own h and
    rho. Returns ``(H_with, rho_with, H_without, rho_without, ok)``; ok is False where a root
    lay beyond the candidate radius. For the few survivors whose sums held removed gas."""
    k = idx.shape[0]
    hw = np.zeros(k)
    rw = np.zeros(k)
    hx = np.zeros(k)
    rx = np.zeros(k)
    ok = np.ones(k, dtype=np.bool_)
    per = box[0] > 0.0 or box[1] > 0.0 or box[2] > 0.0
    # the particles within reach of any query, binned (or all of them in a periodic box)
    reach = np.empty(k)
    for a in range(k):
        reach[a] = search * h[idx[a]]
    cand, lo, hi, rmax = reach_candidates(pos, idx, reach, per)
    nc = cand.shape[0]
    if per:
        start = np.array([0, nc], dtype=np.int64)
        items = cand
        dims = np.ones(3, dtype=np.int64)
        side = np.inf
    else:
        start, items, dims, side = local_grid(pos, cand, lo, hi, rmax)
    for a in prange(k):
        i = idx[a]
        rs = search * h[i]
        if per:
            x0, x1, y0, y1, z0, z1 = 0, 0, 0, 0, 0, 0
        else:
            x0, x1 = grid_range(pos[i, 0], rs, lo, dims, side, 0)
            y0, y1 = grid_range(pos[i, 1], rs, lo, dims, side, 1)
            z0, z1 = grid_range(pos[i, 2], rs, lo, dims, side, 2)
        m_ = 0   # the cells' particles: room for the candidates
        for cx in range(x0, x1 + 1):
            for cy in range(y0, y1 + 1):
                c0 = (cx * dims[1] + cy) * dims[2]
                m_ += start[c0 + z1 + 1] - start[c0 + z0]
        r2a = np.empty(m_)
        ma = np.empty(m_)
        r2b = np.empty(m_)
        mb = np.empty(m_)
        na = 0
        nb = 0
        for cx in range(x0, x1 + 1):
            for cy in range(y0, y1 + 1):
                for cz in range(z0, z1 + 1):
                    c = (cx * dims[1] + cy) * dims[2] + cz
                    for p in range(start[c], start[c + 1]):
                        j = items[p]
                        d2 = _sep2(pos, i, pos, j, box)
                        if d2 < rs * rs:
                            r2a[na] = d2
                            ma[na] = mass[j]
                            na += 1
                            if not gone[j]:
                                r2b[nb] = d2
                                mb[nb] = mass[j]
                                nb += 1
        rb = np.empty(na)
        tt = np.empty((2, na))
        if current[a]:
            H1, r1, s1 = h[i], rho[i], ST_DONE
        else:
            H1, r1, _, _, s1 = _solve_one(r2a, ma, na, mass[i], h[i], rs, etad, ndim, kid, tol, 50,
                                          hmax, True, rb, tt)
        # (from the first root: the removed share moves it by a few percent)
        H2, r2, _, _, s2 = _solve_one(r2b, mb, nb, mass[i], H1 if s1 == ST_DONE else h[i], rs, etad,
                                      ndim, kid, tol, 50, hmax, True, rb, tt)
        hw[a] = H1
        rw[a] = r1
        hx[a] = H2
        rx[a] = r2
        ok[a] = s1 == ST_DONE and s2 == ST_DONE
    return hw, rw, hx, rx, ok


# ----------------------------------------------------------------------------- model
class SinkModel:
    """Sink creation, accretion and merging applied after each full step (see module doc).

    ``cfg_sinks`` is the plain ``physics.sinks`` dict: ``density_threshold``,
    ``accretion_radius``, ``strict``, ``merge``, ``check_bound`` (``enabled`` is the caller's).
    """

    def __init__(self, cfg_sinks: dict, G: float, ndim: int):
        self.threshold = float(cfg_sinks.get("density_threshold", 1e6))
        self.racc = float(cfg_sinks.get("accretion_radius", 0.01))
        self.strict = bool(cfg_sinks.get("strict", False))
        self.merge = bool(cfg_sinks.get("merge", False))
        self.check_bound = bool(cfg_sinks.get("check_bound", True))
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"physics.sinks.density_threshold must be a finite number > 0, got {self.threshold}")
        if not (np.isfinite(self.racc) and self.racc > 0):
            raise ValueError(f"physics.sinks.accretion_radius must be a finite number > 0, got {self.racc}")
        self.G = float(G)
        self.ndim = int(ndim)
        self.n_created = 0
        self.n_accreted = 0
        self.n_merged = 0
        self.last_keep = None

    # -------------------------------------------------------------------------
    @staticmethod
    def _box(box):
        b = np.zeros(3)
        if box is not None:
            bb = np.asarray(box, dtype=np.float64).ravel()
            b[: bb.size] = bb
        return b

    @staticmethod
    def _softening(forces, gas):
        f = getattr(forces, "softening", None)
        if f is None:
            return np.zeros(gas.n)
        return np.ascontiguousarray(np.broadcast_to(np.asarray(f(gas), dtype=np.float64), (gas.n,)))

    def _G(self, forces):
        return float(getattr(forces, "G", self.G))

    def apply(self, gas, sinks, next_id, forces, box, active=None):
        """One pass of accretion, creation and (optionally) merging.

        Returns ``(gas, sinks, next_id, changed)``; ``gas`` is a new state without the
        particles that were accreted or turned into sinks when anything changed, and
        ``self.last_keep`` the surviving particles' indices into the old ``gas`` (None when
        none was removed).  ``active`` (boolean mask, individual time steps between
        synchronisation points): only active particles, whose density, potential and div v
        are fresh, may seed a sink; the caller passes velocities predicted to the current
        time for the others.  A new sink's acceleration is its members' mass-weighted mean
        (used until its next force evaluation)."""
        self.last_keep = None
        n_above = _count_above(gas.rho, self.threshold) if gas.n else 0
        if sinks.n == 0 and n_above == 0:
            return gas, sinks, next_id, False
        G = self._G(forces)
        b = self._box(box)
        changed = False
        sinks = sinks.copy()
        removed = np.zeros(gas.n, dtype=np.bool_)

        # 1. accretion onto existing sinks
        if sinks.n and gas.n:
            with one_thread(gas.n * sinks.n < 4 * SMALL_ELEMENTWISE):   # 3000 x 3: 77 us on 2 threads, 19 on one
                tgt = _accretion_targets(gas.pos, gas.vel, sinks.pos, sinks.vel, sinks.mass, sinks.racc,
                                         G, self.strict, b)
            acc_idx = np.flatnonzero(tgt >= 0)
            if acc_idx.size:
                _absorb(sinks.pos, sinks.vel, sinks.mass, sinks.spin, tgt, acc_idx, gas.pos, gas.vel,
                        gas.mass, b)
                removed[acc_idx] = True
                self.n_accreted += int(acc_idx.size)
                changed = True

        # 2. creation
        if n_above:
            cand, tree = self._candidates(gas, sinks, active, b, forces, n_above, removed)
            if cand.size:
                off, nb = self._groups(gas, cand, b, tree)
                uth = (np.ascontiguousarray(getattr(forces, 'support_thermal_specific', forces.thermal_specific)(gas),
                                            dtype=np.float64)
                       if self.check_bound else np.zeros(gas.n))
                eps = self._softening(forces, gas) if self.check_bound else np.zeros(gas.n)
                # particles accreted in step 1 cannot join a new group (taken = removed)
                owner, npos, nvel, nmass, nspin, nnew = _select_creations(
                    cand, off, nb, gas.pos, gas.vel, gas.mass, gas.ids, gas.pot, gas.divv, uth, eps,
                    sinks.pos, sinks.racc, self.racc, G, self.check_bound, b, removed)
                if nnew:
                    ids = np.arange(next_id, next_id + nnew, dtype=np.uint64)
                    next_id += nnew
                    sinks.append(npos[:nnew], nvel[:nnew], nmass[:nnew], ids, np.full(nnew, self.racc),
                                 nspin[:nnew])
                    if getattr(gas, "acc", None) is not None and gas.acc.shape[0] == gas.n:
                        mem = np.flatnonzero(owner >= 0)
                        macc = np.zeros((nnew, 3))
                        np.add.at(macc, owner[mem], gas.mass[mem, None] * gas.acc[mem])
                        sinks.acc[sinks.n - nnew:] = macc / nmass[:nnew, None]
                    removed |= owner >= 0
                    self.n_created += nnew
                    changed = True

        # 3. merging
        if self.merge and sinks.n > 1:
            alive = _merge(sinks.pos, sinks.vel, sinks.mass, sinks.racc, sinks.spin, sinks.ids, G, b)
            if not alive.all():
                self.n_merged += int((~alive).sum())
                sinks = type(sinks)(**{f: np.ascontiguousarray(getattr(sinks, f)[alive]) for f in sinks.ARRAYS})
                changed = True

        if self.ndim == 2 and sinks.n:
            sinks.pos[:, 2] = 0.0
            sinks.vel[:, 2] = 0.0
        if removed.any():
            self.last_keep = np.flatnonzero(~removed)
            gas = gas.subset(self.last_keep)
        return gas, sinks, next_id, changed

    def may_act(self, gas, sinks, active, box, forces=None) -> bool:
        """Pre-check for ``apply(..., active=active)``: False only when that call would
        change nothing. Without ``forces``: no active particle above the density threshold
        and no particle inside an accretion radius. With it (the engine, for its last tree
        and softening), creation is tested as far as ``apply`` tests it before the groups:
        an active particle above the threshold that passes checks 2-4 (outside the sinks'
        exclusion spheres, div v < 0, a potential minimum within racc); and merging as far
        as a pair of sinks closer than both accretion radii."""
        if gas.n == 0:
            return False
        b = self._box(box)
        if sinks.n > 0 and _inside_any(gas.pos, sinks.pos, sinks.racc, b):
            return True
        if self.merge and sinks.n > 1 and _any_close_pair(sinks.pos, sinks.racc, b):
            return True
        if not _count_above_masked(gas.rho, active, self.threshold):
            return False
        if forces is None:
            return True
        n_above = _count_above(gas.rho, self.threshold)
        return self._candidates(gas, sinks, active, b, forces, n_above)[0].size > 0

    def _candidates(self, gas, sinks, active, b, forces, n_above, removed=None):
        """The particles that pass creation checks 1-4 (above the threshold, not accreted in
        this pass, active if a mask is given, converging, outside the sinks' exclusion
        spheres, a potential minimum within racc), in priority order (increasing potential,
        then id), and the engine's tree when it was built on these positions (else None).
        Check 4 runs before any group is built: near a collapsing core most candidates have
        a neighbour of lower potential (``_potential_minima``, the same test as
        ``_select_creations``)."""
        cand = _indices_above(gas.rho, self.threshold, n_above)
        if removed is not None:
            cand = cand[~removed[cand]]
        if active is not None:
            cand = cand[active[cand]]
        cand = _viable(cand, gas.pos, gas.divv, sinks.pos, sinks.racc, self.racc, b)
        tree = getattr(forces, "tree", None)
        if not (tree is not None and tree.n == gas.n and _same_rows(tree.spos, gas.pos, tree.order)):
            tree = None
        if cand.size:
            order = np.lexsort((gas.ids[cand], gas.pot[cand]))
            cand = np.ascontiguousarray(cand[order])
            cand = cand[_potential_minima(cand, gas.pos, gas.pot, gas.ids, self.racc, b, tree)]
        return cand, tree

    def _groups(self, gas, cand, b, tree=None):
        """CSR neighbour lists (|x_j - x_c| < racc, c included) of the candidates; ``tree``
        (the force engine's last one, already checked to be built on these positions) is
        used when given."""
        from .tree import build_tree, neighbours_gather
        if tree is not None:
            return neighbours_gather(tree, gas.pos, gas.pos[cand], np.full(cand.size, self.racc), box=b)
        if cand.size * gas.n <= 4_000_000:
            return _brute_groups(gas.pos, cand, self.racc, b)
        tree = build_tree(gas.pos, gas.mass, self.ndim)
        return neighbours_gather(tree, gas.pos, gas.pos[cand], np.full(cand.size, self.racc), box=b)


def _potential_minima(cand, pos, pot, ids, racc, box, tree=None):
    """Boolean mask of the candidates c with phi_c <= phi_j for every j with |x_j - x_c| <
    racc (ties: the lower id; creation check 4), each search stopping at the first j that
    fails it. ``tree`` (built on ``pos``) prunes the search; without it every particle is
    scanned. Distances are computed as in the group searches, so a candidate passes here
    exactly when its group has no particle of lower potential."""
    cand = np.ascontiguousarray(cand, dtype=np.int64)
    if tree is None:
        return _minima_brute(cand, pos, pot, ids, float(racc), box)
    return _minima_tree(cand, pos, pot, ids, float(racc), box, tree.spos, tree.order, tree.next,
                        tree.leaf, tree.start, tree.count, tree.bmin, tree.bmax)


@njit(cache=True, inline="always")
def _lower(pot, ids, j, c):
    return pot[j] < pot[c] or (pot[j] == pot[c] and ids[j] < ids[c])


@njit(cache=True)
def _minima_brute(cand, pos, pot, ids, r, box):
    r2 = r * r
    keep = np.ones(cand.shape[0], dtype=np.bool_)
    for q in range(cand.shape[0]):
        c = cand[q]
        for j in range(pos.shape[0]):
            dx = _mi(pos[j, 0] - pos[c, 0], box[0])
            dy = _mi(pos[j, 1] - pos[c, 1], box[1])
            dz = _mi(pos[j, 2] - pos[c, 2], box[2])
            if dx * dx + dy * dy + dz * dz < r2 and _lower(pot, ids, j, c):
                keep[q] = False
                break
    return keep


@njit(cache=True)
def _minima_tree(cand, pos, pot, ids, r, box, spos, order, nxt, leaf, start, count, bmin, bmax):
    """``_potential_minima`` with the tree: ``tree._gather_walk``'s stackless walk (the same
    pruning and distances), left at the first particle of lower potential."""
    r2 = r * r
    nn = nxt.shape[0]
    keep = np.ones(cand.shape[0], dtype=np.bool_)
    for q in range(cand.shape[0]):
        c = cand[q]
        q0 = pos[c, 0]
        q1 = pos[c, 1]
        q2 = pos[c, 2]
        nd = 0
        while nd < nn:
            if _box_dist2(q0, q1, q2, bmin, bmax, nd, box) >= r2:
                nd = nxt[nd]
                continue
            if leaf[nd]:
                s = start[nd]
                for k in range(s, s + count[nd]):
                    dx = _mi(spos[k, 0] - q0, box[0])
                    dy = _mi(spos[k, 1] - q1, box[1])
                    dz = _mi(spos[k, 2] - q2, box[2])
                    if dx * dx + dy * dy + dz * dz < r2 and _lower(pot, ids, order[k], c):
                        keep[q] = False
                        break
                if not keep[q]:
                    break
                nd = nxt[nd]
            else:
                nd += 1
    return keep


@njit(cache=True)
def _same_rows(spos, pos, order):
    """np.array_equal(spos, pos[order]) without the gather (stops at the first difference)."""
    for k in range(order.shape[0]):
        j = order[k]
        for d in range(3):
            if spos[k, d] != pos[j, d]:
                return False
    return True


@njit(cache=True, parallel=True)
def _brute_groups(pos, cand, r, box):
    m = cand.shape[0]
    n = pos.shape[0]
    r2 = r * r
    cnt = np.zeros(m, dtype=np.int64)
    for q in prange(m):
        c = cand[q]
        k = 0
        for j in range(n):
            dx = _mi(pos[j, 0] - pos[c, 0], box[0])
            dy = _mi(pos[j, 1] - pos[c, 1], box[1])
            dz = _mi(pos[j, 2] - pos[c, 2], box[2])
            if dx * dx + dy * dy + dz * dz < r2:
                k += 1
        cnt[q] = k
    off = np.zeros(m + 1, dtype=np.int64)
    for q in range(m):
        off[q + 1] = off[q] + cnt[q]
    idx = np.empty(off[m], dtype=np.int64)
    for q in prange(m):
        c = cand[q]
        k = off[q]
        for j in range(n):
            dx = _mi(pos[j, 0] - pos[c, 0], box[0])
            dy = _mi(pos[j, 1] - pos[c, 1], box[1])
            dz = _mi(pos[j, 2] - pos[c, 2], box[2])
            if dx * dx + dy * dy + dz * dz < r2:
                idx[k] = j
                k += 1
    return off, idx
