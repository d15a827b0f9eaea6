"""Analytic reference solutions for validation: exact Riemann solver (Toro 2009 ch. 4),
Sedov-Taylor blast wave, Lane-Emden polytropes.  numpy only."""
from .lane_emden import lane_emden, lane_emden_n1, polytrope_density
from .riemann import RiemannSolution, exact_riemann, sod_profile
from .sedov import sedov_profile, sedov_radius, sedov_xi0

__all__ = ["exact_riemann", "RiemannSolution", "sod_profile", "sedov_radius", "sedov_profile",
           "sedov_xi0", "lane_emden", "lane_emden_n1", "polytrope_density"]
