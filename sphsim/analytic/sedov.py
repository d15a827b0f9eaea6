"""Sedov-Taylor point blast in a uniform medium (spherical, strong shock, ideal gas).

Shock radius R(t) = xi0 (E t^2 / rho0)^(1/5) (Sedov 1959; Taylor 1950); xi0 = 1.15166 for
gamma = 5/3 and 1.03275 for gamma = 7/5 (computed here from the energy integral).

Profile: the closed-form solution of Landau & Lifshitz (Fluid Mechanics, sec. 106),
parametrised by V in (1/gamma, 2/(gamma+1)] with v = (2 r / 5 t) V:

  (r/R)^5 = [(g+1) V / 2]^-2 [(g+1)/(7-g) (5 - (3g-1) V)]^nu1 [(g+1)/(g-1) (g V - 1)]^nu2
  rho/rho2 = [(g+1)/(g-1) (g V - 1)]^nu3 [(g+1)/(7-g) (5 - (3g-1) V)]^nu4 [(g+1)/(g-1) (1-V)]^nu5
  c^2 = (4 r^2 / 25 t^2) z,  z = g (g-1) (1-V) V^2 / (2 (g V - 1)),   p = rho c^2 / g

with nu1 = -(13g^2 - 7g + 12)/((3g-1)(2g+1)), nu2 = 5(g-1)/(2g+1), nu3 = 3/(2g+1),
nu4 = -nu1/(2-g), nu5 = -2/(2-g), rho2 = rho0 (g+1)/(g-1).  xi0 follows from
E = int_0^R (rho v^2/2 + p/(g-1)) 4 pi r^2 dr.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np


def _table(g, npts=20001):
    n1 = -(13 * g * g - 7 * g + 12) / ((3 * g - 1) * (2 * g + 1))
    n2 = 5 * (g - 1) / (2 * g + 1)
    n3 = 3 / (2 * g + 1)
    n4 = -n1 / (2 - g)
    n5 = -2 / (2 - g)
    Vs = 2 / (g + 1)
    s = np.geomspace(1e-14, g * Vs - 1, npts)  # s = g V - 1
    V = (1 + s) / g
    V[-1] = Vs
    a = (g + 1) / (7 - g) * (5 - (3 * g - 1) * V)
    b = (g + 1) / (g - 1) * (g * V - 1)
    c = (g + 1) / (g - 1) * (1 - V)
    lam = (((g + 1) * V / 2) ** -2 * a ** n1 * b ** n2) ** 0.2
    rho = (g + 1) / (g - 1) * b ** n3 * a ** n4 * c ** n5      # in units of rho0
    vel = 0.4 * lam * V                                          # in units of R/t
    z = g * (g - 1) * (1 - V) * V * V / (2 * (g * V - 1))
    p = rho * 0.16 * lam * lam * z / g                            # in units of rho0 (R/t)^2
    lam[-1] = 1.0
    return lam, rho, vel, p


@lru_cache(maxsize=16)
def _cached(g):
    lam, rho, vel, p = _table(g)
    e = (0.5 * rho * vel * vel + p / (g - 1)) * 4 * math.pi * lam * lam
    I = float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(lam)))
    return lam, rho, vel, p, I ** -0.2


def sedov_xi0(gamma=5.0 / 3.0) -> float:
    """Dimensionless constant xi0 in R = xi0 (E t^2/rho)^(1/5) (spherical, uniform medium)."""
    g = float(gamma)
    if not 1.0 < g < 7.0:
        raise ValueError(f"gamma must be in (1, 7) for the Sedov solution, got {gamma!r}")
    return _cached(g)[4]


def sedov_radius(t, E=1.0, rho0=1.0, gamma=5.0 / 3.0, xi0=None):
    """Shock radius R(t) = xi0 (E t^2 / rho0)^(1/5)."""
    xi0 = sedov_xi0(gamma) if xi0 is None else xi0
    return xi0 * (E * np.asarray(t, dtype=np.float64) ** 2 / rho0) ** 0.2


def sedov_profile(r, t, E=1.0, rho0=1.0, gamma=5.0 / 3.0, p0=0.0):
    """(rho, v_r, p) of the Sedov-Taylor solution at radii r and time t (ambient rho0, p0)."""
    g = float(gamma)
    lam_t, rho_t, vel_t, p_t, xi0 = _cached(g)
    R = sedov_radius(t, E, rho0, g, xi0)
    lam = np.abs(np.asarray(r, dtype=np.float64)) / R
    inside = lam < 1.0
    rho = np.where(inside, rho0 * np.interp(lam, lam_t, rho_t), rho0)
    v = np.where(inside, (R / t) * np.interp(lam, lam_t, vel_t), 0.0)
    p = np.where(inside, rho0 * (R / t) ** 2 * np.interp(lam, lam_t, p_t), p0)
    return rho, v, p
