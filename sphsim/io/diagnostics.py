"""Per-step diagnostics: conserved quantities of gas + sinks, one CSV row per step.

Columns (INTERFACE.md order, more may follow):
step,time,dt,n_gas,n_sink,mass,e_kin,e_therm,e_pot,e_tot,px,py,pz,lx,ly,lz,wall_s, then
energy_error (|E - E0| / |E0|, E0 at step 0), n_active (particle updates in the step),
rho_max, h_min, n_substeps and max_rung (individual time steps: substeps in the block, deepest rung),
m_sink (the mass in sinks), then the energy budget: e_sinks (the energy taken out by sink
creation, accretion and mergers since step 0, ``Simulation._sink_event_energy``), e_radiated
(the viscous heat that a barotropic or isothermal gas radiates away since step 0,
``ForceCalculator.heating``; 0 for adiabatic gas, which keeps it in u) and
energy_budget_error = |e_tot + e_sinks + e_radiated - E0| / |E0|, the integration error alone.
A resumed run keeps the columns its file started with.
"""
from __future__ import annotations

import os

import numpy as np
from numba import njit

COLUMNS = ["step", "time", "dt", "n_gas", "n_sink", "mass", "e_kin", "e_therm", "e_pot", "e_tot",
           "px", "py", "pz", "lx", "ly", "lz", "wall_s", "energy_error", "n_active", "rho_max", "h_min",
           "n_substeps", "max_rung", "m_sink", "e_sinks", "e_radiated", "energy_budget_error"]


@njit(cache=True)
def _totals(m, pos, vel, eth):
    """sum m, sum m v^2 / 2, sum m v, sum m x cross v, sum m u over the particles, each in
    8 partial sums (particle k into sum k % 8) combined pairwise: a fixed order, with the
    error of a pairwise sum rather than of one long chain.  One pass, no temporaries:
    ~0.3 ms at N = 1e5 against ~11 ms for the numpy expressions (np.cross and five
    (N, 3) temporaries), which were 2% of an Evrard step."""
    acc = np.zeros((9, 8))
    for k in range(m.shape[0]):
        lane = k & 7
        mk = m[k]
        x = pos[k, 0]
        y = pos[k, 1]
        z = pos[k, 2]
        vx = vel[k, 0]
        vy = vel[k, 1]
        vz = vel[k, 2]
        acc[0, lane] += mk
        acc[1, lane] += mk * (vx * vx + vy * vy + vz * vz)
        acc[2, lane] += mk * vx
        acc[3, lane] += mk * vy
        acc[4, lane] += mk * vz
        acc[5, lane] += mk * (y * vz - z * vy)
        acc[6, lane] += mk * (z * vx - x * vz)
        acc[7, lane] += mk * (x * vy - y * vx)
        acc[8, lane] += mk * eth[k]
    out = np.empty(9)
    for q in range(9):
        a = acc[q]
        out[q] = ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]))
    return out


def _gas_totals(m, pos, vel, eth):
    return _totals(np.ascontiguousarray(m, dtype=np.float64), np.ascontiguousarray(pos, dtype=np.float64),
                   np.ascontiguousarray(vel, dtype=np.float64),
                   np.ascontiguousarray(np.broadcast_to(np.asarray(eth, dtype=np.float64), np.shape(m))))


def conserved(gas, sinks, e_therm_specific, e_pot):
    """Totals over gas and sinks: mass, kinetic energy, momentum, angular momentum (incl. sink spin)."""
    t = _gas_totals(gas.mass, gas.pos, gas.vel, e_therm_specific)
    mass = float(t[0])
    ekin = 0.5 * float(t[1])
    p = t[2:5].copy()
    L = t[5:8].copy()
    if sinks is not None and sinks.n:
        ms = sinks.mass
        mass += float(np.sum(ms))
        ekin += 0.5 * float(np.sum(ms * np.sum(sinks.vel ** 2, axis=1)))
        p = p + np.sum(ms[:, None] * sinks.vel, axis=0)
        L = L + np.sum(ms[:, None] * np.cross(sinks.pos, sinks.vel), axis=0) + np.sum(sinks.spin, axis=0)
    etherm = float(t[8])
    return dict(mass=mass, e_kin=ekin, e_therm=etherm, e_pot=float(e_pot), e_tot=ekin + etherm + float(e_pot),
                px=p[0], py=p[1], pz=p[2], lx=L[0], ly=L[1], lz=L[2])


def _named(e: OSError, path: str) -> OSError:
    """The error with the file's name (Python's write errors carry none)."""
    return e if e.filename else OSError(e.errno, e.strerror or str(e), path)


class DiagnosticsWriter:
    """Appends rows to DIR/diagnostics.csv; on resume truncates rows past the checkpoint step."""

    def __init__(self, path: str, resume_step: int | None = None):
        self.path = path
        self.columns = list(COLUMNS)
        if resume_step is None or not os.path.exists(path):
            with open(path, "w") as f:
                f.write(",".join(COLUMNS) + "\n")
        else:
            with open(path) as f:
                lines = f.readlines()
            keep = [lines[0]]
            # a run started by an older sphsim goes on with its own columns (a row with more
            # fields than the header would be dropped by every CSV reader)
            self.columns = [c for c in lines[0].strip().split(",") if c]
            for ln in lines[1:]:
                if not ln.endswith("\n"):
                    break  # a torn last line from a killed process
                try:
                    s = int(ln.split(",", 1)[0])
                except ValueError:
                    break
                if s > resume_step:
                    break
                keep.append(ln)
            tmp = path + ".tmp"
            with open(tmp, "w") as f:
                f.writelines(keep)
            os.replace(tmp, path)
        self._f = open(path, "a")

    def write(self, row: dict) -> None:
        vals = []
        for c in self.columns:
            v = row.get(c, "")
            if isinstance(v, (int, np.integer)):
                vals.append(str(int(v)))
            elif isinstance(v, (float, np.floating)):
                vals.append(repr(float(v)))
            else:
                vals.append(str(v))
        try:
            self._f.write(",".join(vals) + "\n")
        except OSError as e:
            raise _named(e, self.path) from e

    def flush(self) -> None:
        try:
            self._f.flush()
            os.fsync(self._f.fileno())
        except OSError as e:
            raise _named(e, self.path) from e

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


def read_diagnostics(path: str) -> dict:
    """Read diagnostics.csv into a dict of numpy arrays, one per column."""
    import csv
    with open(path) as f:
        rows = list(csv.reader(f))
    head = rows[0]
    data = np.array([[float(x) if x != "" else np.nan for x in r] for r in rows[1:] if len(r) == len(head)])
    if data.size == 0:
        return {h: np.array([]) for h in head}
    return {h: data[:, i] for i, h in enumerate(head)}
