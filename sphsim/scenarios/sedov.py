"""Sedov-Taylor point explosion in a periodic cube (code units, hydro only).

Uniform gas rho = 1, P = 1e-6 (gamma = 5/3) in [-1/2, 1/2]^3 (square in 2D) on a lattice;
energy E = 1 is added to the n_inject particles nearest the origin, weighted by the cubic
spline kernel W(r, H) with H the distance of the n_inject-th (plus a half spacing):
du_i = E W_i / sum_j m_j W_j, so sum m du = E exactly (e.g. Rosswog & Price 2007).
The blast radius follows r_s = xi (E t^2 / rho)^(1/5), xi = 1.15 for gamma = 5/3 (3D).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register


class Params(ScenarioParams):
    energy: float = Field(1.0, gt=0, description="blast energy E")
    density: float = Field(1.0, gt=0, description="ambient density")
    pressure: float = Field(1.0e-6, gt=0, description="ambient pressure")
    gamma: float = Field(5.0 / 3.0, gt=1, description="adiabatic index (u = P/((gamma-1) rho))")
    box_size: float = Field(1.0, gt=0, description="side of the periodic cube, centred on the origin")
    n_inject: int = Field(0, ge=0, description="particles receiving the energy (0: physics.hydro.n_neighbours)")
    placement: Literal["cubic", "lattice", "close_packed", "fcc", "glass", "random"] = Field(
        "close_packed", description="particle placement (see sphsim.scenarios.placement)")


def _w_cubic(q):
    """Cubic spline shape (support q < 1), unnormalised."""
    return np.where(q < 0.5, 1.0 - 6.0 * q * q + 6.0 * q ** 3, np.where(q < 1.0, 2.0 * (1.0 - q) ** 3, 0.0))


@register("sedov", "Sedov blast: E = 1 at the origin of a periodic unit cube, rho 1, P 1e-6 (code units)", Params)
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    nd = ctx.ndim
    Ls = p.box_size
    box = (Ls, Ls, Ls if nd == 3 else Ls)
    b3 = np.array([Ls, Ls, Ls if nd == 3 else 0.0])
    if p.placement in ("glass", "random"):
        pos = (pl.glass_box(p.n_particles, b3, nd, ctx.rng) if p.placement == "glass"
               else pl.random_box(p.n_particles, b3, nd, ctx.rng))
    else:
        pos = pl.lattice_in_box(p.n_particles, b3, nd, "cubic" if p.placement == "lattice" else p.placement)
    n = pos.shape[0]
    m = p.density * Ls ** nd / n
    u = np.full(n, p.pressure / ((p.gamma - 1.0) * p.density))
    k = p.n_inject or int(round(pl.n_neighbours(ctx, 50.0 if nd == 3 else 20.0)))
    k = min(max(k, 1), n)
    r = np.sqrt(np.sum(pos * pos, axis=1))
    order = np.argsort(np.round(r, 12), kind="stable")
    spacing = (Ls ** nd / n) ** (1.0 / nd)
    H = r[order[k - 1]] + 0.5 * spacing
    w = _w_cubic(r[order[:k]] / H)
    u[order[:k]] += p.energy * w / (m * w.sum())
    gas = pl.make_gas(pos, np.zeros_like(pos), m, u, ctx, box=box)
    return InitialConditions(gas=gas, box_size=box)
