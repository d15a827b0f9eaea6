"""Uniform-density sphere (M = R = 1 by default), optionally cold: the free-fall test."""
from __future__ import annotations

import numpy as np
from pydantic import Field

from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register
from sphsim.state import ParticleState


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="total mass")
    radius: float = Field(1.0, gt=0, description="sphere radius")
    internal_energy: float = Field(0.05, ge=0, description="specific internal energy of every particle")


def uniform_ball(n: int, ndim: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly distributed in the unit ball (disc in 2D), z = 0 in 2D."""
    out = np.zeros((n, 3))
    got = 0
    while got < n:
        m = max(2 * (n - got), 16)
        x = rng.uniform(-1.0, 1.0, size=(m, ndim))
        x = x[np.sum(x * x, axis=1) < 1.0][: n - got]
        out[got:got + x.shape[0], :ndim] = x
        got += x.shape[0]
    return out


@register("uniform_sphere", "uniform-density sphere, M = R = 1, cold or warm (free-fall test)", Params)
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    pos = uniform_ball(p.n_particles, ctx.ndim, ctx.rng) * p.radius
    pos -= pos.mean(axis=0)
    n = p.n_particles
    gas = ParticleState.from_arrays(pos, np.zeros((n, 3)), np.full(n, p.mass / n),
                                    u=np.full(n, p.internal_energy))
    return InitialConditions(gas=gas)
