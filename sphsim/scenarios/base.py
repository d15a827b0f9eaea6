"""Scenario registry: one initial-condition generator per file, registered by name.

A generator is a function ``generate(params, ctx) -> InitialConditions`` where ``params`` is
an instance of its pydantic parameter model (``extra='forbid'``, every field with a default
and a ``description``) and ``ctx`` a :class:`ScenarioContext`.  Register it with::

    @register("uniform_sphere", "uniform-density sphere, M = R = 1 (code units)", Params)
    def generate(p: Params, ctx: ScenarioContext) -> InitialConditions: ...

Generators work in the run's units (``ctx.units``, ``ctx.G``) and must draw every random
number from ``ctx.rng`` so that the same seed gives bitwise-identical particles.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sphsim.state import ParticleState, SinkState
from sphsim.units import Units


class ScenarioParams(BaseModel):
    """Keys every generator accepts (subclass to add generator-specific keys)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    n_particles: int = Field(10000, ge=1, le=200_000_000, description="number of gas particles")
    seed: int = Field(1, ge=0, description="random seed (>= 0): same seed and config give a bitwise-identical run")

    @model_validator(mode="before")
    @classmethod
    def _no_bool_numbers(cls, data):
        from sphsim.config import reject_bool_numbers
        return reject_bool_numbers(cls, data)


@dataclass
class ScenarioContext:
    ndim: int
    units: Units
    G: float
    rng: np.random.Generator
    physics: dict = field(default_factory=dict)  # the resolved `physics` section (read-only)
    domain: dict = field(default_factory=dict)   # the resolved `domain` section


@dataclass
class InitialConditions:
    gas: ParticleState
    sinks: Optional[SinkState] = None
    box_size: Optional[tuple] = None  # periodic box (Lx, Ly, Lz) the generator used, if any
    time: float = 0.0
    notes: list = field(default_factory=list)  # lines for the run's log (what was assumed or converted)


@dataclass
class Scenario:
    name: str
    description: str
    params: type
    generate: Callable[[Any, ScenarioContext], InitialConditions]
    category: str = "test"  # "astro" (physical units) or "test" (code units)


REGISTRY: dict[str, Scenario] = {}


def register(name: str, description: str, params: type = ScenarioParams, category: str = "test"):
    def deco(fn):
        REGISTRY[name] = Scenario(name, description, params, fn, category)
        return fn
    return deco


def get_scenario(name: str) -> Scenario:
    from sphsim import scenarios  # noqa: F401  (imports every generator module)
    return REGISTRY[name]


def all_scenarios() -> dict[str, Scenario]:
    from sphsim import scenarios  # noqa: F401
    return dict(sorted(REGISTRY.items()))
