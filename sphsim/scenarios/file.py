"""`scenario: file`: start from an HDF5 file in the snapshot format (an earlier run's
snapshot, or a GADGET / SWIFT style file from another code).

What is read: gas from ``/PartType0`` (``Coordinates``, ``Masses`` or ``/Header MassTable[0]``,
optional ``Velocities``, ``InternalEnergy``, ``SmoothingLength``, ``ParticleIDs``) and sinks
from ``/PartType5`` (``AccretionRadius`` defaults to ``physics.sinks.accretion_radius``).

What is checked, since a wrong reading would run and give wrong physics:

* units: a file that gives its unit factors (``/Units`` with the SWIFT or GADGET names, or
  GADGET-4's ``/Parameters``) is converted into the run's units; a file in code units (G = 1)
  cannot be converted into physical ones or back, which is bad input. A file without units is
  taken to be in the run's units, with a note;
* particle types other than gas and sinks (dark matter, stars) are bad input unless
  ``ignore_other_types: true`` drops them (with a note of their number and mass);
* a snapshot split over several files, ``NumPart`` counts that disagree with the datasets,
  comoving (cosmological) files, 2-column coordinates in a 3D run, duplicate or negative
  ``ParticleIDs`` (``renumber_ids: true`` numbers the gas 1..N), and, for an adiabatic gas,
  a file without ``InternalEnergy`` (``internal_energy`` gives one value for all);
* the periodic box: with ``domain.periodic: true`` and no ``domain.box_size`` the file's
  ``/Header PeriodicBox`` (or its ``BoxSize``) is taken.
"""
from __future__ import annotations

from typing import Optional

import h5py
import numpy as np
from pydantic import Field

from sphsim.scenarios.base import InitialConditions, ScenarioContext, ScenarioParams, register
from sphsim.units import LENGTH, MASS, TIME


class Params(ScenarioParams):
    n_particles: Optional[int] = Field(None, ge=1, description="leave unset: the file's particles are taken (if given, it must equal the file's gas count)")
    path: str = Field("", description="HDF5 file to start from (GADGET/SWIFT-style, e.g. runs/x/snapshots/snapshot_0003.hdf5)")
    reset_time: bool = Field(False, description="start at t = 0 instead of the file's time")
    internal_energy: Optional[float] = Field(None, ge=0, description="specific internal energy for every gas particle (run units), replacing the file's InternalEnergy or standing in for a missing one")
    ignore_other_types: bool = Field(False, description="drop particle types other than gas (0) and sinks (5), e.g. dark matter or stars, instead of stopping")
    renumber_ids: bool = Field(False, description="number the gas 1..N and the sinks after it, instead of stopping on duplicate or negative ParticleIDs")


def _header(f) -> dict:
    return dict(f["Header"].attrs) if "Header" in f else {}


def _rows(f, grp: str) -> int:
    if grp not in f:
        return 0
    g = f[grp]
    for k in ("Coordinates", "Masses", "ParticleIDs"):
        if k in g:
            return int(g[k].shape[0])
    return 0


