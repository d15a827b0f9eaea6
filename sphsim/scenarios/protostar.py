"""Rotating molecular-cloud core that collapses into a protostar (sink) with a disk.

A sphere (3D) or disc (2D) of gas of mass M and radius R, uniform or centrally condensed
(rho ~ 1 / (1 + (r / r_core)^2), a Bonnor-Ebert-like core), in solid-body rotation about z,
with the thermal and rotational energies set as fractions of the gravitational energy:

    alpha_therm = E_therm / |E_grav|,   beta_rot = E_rot / |E_grav|.

Sound speed from alpha_therm (the derivation the barotropic EOS uses): the gas is
isothermal at low density with sound speed c_s, P = c_s^2 rho; its thermal energy is that
of a monatomic ideal gas at the same temperature, u = (3/2) k T / (mu m_H) = (3/2) c_s^2 per
unit mass, so E_therm = (3/2) M c_s^2 and

    c_s^2 = (2/3) alpha_therm |E_grav| / M,   uniform sphere: |E_grav| = (3/5) G M^2 / R
    =>  c_s^2 = (2/5) alpha_therm G M / R        (Boss & Bodenheimer 1979 convention).

For other profiles |E_grav| = G int M(r)/r dM is integrated numerically; in 2D (a disc
with 3D gravity) it is the direct pair sum of the particles.  Every particle gets
u = (3/2) c_s^2, so sum m u = alpha_therm |E_grav| exactly.  Put the same c_s into
``physics.eos.cs`` (:func:`sound_speed` computes it; ``configs/protostar.yaml`` quotes it).

Rotation: Omega = sqrt(2 beta_rot |E_grav| / I_z) with I_z = sum m (x^2 + y^2) of the placed
particles, so sum (1/2) m v^2 = beta_rot |E_grav| exactly.  An optional m = 2 density
perturbation rho (1 + A cos 2 phi) is made by moving particles in azimuth
(:func:`azimuthal_perturbation`).  Units: the run's (au, msun, yr by default; G = ctx.G).
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="cloud mass (run mass unit, e.g. msun)")
    radius: float = Field(1000.0, gt=0, description="cloud radius (run length unit, e.g. au)")
    alpha_therm: float = Field(0.3, gt=0, description="E_therm / |E_grav|: u = (3/2) c_s^2; isothermal and barotropic gas follow physics.eos.cs, set it from this (the run warns if they disagree)")
    beta_rot: float = Field(0.08, ge=0, description="E_rot / |E_grav| of the solid-body rotation about z")
    profile: Literal["uniform", "centrally_condensed"] = Field(
        "uniform", description="uniform, or rho ~ 1/(1 + (r/r_core)^2)")
    core_radius: float = Field(0.25, gt=0, description="centrally_condensed: r_core as a fraction of radius")
    perturbation_amplitude: float = Field(0.0, ge=0, lt=1, description="A in rho0 (1 + A cos 2 phi), 0 = none")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass"] = Field(
        "close_packed", description="particle placement (see sphsim.scenarios.placement)")


def profile_density(p, ndim: int):
    """Unnormalised radial density (surface density in 2D) of the chosen profile."""
    if p.profile == "uniform":
        return lambda r: np.ones_like(r)
    rc = p.core_radius * p.radius
    return lambda r: 1.0 / (1.0 + (r / rc) ** 2)


def grav_energy_profile(r, m, G: float) -> float:
    """E_grav = -G int_0^R M(r) / r dM of a spherical profile tabulated as (r, M(r))."""
    dm = np.diff(m)
    mm = 0.5 * (m[1:] + m[:-1])
    rm = 0.5 * (r[1:] + r[:-1])
    return -G * float(np.sum(mm * dm / rm))


def grav_energy(pos, mass, p, ndim: int, G: float) -> float:
    """|E_grav| definition used for alpha, beta: analytic/tabulated profile in 3D, pair sum in 2D."""
    if ndim == 3:
        if p.profile == "uniform":
            return -0.6 * G * p.mass ** 2 / p.radius
        r, m = pl.cumulative_mass(profile_density(p, 3), p.radius, 3)
        return grav_energy_profile(r, m * (p.mass / m[-1]), G)
    n = pos.shape[0]
    stride = max(1, n // 4000)  # deterministic subsample for large N
    sub = slice(0, n, stride)
    k = pos[sub].shape[0]
    w = pl.potential_energy_direct(pos[sub], mass[sub], G)
    return w * (n * (n - 1)) / (k * (k - 1)) if k > 1 else 0.0


def sound_speed(p, G: float, ndim: int = 3, egrav: float | None = None) -> float:
    """Isothermal sound speed from alpha_therm: c_s^2 = (2/3) alpha |E_grav| / M."""
    if egrav is None:
        if ndim != 3:
            raise ValueError("sound_speed in 2D needs the particles' E_grav (pass egrav)")
        egrav = grav_energy(None, None, p, 3, G)
    return math.sqrt(2.0 / 3.0 * p.alpha_therm * abs(egrav) / p.mass)


def azimuthal_perturbation(pos: np.ndarray, A: float) -> np.ndarray:
    """Move particles in azimuth so equal masses sample rho ~ 1 + A cos 2 phi.

    A point at phi0 (uniform in azimuth) goes to the phi solving the cumulative relation
    phi + (A/2) sin 2 phi = phi0 (Newton's method; monotonic for A < 1).
    """
    if A == 0.0:
        return pos
    R = np.hypot(pos[:, 0], pos[:, 1])
    phi0 = np.arctan2(pos[:, 1], pos[:, 0])
    phi = phi0.copy()
    for _ in range(50):
        f = phi + 0.5 * A * np.sin(2.0 * phi) - phi0
        phi -= f / (1.0 + A * np.cos(2.0 * phi))
    out = pos.copy()
    out[:, 0] = R * np.cos(phi)
    out[:, 1] = R * np.sin(phi)
    return out


def rotating_cloud(p, ctx: ScenarioContext, centre=(0.0, 0.0, 0.0), bulk_velocity=(0.0, 0.0, 0.0),
                   particle_mass: float | None = None, cs: float | None = None):
    """Positions, velocities, masses, u of one rotating cloud; returns them and c_s.

    ``p`` has mass, radius, alpha_therm, beta_rot, profile, core_radius,
    perturbation_amplitude, placement, n_particles.  ``cs`` overrides the sound speed.
    """
    ndim, G = ctx.ndim, ctx.G
    n = p.n_particles
    if particle_mass is not None:
        n = max(1, int(round(p.mass / particle_mass)))
    unit = pl.ball(n, ndim, p.placement, ctx.rng, 1.0)
    r, m = pl.cumulative_mass(profile_density(p, ndim), p.radius, ndim)
    pos = pl.stretch_map(unit, r, m, ndim) if p.profile != "uniform" else unit * p.radius
    pos = azimuthal_perturbation(pos, p.perturbation_amplitude)
    mass = np.full(n, p.mass / n)
    pos[:, :ndim] -= (mass[:, None] * pos[:, :ndim]).sum(axis=0) / mass.sum()
    egrav = grav_energy(pos, mass, p, ndim, G)
    if cs is None:
        cs = math.sqrt(2.0 / 3.0 * p.alpha_therm * abs(egrav) / p.mass)
    u = np.full(n, 1.5 * cs * cs)
    Iz = float(np.sum(mass * (pos[:, 0] ** 2 + pos[:, 1] ** 2)))
    omega = math.sqrt(2.0 * p.beta_rot * abs(egrav) / Iz) if Iz > 0 else 0.0
    vel = np.zeros_like(pos)
    vel[:, 0] = -omega * pos[:, 1]
    vel[:, 1] = omega * pos[:, 0]
    pos += np.asarray(centre, dtype=np.float64)[None, :]
    vel += np.asarray(bulk_velocity, dtype=np.float64)[None, :]
    return pos, vel, mass, u, cs, omega, egrav


@register("protostar", "rotating cloud core (alpha_therm, beta_rot) collapsing to a protostar + disk (au/msun/yr)",
          Params, category="astro")
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    pos, vel, mass, u, cs, omega, egrav = rotating_cloud(p, ctx)
    return InitialConditions(gas=pl.make_gas(pos, vel, mass, u, ctx))
