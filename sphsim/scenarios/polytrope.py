"""n = 1 polytrope in hydrostatic equilibrium (Lane-Emden solution), M = R = G = 1.

rho(r) = rho_c sin(pi r/R) / (pi r/R), rho_c = pi M / (4 R^3) (= pi/4), with
P = K rho^2, K = 2 G R^2 / pi (= 2/pi): the radius of an n = 1 polytrope is
R = sqrt(pi K / (2 G)) independent of mass (Chandrasekhar 1939).  M(r) =
(4 rho_c R^3/pi^2) [sin(pi r/R) - (pi r/R) cos(pi r/R)].  Stretch-mapped from a lattice
ball.  u = K rho / (gamma - 1) with gamma = 2 (P = (gamma - 1) rho u), so an adiabatic run
starts in the same equilibrium as ``eos: {type: polytropic, K: 0.6366, gamma: 2}``.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="total mass M")
    radius: float = Field(1.0, gt=0, description="stellar radius R (sets K = 2 G R^2 / pi)")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass"] = Field(
        "close_packed", description="placement of the uniform ball before stretch mapping")


def density(r, M=1.0, R=1.0):
    """rho(r) = rho_c sin(pi r / R) / (pi r / R), rho_c = pi M / (4 R^3)."""
    x = np.pi * np.asarray(r, dtype=np.float64) / R
    rho_c = math.pi * M / (4.0 * R ** 3)
    return np.where(x < np.pi, rho_c * np.sinc(x / np.pi), 0.0)


def enclosed_mass(r, M=1.0, R=1.0):
    x = np.pi * np.asarray(r, dtype=np.float64) / R
    return M * (np.sin(x) - x * np.cos(x)) / np.pi


def polytropic_K(R: float, G: float) -> float:
    return 2.0 * G * R * R / math.pi


@register("polytrope", "n = 1 polytrope in equilibrium, M = R = 1, K = 2/pi (code units)", Params)
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    if ctx.ndim != 3:
        raise ValueError("polytrope is a 3D test: set dimensions: 3")
    n = p.n_particles
    unit = pl.ball(n, 3, p.placement, ctx.rng, 1.0)
    r = np.linspace(0.0, p.radius, 8193)
    pos = pl.stretch_map(unit, r, enclosed_mass(r, p.mass, p.radius), 3)
    rr = np.sqrt(np.sum(pos * pos, axis=1))
    u = polytropic_K(p.radius, ctx.G) * density(rr, p.mass, p.radius)  # K rho / (gamma - 1), gamma = 2
    return InitialConditions(gas=pl.make_gas(pos, np.zeros((n, 3)), np.full(n, p.mass / n), u, ctx))