def _check_file(path: str, p: Params, ctx: ScenarioContext, notes: list) -> dict:
    """Checks on the raw file before it is read as a state; returns facts read on the way."""
    facts = {}
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError):
        return facts  # read_snapshot names the problem
    with f:
        hd = _header(f)
        nfiles = int(np.asarray(hd.get("NumFilesPerSnapshot", 1)).ravel()[0])
        if nfiles > 1:
            raise ValueError(f"'{path}' is one of {nfiles} files of a snapshot (/Header NumFilesPerSnapshot); "
                             f"combine them into one file first (sphsim reads single-file snapshots)")
        z = float(np.asarray(hd.get("Redshift", 0.0)).ravel()[0])
        comoving = False
        if "Parameters" in f:
            comoving = bool(int(np.asarray(f["Parameters"].attrs.get("ComovingIntegrationOn", 0)).ravel()[0]))
        if z != 0.0 or comoving:
            raise ValueError(f"'{path}' is a cosmological (comoving) snapshot (Redshift = {z:g}"
                             f"{', ComovingIntegrationOn = 1' if comoving else ''}); sphsim runs in physical "
                             f"coordinates: convert positions, velocities and masses to physical units "
                             f"(no scale factor, no little h) and set the header Redshift to 0")
        npart = np.asarray(hd.get("NumPart_ThisFile", []), dtype=np.int64).ravel()
        rows = [_rows(f, f"PartType{k}") for k in range(max(6, npart.size))]
        for k, key in ((0, "NumPart_ThisFile"), (5, "NumPart_ThisFile")):
            if npart.size > k and npart[k] != rows[k] and (rows[k] or npart[k]):
                raise ValueError(f"'{path}': /Header {key}[{k}] = {int(npart[k])} but /PartType{k} holds "
                                 f"{rows[k]} particles; fix the header or the datasets")
        tot = np.asarray(hd.get("NumPart_Total", []), dtype=np.int64).ravel()
        if tot.size:
            hw = np.asarray(hd.get("NumPart_Total_HighWord", np.zeros(tot.size)), dtype=np.int64).ravel()
            if hw.size == tot.size:
                tot = tot + (hw << 32)
            if tot.size and tot[0] != rows[0]:
                raise ValueError(f"'{path}': /Header NumPart_Total[0] = {int(tot[0])} but the file holds {rows[0]} gas "
                                 f"particles: is it one part of a multi-file snapshot? Combine the parts first")
        others = []
        mtab = np.asarray(hd.get("MassTable", np.zeros(6)), dtype=np.float64).ravel()
        for k, nk in enumerate(rows):
            if k in (0, 5) or nk == 0:
                continue
            g = f[f"PartType{k}"]
            if "Masses" in g:
                mk = float(np.sum(np.asarray(g["Masses"][...], dtype=np.float64)))
            else:
                mk = float(mtab[k]) * nk if mtab.size > k else float("nan")
            others.append(f"PartType{k}: {nk} particles, mass {mk:.6g} (file units)")
        if others:
            if not p.ignore_other_types:
                raise ValueError(f"'{path}' holds particles sphsim does not evolve ({'; '.join(others)}); sphsim "
                                 f"evolves gas (PartType0) and sinks (PartType5). Remove them from the file, or "
                                 f"set initial_conditions.ignore_other_types: true to drop them")
            notes.append(f"initial conditions: dropped {'; '.join(others)} (ignore_other_types)")
        g0 = f["PartType0"] if "PartType0" in f else None
        if g0 is not None and "Coordinates" in g0:
            ncol = g0["Coordinates"].shape[1] if len(g0["Coordinates"].shape) == 2 else 0
            if ncol == 2 and ctx.ndim == 3:
                raise ValueError(f"'{path}' holds 2D positions (Coordinates of 2 columns) but dimensions: 3; "
                                 f"set dimensions: 2, or give the file three coordinates")
            facts["has_u"] = "InternalEnergy" in g0
            for grp in ("PartType0", "PartType5"):
                if grp in f and "ParticleIDs" in f[grp]:
                    ids = np.asarray(f[grp]["ParticleIDs"][...])
                    if np.issubdtype(ids.dtype, np.signedinteger) and ids.size and ids.min() < 0:
                        facts["bad_ids"] = f"/{grp}/ParticleIDs has negative values (min {int(ids.min())})"
        pb = np.asarray(hd.get("PeriodicBox", np.zeros(3)), dtype=np.float64).ravel()
        bs = np.asarray(hd.get("BoxSize", 0.0), dtype=np.float64).ravel()   # SWIFT: three lengths
        facts["periodic_box"] = pb if pb.size == 3 and np.any(pb > 0) else None
        facts["box_size"] = (bs[:3] if bs.size >= 3 else np.full(3, bs[0] if bs.size else 0.0))
        if "Dimension" in hd:
            dim = int(np.asarray(hd["Dimension"]).ravel()[0])
            if dim == 2 and ctx.ndim == 3:
                raise ValueError(f"'{path}' is a 2D snapshot (/Header Dimension = 2: surface densities, z = 0) but "
                                 f"the run has dimensions: 3; set dimensions: 2 (a 2D config) to continue it")
    return facts


def _convert(snap, units, path: str, notes: list) -> float:
    """Convert the snapshot's state into ``units`` in place; returns the length factor."""
    fu = snap.units
    if not snap.units_declared:
        notes.append(f"initial conditions: '{path}' gives no units (/Units); its values are taken in the run's "
                     f"units ({units.length}/{units.mass}/{units.time})")
        return 1.0
    if fu.is_code and units.is_code:
        return 1.0

    def spell(u):
        if u.is_code:
            return "code units (G = 1)"
        return f"length {u.U_L:.6g} cm, mass {u.U_M:.6g} g, time {u.U_t:.6g} s"
    if fu.is_code or units.is_code:
        if fu.is_code:
            hint = "units: code"
        else:
            near = {t: min(tab, key=lambda k: abs(np.log(tab[k] / v)))
                    for t, tab, v in (("length", LENGTH, fu.U_L), ("mass", MASS, fu.U_M), ("time", TIME, fu.U_t))}
            hint = (f"a physical unit system, e.g. units: {{length: {near['length']}, mass: {near['mass']}, "
                    f"time: {near['time']}}} (the file's values are then converted)")
        raise ValueError(f"'{path}' is in {spell(fu)} (its /Units) but the run is in {spell(units)}; code units "
                         f"cannot be converted to physical ones or back: set {hint}")
    fl, fm, ft = fu.U_L / units.U_L, fu.U_M / units.U_M, fu.U_t / units.U_t
    if fl == 1.0 and fm == 1.0 and ft == 1.0:
        return 1.0
    fv = fl / ft
    g, s = snap.gas, snap.sinks
    g.pos *= fl
    g.vel *= fv
    g.mass *= fm
    g.u *= fv * fv
    g.h *= fl
    g.rho *= fm / fl ** 3
    g.P *= fm / (fl * ft * ft)
    g.acc *= fl / (ft * ft)
    g.pot *= fv * fv
    if s.n:
        s.pos *= fl
        s.vel *= fv
        s.mass *= fm
        s.racc *= fl
        s.spin *= fm * fl * fv
    snap.time *= ft
    notes.append(f"initial conditions: converted from the file's units ({spell(fu)}) to the run's "
                 f"(length x {fl:.6g}, mass x {fm:.6g}, time x {ft:.6g})")
    return fl


