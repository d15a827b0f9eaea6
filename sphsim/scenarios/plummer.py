"""Plummer (1911) sphere in equilibrium, M = a = G = 1, for gravity-only runs.

rho(r) = (3 M / 4 pi a^3) (1 + r^2/a^2)^(-5/2); radii from inverting M(r)/M =
r^3 / (r^2 + a^2)^(3/2) at a uniform deviate X (truncated at r_max, i.e. X < M(r_max)/M),
speeds from the isotropic distribution function f(E) ~ (-E)^(7/2): v = q v_esc(r),
v_esc = sqrt(2 G M) (r^2 + a^2)^(-1/4), q drawn from g(q) = q^2 (1 - q^2)^(7/2) by von Neumann
rejection, isotropic directions (Aarseth, Henon & Wielen 1974).  The untruncated model has
E_tot = -(3 pi / 64) G M^2 / a.  u = 0 (cold, collisionless): run with hydro off.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="total mass M")
    scale_radius: float = Field(1.0, gt=0, description="Plummer scale radius a")
    r_max: float = Field(10.0, gt=0, description="truncation radius in units of a (mass beyond is dropped)")


def _iso_dirs(n, rng):
    cos_t = rng.uniform(-1.0, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    s = np.sqrt(1.0 - cos_t ** 2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), cos_t], axis=1)


@register("plummer", "Plummer sphere in virial equilibrium, M = a = 1, gravity only (code units)", Params)
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    if ctx.ndim != 3:
        raise ValueError("plummer is a 3D model: set dimensions: 3")
    n, rng = p.n_particles, ctx.rng
    xmax = p.r_max ** 3 / (p.r_max ** 2 + 1.0) ** 1.5
    X = rng.uniform(0.0, xmax, n)
    X = np.maximum(X, 1e-12)
    r = 1.0 / np.sqrt(X ** (-2.0 / 3.0) - 1.0)  # in units of a
    pos = _iso_dirs(n, rng) * r[:, None]
    q = np.empty(n)
    got = 0
    while got < n:  # von Neumann rejection for g(q) = q^2 (1-q^2)^3.5, max 0.1
        m = 3 * (n - got) + 16
        x = rng.uniform(0.0, 1.0, m)
        y = rng.uniform(0.0, 0.1, m)
        acc = x[y < x * x * (1.0 - x * x) ** 3.5][: n - got]
        q[got:got + acc.size] = acc
        got += acc.size
    v = q * math.sqrt(2.0) * (1.0 + r * r) ** -0.25  # G = M = a = 1
    vel = _iso_dirs(n, rng) * v[:, None]
    # scale to M, a, G: lengths by a, velocities by sqrt(G M / a)
    pos *= p.scale_radius
    vel *= math.sqrt(ctx.G * p.mass / p.scale_radius)
    mass = np.full(n, p.mass / n)
    return InitialConditions(gas=pl.make_gas(pos, vel, mass, 0.0, ctx))
