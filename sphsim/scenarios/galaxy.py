"""Cold rotating gas settling into a disk galaxy inside a static dark-matter halo.

A uniform gas spheroid (axis ratio ``axis_ratio``: 1 = sphere, < 1 an oblate, disc-like
body; a disc in 2D) of mass M_gas and radius R sits in the static potential of
``physics.external_potential`` (hernquist, nfw, logarithmic, ... centred on the origin).
Each particle gets an azimuthal velocity that is a fraction f < 1 of the circular speed
at its position,

    v_phi = f sqrt(R g_R),   g_R = radial (cylindrical) pull of halo + gas,

so the gas is sub-centrifugal: it falls in, conserves its specific angular momentum
j = f v_c R and spins up into a flattened, rotationally supported disk at the radii where
v_c(r) r = j, with spiral arms on the way.  The gas is cold (sound speed ``sound_speed``,
u = c_s^2 / (gamma (gamma - 1)), the adiabatic sound speed), so pressure is low.  The gas self-gravity in
g_R uses the enclosed gas mass of the homoeoid through the particle (uniform: M (m/R)^3).

Halo pulls (G = ctx.G; r^2 = R^2 + z^2), matching sphsim.physics.potentials:
point_mass G M R / r^3; plummer G M R / (r^2 + a^2)^(3/2); hernquist G M R / (r (r + a)^2);
nfw G M [ln(1 + x) - x/(1 + x)] R / r^3 with x = r/a; miyamoto_nagai
G M R / (R^2 + (a + sqrt(z^2 + b^2))^2)^(3/2); logarithmic v0^2 R / (a^2 + R^2 + z^2/q^2).
Units: the run's (kpc, msun, Myr in configs/galaxy.yaml).
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    gas_mass: float = Field(1.0e10, gt=0, description="gas mass (run mass unit, e.g. msun)")
    radius: float = Field(20.0, gt=0, description="radius of the gas body (run length unit, e.g. kpc)")
    axis_ratio: float = Field(1.0, gt=0, le=1, description="z semi-axis / radius: 1 sphere, < 1 oblate (3D only)")
    rotation_fraction: float = Field(0.6, ge=0, description="v_phi / v_circ (< 1: sub-centrifugal, gas spirals in)")
    sound_speed: float = Field(0.01, gt=0, description="gas sound speed (run velocity unit; 0.01 kpc/Myr = 9.8 km/s)")
    gamma: float = Field(5.0 / 3.0, gt=1, description="adiabatic index used to turn the sound speed into u")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass"] = Field(
        "close_packed", description="particle placement (see sphsim.scenarios.placement)")


def halo_pull_R(ext, R, z, G):
    """Cylindrical-radial acceleration magnitude g_R of the external potential at (R, z)."""
    if not ext:
        return np.zeros_like(R)
    t = ext.get("type")
    M, a, b = ext.get("mass", 1.0), ext.get("a", 1.0), ext.get("b", 0.1)
    r = np.sqrt(R * R + z * z) + 1e-300
    if t == "point_mass":
        return G * M * R / r ** 3
    if t == "plummer":
        return G * M * R / (r * r + a * a) ** 1.5
    if t == "hernquist":
        return G * M * R / (r * (r + a) ** 2)
    if t == "nfw":
        x = r / a
        return G * M * (np.log1p(x) - x / (1.0 + x)) * R / r ** 3
    if t == "miyamoto_nagai":
        return G * M * R / (R * R + (a + np.sqrt(z * z + b * b)) ** 2) ** 1.5
    if t == "logarithmic":
        v0, q = ext.get("v0", 1.0), ext.get("q", 1.0)
        return v0 * v0 * R / (a * a + R * R + z * z / (q * q))
    raise ValueError(f"physics.external_potential.type '{t}' is not known to the galaxy generator")


@register("galaxy", "cold sub-centrifugal gas in a static halo spiralling into a disk galaxy (kpc/msun/Myr)",
          Params, category="astro")
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    ndim, G, n = ctx.ndim, ctx.G, p.n_particles
    pos = pl.ball(n, ndim, p.placement, ctx.rng, p.radius)
    q = p.axis_ratio if ndim == 3 else 1.0
    pos[:, 2] *= q
    mass = np.full(n, p.gas_mass / n)
    pl.recentre(pos, np.zeros_like(pos), mass, ndim)
    Rc = np.hypot(pos[:, 0], pos[:, 1])
    z = pos[:, 2]
    r = np.sqrt(Rc ** 2 + z ** 2) + 1e-300
    # gas: enclosed mass of the homoeoid through the particle, treated as a sphere of radius r
    msh = np.sqrt(Rc ** 2 + (z / q) ** 2) / p.radius
    menc = p.gas_mass * np.minimum(msh, 1.0) ** (3 if ndim == 3 else 2)
    gR = halo_pull_R((ctx.physics or {}).get("external_potential"), Rc, z, G) + G * menc * Rc / r ** 3
    vphi = p.rotation_fraction * np.sqrt(Rc * gR)
    vel = np.zeros((n, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        cphi = np.where(Rc > 0, pos[:, 0] / np.where(Rc > 0, Rc, 1.0), 0.0)
        sphi = np.where(Rc > 0, pos[:, 1] / np.where(Rc > 0, Rc, 1.0), 0.0)
    vel[:, 0] = -vphi * sphi
    vel[:, 1] = vphi * cphi
    u = p.sound_speed ** 2 / (p.gamma * (p.gamma - 1.0))
    # u from the adiabatic sound speed c^2 = gamma (gamma - 1) u; isothermal runs use eos.cs
    return InitialConditions(gas=pl.make_gas(pos, vel, mass, u, ctx))
