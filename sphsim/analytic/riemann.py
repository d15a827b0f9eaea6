"""Exact solution of the Riemann problem for the 1D Euler equations of an ideal gas
(Toro 2009, "Riemann Solvers and Numerical Methods for Fluid Dynamics", ch. 4).

The star pressure solves f(p) = f_L(p) + f_R(p) + (u_R - u_L) = 0 (Toro eq. 4.5) with
f_K = (p - p_K) sqrt(A_K / (p + B_K)) for a shock (p > p_K; A_K = 2 / ((gamma+1) rho_K),
B_K = (gamma-1)/(gamma+1) p_K) and f_K = 2 c_K/(gamma-1) [(p/p_K)^((gamma-1)/(2gamma)) - 1]
for a rarefaction (eqs. 4.6-4.7), solved by Newton-Raphson from the two-rarefaction guess
(eq. 4.46) to relative tolerance 1e-12; u* = (u_L + u_R + f_R - f_L)/2 (eq. 4.9).  The
solution is sampled at x/t following Toro sec. 4.5 (figs. 4.14-4.15).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class RiemannSolution:
    p_star: float
    u_star: float
    rho_star_L: float
    rho_star_R: float
    gamma: float
    left: tuple   # (rho, u, p)
    right: tuple

    def _waves(self):
        g = self.gamma
        rl, ul, pl = self.left
        rr, ur, pr = self.right
        cl = math.sqrt(g * pl / rl)
        cr = math.sqrt(g * pr / rr)
        ps, us = self.p_star, self.u_star
        w = {}
        if ps > pl:
            w["L"] = ("shock", ul - cl * math.sqrt((g + 1) / (2 * g) * ps / pl + (g - 1) / (2 * g)))
        else:
            csl = cl * (ps / pl) ** ((g - 1) / (2 * g))
            w["L"] = ("rarefaction", ul - cl, us - csl)
        if ps > pr:
            w["R"] = ("shock", ur + cr * math.sqrt((g + 1) / (2 * g) * ps / pr + (g - 1) / (2 * g)))
        else:
            csr = cr * (ps / pr) ** ((g - 1) / (2 * g))
            w["R"] = ("rarefaction", us + csr, ur + cr)
        return w

    def wave_speeds(self) -> dict:
        """{'L': (kind, speed(s)), 'contact': u*, 'R': (kind, speed(s))}."""
        w = self._waves()
        w["contact"] = self.u_star
        return w

    def sample(self, x, t, x0=0.0):
        """(rho, u, p) arrays at positions x and time t > 0 (interface at x0)."""
        g = self.gamma
        rl, ul, pl = self.left
        rr, ur, pr = self.right
        cl = math.sqrt(g * pl / rl)
        cr = math.sqrt(g * pr / rr)
        ps, us = self.p_star, self.u_star
        s = (np.asarray(x, dtype=np.float64) - x0) / t
        rho = np.empty_like(s)
        u = np.empty_like(s)
        p = np.empty_like(s)
        left = s <= us
        # --- left of the contact
        if ps > pl:
            SL = self._waves()["L"][1]
            m = left & (s < SL)
            rho[m], u[m], p[m] = rl, ul, pl
            m = left & (s >= SL)
            rho[m], u[m], p[m] = self.rho_star_L, us, ps
        else:
            _, sh, st = self._waves()["L"]
            m = left & (s < sh)
            rho[m], u[m], p[m] = rl, ul, pl
            m = left & (s >= sh) & (s <= st)
            c = 2 / (g + 1) * (cl + (g - 1) / 2 * (ul - s[m]))
            u[m] = 2 / (g + 1) * (cl + (g - 1) / 2 * ul + s[m])
            rho[m] = rl * (c / cl) ** (2 / (g - 1))
            p[m] = pl * (c / cl) ** (2 * g / (g - 1))
            m = left & (s > st)
            rho[m], u[m], p[m] = self.rho_star_L, us, ps
        right = ~left
        if ps > pr:
            SR = self._waves()["R"][1]
            m = right & (s > SR)
            rho[m], u[m], p[m] = rr, ur, pr
            m = right & (s <= SR)
            rho[m], u[m], p[m] = self.rho_star_R, us, ps
        else:
            _, st, sh = self._waves()["R"]
            m = right & (s > sh)
            rho[m], u[m], p[m] = rr, ur, pr
            m = right & (s <= sh) & (s >= st)
            c = 2 / (g + 1) * (cr - (g - 1) / 2 * (ur - s[m]))
            u[m] = 2 / (g + 1) * (-cr + (g - 1) / 2 * ur + s[m])
            rho[m] = rr * (c / cr) ** (2 / (g - 1))
            p[m] = pr * (c / cr) ** (2 * g / (g - 1))
            m = right & (s < st)
            rho[m], u[m], p[m] = self.rho_star_R, us, ps
        return rho, u, p


def _fk(p, rk, pk, ck, g):
    if p > pk:
        A = 2.0 / ((g + 1.0) * rk)
        B = (g - 1.0) / (g + 1.0) * pk
        sq = math.sqrt(A / (p + B))
        return (p - pk) * sq, sq * (1.0 - 0.5 * (p - pk) / (B + p))
    pr = p / pk
    return (2.0 * ck / (g - 1.0) * (pr ** ((g - 1.0) / (2.0 * g)) - 1.0),
            1.0 / (rk * ck) * pr ** (-(g + 1.0) / (2.0 * g)))


def exact_riemann(rho_l, u_l, p_l, rho_r, u_r, p_r, gamma=5.0 / 3.0, tol=1e-12,
                  max_iter=100) -> RiemannSolution:
    """Star state of the Riemann problem (Toro ch. 4); raises ValueError on vacuum."""
    g = float(gamma)
    for name, v in (("rho_l", rho_l), ("p_l", p_l), ("rho_r", rho_r), ("p_r", p_r)):
        if not v > 0:
            raise ValueError(f"{name} must be > 0, got {v!r}")
    cl = math.sqrt(g * p_l / rho_l)
    cr = math.sqrt(g * p_r / rho_r)
    if 2.0 / (g - 1.0) * (cl + cr) <= u_r - u_l:
        raise ValueError("the initial data generate a vacuum (pressure positivity condition fails)")
    z = (g - 1.0) / (2.0 * g)
    p = ((cl + cr - 0.5 * (g - 1.0) * (u_r - u_l)) / (cl / p_l ** z + cr / p_r ** z)) ** (1.0 / z)
    p = max(p, 1e-14 * min(p_l, p_r))
    for _ in range(max_iter):
        fl, dl = _fk(p, rho_l, p_l, cl, g)
        fr, dr = _fk(p, rho_r, p_r, cr, g)
        pn = p - (fl + fr + u_r - u_l) / (dl + dr)
        if pn <= 0.0:
            pn = 0.5 * p
        done = abs(pn - p) <= tol * 0.5 * (pn + p)
        p = pn
        if done:
            break
    fl, _ = _fk(p, rho_l, p_l, cl, g)
    fr, _ = _fk(p, rho_r, p_r, cr, g)
    u = 0.5 * (u_l + u_r) + 0.5 * (fr - fl)
    gm = (g - 1.0) / (g + 1.0)

    def rho_star(rk, pk):
        if p > pk:
            return rk * (p / pk + gm) / (gm * p / pk + 1.0)
        return rk * (p / pk) ** (1.0 / g)

    return RiemannSolution(p, u, rho_star(rho_l, p_l), rho_star(rho_r, p_r), g,
                           (float(rho_l), float(u_l), float(p_l)),
                           (float(rho_r), float(u_r), float(p_r)))


def sod_profile(x, t, x0=0.0, gamma=5.0 / 3.0, left=(1.0, 0.0, 1.0), right=(0.125, 0.0, 0.1)):
    """(rho, u, p) of the Sod problem (defaults: rho 1/0.125, P 1/0.1, at rest) at x, t."""
    sol = exact_riemann(*left, *right, gamma=gamma)
    return sol.sample(x, t, x0)
