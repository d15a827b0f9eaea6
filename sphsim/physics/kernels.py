"""SPH smoothing kernels with compact support H (the *support radius*, W = 0 for r >= H).

Conventions follow Dehnen & Aly (2012, MNRAS 425, 1068), table 1: every kernel is written
as ``W(r, H) = C_d w(q) / H^d`` with ``q = r / H`` in [0, 1], so that

    W       = kernel_w(q, ndim, kid)  / H**ndim
    dW/dr   = kernel_dw(q, ndim, kid) / H**(ndim + 1)

and ``integral W d^d r = 1`` in 1, 2 and 3 dimensions.  Kernels (``KERNELS`` ids):

* ``cubic_spline`` (0): M4 B-spline, D&A's (1-q)^3_+ - 4 (1/2-q)^3_+ (C = 8/3, 80/(7 pi),
  16/pi) written here as w = 1 - 6q^2 + 6q^3 (q < 1/2), 2 (1-q)^3 (1/2 <= q < 1), i.e. twice
  that shape, with C = 4/3, 40/(7 pi), 8/pi.
  In the classic Monaghan notation the support is 2h, so h_Monaghan = H/2.
* ``wendland_c2`` (1): (1-q)^4 (1+4q) in 2D/3D (C = 7/pi, 21/(2 pi)); (1-q)^3 (1+3q) in 1D
  (C = 5/4).
* ``wendland_c4`` (2): (1-q)^6 (1 + 6q + 35/3 q^2) in 2D/3D (C = 9/pi, 495/(32 pi));
  (1-q)^5 (1 + 5q + 8q^2) in 1D (C = 3/2).
* ``quintic`` (3): M6 B-spline, (1-q)^5 - 6 (2/3-q)^5_+ + 15 (1/3-q)^5_+,
  C = 243/40, 15309/(478 pi), 2187/(40 pi).

``eta_for`` maps a requested neighbour number to the constant ``eta`` in
``H = eta (m / rho)^(1/d)``: ``n = (4 pi / 3) eta^3`` (3D), ``pi eta^2`` (2D), ``2 eta`` (1D),
i.e. ``n`` is the mean number of particles inside the support sphere.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

KERNELS = {"cubic_spline": 0, "wendland_c2": 1, "wendland_c4": 2, "quintic": 3}

_PI = math.pi


@njit(cache=True)
def kernel_norm(ndim, kid):
    """Normalisation constant C_d of Dehnen & Aly (2012) table 1."""
    if kid == 0:
        if ndim == 3:
            return 8.0 / _PI
        elif ndim == 2:
            return 40.0 / (7.0 * _PI)
        return 4.0 / 3.0
    elif kid == 1:
        if ndim == 3:
            return 21.0 / (2.0 * _PI)
        elif ndim == 2:
            return 7.0 / _PI
        return 5.0 / 4.0
    elif kid == 2:
        if ndim == 3:
            return 495.0 / (32.0 * _PI)
        elif ndim == 2:
            return 9.0 / _PI
        return 3.0 / 2.0
    else:
        if ndim == 3:
            return 2187.0 / (40.0 * _PI)
        elif ndim == 2:
            return 15309.0 / (478.0 * _PI)
        return 243.0 / 40.0


@njit(cache=True)
def kernel_shape(q, ndim, kid):
    """Un-normalised kernel shape w(q) (0 for q >= 1)."""
    if q >= 1.0:
        return 0.0
    if kid == 0:
        if q < 0.5:
            return 1.0 - 6.0 * q * q + 6.0 * q * q * q
        t = 1.0 - q
        return 2.0 * t * t * t
    elif kid == 1:
        t = 1.0 - q
        if ndim == 1:
            return t * t * t * (1.0 + 3.0 * q)
        t2 = t * t
        return t2 * t2 * (1.0 + 4.0 * q)
    elif kid == 2:
        t = 1.0 - q
        if ndim == 1:
            t2 = t * t
            return t2 * t2 * t * (1.0 + 5.0 * q + 8.0 * q * q)
        t3 = t * t * t
        return t3 * t3 * (1.0 + 6.0 * q + (35.0 / 3.0) * q * q)
    else:
        t = 1.0 - q
        t2 = t * t
        w = t2 * t2 * t
        if q < 2.0 / 3.0:
            s = 2.0 / 3.0 - q
            s2 = s * s
            w -= 6.0 * s2 * s2 * s
            if q < 1.0 / 3.0:
                s = 1.0 / 3.0 - q
                s2 = s * s
                w += 15.0 * s2 * s2 * s
        return w


@njit(cache=True)
def kernel_dshape(q, ndim, kid):
    """dw/dq of the un-normalised shape (0 for q >= 1; 0 at q = 0 for every kernel)."""
    if q >= 1.0:
        return 0.0
    if kid == 0:
        if q < 0.5:
            return -12.0 * q + 18.0 * q * q
        t = 1.0 - q
        return -6.0 * t * t
    elif kid == 1:
        t = 1.0 - q
        if ndim == 1:
            return -12.0 * q * t * t
        return -20.0 * q * t * t * t
    elif kid == 2:
        t = 1.0 - q
        if ndim == 1:
            t2 = t * t
            return -14.0 * q * t2 * t2 * (1.0 + 4.0 * q)
        t2 = t * t
        return -(56.0 / 3.0) * q * t2 * t2 * t * (1.0 + 5.0 * q)
    else:
        t = 1.0 - q
        t2 = t * t
        d = -5.0 * t2 * t2
        if q < 2.0 / 3.0:
            s = 2.0 / 3.0 - q
            s2 = s * s
            d += 30.0 * s2 * s2
            if q < 1.0 / 3.0:
                s = 1.0 / 3.0 - q
                s2 = s * s
                d -= 75.0 * s2 * s2
        return d


@njit(cache=True)
def kernel_w(q, ndim, kid):
    """Dimensionless kernel: W(r, H) = kernel_w(r/H, ndim, kid) / H^ndim."""
    return kernel_norm(ndim, kid) * kernel_shape(q, ndim, kid)


@njit(cache=True)
def kernel_dw(q, ndim, kid):
    """Dimensionless derivative: dW/dr = kernel_dw(r/H, ndim, kid) / H^(ndim+1)."""
    return kernel_norm(ndim, kid) * kernel_dshape(q, ndim, kid)


def kernel_id(name) -> int:
    """Kernel id for a name (or pass-through int); ValueError naming the valid choices."""
    if isinstance(name, (int, np.integer)):
        if int(name) in KERNELS.values():
            return int(name)
    elif name in KERNELS:
        return KERNELS[name]
    raise ValueError(f"physics.hydro.kernel: unknown kernel {name!r}; choose one of "
                     f"{', '.join(KERNELS)}")


def eta_for(n_neighbours, ndim, kid=0) -> float:
    """eta in H = eta (m/rho)^(1/ndim) such that the support volume holds ``n_neighbours``
    particles on average: (4 pi/3) eta^3 = n (3D), pi eta^2 = n (2D), 2 eta = n (1D).

    The mapping does not depend on the kernel (``kid`` is accepted for the API); pick larger
    ``n_neighbours`` for the Wendland and quintic kernels (Dehnen & Aly 2012 recommend
    ~100-200 for Wendland C2/C4 in 3D, ~60 for the cubic spline).
    """
    n = float(n_neighbours)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"physics.hydro.n_neighbours must be a positive number, got {n_neighbours!r}")
    if ndim == 3:
        return (3.0 * n / (4.0 * math.pi)) ** (1.0 / 3.0)
    if ndim == 2:
        return math.sqrt(n / math.pi)
    if ndim == 1:
        return 0.5 * n
    raise ValueError(f"dimensions must be 1, 2 or 3, got {ndim!r}")


def min_neighbours(ndim, kid) -> float:
    """Smallest neighbour number for which H = eta (m/rho)^(1/d) has a solution: the self
    contribution m C w(0) / H^d must be below m eta^d / H^d (w(0) C < eta^d)."""
    w0 = float(kernel_w(0.0, ndim, kid))
    if ndim == 3:
        return 4.0 * math.pi / 3.0 * w0
    if ndim == 2:
        return math.pi * w0
    return 2.0 * w0
