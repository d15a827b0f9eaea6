"""`scenario: file`: start from an HDF5 file in the snapshot format (any earlier run's snapshot)."""
from __future__ import annotations

import numpy as np
from pydantic import Field

from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams


class Params(ScenarioParams):
    path: str = Field("", description="HDF5 snapshot to start from (GADGET-style, e.g. runs/x/snapshots/snapshot_0003.hdf5)")
    reset_time: bool = Field(False, description="start at t = 0 instead of the file's time")


def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    from sphsim.io.snapshot import read_snapshot  # I/O at the edge: scenario loading
    if not p.path:
        raise ValueError("initial_conditions.path is empty: give the HDF5 file to start from")
    snap = read_snapshot(p.path)
    gas = snap.gas
    if ctx.ndim == 2 and np.any(gas.pos[:, 2] != 0):
        raise ValueError(f"initial_conditions.path '{p.path}' holds 3D positions but dimensions: 2")
    sinks = snap.sinks if snap.sinks.n else None
    return InitialConditions(gas=gas, sinks=sinks, time=0.0 if p.reset_time else snap.time)