@register("file", "start from an HDF5 snapshot (an earlier run's, or a GADGET/SWIFT-style file): "
                  "gas and sinks, converted to the run's units", Params, category="input")
def generate(p: Params, ctx: ScenarioContext) -> InitialConditions:
    from sphsim.io.snapshot import read_snapshot  # I/O at the edge: scenario loading
    if not p.path:
        raise ValueError("initial_conditions.path is empty: give the HDF5 file to start from")
    notes: list = []
    facts = _check_file(p.path, p, ctx, notes)
    snap = read_snapshot(p.path)
    fl = _convert(snap, ctx.units, p.path, notes)
    gas = snap.gas
    if ctx.ndim == 2 and np.any(gas.pos[:, 2] != 0):
        raise ValueError(f"initial_conditions.path '{p.path}' holds 3D positions but dimensions: 2")
    if p.n_particles is not None and p.n_particles != gas.n:
        raise ValueError(f"initial_conditions.n_particles = {p.n_particles} but '{p.path}' holds {gas.n} gas "
                         f"particles; remove the key (a file run takes the file's particles)")
    phys = ctx.physics or {}
    eos = (phys.get("eos") or {}).get("type")
    if p.internal_energy is not None:
        gas.u[:] = float(p.internal_energy)
        if facts.get("has_u"):
            notes.append(f"initial conditions: InternalEnergy replaced by initial_conditions.internal_energy = "
                         f"{p.internal_energy:g}")
    elif eos == "adiabatic" and facts.get("has_u") is False:
        raise ValueError(f"'{p.path}' has no /PartType0/InternalEnergy, which an adiabatic gas needs "
                         f"(it would start at u = 0, cold); add it to the file, or set "
                         f"initial_conditions.internal_energy")
    sinks = snap.sinks if snap.sinks.n else None
    if sinks is not None:
        racc = float((phys.get("sinks") or {}).get("accretion_radius", 0.0) or 0.0)
        missing = sinks.racc <= 0.0
        if np.any(missing):
            if racc <= 0.0:
                raise ValueError(f"'{p.path}': {int(missing.sum())} sinks have no AccretionRadius; set "
                                 f"physics.sinks.accretion_radius")
            sinks.racc[missing] = racc
            notes.append(f"initial conditions: {int(missing.sum())} sinks without an AccretionRadius take "
                         f"physics.sinks.accretion_radius = {racc:g}")
    ids_all = gas.ids if sinks is None else np.concatenate([gas.ids, sinks.ids])
    bad = facts.get("bad_ids")
    if bad is None and np.unique(ids_all).size != ids_all.size:
        bad = f"ParticleIDs are not unique ({ids_all.size - np.unique(ids_all).size} duplicates over gas and sinks)"
    if bad is not None:
        if not p.renumber_ids:
            raise ValueError(f"'{p.path}': {bad}; fix the file, or set initial_conditions.renumber_ids: true")
        gas.ids[:] = np.arange(1, gas.n + 1, dtype=np.uint64)
        if sinks is not None:
            sinks.ids[:] = np.arange(gas.n + 1, gas.n + 1 + sinks.n, dtype=np.uint64)
        notes.append(f"initial conditions: {bad}; renumbered 1..{ids_all.size} (renumber_ids)")
    box = None
    dom = ctx.domain or {}
    pb = facts.get("periodic_box")
    if dom.get("periodic") and dom.get("box_size") is None:
        if pb is not None:
            box = tuple(float(x) * fl for x in pb)
        elif np.all(facts.get("box_size", np.zeros(3)) > 0.0):
            box = tuple(float(b) * fl for b in facts["box_size"])
        if box is not None:
            notes.append(f"initial conditions: periodic box {' x '.join(f'{b:.6g}' for b in box)} from the file")
    elif pb is not None and not dom.get("periodic"):
        notes.append(f"initial conditions: '{p.path}' comes from a periodic box "
                     f"({' x '.join(f'{b * fl:.6g}' for b in pb)}); this run's domain is open "
                     f"(domain.periodic: false)")
    return InitialConditions(gas=gas, sinks=sinks, box_size=box, time=0.0 if p.reset_time else snap.time,
                             notes=notes)
