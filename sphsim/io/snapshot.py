"""GADGET-style HDF5 snapshots (readable by yt, pynbody and h5py); see INTERFACE.md.

Files are written atomically: to ``NAME.tmp`` in the same folder, flushed and fsynced, then
renamed, so a killed process never leaves a partial snapshot under the final name.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import h5py
import numpy as np

from sphsim.state import ParticleState, SinkState
from sphsim.units import TIME, Units


class SnapshotError(Exception):
    """A file that is missing, unreadable or not an sphsim/GADGET snapshot."""


@dataclass
class Snapshot:
    time: float
    gas: ParticleState
    sinks: SinkState
    units: Units
    ndim: int
    box_size: float
    scenario: str
    kernel: str
    config_yaml: str
    extra: dict  # optional datasets read back (Acceleration, Potential)
    units_declared: bool = False  # the file gives its unit factors (/Units, or GADGET-4 /Parameters)
    periodic_box: Optional[np.ndarray] = None  # (3,) /Header PeriodicBox (0 on an open axis), None if absent


def atomic_h5_write(path: str, writer) -> None:
    """Call ``writer(h5file)``, then put the file at ``path`` atomically: the HDF5 file is
    built in memory (h5py's core driver, no backing store), its image written to
    ``path + '.tmp'`` with plain file I/O and fsynced, then renamed onto ``path``.

    Building in memory keeps HDF5 away from a full disk: when HDF5 itself meets ENOSPC it
    raises a RuntimeError on flush, another on close, and can leave the library in a state
    that crashes the interpreter at exit (h5py 3.16 / HDF5 2.0, a 2026-12-15 audit). Here a
    full disk is an ordinary ``OSError`` from ``os.write``, naming ``path``; the ``.tmp`` is
    removed and ``path`` (an older snapshot or checkpoint of that name) is left as it was."""
    tmp = path + ".tmp"
    f = h5py.File(os.path.basename(path), "w", driver="core", backing_store=False)
    try:
        writer(f)
        f.flush()
        image = f.id.get_file_image()
    except OSError as e:
        if not e.filename:
            raise OSError(e.errno, e.strerror or str(e), path) from e
        raise
    finally:
        f.close()
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(image)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as e:
        # a failed write (disk full, interrupted) leaves ``path`` as it was and frees the space
        try:
            os.remove(tmp)
        except OSError:
            pass
        if isinstance(e, OSError) and not e.filename:
            raise OSError(e.errno, e.strerror or str(e), path) from e
        raise
    try:
        dfd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
        os.fsync(dfd)
        os.close(dfd)
    except OSError:
        pass


def _b(s: str):
    return np.bytes_(s)


def write_snapshot(path: str, time: float, gas: ParticleState, sinks: Optional[SinkState], units: Units,
                   ndim: int, scenario: str, kernel: str, config_yaml: str, box_size: float = 0.0,
                   extra_fields=(), periodic_box=None) -> None:
    """Write one snapshot in the contract's format.

    Beyond INTERFACE.md: ``/Header`` ``PeriodicBox`` (3 lengths, 0 on an open axis; periodic
    axes span [-L/2, L/2)), from ``periodic_box`` or else ``box_size`` on all three axes, and
    ``/Units`` also under the GADGET names (``gadget_unit_attrs``)."""
    nsink = 0 if sinks is None else sinks.n

    def writer(f):
        npart = np.array([gas.n, 0, 0, 0, 0, nsink], dtype=np.uint32)
        hd = f.create_group("Header")
        hd.attrs["Time"] = float(time)
        hd.attrs["NumPart_ThisFile"] = npart
        hd.attrs["NumPart_Total"] = npart
        hd.attrs["NumPart_Total_HighWord"] = np.zeros(6, dtype=np.uint32)
        hd.attrs["MassTable"] = np.zeros(6, dtype=np.float64)
        hd.attrs["BoxSize"] = float(box_size)
        pb = np.full(3, float(box_size)) if periodic_box is None else np.asarray(periodic_box, dtype=np.float64)
        hd.attrs["PeriodicBox"] = np.where(pb > 0.0, pb, 0.0)
        hd.attrs["Redshift"] = 0.0
        hd.attrs["NumFilesPerSnapshot"] = np.int32(1)
        hd.attrs["Dimension"] = np.int32(ndim)
        hd.attrs["Code"] = _b("sphsim")
        hd.attrs["Scenario"] = _b(scenario)
        hd.attrs["Kernel"] = _b(kernel)
        hd.attrs["Flag_Sfr"] = np.int32(0)
        hd.attrs["Flag_Cooling"] = np.int32(0)
        hd.attrs["Flag_Feedback"] = np.int32(0)
        hd.attrs["Flag_DoublePrecision"] = np.int32(1)
        hd.attrs["Omega0"] = 0.0
        hd.attrs["OmegaLambda"] = 0.0
        hd.attrs["HubbleParam"] = 1.0
        un = f.create_group("Units")
        un.attrs["Unit length in cgs (U_L)"] = float(units.U_L)
        un.attrs["Unit mass in cgs (U_M)"] = float(units.U_M)
        un.attrs["Unit time in cgs (U_t)"] = float(units.U_t)
        un.attrs["Unit current in cgs (U_I)"] = 1.0
        un.attrs["Unit temperature in cgs (U_T)"] = 1.0
        # factors of 1 mean code units (G = 1) or cgs: say which
        un.attrs["Unit system"] = _b("code" if units.is_code else f"{units.length}/{units.mass}/{units.time}")
        # the same factors under the GADGET / OWLS names that pynbody's GadgetHDF reader and
        # yt's ``unit_base`` look for (see ``yt_load_kwargs``)
        for k, v in gadget_unit_attrs(units).items():
            un.attrs[k] = v
        pa = f.create_group("Parameters")
        pa.attrs["yaml"] = _b(config_yaml)
        # pynbody's GADGET-HDF reader takes the time from here (else from a cosmology)
        pa.attrs["Time_GYR"] = float(time) * float(units.U_t) / TIME["Gyr"]
        g = f.create_group("PartType0")
        g["Coordinates"] = gas.pos
        g["Velocities"] = gas.vel
        g["Masses"] = gas.mass
        g["ParticleIDs"] = gas.ids.astype(np.uint64)
        g["Density"] = gas.rho
        g["SmoothingLength"] = gas.h
        g["InternalEnergy"] = gas.u
        g["Pressure"] = gas.P
        if "Acceleration" in extra_fields:
            g["Acceleration"] = gas.acc
        if "Potential" in extra_fields:
            g["Potential"] = gas.pot
        if nsink:
            s = f.create_group("PartType5")
            s["Coordinates"] = sinks.pos
            s["Velocities"] = sinks.vel
            s["Masses"] = sinks.mass
            s["ParticleIDs"] = sinks.ids.astype(np.uint64)
            s["AccretionRadius"] = sinks.racc
            s["SpinAngularMomentum"] = sinks.spin
            if "Acceleration" in extra_fields:
                s["Acceleration"] = sinks.acc
            if "Potential" in extra_fields:
                s["Potential"] = sinks.pot

        for grp in ("PartType0", "PartType5"):
            if grp in f:
                for name, dset in f[grp].items():
                    for k, v in dataset_unit_attrs(name, units).items():
                        dset.attrs[k] = v

    atomic_h5_write(path, writer)


# the dimension of every dataset as powers of (U_M, U_L, U_T); ParticleIDs has none
_DIMS = {"Coordinates": (0, 1, 0), "Velocities": (0, 1, -1), "Masses": (1, 0, 0), "Density": (1, -3, 0),
         "SmoothingLength": (0, 1, 0), "InternalEnergy": (0, 2, -2), "Pressure": (1, -1, -2),
         "Acceleration": (0, 1, -2), "Potential": (0, 2, -2), "AccretionRadius": (0, 1, 0),
         "SpinAngularMomentum": (1, 2, -1)}


def dataset_unit_attrs(name: str, units: Units) -> dict:
    """Per-dataset unit attributes in the OWLS / EAGLE convention, which pynbody's
    GADGET-HDF reader reads for any array: ``VarDescription`` (the unit as powers of U_M,
    U_L, U_T: the OWLS / EAGLE symbols, in which U_T is time, as pynbody parses them, not
    SWIFT's temperature), ``CGSConversionFactor`` (U_M^a U_L^b U_T^c) and the cosmological exponents
    ``aexp-scale-exponent`` and ``h-scale-exponent`` (0: physical, no little h)."""
    if name not in _DIMS:
        return {}
    dims = _DIMS[name]
    parts = []
    for sym, p in zip(("U_M", "U_L", "U_T"), dims):
        if p:
            parts.append(sym if p == 1 else f"{sym}^{p}")
    cgs = float(units.U_M) ** dims[0] * float(units.U_L) ** dims[1] * float(units.U_t) ** dims[2]
    return {"VarDescription": _b(f"{name} [ {' '.join(parts)} ] (run units; times CGSConversionFactor: cgs)"),
            "CGSConversionFactor": cgs, "aexp-scale-exponent": 0.0, "h-scale-exponent": 0.0}


def gadget_unit_attrs(units: Units) -> dict:
    """The run's unit factors under the GADGET-2 / OWLS attribute names (cgs):
    ``UnitLength_in_cm``, ``UnitMass_in_g``, ``UnitTime_in_s``, ``UnitVelocity_in_cm_per_s``
    (= U_L / U_t) and ``UnitEnergy_in_cgs`` (= U_M U_L^2 / U_t^2)."""
    UL, UM, Ut = float(units.U_L), float(units.U_M), float(units.U_t)
    return {"UnitLength_in_cm": UL, "UnitMass_in_g": UM, "UnitTime_in_s": Ut,
            "UnitVelocity_in_cm_per_s": UL / Ut, "UnitEnergy_in_cgs": UM * UL * UL / (Ut * Ut)}


# sphsim kernel name -> yt's ``kernel_name`` (yt.load's SPH kernels, support radius = h)
YT_KERNELS = {"cubic_spline": "cubic", "quintic": "quintic", "wendland_c2": "wendland2",
              "wendland_c4": "wendland4"}


def yt_load_kwargs(path: str) -> dict:
    """Keyword arguments for ``yt.load(path, **kw)`` so that yt reads an sphsim snapshot in
    its own units and with its own kernel.

    yt's GADGET HDF5 frontend takes units only from the caller (``unit_base``; without it it
    assumes kpc and 1e10 Msun) and assumes the cubic spline.  Returns ``unit_base`` (the
    factors of ``/Units``), ``kernel_name`` (from ``/Header`` ``Kernel``) and, for a periodic
    run, ``bounding_box``: yt takes a nonzero ``BoxSize`` as the cube [0, BoxSize]^3, while
    sphsim's periodic axes span [-L/2, L/2) (``/Header`` ``PeriodicBox``); an open axis gets
    the particles' extent (padded; +-1 where it is flat, as z in 2D)::

        import yt
        from sphsim.io.snapshot import yt_load_kwargs
        ds = yt.load(fn, **yt_load_kwargs(fn))
    """
    snap = read_snapshot(path, validate=False)
    kw = {"unit_base": {k: v for k, v in gadget_unit_attrs(snap.units).items()
                        if k != "UnitTime_in_s"},
          "kernel_name": YT_KERNELS.get(snap.kernel, "cubic")}
    if snap.box_size > 0.0:
        with h5py.File(path, "r") as f:
            pb = np.asarray(f["Header"].attrs.get("PeriodicBox", np.full(3, snap.box_size)), dtype=np.float64)
        pos = snap.gas.pos if not snap.sinks.n else np.vstack([snap.gas.pos, snap.sinks.pos])
        bbox = []
        for d in range(3):
            if pb[d] > 0.0:
                bbox.append([-0.5 * pb[d], 0.5 * pb[d]])
            else:
                lo, hi = float(pos[:, d].min()), float(pos[:, d].max())
                pad = 0.01 * (hi - lo) if hi > lo else 1.0
                bbox.append([lo - pad, hi + pad])
        kw["bounding_box"] = bbox
    return kw


def _num(v) -> float:
    """An attribute as a float: a scalar, or the first entry of an array (SWIFT writes every
    attribute as a 1-element array, and BoxSize as three lengths)."""
    a = np.asarray(v, dtype=np.float64).ravel()
    return float(a[0]) if a.size else 0.0


def _attr_str(v) -> str:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return _attr_str(v.item())
    return str(v)


def read_snapshot(path: str, validate: bool = True) -> Snapshot:
    """Read a snapshot written by sphsim (or any GADGET-style HDF5 file with PartType0).

    Raises :class:`SnapshotError` with a message naming the file and the problem when the
    file is missing, truncated, lacks required datasets, or holds non-finite/invalid values.
    """
    if not os.path.exists(path):
        raise SnapshotError(f"snapshot file '{path}' does not exist: check the path")
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise SnapshotError(f"'{path}' is not a readable HDF5 file (truncated or another format): {e}")
    try:
        with f:
            if "PartType0" not in f or "Header" not in f:
                raise SnapshotError(f"'{path}' is not a GADGET-style snapshot: it has no /Header or /PartType0 group")
            hd = f["Header"].attrs
            g = f["PartType0"]
            mtab = np.asarray(hd.get("MassTable", np.zeros(6)), dtype=np.float64).ravel()
            if "Coordinates" not in g:
                raise SnapshotError(f"'{path}': /PartType0/Coordinates is missing")
            if "Masses" not in g and not (mtab.size > 0 and mtab[0] > 0):
                raise SnapshotError(f"'{path}': /PartType0/Masses is missing (and /Header MassTable[0] is 0): "
                                    f"give every particle's mass, or one mass for all in MassTable[0]")
            pos = np.asarray(g["Coordinates"][...], dtype=np.float64)
            n = pos.shape[0]
            if pos.ndim != 2 or pos.shape[1] not in (2, 3):
                raise SnapshotError(f"'{path}': /PartType0/Coordinates must have shape (N, 3), got {pos.shape}")

            def ds(grp, name, shape, default=0.0):
                if name in grp:
                    a = np.asarray(grp[name][...], dtype=np.float64)
                    if a.shape[0] != shape[0]:
                        raise SnapshotError(f"'{path}': {grp.name}/{name} has {a.shape[0]} rows, expected {shape[0]}")
                    return a.reshape(shape) if a.size == np.prod(shape) else a
                return np.full(shape, default)

            vel = ds(g, "Velocities", (n, 3)) if "Velocities" in g else np.zeros((n, 3))
            if vel.shape[1] == 2:
                vel = np.hstack([vel, np.zeros((n, 1))])
            if pos.shape[1] == 2:
                pos = np.hstack([pos, np.zeros((n, 1))])
            mass = ds(g, "Masses", (n,)) if "Masses" in g else np.full(n, float(mtab[0]))
            ids = np.asarray(g["ParticleIDs"][...], dtype=np.uint64) if "ParticleIDs" in g else np.arange(n, dtype=np.uint64)
            gas = ParticleState.from_arrays(pos, vel, mass, u=ds(g, "InternalEnergy", (n,)),
                                            h=ds(g, "SmoothingLength", (n,)), ids=ids)
            gas.rho[:] = ds(g, "Density", (n,))
            gas.P[:] = ds(g, "Pressure", (n,))
            extra = {}
            if "Acceleration" in g:
                extra["Acceleration"] = np.asarray(g["Acceleration"][...])
                gas.acc[:] = extra["Acceleration"]
            if "Potential" in g:
                extra["Potential"] = np.asarray(g["Potential"][...])
                gas.pot[:] = extra["Potential"]
            sinks = SinkState.empty(0)
            if "PartType5" in f:
                s = f["PartType5"]
                m5 = float(mtab[5]) if mtab.size > 5 else 0.0
                for k in ("Coordinates", "Velocities") + (() if m5 > 0 else ("Masses",)):
                    if k not in s:
                        raise SnapshotError(f"'{path}': /PartType5/{k} is missing (sink particles need "
                                            f"Coordinates, Velocities and Masses, or MassTable[5])")
                ns = s["Coordinates"].shape[0]
                sinks = SinkState.empty(ns)
                sinks.pos[:] = ds(s, "Coordinates", (ns, 3))
                sinks.vel[:] = ds(s, "Velocities", (ns, 3))
                sinks.mass[:] = ds(s, "Masses", (ns,)) if "Masses" in s else m5
                if "ParticleIDs" in s:
                    sinks.ids[:] = np.asarray(s["ParticleIDs"][...]).astype(np.uint64)
                else:
                    sinks.ids[:] = np.arange(n, n + ns, dtype=np.uint64)
                if "AccretionRadius" in s:
                    sinks.racc[:] = s["AccretionRadius"][...]
                if "SpinAngularMomentum" in s:
                    sinks.spin[:] = s["SpinAngularMomentum"][...]
            units = Units()
            ua = None
            if "Units" in f:
                ua = f["Units"].attrs
            elif "Parameters" in f and "UnitLength_in_cm" in f["Parameters"].attrs:
                ua = f["Parameters"].attrs  # GADGET-4 keeps its unit factors with the parameters
            if ua is not None:
                # SWIFT names (sphsim's own), else the GADGET / OWLS names of other codes
                UL = _num(ua.get("Unit length in cgs (U_L)", ua.get("UnitLength_in_cm", 1.0)))
                UM = _num(ua.get("Unit mass in cgs (U_M)", ua.get("UnitMass_in_g", 1.0)))
                if "Unit time in cgs (U_t)" in ua:
                    Ut = _num(ua["Unit time in cgs (U_t)"])
                elif "UnitTime_in_s" in ua:
                    Ut = _num(ua["UnitTime_in_s"])
                elif "UnitVelocity_in_cm_per_s" in ua:
                    Ut = UL / _num(ua["UnitVelocity_in_cm_per_s"])
                else:
                    Ut = 1.0
                # factors of 1 are code units (G = 1) in sphsim's files, which say so since
                # 2026-12-15 ("Unit system"; older ones are sphsim's by their Code), and cgs in
                # any other code's file
                system = _attr_str(ua["Unit system"]) if "Unit system" in ua else None
                ours = _attr_str(hd.get("Code", b"")) == "sphsim"
                code = system == "code" if system is not None else ours
                units = _units_from_factors(UL, UM, Ut, code=code)
            cfg = _attr_str(f["Parameters"].attrs["yaml"]) if "Parameters" in f and "yaml" in f["Parameters"].attrs else ""
            snap = Snapshot(time=_num(hd.get("Time", 0.0)), gas=gas, sinks=sinks, units=units,
                            ndim=int(_num(hd.get("Dimension", 3))), box_size=_num(hd.get("BoxSize", 0.0)),
                            scenario=_attr_str(hd.get("Scenario", b"unknown")),
                            kernel=_attr_str(hd.get("Kernel", b"cubic_spline")), config_yaml=cfg, extra=extra,
                            units_declared=ua is not None,
                            periodic_box=(np.asarray(hd["PeriodicBox"], dtype=np.float64).ravel()[:3]
                                          if "PeriodicBox" in hd else None))
    except SnapshotError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise SnapshotError(f"'{path}' could not be read as a snapshot ({type(e).__name__}: {e})")
    if validate:
        validate_particles(snap.gas, path)
    return snap


def validate_particles(gas: ParticleState, path: str = "input") -> None:
    if gas.n < 1:
        raise SnapshotError(f"'{path}' holds no gas particles")
    for name in ("pos", "vel", "mass", "u", "h"):
        a = getattr(gas, name)
        if not np.all(np.isfinite(a)):
            bad = int(np.argmax((~np.isfinite(a.reshape(a.shape[0], -1))).any(axis=1)))
            raise SnapshotError(f"'{path}': non-finite {name} for particle index {bad} (id {int(gas.ids[bad])}): "
                                f"every value must be a finite number; fix or remove that particle in the file")
    if np.any(gas.mass <= 0):
        bad = int(np.argmax(gas.mass <= 0))
        raise SnapshotError(f"'{path}': particle index {bad} has non-positive mass {gas.mass[bad]}: masses "
                            f"must be > 0; fix or remove that particle in the file")
    if np.any(gas.u < 0):
        bad = int(np.argmax(gas.u < 0))
        raise SnapshotError(f"'{path}': particle index {bad} has negative internal energy {gas.u[bad]}: "
                            f"InternalEnergy must be >= 0; fix or remove that particle in the file")


def _units_from_factors(UL, UM, Ut, code: bool = True) -> Units:
    from sphsim.units import LENGTH, MASS
    if UL == 1.0 and UM == 1.0 and Ut == 1.0 and code:
        return Units()

    def name(table, v):
        for k, x in table.items():
            if abs(x / v - 1) < 1e-9:
                return k
        return f"{v:g} cgs"
    return Units(length=name(LENGTH, UL), mass=name(MASS, UM), time=name(TIME, Ut), U_L=UL, U_M=UM, U_t=Ut)
