"""Checkpoints: the full restart state as HDF5, written atomically.

A checkpoint holds every particle array (gas and sinks), time, step, the last dt, the output
counters, the RNG state, the id counter, the reference energy and the resolved config with its
physics hash, so that ``--resume`` continues bit for bit as if the run had never stopped.
Files are written to ``*.tmp`` in the same folder, fsynced and renamed; the latest two are kept.
"""
from __future__ import annotations

import glob
import json
import os

import h5py
import numpy as np

from sphsim.io.snapshot import atomic_h5_write
from sphsim.state import ParticleState, SinkState


def checkpoint_path(cdir: str, step: int) -> str:
    return os.path.join(cdir, f"checkpoint_{step:010d}.hdf5")


def write_checkpoint(cdir: str, step: int, gas: ParticleState, sinks: SinkState, scalars: dict,
                     config_yaml: str, keep: int = 2) -> str:
    os.makedirs(cdir, exist_ok=True)
    path = checkpoint_path(cdir, step)

    def writer(f):
        g = f.create_group("gas")
        for name in ParticleState.ARRAYS:
            g[name] = getattr(gas, name)
        s = f.create_group("sinks")
        for name in SinkState.ARRAYS:
            s[name] = getattr(sinks, name)
        f.attrs["scalars"] = json.dumps(scalars)
        f.attrs["config_yaml"] = np.bytes_(config_yaml)

    atomic_h5_write(path, writer)
    old = sorted(glob.glob(os.path.join(glob.escape(cdir), "checkpoint_*.hdf5")))
    for p in old[:-keep]:
        try:
            os.remove(p)
        except OSError:
            pass
    return path


def all_checkpoints(cdir: str) -> list[str]:
    """The checkpoints in ``cdir``, oldest first."""
    return sorted(glob.glob(os.path.join(glob.escape(cdir), "checkpoint_*.hdf5")))


def latest_checkpoint(cdir: str) -> str | None:
    files = all_checkpoints(cdir)
    return files[-1] if files else None


def remove_stale_tmp(*dirs: str) -> list[str]:
    removed = []
    for d in dirs:
        for p in glob.glob(os.path.join(glob.escape(d), "*.tmp")):
            os.remove(p)
            removed.append(p)
    return removed


def checkpoint_scalars(path: str) -> dict:
    """The scalars (t, step, ...) of a checkpoint, without reading its particles."""
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs["scalars"])


def read_checkpoint(path: str):
    with h5py.File(path, "r") as f:
        gas = ParticleState(**{n: f["gas"][n][...] for n in ParticleState.ARRAYS if n in f["gas"]})
        sinks = SinkState(**{n: f["sinks"][n][...] for n in SinkState.ARRAYS})
        scalars = json.loads(f.attrs["scalars"])
        cy = f.attrs["config_yaml"]
        cy = cy.decode() if isinstance(cy, bytes) else str(cy)
    return gas, sinks, scalars, cy
