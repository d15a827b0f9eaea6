"""Time integration: kick-drift-kick leapfrog and the time-step criteria.

KDK leapfrog (e.g. Springel 2005, sec. 5; Price 2012, eq. 73-75) with predicted velocities
and energies at the force time:

    v^{n+1/2} = v^n + dt/2 a^n,          u^{n+1/2} = u^n + dt/2 (du/dt)^n
    x^{n+1}   = x^n + dt v^{n+1/2}
    v* = v^{n+1/2} + dt/2 a^n  (prediction used by viscosity), forces at x^{n+1}
    v^{n+1}   = v^{n+1/2} + dt/2 a^{n+1},  u^{n+1} = u^{n+1/2} + dt/2 (du/dt)^{n+1}

Step criteria per particle (global step = minimum):
    Courant      dt_C = C (H/2) / v_sig            (Monaghan 1997; H/2 = h for the M4 kernel)
    acceleration dt_a = sqrt(eta_a L / |a|),  L = H/2 for gas with hydro, and with gravity on
                 L = min(H/2, 2.8 eps) (the spline-softening length; GADGET-2 uses eps), so
                 close gravitating pairs are resolved in time when eps << h; without
                 hydro (pure N-body) L = eps, GADGET-2's choice (Springel 2005: dt =
                 sqrt(2 eta eps / |a|)), a factor sqrt(2.8) shorter than the 2.8 eps used
                 with hydro
    energy       dt_u = 0.3 u / |du/dt|  where du/dt < 0  (a safeguard of this code, not
                 from a paper: u falls by at most 30% in a step, so it stays positive)

The Courant number C is divided by max(1, alpha, alpha_u) (``courant_number``): the
viscous and conductive terms relax velocity and energy differences at a rate ~ alpha
v_sig / h (Monaghan 1992, sec. 10.3, dt = C h / (c + 1.2 (alpha c + beta max mu))), so an
explicit step must shrink in proportion above alpha = 1. At the usual alpha <= 1 nothing
changes.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from sphsim.physics.parallel import SMALL_ELEMENTWISE, one_thread


@njit(cache=True, inline="always")
def _dt_one(i, h, vsig, acc, u, dudt, soft, courant, eta, use_hydro, adiabatic, use_grav):
    dt = np.inf
    if use_hydro:
        hh = 0.5 * h[i]
        if vsig[i] > 0.0:
            dt = min(dt, courant * hh / vsig[i])
        L = max(hh, 1e-300)
        if use_grav and 2.8 * soft[i] < L:
            L = 2.8 * soft[i]
    else:
        L = soft[i]
    a2 = acc[i, 0] * acc[i, 0] + acc[i, 1] * acc[i, 1] + acc[i, 2] * acc[i, 2]
    if a2 > 0.0:
        dt = min(dt, np.sqrt(eta * L / np.sqrt(a2)))
    if adiabatic and dudt[i] < 0.0 and u[i] > 0.0:
        dt = min(dt, 0.3 * u[i] / (-dudt[i]))
    return dt


@njit(cache=True, parallel=True)
def _particle_dt(h, vsig, acc, u, dudt, soft, courant, eta, use_hydro, adiabatic, use_grav):
    n = h.shape[0]
    out = np.empty(n)
    for i in prange(n):
        out[i] = _dt_one(i, h, vsig, acc, u, dudt, soft, courant, eta, use_hydro, adiabatic, use_grav)
    return out


@njit(cache=True)
def _particle_dt_at(idx, h, vsig, acc, u, dudt, soft, courant, eta, use_hydro, adiabatic, use_grav):
    out = np.empty(idx.shape[0])
    for k in range(idx.shape[0]):
        out[k] = _dt_one(idx[k], h, vsig, acc, u, dudt, soft, courant, eta, use_hydro, adiabatic,
                         use_grav)
    return out


def courant_number(courant, alpha, alpha_max=0.0, time_dependent=False, conductivity=0.0):
    """The Courant number used in dt_C: ``courant / max(1, alpha_ceiling, conductivity)``,
    alpha_ceiling = alpha, or max(alpha, alpha_max) with the time-dependent switch."""
    a = max(float(alpha), float(alpha_max)) if time_dependent else float(alpha)
    return float(courant) / max(1.0, a, float(conductivity))


def particle_timesteps(gas, courant, eta, soft, use_hydro, adiabatic, use_grav=False, index=None):
    """Per-particle step from the Courant, acceleration and energy criteria (array of length N,
    or of the particles ``index`` only: the same values).

    ``soft``: Plummer-equivalent softening per particle (used when ``use_grav`` or no hydro)."""
    if index is not None:
        return _particle_dt_at(np.ascontiguousarray(index, dtype=np.int64), gas.h, gas.vsig, gas.acc, gas.u,
                               gas.dudt, soft, float(courant), float(eta), bool(use_hydro), bool(adiabatic),
                               bool(use_grav))
    with one_thread(gas.h.shape[0] < SMALL_ELEMENTWISE):
        return _particle_dt(gas.h, gas.vsig, gas.acc, gas.u, gas.dudt, soft, float(courant), float(eta),
                            bool(use_hydro), bool(adiabatic), bool(use_grav))


def sink_timesteps(sinks, eta, box=None, pair_length=True):
    """Acceleration criterion for sinks, dt = sqrt(eta L / |a|), with L the accretion radius,
    or the distance to the nearest other sink where that is smaller: sinks' mutual gravity is
    Newtonian down to racc and softened (eps = racc / 2.8) inside it, so a pair passing closer
    than racc needs steps that resolve its separation (L >= racc / 2.8, where the softened
    pull vanishes: coincident sinks keep a finite step). (An eccentric equal-mass pair passing
    at 0.4 racc, eta_accel 0.01, global steps: 5.4% largest energy drift with L = racc, 4.7%
    with this length, a 2026-12-15 audit; the rest is adaptive-step leapfrog at pericentre.)
    ``box``: periodic lengths (0 = open);
    ``pair_length=False``: L = racc always (sinks softened with racc, the older model)."""
    if sinks.n == 0:
        return np.array([np.inf])
    a = np.sqrt(np.sum(sinks.acc ** 2, axis=1))
    L = sinks.racc.astype(np.float64).copy()
    if sinks.n > 1 and pair_length:
        d = sinks.pos[:, None, :] - sinks.pos[None, :, :]
        if box is not None:
            b = np.asarray(box, dtype=np.float64)
            per = b > 0
            d[..., per] -= b[per] * np.round(d[..., per] / b[per])
        r = np.sqrt(np.sum(d * d, axis=2))
        np.fill_diagonal(r, np.inf)
        # not below the sinks' softening racc / 2.8, inside which the pull falls to zero
        # (coincident sinks, d = 0, would otherwise stop the clock)
        L = np.minimum(L, np.maximum(r.min(axis=1), L / 2.8))
    with np.errstate(divide="ignore"):
        return np.where(a > 0, np.sqrt(eta * L / np.where(a > 0, a, 1.0)), np.inf)


@njit(cache=True, parallel=True)
def _kick(vel, acc, dt, ndim):
    n = vel.shape[0]
    for i in prange(n):
        for d in range(ndim):
            vel[i, d] += dt * acc[i, d]


@njit(cache=True, parallel=True)
def _drift(pos, vel, dt, ndim):
    n = pos.shape[0]
    for i in prange(n):
        for d in range(ndim):
            pos[i, d] += dt * vel[i, d]


@njit(cache=True, parallel=True)
def _wrap_periodic(pos, box):
    """Map positions into [-L/2, L/2) on periodic axes (box[d] > 0)."""
    n = pos.shape[0]
    for i in prange(n):
        for d in range(3):
            L = box[d]
            if L > 0.0:
                x = pos[i, d] + 0.5 * L
                x = x - L * np.floor(x / L)
                pos[i, d] = x - 0.5 * L


# ------------------------------------------------------------------ individual (block) steps
@njit(cache=True, parallel=True)
def _kick_active(vel, acc, dt, active, ndim):
    """v_i += dt_i a_i for the active particles (per-particle step dt_i)."""
    n = vel.shape[0]
    for i in prange(n):
        if active[i]:
            for d in range(ndim):
                vel[i, d] += dt[i] * acc[i, d]


# element-wise passes: on one thread below SMALL_ELEMENTWISE particles (physics.parallel)
def kick(vel, acc, dt, ndim):
    """v += dt a (all particles)."""
    with one_thread(vel.shape[0] < SMALL_ELEMENTWISE):
        _kick(vel, acc, dt, ndim)


def drift(pos, vel, dt, ndim):
    """x += dt v (all particles)."""
    with one_thread(pos.shape[0] < SMALL_ELEMENTWISE):
        _drift(pos, vel, dt, ndim)


def wrap_periodic(pos, box):
    """Map positions into [-L/2, L/2) on periodic axes (box[d] > 0)."""
    with one_thread(pos.shape[0] < SMALL_ELEMENTWISE):
        _wrap_periodic(pos, box)


def kick_active(vel, acc, dt, active, ndim):
    """v_i += dt_i a_i for the active particles (per-particle step dt_i)."""
    with one_thread(vel.shape[0] < SMALL_ELEMENTWISE):
        _kick_active(vel, acc, dt, active, ndim)


def rungs_for(dts, block_dt, max_rung, min_rung=0):
    """Smallest rung r with block_dt / 2^r <= dt_i (power-of-two hierarchy; Springel 2005, sec. 5)."""
    dts = np.ascontiguousarray(dts, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.ceil(np.log2(block_dt / dts))
    return _finish_rungs(r, dts, float(block_dt), float(min_rung), float(max_rung))


@njit(cache=True)
def _finish_rungs(r, dts, block_dt, lo, hi):
    """The rest of ``rungs_for`` in one pass: a non-finite r becomes 0, r is clipped to
    [lo, hi], and raised by one where rounding in log2 left the step too long (the numpy
    expressions it replaces, element by element: 2^r is exact, so the values are the same)."""
    out = np.empty(r.shape[0], dtype=np.int64)
    for i in range(r.shape[0]):
        x = r[i] if np.isfinite(r[i]) else 0.0
        x = min(max(x, lo), hi)
        k = np.int64(x)
        if block_dt / (2.0 ** k) > dts[i] * (1 + 1e-12) and k < hi:
            k += 1
        out[i] = k
    return out


@njit(cache=True)
def settle_rungs(rnew, rung, idx, now, R):
    """rung[idx] = rnew, except that a longer step than the current one (rnew < rung) must
    start on a multiple of its own length 2^(R - r): such a rung is raised until it does
    (at the latest back to the current rung).  In place."""
    for k in range(idx.shape[0]):
        i = idx[k]
        r = rnew[k]
        while r < rung[i] and now % (np.int64(1) << (R - r)) != 0:
            r += 1
        rung[i] = r


@njit(cache=True)
def _open_steps(idx, rung, length, dts, tau, R, vel, acc, u, dudt, with_u, ndim, frac):
    """New step lengths of the particles idx from their rungs, the fraction of its own
    criterion step each covers (min(L tau / dt, 1); 1 without a finite criterion), and
    their opening half kicks v += (L tau / 2) a (and u += (L tau / 2) du/dt)."""
    for k in range(idx.shape[0]):
        i = idx[k]
        L = np.int64(1) << (R - rung[i])
        length[i] = L
        d = dts[k]
        if np.isfinite(d) and d > 0.0:
            frac[k] = min((L * tau) / d, 1.0)
        else:
            frac[k] = 1.0
        op = 0.5 * L * tau
        for a in range(ndim):
            vel[i, a] += op * acc[i, a]
        if with_u:
            u[i] += op * dudt[i]


def open_steps(idx, rung, length, dts, tau, R, vel, acc, u, dudt, with_u, ndim) -> float:
    """``_open_steps`` for the active particles idx (``dts``: their criterion steps); returns
    their contribution to the criterion bound (sum of the covered fractions, numpy's
    pairwise sum as in ``simulation._bound_sum``)."""
    frac = np.empty(idx.shape[0])
    _open_steps(np.ascontiguousarray(idx, dtype=np.int64), rung, length, dts, float(tau), np.int64(R), vel,
                acc, u, dudt, bool(with_u), int(ndim), frac)
    return float(np.sum(frac))


@njit(cache=True, parallel=True)
def _limit_pass(rung, offs, idx, query, out, max_jump):
    m = query.shape[0]
    for k in prange(m):
        i = query[k]
        r = rung[i]
        for p in range(offs[k], offs[k + 1]):
            j = idx[p]
            if rung[j] - max_jump > r:
                r = rung[j] - max_jump
        out[k] = r


def limit_rungs(rung, query, offs, idx, max_jump=2, passes=2):
    """Saitoh & Makino (2009) limiter: a particle's step is at most 2^max_jump (= 4) times its
    neighbours' steps, i.e. rung_i >= max_j rung_j - 2 over its neighbours j.  ``query`` are the
    particle indices whose neighbour lists (CSR ``offs``, ``idx``) are given."""
    rung = rung.copy()
    out = np.empty(query.shape[0], dtype=np.int64)
    for _ in range(passes):
        with one_thread(query.shape[0] < SMALL_ELEMENTWISE):
            _limit_pass(rung, offs, idx, query, out, max_jump)
        if np.array_equal(out, rung[query]):
            break
        rung[query] = out
    return rung


@njit(cache=True)
def _predict_inactive(vel, acc, u, dudt, active, tbeg, length, now, tau, with_u, vout, uout):
    every = active.shape[0] == 0
    for i in range(vel.shape[0]):
        if not every and active[i]:
            for d in range(3):
                vout[i, d] = vel[i, d]
            uout[i] = u[i]
            continue
        dt = ((now - tbeg[i]) - 0.5 * length[i]) * tau
        for d in range(3):
            vout[i, d] = vel[i, d] + dt * acc[i, d]
        if with_u:
            x = u[i] + dt * dudt[i]
            uout[i] = x if (x > 0.0 or x != x) else 0.0   # np.maximum(x, 0.0), NaN kept
        else:
            uout[i] = u[i]


def predict_inactive(vel, acc, u, dudt, active, tbeg, length, now, tau, with_u):
    """Velocities (and, with ``with_u``, energies) of every particle at tick ``now`` of a
    block: the active (synchronised) particles' own values, and for the inactive ones, which
    hold half-kicked (mid-step) values, v + (t - t_mid) a and max(u + (t - t_mid) du/dt, 0)
    with t - t_mid = ((now - tbeg) - L / 2) tau; ``active=None``: every particle predicted
    that way.  One compiled pass with the same operations as the numpy expressions it
    replaces (bitwise the same values, without their five temporaries)."""
    vout = np.empty_like(vel)
    uout = np.empty_like(u)
    if active is None:   # predict every particle (do_block's force-time prediction)
        active = np.zeros(0, dtype=np.bool_)
    c = np.ascontiguousarray
    _predict_inactive(c(vel), c(acc), c(u), c(dudt), c(active), c(tbeg, dtype=np.int64),
                      c(length, dtype=np.int64), np.int64(now), float(tau),
                      bool(with_u), vout, uout)
    return vout, uout


@njit(cache=True)
def _wake_need(rung, query, offs, idx, max_jump, active):
    """need_j (see ``wake_up``) and the inactive j with need_j > rung_j, ascending."""
    n = rung.shape[0]
    need = np.full(n, -1, dtype=np.int64)
    for k in range(query.shape[0]):
        r = rung[query[k]] - max_jump
        for p in range(offs[k], offs[k + 1]):
            j = idx[p]
            if r > need[j]:
                need[j] = r
    cand = np.empty(n, dtype=np.int64)
    m = 0
    for j in range(n):
        if not active[j] and need[j] > rung[j]:
            cand[m] = j
            m += 1
    return need, cand[:m]


def wake_up(rung, length, tbeg, query, active, lists, now, R, tau, vel, acc, u, dudt, ndim,
            max_jump=2, cuts_out=None):
    """Wake-up part of the Saitoh & Makino (2009) limiter for block steps, in place.

    After the active particles ``query`` got new rungs at tick ``now``, an inactive
    neighbour j (in the gather lists ``lists`` = CSR (offs, idx) of the query particles) whose
    step is more than 2^max_jump times a neighbour's, rung_j < max_i rung_i - max_jump, has
    its current step cut short: it ends at the first tick after ``now`` on the grid of the
    required rung r' (t_w = (now // L' + 1) L', L' = 2^(R - r')), never later than the
    step's original end.  Its opening half kick, given for the full old step L, is corrected
    to the shortened one (Durier & Dalla Vecchia 2012, MNRAS 419, 465):

        v_j -= (L - L_new) tau a_j / 2,   u_j -= (L - L_new) tau (du/dt)_j / 2,

    with L_new = t_w - tbeg_j and a_j the acceleration of that opening kick, so that the
    step closes at t_w with the usual half kick as a KDK step of length L_new.  rung_j
    becomes r'.  Returns the number of particles woken; a list ``cuts_out`` receives
    (woken indices, their (L - L_new) tau / 2), for the energy budget's mirror of the cut.
    """
    offs, idx = lists
    if idx.shape[0] == 0:
        return 0
    # need_j = max over the query rows holding j of rung_i - max_jump (order independent)
    need, cand = _wake_need(np.ascontiguousarray(rung, dtype=np.int64), np.ascontiguousarray(query, dtype=np.int64),
                            np.ascontiguousarray(offs, dtype=np.int64), np.ascontiguousarray(idx, dtype=np.int64),
                            np.int64(max_jump), np.ascontiguousarray(active, dtype=np.bool_))
    if cand.size == 0:
        return 0
    Lt = np.left_shift(np.int64(1), R - need[cand])
    tw = (now // Lt + 1) * Lt
    tend = tbeg[cand] + length[cand]
    ok = tw < tend
    cand, tw = cand[ok], tw[ok]
    if cand.size == 0:
        return 0
    new_len = tw - tbeg[cand]
    cut = 0.5 * (length[cand] - new_len) * tau
    vel[cand, :ndim] -= cut[:, None] * acc[cand, :ndim]
    if u is not None:
        u[cand] -= cut * dudt[cand]
    length[cand] = new_len
    rung[cand] = need[cand]
    if cuts_out is not None:
        cuts_out.append((cand, cut))
    return int(cand.size)
