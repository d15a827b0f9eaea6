"""Evrard (1988) adiabatic collapse: a cold gas sphere with rho ~ 1/r.

rho(r) = M / (2 pi R^2 r) for r <= R, so M(r) = M (r/R)^2; M = R = G = 1 and a uniform
specific internal energy u = 0.05 (gamma = 5/3).  E_grav = -(2/3) G M^2 / R,
E_therm = M u = 0.05, so E_tot = -0.6167 at t = 0.  Made by the stretch mapping of a
uniform lattice ball (Herant 1994; a point at r0 of the unit ball goes to r = R r0^(3/2)).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="total mass M")
    radius: float = Field(1.0, gt=0, description="sphere radius R")
    internal_energy: float = Field(0.05, ge=0, description="specific internal energy of every particle")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass"] = Field(
        "close_packed", description="placement of the uniform ball before stretch mapping")


def density(r, M=1.0, R=1.0):
    """rho(r) = M / (2 pi R^2 r) (r <= R)."""
    return np.where(r <= R, M / (2.0 * np.pi * R * R * np.maximum(r, 1e-300)), 0.0)


@register("evrard", "Evrard collapse: cold rho ~ 1/r sphere, M = R = 1, u = 0.05 (code units)", Params)
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    if ctx.ndim != 3:
        raise ValueError("evrard is a 3D test: set dimensions: 3")
    n = p.n_particles
    unit = pl.ball(n, 3, p.placement, ctx.rng, 1.0)
    r0 = np.sqrt(np.sum(unit * unit, axis=1))
    # exact inverse of M(r)/M = (r/R)^2 = q = r0^3
    scale = np.where(r0 > 0, p.radius * np.minimum(r0, 1.0) ** 1.5 / np.where(r0 > 0, r0, 1.0), 0.0)
    pos = unit * scale[:, None]
    return InitialConditions(gas=pl.make_gas(pos, np.zeros((n, 3)), np.full(n, p.mass / n),
                                             p.internal_energy, ctx))
