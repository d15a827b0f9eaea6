"""Boss & Bodenheimer (1979) / Burkert & Bodenheimer (1993) isothermal binary-fragmentation test.

A uniform sphere of M = 1 Msun and R = 5e16 cm in solid-body rotation, with
alpha_therm = E_therm/|E_grav| = 0.26 and beta_rot = E_rot/|E_grav| = 0.16, and an m = 2
density perturbation rho = rho0 (1 + A cos 2 phi): A = 0.1 (Burkert & Bodenheimer 1993;
Bate & Burkert 1997), A = 0.5 in the original Boss & Bodenheimer (1979) variant.  The
perturbation is made by azimuthal displacement of equal-mass particles
(:func:`sphsim.scenarios.protostar.azimuthal_perturbation`).

Derived numbers (R = 5e16 cm, M = 1 Msun): rho0 = 3M/(4 pi R^3) = 3.80e-18 g cm^-3;
c_s^2 = (2/5) alpha G M / R gives c_s = 0.166 km/s (= 0.03505 au/yr);
t_ff = sqrt(3 pi / (32 G rho0)) = 1.078e12 s = 3.415e4 yr; the standard run ends at 1.5 t_ff.
Barotropic EOS: isothermal up to rho_crit = 1e-14 g cm^-3 (= 1.683e-8 msun/au^3), then
P ~ rho^(7/5).  :func:`derived` returns these in any run units (configs quote them).
"""
from __future__ import annotations

import math
from typing import Literal, Optional

from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register
from sphsim.scenarios.protostar import rotating_cloud
from sphsim.units import G_CGS

R_CM = 5.0e16
RHO_CRIT_CGS = 1.0e-14


class Params(ScenarioParams):
    mass: float = Field(1.0, gt=0, description="cloud mass (run mass unit; 1 Msun in the standard test)")
    radius: Optional[float] = Field(None, gt=0, description="cloud radius in run length units; null: 5e16 cm (3342 au)")
    alpha_therm: float = Field(0.26, gt=0, description="E_therm / |E_grav|")
    beta_rot: float = Field(0.16, ge=0, description="E_rot / |E_grav| (solid body about z)")
    perturbation_amplitude: float = Field(0.1, ge=0, lt=1, description="A in rho0 (1 + A cos 2 phi); 0.5 = Boss & Bodenheimer 1979")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "random", "glass"] = Field(
        "close_packed", description="particle placement (see sphsim.scenarios.placement)")


class _Cloud:
    def __init__(self, p: Params, radius: float):
        self.mass, self.radius = p.mass, radius
        self.alpha_therm, self.beta_rot = p.alpha_therm, p.beta_rot
        self.profile, self.core_radius = "uniform", 1.0
        self.perturbation_amplitude, self.placement = p.perturbation_amplitude, p.placement
        self.n_particles = p.n_particles


def radius_run_units(p: Params, units) -> float:
    if p.radius is not None:
        return p.radius
    if units.is_code:
        raise ValueError("boss_bodenheimer with units: code needs initial_conditions.radius "
                         "(or use units {length: au, mass: msun, time: yr})")
    return R_CM / units.U_L


def derived(p: Params, units) -> dict:
    """Sound speed, rho0, free-fall time and rho_crit (1e-14 g/cm^3) in the run's units."""
    R = radius_run_units(p, units)
    G = units.G
    rho0 = 3.0 * p.mass / (4.0 * math.pi * R ** 3)
    cs = math.sqrt(0.4 * p.alpha_therm * G * p.mass / R)
    return {"radius": R, "rho0": rho0, "cs": cs, "t_ff": math.sqrt(3.0 * math.pi / (32.0 * G * rho0)),
            "rho_crit": RHO_CRIT_CGS / units.U_rho if not units.is_code else float("nan")}


@register("boss_bodenheimer", "Boss-Bodenheimer isothermal binary fragmentation test (1 Msun, alpha 0.26, beta 0.16, m=2)",
          Params, category="astro")
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    if ctx.ndim != 3:
        raise ValueError("boss_bodenheimer is a 3D test: set dimensions: 3")
    cloud = _Cloud(p, radius_run_units(p, ctx.units))
    pos, vel, mass, u, cs, omega, egrav = rotating_cloud(cloud, ctx)
    return InitialConditions(gas=pl.make_gas(pos, vel, mass, u, ctx))
