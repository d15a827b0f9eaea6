"""SPH momentum and energy equations in the grad-h form, with artificial viscosity.

Equations (Price 2012, J. Comput. Phys. 231, 759, eqs. 34-35; Springel & Hernquist 2002),
x_ij = x_i - x_j (minimum image in periodic boxes), r_hat = x_ij / r, v_ij = v_i - v_j,
w_ij = v_ij . r_hat, F_ij(H) = dW/dr(r, H) <= 0:

    dv_i/dt = - sum_j m_j [ (P_i + q_i^ij) / (Omega_i rho_i^2) F_ij(H_i)
                          + (P_j + q_j^ij) / (Omega_j rho_j^2) F_ij(H_j) ] r_hat
    du_i/dt =   sum_j m_j (P_i + q_i^ij) / (Omega_i rho_i^2) F_ij(H_i) w_ij

Artificial viscosity, ``visc_form=0`` (Monaghan 1997 signal-velocity form, with beta
multiplying alpha as in Morris & Monaghan 1997, so a time-dependent alpha scales both terms;
Phantom, Price et al. 2018, instead uses a per-particle v_sig,i = alpha_i c_i + beta |w_ij|
with beta not multiplied by alpha): for approaching pairs (w_ij < 0)

    q_i^ij = -1/2 rho_i abar_ij fbar_ij v_sig,ij w_ij,   v_sig,ij = (c_i + c_j)/2 - beta w_ij

(abar = (alpha_i + alpha_j)/2, fbar = Balsara factor (f_i + f_j)/2 or 1); with beta = 2 this is
Monaghan's v_sig = c_i + c_j - 4 w_ij with K = alpha/2.  The viscous heating term follows from
putting q in the energy equation, so total energy is conserved exactly in continuous time.

``visc_form=1`` (Monaghan & Pongracic 1985; Monaghan 1992 eq. 4.2): for v_ij . x_ij < 0

    Pi_ij = fbar abar (-cbar mu_ij + beta mu_ij^2) / rhobar,  mu_ij = hbar v_ij.x_ij / (r^2 + 0.01 hbar^2)
    dv_i/dt += -sum_j m_j Pi_ij gradbar W,   du_i/dt += 1/2 sum_j m_j Pi_ij v_ij . gradbar W

with gradbar W = (F_ij(H_i) + F_ij(H_j))/2 r_hat and hbar = (H_i + H_j)/4 (the Monaghan h = H/2).
In both forms beta multiplies alpha, so alpha = 0 switches viscosity off and alpha = 1,
beta = 2 is the standard choice.

Balsara (1995) switch: f_i = |div v|_i / (|div v|_i + |curl v|_i + 1e-4 c_i / h_i), h = H/2, with
(Price 2012 eqs. 100-101)  div v_i = -1/(Omega_i rho_i) sum_j m_j w_ij F_ij(H_i),
curl v_i = -1/(Omega_i rho_i) sum_j m_j (v_ij x r_hat) F_ij(H_i).

Artificial conductivity (Price 2008, eq. 28), coefficient alpha_u = ``conductivity``:

    du_i/dt += sum_j m_j alpha_u v_sig^u (u_i - u_j) Fbar_ij / rhobar,
    v_sig^u = sqrt(|P_i - P_j| / rhobar),  Fbar = (F(H_i)/Omega_i + F(H_j)/Omega_j)/2.

Pairwise forces are antisymmetric bit for bit (each i sums its own neighbour list in fixed
order; no scatter writes), so total momentum is conserved to round-off and results do not
depend on the thread count.

Returned ``vsig_i`` = max over neighbours of (c_i + c_j)/2 + beta max(-w_ij, 0) (and >= c_i),
used by :func:`courant_dt`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import get_num_threads, njit, prange

from .density import _box3, _lane_sum, min_image
from .kernels import kernel_dshape, kernel_norm
from .parallel import SMALL_ELEMENTWISE, one_thread


@njit(parallel=True, cache=True)
def _divcurl(targets, pos, vel, mass, invh, fac, rho, omega, cs, offs, nbr, ndim, kid, box,
             divv, curlv, fbal):
    """div v, |curl v| and the Balsara factor for particles ``targets``; row ``a`` of the CSR
    neighbour list (offs, nbr) belongs to particle targets[a]."""
    for a in prange(targets.shape[0]):
        i = targets[a]
        xi = pos[i, 0]
        yi = pos[i, 1]
        zi = pos[i, 2]
        vxi = vel[i, 0]
        vyi = vel[i, 1]
        vzi = vel[i, 2]
        ih = invh[i]
        fi = fac[i]
        dv = 0.0
        cx = 0.0
        cy = 0.0
        cz = 0.0
        for k in range(offs[a], offs[a + 1]):
            j = nbr[k]
            if j == i:
                continue
            dx = min_image(xi - pos[j, 0], box[0])
            dy = min_image(yi - pos[j, 1], box[1])
            dz = min_image(zi - pos[j, 2], box[2])
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            q = r * ih
            if q >= 1.0 or r == 0.0:
                continue
            F = mass[j] * fi * kernel_dshape(q, ndim, kid) / r
            ux = vxi - vel[j, 0]
            uy = vyi - vel[j, 1]
            uz = vzi - vel[j, 2]
            dv += (ux * dx + uy * dy + uz * dz) * F
            cx += (uy * dz - uz * dy) * F
            cy += (uz * dx - ux * dz) * F
            cz += (ux * dy - uy * dx) * F
        s = -1.0 / (omega[i] * rho[i]) if rho[i] > 0.0 else 0.0
        divv[i] = s * dv
        curlv[i] = abs(s) * math.sqrt(cx * cx + cy * cy + cz * cz)
        den = abs(divv[i]) + curlv[i] + 1e-4 * cs[i] * 2.0 * ih
        fbal[i] = abs(divv[i]) / den if den > 0.0 else 1.0


@njit(parallel=True, cache=True)
def _forces(targets, pos, vel, mass, h, invh, fac, rho, P, cs, omega, A, B, alpha, fbal, u,
            offs, nbr, ndim, kid, box, visc_form, beta, cond, acc, dudt, vsig):
    """Accelerations, du/dt and vsig for particles ``targets`` (row ``a`` of the CSR list
    belongs to targets[a]); every other particle enters only as a neighbour."""
    for a in prange(targets.shape[0]):
        i = targets[a]
        xi = pos[i, 0]
        yi = pos[i, 1]
        zi = pos[i, 2]
        vxi = vel[i, 0]
        vyi = vel[i, 1]
        vzi = vel[i, 2]
        ihi = invh[i]
        faci = fac[i]
        rhoi = rho[i]
        ci = cs[i]
        Ai = A[i]
        Bi = B[i]
        ax = 0.0
        ay = 0.0
        az = 0.0
        du = 0.0
        vs = ci
        for k in range(offs[a], offs[a + 1]):
            j = nbr[k]
            if j == i:
                continue
            dx = min_image(xi - pos[j, 0], box[0])
            dy = min_image(yi - pos[j, 1], box[1])
            dz = min_image(zi - pos[j, 2], box[2])
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            if r == 0.0:
                continue
            ihj = invh[j]
            qi = r * ihi
            qj = r * ihj
            Fi = faci * kernel_dshape(qi, ndim, kid) if qi < 1.0 else 0.0
            Fj = fac[j] * kernel_dshape(qj, ndim, kid) if qj < 1.0 else 0.0
            if Fi == 0.0 and Fj == 0.0:
                continue
            invr = 1.0 / r
            ex = dx * invr
            ey = dy * invr
            ez = dz * invr
            w = (vxi - vel[j, 0]) * ex + (vyi - vel[j, 1]) * ey + (vzi - vel[j, 2]) * ez
            rhoj = rho[j]
            Aj = A[j]
            cbar = 0.5 * (ci + cs[j])
            vsij = cbar - beta * w if w < 0.0 else cbar
            if vsij > vs:
                vs = vsij
            mj = mass[j]
            if visc_form == 0:
                ti = Ai
                tj = Aj
                if w < 0.0:
                    qf = -0.5 * 0.5 * (alpha[i] + alpha[j]) * 0.5 * (fbal[i] + fbal[j]) * vsij * w
                    ti = Ai + qf * Bi
                    tj = Aj + qf * B[j]
                g = -mj * (ti * Fi + tj * Fj)
                du += mj * ti * Fi * w
            else:
                g = -mj * (Ai * Fi + Aj * Fj)
                du += mj * Ai * Fi * w
                if w < 0.0:
                    hb = 0.25 * (h[i] + h[j])
                    mu = hb * w * r / (r * r + 0.01 * hb * hb)
                    Pij = (0.5 * (fbal[i] + fbal[j]) * 0.5 * (alpha[i] + alpha[j])
                           * (-cbar * mu + beta * mu * mu) / (0.5 * (rhoi + rhoj)))
                    gb = 0.5 * (Fi + Fj)
                    g -= mj * Pij * gb
                    du += 0.5 * mj * Pij * gb * w
            if cond > 0.0:
                rb = 0.5 * (rhoi + rhoj)
                vu = math.sqrt(abs(P[i] - P[j]) / rb)
                fb = 0.5 * (Fi / omega[i] + Fj / omega[j])
                du += mj * cond * vu * (u[i] - u[j]) * fb / rb
            ax += g * ex
            ay += g * ey
            az += g * ez
        acc[i, 0] = ax
        acc[i, 1] = ay
        acc[i, 2] = az
        dudt[i] = du
        vsig[i] = vs


@njit(cache=True, inline="always")
def _dshape(q, ndim, kid):
    """kernel_dshape for q < 1 with the cubic spline written out (same arithmetic, so the
    results are bitwise those of kernel_dshape; the other kernels call it)."""
    if kid == 0:
        if q < 0.5:
            return -12.0 * q + 18.0 * q * q
        t = 1.0 - q
        return -6.0 * t * t
    return kernel_dshape(q, ndim, kid)


@njit(cache=True, inline="always")
def _dshape_masked(q, ndim, kid):
    """kernel_dshape(q) for q < 1 and exactly 0.0 for q >= 1, without branches for the
    cubic spline: both pieces are computed and combined with 0/1 factors (d1 * 1 + d2 * 0
    = d1 bitwise), so the values are those of ``q < 1 ? _dshape(q) : 0`` while the
    ~50%-unpredictable q < 0.5 and q < 1 tests cost no mispredicted branches."""
    if kid == 0:
        fin = np.float64(q < 1.0)
        qc = min(q, 1.0)
        fn = np.float64(qc < 0.5)
        t = 1.0 - qc
        return ((-12.0 * qc + 18.0 * qc * qc) * fn + (-6.0 * t * t) * (1.0 - fn)) * fin
    return kernel_dshape(q, ndim, kid) if q < 1.0 else 0.0


@njit(cache=True, inline="always")
def _put_row(pk, i, pos, vel, invh, fac_i, cs, A_i, B_i, mass, alpha, fbal_i):
    """Row i of the packed pair-loop inputs (see ``_pack``)."""
    pk[i, 0] = pos[i, 0]
    pk[i, 1] = pos[i, 1]
    pk[i, 2] = pos[i, 2]
    pk[i, 3] = vel[i, 0]
    pk[i, 4] = vel[i, 1]
    pk[i, 5] = vel[i, 2]
    pk[i, 6] = invh[i]
    pk[i, 7] = fac_i
    pk[i, 8] = cs[i]
    pk[i, 9] = A_i
    pk[i, 10] = B_i
    pk[i, 11] = mass[i]
    pk[i, 12] = alpha[i]
    pk[i, 13] = fbal_i


@njit(parallel=True, cache=True)
def _pack(pos, vel, invh, fac, cs, A, B, mass, alpha, fbal):
    """Per-particle inputs of the pair loop in one row (14 doubles, two cache lines), so a
    neighbour costs two line fetches instead of one per array."""
    n = pos.shape[0]
    pk = np.empty((n, 14))
    for i in prange(n):
        _put_row(pk, i, pos, vel, invh, fac[i], cs, A[i], B[i], mass, alpha, fbal[i])
    return pk


@njit(cache=True, error_model="numpy")
def _pack_at(rows, pos, vel, invh, fac_r, cs, P, omega, rho, mass, alpha):
    """``_pack`` for the particles ``rows`` only (fac_r: their kernel factors), with
    A = P / (omega rho^2) and B = 1 / (omega rho) evaluated as the full call's numpy
    expressions do; the other rows are left unset, and fbal (column 13) is 1."""
    n = pos.shape[0]
    pk = np.empty((n, 14))
    for k in range(rows.shape[0]):
        i = rows[k]
        _put_row(pk, i, pos, vel, invh, fac_r[k], cs, P[i] / (omega[i] * rho[i] * rho[i]),
                 1.0 / (omega[i] * rho[i]), mass, alpha, 1.0)
    return pk


@njit(cache=True, inline="always")
def _chunk_rows(targets, offs, eoffs, c, nch):
    """Targets a0..a1-1 of chunk c of nch and the longest row (+ extra row) among them."""
    nt = targets.shape[0]
    a0 = c * nt // nch
    a1 = (c + 1) * nt // nch
    L = 1
    for a in range(a0, a1):
        L = max(L, offs[a + 1] - offs[a] + eoffs[a + 1] - eoffs[a])
    return a0, a1, L


@njit(cache=True, inline="always")
def _pack_row(pk, nbr, k0, n, o, cols, w, jj):
    """Columns 0..cols-1 of the packed rows of neighbours nbr[k0 : k0 + n] into the
    scratch rows w[:cols, o : o + n] (structure of arrays, so the pair pass vectorises);
    their indices into jj."""
    for k in range(n):
        j = nbr[k0 + k]
        jj[o + k] = j
        for c in range(cols):
            w[c, o + k] = pk[j, c]


@njit(cache=True, inline="always")
def _force_terms(w, t, k, xi, yi, zi, vxi, vyi, vzi, ihi, faci, ci, Ai, Bi, ali, fbi, beta,
                 ndim, kid, per, box, soft, zsi, zw):
    """Pair k of ``_forces_packed`` (neighbour columns w[:, k]) into t[:, k]: the terms of
    a_x, a_y, a_z, du/dt and the pair's signal velocity (times the 0/1 pair factor)."""
    dx = xi - w[0, k]
    dy = yi - w[1, k]
    dz = zi - w[2, k]
    if per:
        dx = min_image(dx, box[0])
        dy = min_image(dy, box[1])
        dz = min_image(dz, box[2])
    r = math.sqrt(dx * dx + dy * dy + dz * dz)
    nz = np.float64(r != 0.0)
    invr = 1.0 / (r + (1.0 - nz))    # 1 / r, or 1 at r = 0 (where every term is times 0)
    qi = r * ihi
    qj = r * w[6, k]
    # branch-free (the w < 0 and q tests are unpredictable): 0/1 factors select the same
    # values as the branches of _forces (x * 1 = x, y + (+-0) = y)
    Fi = faci * _dshape_masked(qi, ndim, kid)
    Fj = w[7, k] * _dshape_masked(qj, ndim, kid)
    fon = np.float64((Fi != 0.0) | (Fj != 0.0)) * nz   # 0: the pair is skipped
    ex = dx * invr
    ey = dy * invr
    ez = dz * invr
    wij = (vxi - w[3, k]) * ex + (vyi - w[4, k]) * ey + (vzi - w[5, k]) * ez
    cbar = 0.5 * (ci + w[8, k])
    fw = np.float64(wij < 0.0)
    vsij = cbar - beta * (wij * fw)
    t[4, k] = vsij * fon
    mj = w[11, k] * fon
    qf = (-0.5 * 0.5 * (ali + w[12, k]) * 0.5 * (fbi + w[13, k]) * vsij * wij) * fw
    ti = Ai + qf * Bi
    tj = w[9, k] + qf * w[10, k]
    g = -mj * (ti * Fi + tj * Fj)
    if soft:   # the adaptive-softening term (gravity.softening_grad_h): momentum only
        g = g - mj * (zsi * Fi + zw[k] * Fj)
    t[3, k] = mj * ti * Fi * wij
    t[0, k] = g * ex
    t[1, k] = g * ey
    t[2, k] = g * ez


