"""Particle state: structure-of-arrays containers, no physics.

Conventions (used by every module):

* positions, velocities, accelerations are always ``(N, 3)`` float64; a 2D run keeps
  ``z = vz = az = 0`` and passes ``ndim = 2`` to the physics kernels;
* ``h`` is the kernel's *support radius* H (``W(r) = 0`` for ``r >= H``), the same number
  GADGET writes as ``SmoothingLength``;
* ``u`` is the specific internal energy, ``pot`` the gravitational potential per unit mass;
* ``ids`` are uint64 and stable for the whole run (sinks take ids from the same counter).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np


def _z(n, *shape):
    return np.zeros((n,) + shape, dtype=np.float64)


@dataclass
class ParticleState:
    """Gas particles (GADGET PartType0)."""

    pos: np.ndarray
    vel: np.ndarray
    mass: np.ndarray
    ids: np.ndarray
    u: np.ndarray
    h: np.ndarray
    rho: np.ndarray
    P: np.ndarray
    cs: np.ndarray
    acc: np.ndarray
    dudt: np.ndarray
    pot: np.ndarray
    omega: np.ndarray  # grad-h correction factor (Price 2012 eq. 31 'Omega')
    alpha: np.ndarray  # per-particle artificial viscosity parameter
    divv: np.ndarray
    vsig: np.ndarray   # maximum signal speed seen by the particle in the last force pass
    curlv: np.ndarray = None  # |curl v| at the particle's last force evaluation (Balsara switch)
    zsoft: np.ndarray = None  # adaptive-softening coefficient Z of the last evaluation (gravity.softening_grad_h)

    def __post_init__(self):
        if self.curlv is None:   # checkpoints written before curlv was stored
            self.curlv = np.zeros(self.mass.shape[0])
        if self.zsoft is None:   # checkpoints written before zsoft was stored
            self.zsoft = np.zeros(self.mass.shape[0])

    ARRAYS = ("pos", "vel", "mass", "ids", "u", "h", "rho", "P", "cs", "acc", "dudt",
              "pot", "omega", "alpha", "divv", "vsig", "curlv", "zsoft")

    @classmethod
    def empty(cls, n: int) -> "ParticleState":
        return cls(pos=_z(n, 3), vel=_z(n, 3), mass=_z(n), ids=np.arange(n, dtype=np.uint64),
                   u=_z(n), h=_z(n), rho=_z(n), P=_z(n), cs=_z(n), acc=_z(n, 3), dudt=_z(n),
                   pot=_z(n), omega=np.ones(n), alpha=_z(n), divv=_z(n), vsig=_z(n), curlv=_z(n),
                   zsoft=_z(n))

    @classmethod
    def from_arrays(cls, pos, vel, mass, u=None, h=None, ids=None) -> "ParticleState":
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        n = pos.shape[0]
        s = cls.empty(n)
        s.pos[:, : pos.shape[1]] = pos
        v = np.asarray(vel, dtype=np.float64)
        s.vel[:, : v.shape[1]] = v
        s.mass[:] = mass
        if u is not None:
            s.u[:] = u
        if h is not None:
            s.h[:] = h
        if ids is not None:
            s.ids[:] = np.asarray(ids, dtype=np.uint64)
        return s

    @property
    def n(self) -> int:
        return self.mass.shape[0]

    def subset(self, keep: np.ndarray) -> "ParticleState":
        """A new state holding only the particles selected by index/boolean array ``keep``."""
        return ParticleState(**{f: np.ascontiguousarray(getattr(self, f)[keep]) for f in self.ARRAYS})

    def permute(self, order: np.ndarray) -> None:
        """Reorder all arrays in place (e.g. along the Morton curve).  From 16384 particles
        on, with the tree's parallel gathers (exact copies: 1.4 ms against 4.7-5.5 ms for
        numpy's fancy indexing of the 17 arrays at N = 1e5, 1% of an Evrard step)."""
        from sphsim.physics.parallel import SMALL_ELEMENTWISE
        if order.shape[0] < SMALL_ELEMENTWISE or order.shape[0] != self.n:
            for f in self.ARRAYS:
                setattr(self, f, np.ascontiguousarray(getattr(self, f)[order]))
            return
        from sphsim.physics.tree import _gather, _gather_rows
        order = np.ascontiguousarray(order, dtype=np.int64)
        for f in self.ARRAYS:
            a = np.ascontiguousarray(getattr(self, f))
            if a.ndim == 2 and a.dtype == np.float64:
                setattr(self, f, _gather_rows(a, order))
            elif a.ndim == 1:
                setattr(self, f, _gather(a, order))
            else:
                setattr(self, f, np.ascontiguousarray(a[order]))

    def copy(self) -> "ParticleState":
        return ParticleState(**{f: getattr(self, f).copy() for f in self.ARRAYS})


@dataclass
class SinkState:
    """Sink particles (GADGET PartType5)."""

    pos: np.ndarray
    vel: np.ndarray
    mass: np.ndarray
    ids: np.ndarray
    racc: np.ndarray
    spin: np.ndarray
    acc: np.ndarray
    pot: np.ndarray

    ARRAYS = ("pos", "vel", "mass", "ids", "racc", "spin", "acc", "pot")

    @classmethod
    def empty(cls, n: int = 0) -> "SinkState":
        return cls(pos=_z(n, 3), vel=_z(n, 3), mass=_z(n), ids=np.zeros(n, dtype=np.uint64),
                   racc=_z(n), spin=_z(n, 3), acc=_z(n, 3), pot=_z(n))

    @property
    def n(self) -> int:
        return self.mass.shape[0]

    def append(self, pos, vel, mass, ids, racc, spin=None) -> None:
        k = np.atleast_1d(mass).shape[0]
        spin = np.zeros((k, 3)) if spin is None else spin
        self.pos = np.vstack([self.pos, np.reshape(pos, (k, 3))])
        self.vel = np.vstack([self.vel, np.reshape(vel, (k, 3))])
        self.mass = np.concatenate([self.mass, np.atleast_1d(mass).astype(np.float64)])
        self.ids = np.concatenate([self.ids, np.atleast_1d(ids).astype(np.uint64)])
        self.racc = np.concatenate([self.racc, np.atleast_1d(racc).astype(np.float64)])
        self.spin = np.vstack([self.spin, np.reshape(spin, (k, 3))])
        self.acc = np.vstack([self.acc, np.zeros((k, 3))])
        self.pot = np.concatenate([self.pot, np.zeros(k)])

    def copy(self) -> "SinkState":
        return SinkState(**{f: getattr(self, f).copy() for f in self.ARRAYS})
