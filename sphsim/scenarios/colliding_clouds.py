"""Two gas clouds on a collision course: binary star formation from colliding clouds.

Cloud 1 (mass M1, radius R1) and cloud 2 (M2, R2), uniform or centrally condensed, are
placed with centre separation ``separation`` along x and impact parameter b along y, and
approach each other with relative speed v_rel; positions and velocities are in the
centre-of-mass frame (cloud 1 at -M2/M d, moving +M2/M v_rel, cloud 2 opposite).  The
shocked, compressed slab between them is Jeans unstable and, carrying the orbital angular
momentum L = mu v_rel b, fragments into a bound pair (e.g. Bhattal et al. 1998).  Both
clouds share one isothermal sound speed, fixed by alpha_therm of cloud 1 (c_s^2 = (2/3)
alpha |E_grav,1| / M1, see sphsim.scenarios.protostar); each may spin (beta_rot, about z).
Particles have equal masses, so particle numbers split in proportion to the cloud masses.
Units: the run's (au, msun, yr by default).
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register
from sphsim.scenarios.protostar import rotating_cloud


class Params(ScenarioParams):
    mass_1: float = Field(1.0, gt=0, description="mass of cloud 1 (run mass unit)")
    mass_2: float = Field(1.0, gt=0, description="mass of cloud 2")
    radius_1: float = Field(1000.0, gt=0, description="radius of cloud 1 (run length unit)")
    radius_2: float = Field(1000.0, gt=0, description="radius of cloud 2")
    separation: float = Field(2500.0, gt=0, description="initial centre-to-centre distance along x")
    impact_parameter: float = Field(500.0, ge=0, description="offset of the centres along y")
    relative_velocity: float = Field(0.4, ge=0, description="closing speed (run velocity unit; 0.4 au/yr = 1.9 km/s)")
    alpha_therm: float = Field(0.3, gt=0, description="E_therm/|E_grav| of cloud 1: u = (3/2) c_s^2 of both; isothermal and barotropic gas follow physics.eos.cs, set it from this (the run warns if they disagree)")
    beta_rot: float = Field(0.0, ge=0, description="spin of each cloud about z, E_rot/|E_grav| of that cloud")
    profile: Literal["uniform", "centrally_condensed"] = Field("uniform", description="density profile of both clouds")
    core_radius: float = Field(0.25, gt=0, description="centrally_condensed: r_core / radius")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass"] = Field(
        "close_packed", description="particle placement (see sphsim.scenarios.placement)")


class _Cloud:
    def __init__(self, p: Params, k: int):
        self.mass = p.mass_1 if k == 1 else p.mass_2
        self.radius = p.radius_1 if k == 1 else p.radius_2
        self.alpha_therm, self.beta_rot = p.alpha_therm, p.beta_rot
        self.profile, self.core_radius = p.profile, p.core_radius
        self.perturbation_amplitude, self.placement = 0.0, p.placement
        self.n_particles = p.n_particles


@register("colliding_clouds", "two clouds colliding (relative velocity, impact parameter) -> binary (au/msun/yr)",
          Params, category="astro")
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    if p.separation < p.radius_1 + p.radius_2:
        raise ValueError(f"initial_conditions.separation ({p.separation}) must be >= radius_1 + radius_2 "
                         f"({p.radius_1 + p.radius_2}) so the clouds start apart")
    M = p.mass_1 + p.mass_2
    mpart = M / p.n_particles
    f1, f2 = p.mass_2 / M, p.mass_1 / M
    c1, c2 = _Cloud(p, 1), _Cloud(p, 2)
    x1, v1, m1, u1, cs, _, _ = rotating_cloud(c1, ctx, centre=(-f1 * p.separation, -f1 * p.impact_parameter, 0.0),
                                              bulk_velocity=(f1 * p.relative_velocity, 0.0, 0.0), particle_mass=mpart)
    x2, v2, m2, u2, _, _, _ = rotating_cloud(c2, ctx, centre=(f2 * p.separation, f2 * p.impact_parameter, 0.0),
                                             bulk_velocity=(-f2 * p.relative_velocity, 0.0, 0.0), particle_mass=mpart,
                                             cs=cs)
    pos = np.concatenate([x1, x2])
    vel = np.concatenate([v1, v2])
    mass = np.concatenate([m1, m2])
    u = np.concatenate([u1, u2])
    return InitialConditions(gas=pl.make_gas(pos, vel, mass, u, ctx))