@njit(cache=True, inline="always")
def _divcurl_terms(w, t, fl, jj, h, k, i, xi, yi, zi, vxi, vyi, vzi, ih, fi, ndim, kid, per,
                   want, box):
    """Pair k of ``_divcurl_packed`` into t[:, k] (div v and curl v terms) and, with
    ``want``, its one-sided flag into fl[k]."""
    dx = xi - w[0, k]
    dy = yi - w[1, k]
    dz = zi - w[2, k]
    if want:
        if per:
            L0 = box[0]
            L1 = box[1]
            L2 = box[2]
            gx = dx - (L0 * np.floor(dx / L0 + 0.5) if L0 > 0.0 else 0.0)
            gy = dy - (L1 * np.floor(dy / L1 + 0.5) if L1 > 0.0 else 0.0)
            gz = dz - (L2 * np.floor(dz / L2 + 0.5) if L2 > 0.0 else 0.0)
            r2g = gx * gx + gy * gy + gz * gz
        else:
            r2g = dx * dx + dy * dy + dz * dz
        hj = w[12, k]
        fl[k] = (r2g >= hj * hj) & (jj[k] != i)
    if per:
        dx = min_image(dx, box[0])
        dy = min_image(dy, box[1])
        dz = min_image(dz, box[2])
    r = math.sqrt(dx * dx + dy * dy + dz * dz)
    nz = np.float64(r != 0.0)
    q = r * ih
    # q >= 1 gives F = 0 (a +-0.0 term, as the branchy loop's skipped pair); r = 0 times 0
    F = w[11, k] * fi * _dshape_masked(q, ndim, kid) / (r + (1.0 - nz)) * nz
    ux = vxi - w[3, k]
    uy = vyi - w[4, k]
    uz = vzi - w[5, k]
    t[0, k] = (ux * dx + uy * dy + uz * dz) * F
    t[1, k] = (uy * dz - uz * dy) * F
    t[2, k] = (uz * dx - ux * dz) * F
    t[3, k] = (ux * dy - uy * dx) * F


