"""Uniform-density sphere (M = R = 1 by default), optionally cold: the free-fall test.

A cold (u = 0) uniform sphere collapses homologously; every shell reaches the centre at
t_ff = sqrt(3 pi / (32 G rho0)) = (pi/2) sqrt(R^3 / (2 G M)) (= 1.1107 for M = R = G = 1),
and a shell starting at r0 follows r = r0 cos^2(zeta), zeta + sin(2 zeta)/2 = (pi/2) t/t_ff.
E_grav = -(3/5) G M^2 / R.  In 2D the body is a uniform disc (z = 0).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="total mass")
    radius: float = Field(1.0, gt=0, description="sphere radius")
    internal_energy: float = Field(0.05, ge=0, description="specific internal energy of every particle")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass", "shells"] = Field(
        "random", description="particle placement (see sphsim.scenarios.placement); shells: "
        "concentric Fibonacci shells, the free-fall test's choice (3D)")


def uniform_ball(n: int, ndim: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly distributed in the unit ball (disc in 2D), z = 0 in 2D."""
    return pl.random_ball(n, ndim, rng, 1.0)


@register("uniform_sphere", "uniform-density sphere, M = R = 1, cold or warm (free-fall test)", Params)
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    n = p.n_particles
    pos = pl.ball(n, ctx.ndim, p.placement, ctx.rng, p.radius)
    gas = pl.make_gas(pos, np.zeros((n, 3)), np.full(n, p.mass / n), p.internal_energy, ctx)
    return InitialConditions(gas=gas)
