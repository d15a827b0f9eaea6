"""Lane-Emden equation  (1/xi^2) d/dxi (xi^2 dtheta/dxi) = -theta^n,  theta(0) = 1, theta'(0) = 0
(Chandrasekhar 1939, ch. IV).  n = 1: theta = sin(xi)/xi, xi_1 = pi.  General n: classical
4th-order Runge-Kutta from the series theta = 1 - xi^2/6 + n xi^4/120 near the centre.

A polytrope P = K rho^(1 + 1/n) of mass M and radius R (gravitational constant G) has
rho = rho_c theta^n(xi_1 r / R), rho_c = M xi_1 / (4 pi R^3 |theta'(xi_1)|) and
K = 4 pi G R^2 rho_c^(1 - 1/n) / ((n + 1) xi_1^2); for n = 1, M = R = G = 1: rho_c = pi/4,
K = 2/pi.
"""
from __future__ import annotations

import math

import numpy as np


def lane_emden_n1(xi):
    """theta(xi) = sin(xi)/xi for n = 1 (1 at xi = 0)."""
    xi = np.asarray(xi, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(xi == 0.0, 1.0, np.sin(xi) / np.where(xi == 0.0, 1.0, xi))


def lane_emden(n, dxi=1e-3, xi_max=50.0):
    """Integrate the Lane-Emden equation for index n.

    Returns ``(xi, theta, dtheta, xi1, dtheta1)``: the tabulated solution up to the first
    zero xi1 (or xi_max if there is none, n >= 5), and theta'(xi1).
    """
    n = float(n)
    if n < 0:
        raise ValueError(f"polytropic index n must be >= 0, got {n!r}")
    x = 1e-4
    th = 1.0 - x * x / 6.0 + n * x ** 4 / 120.0
    dth = -x / 3.0 + n * x ** 3 / 30.0

    def rhs(x, th, dth):
        return dth, -(max(th, 0.0) ** n) - 2.0 * dth / x

    xs, ths, dths = [0.0, x], [1.0, th], [0.0, dth]
    while x < xi_max:
        h = dxi
        k1 = rhs(x, th, dth)
        k2 = rhs(x + h / 2, th + h / 2 * k1[0], dth + h / 2 * k1[1])
        k3 = rhs(x + h / 2, th + h / 2 * k2[0], dth + h / 2 * k2[1])
        k4 = rhs(x + h, th + h * k3[0], dth + h * k3[1])
        thn = th + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        dthn = dth + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if thn <= 0.0:
            # root of the cubic Hermite interpolant on the last step (error O(h^4))
            f = th / (th - thn)
            for _ in range(30):
                h00 = 2 * f ** 3 - 3 * f ** 2 + 1
                h10 = f ** 3 - 2 * f ** 2 + f
                h01 = -2 * f ** 3 + 3 * f ** 2
                h11 = f ** 3 - f ** 2
                p = h00 * th + h10 * h * dth + h01 * thn + h11 * h * dthn
                dp = ((6 * f ** 2 - 6 * f) * th + (3 * f ** 2 - 4 * f + 1) * h * dth
                      + (-6 * f ** 2 + 6 * f) * thn + (3 * f ** 2 - 2 * f) * h * dthn)
                step = p / dp
                f -= step
                if abs(step) < 1e-15:
                    break
            x1 = x + f * h
            d1 = dth + f * (dthn - dth)
            xs.append(x1)
            ths.append(0.0)
            dths.append(d1)
            return np.array(xs), np.array(ths), np.array(dths), x1, d1
        x += h
        th, dth = thn, dthn
        xs.append(x)
        ths.append(th)
        dths.append(dth)
    return np.array(xs), np.array(ths), np.array(dths), x, dth


def polytrope_constants(n=1.0, M=1.0, R=1.0, G=1.0):
    """(rho_c, K, xi1, dtheta1) of the n-polytrope with mass M and radius R."""
    if float(n) == 1.0:
        xi1, d1 = math.pi, -1.0 / math.pi
    else:
        _, _, _, xi1, d1 = lane_emden(n)
    rho_c = M * xi1 / (4.0 * math.pi * R ** 3 * abs(d1))
    K = 4.0 * math.pi * G * R ** 2 * rho_c ** (1.0 - 1.0 / n) / ((n + 1.0) * xi1 ** 2)
    return rho_c, K, xi1, d1


def polytrope_density(r, n=1.0, M=1.0, R=1.0):
    """rho(r) of the n-polytrope with mass M and radius R (0 outside R)."""
    r = np.asarray(r, dtype=np.float64)
    rho_c, _, xi1, _ = polytrope_constants(n, M, R)
    xi = xi1 * np.abs(r) / R
    if float(n) == 1.0:
        th = lane_emden_n1(xi)
    else:
        xs, ths, _, _, _ = lane_emden(n)
        th = np.interp(xi, xs, ths)
    th = np.where(np.abs(r) < R, np.maximum(th, 0.0), 0.0)
    return rho_c * th ** n