@njit(parallel=True, cache=True)
def _forces_packed(targets, pk, offs, nbr, eoffs, enbr, ndim, kid, box, beta, acc, dudt, vsig,
                   nch, Z, soft):
    """``_forces`` for the signal-velocity viscosity without conductivity (the default
    scheme) on packed rows: the same arithmetic per pair as ``_forces``; the sums are
    added in the fixed lanes of ``density._lane_sum`` (results equal to round-off, and
    independent of the thread count; vsig, a maximum, is bitwise the same).  Particle
    targets[a]'s neighbours are row a of (offs, nbr) followed by row a of (eoffs, enbr)
    (the extra rows of ``extra_rows``; empty rows: eoffs all 0).

    Per target three passes: its neighbours' packed rows are copied into columns
    (structure of arrays), the pair terms are computed for all of them without branches
    (the w < 0 and q tests are unpredictable; 0/1 factors select the same values as the
    branches of ``_forces``, pairs at r = 0, the particle itself included, are multiplied
    by 0), and the terms are summed.  About 2-3x faster per pair than one scalar pass.
    With ``soft`` the adaptive-softening term -m_j (Z_i F_i + Z_j F_j) e_ij joins the
    accelerations (``Z``: length N; unread otherwise)."""
    per = box[0] > 0.0 or box[1] > 0.0 or box[2] > 0.0
    nt = targets.shape[0]
    nch = max(min(nch, nt), 1)
    for c in prange(nch):
        a0, a1, L = _chunk_rows(targets, offs, eoffs, c, nch)
        w = np.empty((14, L))
        t = np.empty((5, L))
        jj = np.empty(L, dtype=np.int64)
        zw = np.empty(L if soft else 0)
        for a in range(a0, a1):
            i = targets[a]
            xi = pk[i, 0]
            yi = pk[i, 1]
            zi = pk[i, 2]
            vxi = pk[i, 3]
            vyi = pk[i, 4]
            vzi = pk[i, 5]
            ihi = pk[i, 6]
            faci = pk[i, 7]
            ci = pk[i, 8]
            Ai = pk[i, 9]
            Bi = pk[i, 10]
            ali = pk[i, 12]
            fbi = pk[i, 13]
            n1 = offs[a + 1] - offs[a]
            n2 = eoffs[a + 1] - eoffs[a]
            na = n1 + n2
            _pack_row(pk, nbr, offs[a], n1, 0, 14, w, jj)
            _pack_row(pk, enbr, eoffs[a], n2, n1, 14, w, jj)
            zsi = 0.0
            if soft:
                zsi = Z[i]
                for k in range(na):
                    zw[k] = Z[jj[k]]
            if kid == 0 and not per:   # constants folded: the loop vectorises
                for k in range(na):
                    _force_terms(w, t, k, xi, yi, zi, vxi, vyi, vzi, ihi, faci, ci, Ai, Bi, ali,
                                 fbi, beta, 3, 0, False, box, soft, zsi, zw)
            else:
                for k in range(na):
                    _force_terms(w, t, k, xi, yi, zi, vxi, vyi, vzi, ihi, faci, ci, Ai, Bi, ali,
                                 fbi, beta, ndim, kid, per, box, soft, zsi, zw)
            vs = ci
            for k in range(na):
                vs = max(vs, t[4, k])
            acc[i, 0] = _lane_sum(t, 0, na)
            acc[i, 1] = _lane_sum(t, 1, na)
            acc[i, 2] = _lane_sum(t, 2, na)
            dudt[i] = _lane_sum(t, 3, na)
            vsig[i] = vs


@njit(parallel=True, cache=True)
def _divcurl_packed(targets, pk, rho, omega, cs, offs, nbr, ndim, kid, box, divv, curlv, fbal,
                    h, flags, nflag, nch):
    """``_divcurl`` on packed rows: the same arithmetic per pair, the sums added in the
    fixed lanes of ``density._lane_sum`` (results equal to round-off; passes as in
    ``_forces_packed``).

    With ``flags`` of the length of nbr (rows = gather rows, r_ij < h_i: ``extra_rows``):
    flags[k] = 1 when entry k (j in row a, i = targets[a]) is one-sided, i.e. i fails the
    gather test of query j, r2 >= h_j^2 with r2 computed as ``density._dens_group`` does
    for that query (x_i - x_j, floor minimum image, no fused multiply-add), so it is
    bitwise the decision that built row j; nflag[a] = row a's flagged entries.  (A
    zero-length ``flags``: none computed.)"""
    per = box[0] > 0.0 or box[1] > 0.0 or box[2] > 0.0
    want = flags.shape[0] > 0
    L0 = box[0]
    L1 = box[1]
    L2 = box[2]
    nt = targets.shape[0]
    nch = max(min(nch, nt), 1)
    noff = np.zeros(nt + 1, dtype=np.int64)
    for c in prange(nch):
        a0, a1, L = _chunk_rows(targets, offs, noff, c, nch)
        w = np.empty((13, L))
        t = np.empty((4, L))
        jj = np.empty(L, dtype=np.int64)
        fl = np.empty(L, dtype=np.int64)
        for a in range(a0, a1):
            i = targets[a]
            xi = pk[i, 0]
            yi = pk[i, 1]
            zi = pk[i, 2]
            vxi = pk[i, 3]
            vyi = pk[i, 4]
            vzi = pk[i, 5]
            ih = pk[i, 6]
            fi = pk[i, 7]
            k0 = offs[a]
            na = offs[a + 1] - k0
            _pack_row(pk, nbr, k0, na, 0, 12, w, jj)
            if want:
                for k in range(na):
                    w[12, k] = h[jj[k]]
            if kid == 0 and not per:   # constants folded: the loop vectorises
                if want:
                    for k in range(na):
                        _divcurl_terms(w, t, fl, jj, h, k, i, xi, yi, zi, vxi, vyi, vzi, ih, fi,
                                       3, 0, False, True, box)
                else:
                    for k in range(na):
                        _divcurl_terms(w, t, fl, jj, h, k, i, xi, yi, zi, vxi, vyi, vzi, ih, fi,
                                       3, 0, False, False, box)
            else:
                for k in range(na):
                    _divcurl_terms(w, t, fl, jj, h, k, i, xi, yi, zi, vxi, vyi, vzi, ih, fi,
                                   ndim, kid, per, want, box)
            dv = _lane_sum(t, 0, na)
            cx = _lane_sum(t, 1, na)
            cy = _lane_sum(t, 2, na)
            cz = _lane_sum(t, 3, na)
            s = -1.0 / (omega[i] * rho[i]) if rho[i] > 0.0 else 0.0
            divv[i] = s * dv
            curlv[i] = abs(s) * math.sqrt(cx * cx + cy * cy + cz * cz)
            den = abs(divv[i]) + curlv[i] + 1e-4 * cs[i] * 2.0 * ih
            fbal[i] = abs(divv[i]) / den if den > 0.0 else 1.0
            if want:
                nf = 0
                for k in range(na):
                    flags[k0 + k] = fl[k]
                    nf += fl[k]
                nflag[a] = nf


@njit(parallel=True, cache=True)
def _softening_term(targets, offs, nbr, eoffs, enbr, pos, invh, fac, mass, Z, ndim, kid, box,
                    acc):
    """acc[i] += -sum_j m_j [Z_i F_ij(H_i) + Z_j F_ij(H_j)] e_ij for i = targets[a] over row
    a of (offs, nbr) and of (eoffs, enbr) (disjoint rows holding every j within max(H_i,
    H_j)), with F the kernel's radial derivative as in the pressure term (Fi = fac_i
    W'(r / H_i)) and e_ij the unit vector from j to i: the adaptive-softening term of
    ``gravity.softening_grad_h`` (Price & Monaghan 2007)."""
    per = box[0] > 0.0 or box[1] > 0.0 or box[2] > 0.0
    for a in prange(targets.shape[0]):
        i = targets[a]
        zi = Z[i]
        ax = 0.0
        ay = 0.0
        az = 0.0
        for part in range(2):
            o = offs if part == 0 else eoffs
            nb = nbr if part == 0 else enbr
            for p in range(o[a], o[a + 1]):
                j = nb[p]
                dx = pos[i, 0] - pos[j, 0]
                dy = pos[i, 1] - pos[j, 1]
                dz = pos[i, 2] - pos[j, 2]
                if per:
                    dx = min_image(dx, box[0])
                    dy = min_image(dy, box[1])
                    dz = min_image(dz, box[2])
                r = math.sqrt(dx * dx + dy * dy + dz * dz)
                if r == 0.0:
                    continue
                Fi = fac[i] * _dshape_masked(r * invh[i], ndim, kid)
                Fj = fac[j] * _dshape_masked(r * invh[j], ndim, kid)
                g = -mass[j] * (zi * Fi + Z[j] * Fj) / r
                ax += g * dx
                ay += g * dy
                az += g * dz
        acc[i, 0] += ax
        acc[i, 1] += ay
        acc[i, 2] += az


def n_chunks():
    """Work chunks of the packed pair loops (each allocates its scratch rows once): 16 per
    thread, for load balance (results do not depend on it)."""
    return 16 * get_num_threads()


def _arr(x, n, name):
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or an array of length {n}, got shape {a.shape}")
    return np.ascontiguousarray(a)


@njit(parallel=True, cache=True)
def _balsara_from(divv, curlv, cs, invh, fbal):
    """Balsara factors from stored div v and |curl v| (the same formula as ``_divcurl``)."""
    for i in prange(divv.shape[0]):
        den = abs(divv[i]) + curlv[i] + 1e-4 * cs[i] * 2.0 * invh[i]
        fbal[i] = abs(divv[i]) / den if den > 0.0 else 1.0

def _symmetric_rows(tree, h, targets, boxa):
    """Symmetric neighbour rows for original particle indices ``targets`` (h = support radii).

    Returns ``(targets', offs, idx)`` with ``targets'`` the same particles in tree (Morton)
    order, for memory locality; row a belongs to targets'[a]."""
    from .tree import neighbours_symmetric_subset
    return neighbours_symmetric_subset(tree, h, targets, boxa)


def _active_index(active, n, name="active"):
    if active is None:
        return None
    m = np.asarray(active)
    if m.dtype != np.bool_ or m.shape != (n,):
        raise ValueError(f"{name}: expected a boolean mask of length {n}, got dtype {m.dtype} "
                         f"and shape {m.shape}")
    return np.flatnonzero(m).astype(np.int64)


def hydro_forces(tree, pos, vel, mass, h, rho, P, cs, omega, alpha, ndim, kid, box,
                 visc_form=0, beta=2.0, balsara=True, conductivity=0.0, u=None,
                 neighbours=None, active=None, balsara_prev=None, gather_rows=None,
                 active_rows=None, rows_read=None, grav_z=None):
    """Hydrodynamic accelerations and du/dt (see module docstring).

    Returns ``(acc (N,3), dudt (N,), vsig (N,), divv (N,), curlv (N,))``.
    ``neighbours`` = precomputed ``(offsets, idx)`` from ``neighbours_symmetric`` (all j, i
    included, with r_ij < max(H_i, H_j)); by default they are fetched from ``tree``.

    ``active`` (boolean mask of length N, individual time steps): only the active particles'
    outputs are computed; *every* inactive entry of all five returned arrays is 0.  Active
    particles still see all particles as neighbours, with the current pos, vel, h, rho, P, cs,
    omega, alpha (and the Balsara factor of their neighbours, recomputed from ``vel``), so
    their results are bitwise identical to the all-active call.  Cost: the neighbour loops run
    over the active particles only, plus (``balsara=True``) the div v / curl v loop over the
    active particles and all their neighbours (the neighbours' Balsara factors enter the
    viscosity); for a spatially compact 5% active set this is ~4x cheaper than the full call,
    for a random 5% set (neighbours cover everything) about the same.  With ``active``, ``neighbours`` (if
    given) must hold one row per active particle, in ascending particle order.

    ``gather_rows = (offsets, idx)`` (without ``active``; instead of ``neighbours``): the
    gather rows at h (row i: every j with r_ij < H_i, ``density.compute_density``'s
    lists).  div v / curl v run over them (only r < H_i contributes), flagging the
    one-sided entries on the way, and the forces run over each gather row followed by its
    extra row (``tree.extra_rows``): the pairs of the symmetric rows, summed in another
    order (results equal to round-off).

    ``balsara_prev = (divv, curlv)`` (with ``active``): the inactive neighbours' Balsara
    factors are taken from these stored values (each particle's div v and |curl v| at its
    last force evaluation, as GADGET-2 does with individual steps) instead of being
    recomputed from their own neighbour lists, which removes the second neighbour ring from
    the cost; the results then differ from the all-active call by the change of the
    neighbours' div v and curl v since their last step.

    ``active_rows = (goffs, gidx, eoffs, enbr)`` (with ``active`` and ``balsara_prev`` or
    ``balsara=False``; instead of ``neighbours``): row a of the active particles in
    ascending order as its gather row (``density.compute_density``'s ``lists_out``)
    followed by its extra row (``tree.symmetric_active_rows``), together the symmetric
    row's set; div v / curl v run over the gather rows, the forces over both (results
    equal to those of the symmetric rows to round-off).

    ``rows_read`` (with ``active_rows`` and ``balsara_prev``; individual time steps, small
    active subsets): the indices of every particle the pair loops read (the active ones and
    every entry of their rows). Only these particles' packed inputs are prepared (the rest
    of the N rows are never read); the results are the same.

    ``grav_z`` (length N): the coefficients Z of the adaptive-softening term
    (``gravity.softening_grad_h``, Price & Monaghan 2007), added to the accelerations over
    the same rows, -sum_j m_j (Z_i F_ij(H_i) + Z_j F_ij(H_j)) e_ij; du/dt is unchanged.
    """
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    vel = np.ascontiguousarray(vel, dtype=np.float64)
    n = pos.shape[0]
    mass = _arr(mass, n, "mass")
    h = _arr(h, n, "h")
    rho = _arr(rho, n, "rho")
    P = _arr(P, n, "P")
    cs = _arr(cs, n, "cs")
    omega = _arr(omega, n, "omega")
    alpha = _arr(alpha, n, "alpha")
    boxa = _box3(box)
    if visc_form not in (0, 1):
        raise ValueError(f"physics.viscosity.form must be 0 (Monaghan 1997 signal velocity) or 1 "
                         f"(Monaghan & Pongracic alpha/beta), got {visc_form!r}")
    cond = float(conductivity)
    if cond > 0.0 and u is None:
        raise ValueError("artificial conductivity needs the specific internal energy u")
    u = np.zeros(n) if u is None else _arr(u, n, "u")
    act = _active_index(active, n)
    packed = int(visc_form) == 0 and cond == 0.0
    if gather_rows is not None:
        if act is not None:
            raise ValueError("hydro_forces: gather_rows serves the all-active call only")
        if not packed:   # the generic loops take the merged symmetric rows
            from .tree import symmetric_from_gather
            neighbours = symmetric_from_gather(*gather_rows)
            gather_rows = None
    if act is None:
        targets = np.arange(n, dtype=np.int64)
        if gather_rows is not None:
            offs, nbr = gather_rows
        elif neighbours is None:
            from .tree import neighbours_symmetric
            offs, nbr = neighbours_symmetric(tree, pos, h, boxa)
        else:
            offs, nbr = neighbours
    else:
        targets = act
        if active_rows is not None and (balsara_prev is not None or not balsara):
            offs, nbr, aeoffs, aenbr = (np.asarray(x, dtype=np.int64) for x in active_rows)
            if offs.shape[0] != act.shape[0] + 1 or aeoffs.shape[0] != act.shape[0] + 1:
                raise ValueError("hydro_forces: active_rows must hold one row per active particle")
            if not packed:   # the generic loops take one row per target
                from .tree import concat_rows
                offs, nbr = concat_rows(offs, nbr, aeoffs, aenbr)
                active_rows = None
        elif neighbours is None:
            active_rows = None
            targets, offs, nbr = _symmetric_rows(tree, h, act, boxa)
        else:
            active_rows = None
            offs, nbr = neighbours
    offs = np.asarray(offs, dtype=np.int64)
    nbr = np.asarray(nbr, dtype=np.int64)
    invh = 1.0 / h
    divv = np.zeros(n)
    curlv = np.zeros(n)
    fbal = np.ones(n)
    pk = None
    subset = (rows_read is not None and packed and act is not None and active_rows is not None
              and balsara and balsara_prev is not None)
    if subset:   # the rows the pair loops read (same values as the full pack)
        rr = np.ascontiguousarray(rows_read, dtype=np.int64)
        fac_r = kernel_norm(int(ndim), int(kid)) * invh[rr] ** (int(ndim) + 1)
        pk = _pack_at(rr, pos, vel, invh, fac_r, cs, P, omega, rho, mass, alpha)
    else:
        fac = kernel_norm(int(ndim), int(kid)) * invh ** (int(ndim) + 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            A = P / (omega * rho * rho)
            B = 1.0 / (omega * rho)
        if packed:
            with one_thread(n < SMALL_ELEMENTWISE):   # 3000 rows: 51 us on 2 threads, 33 us on one
                pk = _pack(pos, vel, invh, fac, cs, A, B, mass, alpha, fbal)
    flags = np.empty(nbr.shape[0] if gather_rows is not None else 0, dtype=np.uint8)
    nflag = np.zeros(n if gather_rows is not None else 0, dtype=np.int64)
    none8 = np.empty(0, dtype=np.uint8)
    none64 = np.empty(0, dtype=np.int64)
    none_f = np.empty(0)

    def divcurl(tg, o, nb, fl=none8, nf=none64):
        if packed:
            _divcurl_packed(tg, pk, rho, omega, cs, o, nb, int(ndim), int(kid), boxa, divv, curlv,
                            fbal, h, fl, nf, n_chunks())
        else:
            _divcurl(tg, pos, vel, mass, invh, fac, rho, omega, cs, o, nb, int(ndim), int(kid), boxa,
                     divv, curlv, fbal)

    if act is None or not balsara:
        divcurl(targets, offs, nbr, flags, nflag)
    elif balsara_prev is not None:
        dprev = _arr(balsara_prev[0], n, "balsara_prev divv")
        cprev = _arr(balsara_prev[1], n, "balsara_prev curlv")
        _balsara_from(dprev, cprev, cs, invh, fbal)
        divcurl(targets, offs, nbr)
    else:
        # the Balsara factor of every neighbour of an active particle enters its force
        if tree is None:
            raise ValueError("hydro_forces: active with balsara=True needs the tree (the "
                             "neighbours' Balsara factors need their own neighbour lists)")
        ring, roffs, rnbr = _symmetric_rows(tree, h, np.unique(nbr), boxa)
        divcurl(ring, roffs, rnbr)
    if not balsara:
        fbal[:] = 1.0
    acc = np.zeros((n, 3))
    dudt = np.zeros(n)
    vsig = np.zeros(n)
    if packed:
        pk[:, 13] = fbal
        if gather_rows is not None:
            from .tree import extra_rows
            eoffs, enbr = extra_rows(offs, nbr, flags, nflag)
        elif act is not None and active_rows is not None:
            eoffs, enbr = aeoffs, aenbr
        else:
            eoffs, enbr = np.zeros(targets.shape[0] + 1, dtype=np.int64), none64
        zs = none_f if grav_z is None else _arr(grav_z, n, "grav_z")
        _forces_packed(targets, pk, offs, nbr, eoffs, enbr, int(ndim), int(kid), boxa, float(beta),
                       acc, dudt, vsig, n_chunks(), zs, grav_z is not None)
    else:
        _forces(targets, pos, vel, mass, h, invh, fac, rho, P, cs, omega, A, B, alpha, fbal, u,
                offs, nbr, int(ndim), int(kid), boxa, int(visc_form), float(beta), cond, acc,
                dudt, vsig)
    if grav_z is not None and not packed:   # the adaptive-softening term (momentum only)
        eoffs, enbr = np.zeros(targets.shape[0] + 1, dtype=np.int64), none64
        fac_all = kernel_norm(int(ndim), int(kid)) * invh ** (int(ndim) + 1)
        with one_thread(targets.shape[0] < 256):
            _softening_term(targets, offs, nbr, eoffs, enbr, pos, invh, fac_all, mass,
                            _arr(grav_z, n, "grav_z"), int(ndim), int(kid), boxa, acc)
    if act is not None:
        inactive = np.ones(n, dtype=np.bool_)
        inactive[act] = False
        divv[inactive] = 0.0
        curlv[inactive] = 0.0
    return acc, dudt, vsig, divv, curlv


def alpha_derivative(alpha, divv, h, cs, alpha_min=0.1, alpha_max=1.0, sigma=0.1):
    """Time-dependent viscosity: d alpha/dt = -(alpha - alpha_min)/tau
    + max(-div v, 0) (alpha_max - alpha), tau = (H/2) / (sigma c_s) = H / (2 sigma c_s).
    The decay is Morris & Monaghan (1997); their source was S = max(-div v, 0), and the factor
    (alpha_max - alpha), which bounds alpha by alpha_max, is Rosswog et al. (2000)."""
    alpha = np.asarray(alpha, dtype=np.float64)
    with np.errstate(divide="ignore"):
        inv_tau = 2.0 * sigma * np.asarray(cs) / np.asarray(h)
    src = np.maximum(-np.asarray(divv), 0.0)
    return -(alpha - alpha_min) * inv_tau + src * (alpha_max - alpha)


def alpha_update(alpha, divv, h, cs, dt, alpha_min=0.1, alpha_max=1.0, sigma=0.1):
    """One implicit (backward-Euler) step of :func:`alpha_derivative`; unconditionally stable
    and keeps alpha within [alpha_min, alpha_max]:
    alpha' = (alpha + dt (alpha_min/tau + S alpha_max)) / (1 + dt (1/tau + S))."""
    alpha = np.asarray(alpha, dtype=np.float64)
    inv_tau = 2.0 * sigma * np.asarray(cs, dtype=np.float64) / np.asarray(h, dtype=np.float64)
    S = np.maximum(-np.asarray(divv, dtype=np.float64), 0.0)
    a = (alpha + dt * (alpha_min * inv_tau + S * alpha_max)) / (1.0 + dt * (inv_tau + S))
    return np.clip(a, alpha_min, alpha_max)


def courant_dt(h, vsig, courant, h_factor=0.5, per_particle=False):
    """Signal-velocity time step dt = courant * (h_factor * H) / vsig (Monaghan 1997).

    Length: h_factor * H with h_factor = 0.5, the Monaghan h of the cubic spline (support 2h),
    used for every kernel. ``vsig`` is the largest pair signal speed (c_i + c_j)/2 - beta w_ij
    (w_ij < 0): half of Monaghan's (1997) c_i + c_j - 4 w_ij, the convention of Phantom's
    c + 2|w| (Price et al. 2018) for which C = 0.3 is the usual factor. With Monaghan's full
    sum the same ``courant`` would give half the step.  Returns the minimum over particles (inf if every vsig is 0), or
    the per-particle array with ``per_particle=True``.
    """
    h = np.asarray(h, dtype=np.float64)
    v = np.asarray(vsig, dtype=np.float64)
    with np.errstate(divide="ignore"):
        dt = np.where(v > 0.0, courant * h_factor * h / np.where(v > 0.0, v, 1.0), np.inf)
    if per_particle:
        return dt
    return float(np.min(dt)) if dt.size else np.inf


update_alpha = alpha_update  # name used by sphsim.simulation
