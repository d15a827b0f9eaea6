"""``sphsim plot DIR``: PNG plots of a run's diagnostics.csv (and of a sweep's summary.csv).

Run directory (DIR/diagnostics.csv, columns per INTERFACE.md), written to DIR/plots/:

* ``energy.png``   e_kin, e_therm, e_pot, e_tot vs time, and the relative energy error
  ``|E(t) - E(0)| / |E(0)|`` (log scale); for runs with sinks or a barotropic / isothermal
  gas also the closed budget E = e_tot + e_sinks + e_radiated (dashed), whose error is the
  integration error alone;
* ``momentum.png`` linear momentum error ``|p(t) - p(0)| / (M v_scale)`` with
  ``v_scale = sqrt(2 max(e_kin) / M)`` (or 1 when nothing moves), and angular momentum error
  ``|L(t) - L(0)| / |L(0)|`` (absolute when L(0) = 0);
* ``timestep.png`` dt vs time; with individual time steps (diagnostics columns
  ``n_substeps``, ``max_rung``, ``n_active``) the block length and the deepest rung's step
  dt / 2^max_rung, and below it the particle updates per block against n_gas x substeps
  (what updating every particle at every substep would cost);
* ``sinks.png`` n_sink and the mass in sinks (m_sink) vs time.

Axes carry the run's units, read from DIR/config.yaml (``units``; "code units" for G = 1).

Sweep directory (DIR/summary.csv): ``sweep_<metric>.png`` for energy_error, wall_s and
n_sink vs the first grid key, one line per value of the second key if any.
"""
from __future__ import annotations

import csv
import math
import os

import numpy as np

DIAG_COLUMNS = ("step", "time", "dt", "n_gas", "n_sink", "mass", "e_kin", "e_therm", "e_pot", "e_tot",
                "px", "py", "pz", "lx", "ly", "lz", "wall_s")
SUMMARY_TAIL = ("status", "wall_s", "time", "steps", "energy_error", "n_sink")


def read_diagnostics(path: str) -> dict:
    """Columns of diagnostics.csv as float arrays; ValueError naming the file if malformed."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise ValueError(f"cannot read '{path}': {e}")
    if not rows:
        raise ValueError(f"'{path}' is empty: it should start with the header {','.join(DIAG_COLUMNS)}")
    head = [h.strip() for h in rows[0]]
    missing = [c for c in ("time", "dt", "e_kin", "e_therm", "e_pot", "e_tot") if c not in head]
    if missing:
        raise ValueError(f"'{path}' lacks the column(s) {', '.join(missing)}: it should have the header "
                         f"{','.join(DIAG_COLUMNS)}")
    body = [r for r in rows[1:] if r and len(r) >= len(head)]
    if not body:
        raise ValueError(f"'{path}' has a header but no complete data rows: let the run write at least one step")
    out = {}
    for j, name in enumerate(head):
        try:
            out[name] = np.array([float(r[j]) for r in body])
        except ValueError:
            out[name] = np.array([r[j] for r in body])
    return out


def _fig(n=1, h=3.2):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axs = plt.subplots(n, 1, figsize=(7, h * n), sharex=True, squeeze=False)
    return plt, fig, axs[:, 0]


def _save(plt, fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _pos(a):
    """Values for a log axis: zeros shown at the smallest positive value / 10."""
    a = np.abs(np.asarray(a, dtype=np.float64))
    p = a[a > 0]
    floor = p.min() / 10 if p.size else 1e-16
    return np.maximum(a, floor)


def conservation_errors(d: dict) -> dict:
    """Relative energy, linear and angular momentum errors vs time (see module docstring)."""
    E = d["e_tot"]
    E0 = E[0]
    dE = np.abs(E - E0) / (abs(E0) if E0 != 0 else max(np.max(np.abs(E)), 1e-300))
    res = {"energy": dE}
    if "e_sinks" in d and "e_radiated" in d and (np.any(d["e_sinks"]) or np.any(d["e_radiated"])):
        # the energy budget: sinks' events and radiated heat added back (diagnostics.py)
        Eb = E + d["e_sinks"] + d["e_radiated"]
        res["budget"] = np.abs(Eb - E0) / (abs(E0) if E0 != 0 else max(np.max(np.abs(E)), 1e-300))
    if all(k in d for k in ("px", "py", "pz")):
        p = np.stack([d["px"], d["py"], d["pz"]], axis=1)
        M = d["mass"] if "mass" in d else np.ones_like(E)
        ek = float(np.max(d["e_kin"])) if "e_kin" in d else 0.0
        vs = math.sqrt(2 * ek / M[0]) if ek > 0 and M[0] > 0 else 1.0
        res["momentum"] = np.linalg.norm(p - p[0], axis=1) / (M[0] * vs if M[0] > 0 else 1.0)
    if all(k in d for k in ("lx", "ly", "lz")):
        L = np.stack([d["lx"], d["ly"], d["lz"]], axis=1)
        L0 = np.linalg.norm(L[0])
        res["angular_momentum"] = np.linalg.norm(L - L[0], axis=1) / (L0 if L0 > 0 else 1.0)
        res["angular_momentum_relative"] = L0 > 0
    return res


def run_units(run_dir: str):
    """The run's :class:`sphsim.units.Units` from DIR/config.yaml (code units if absent or
    unreadable: the plots then say "code units")."""
    import yaml

    from sphsim.units import Units, make_units
    try:
        with open(os.path.join(run_dir, "config.yaml")) as f:
            return make_units((yaml.safe_load(f) or {}).get("units", "code"))
    except (OSError, yaml.YAMLError, ValueError, KeyError, TypeError, AttributeError):
        return Units()   # labels are not worth failing the plots for


def _ulab(name: str, units, quantity: str) -> str:
    lab = units.label(quantity) if units is not None else ""
    return f"{name} [{lab}]" if lab else name


def plot_diagnostics(csv_path: str, out_dir: str, units=None) -> list[str]:
    """The run-directory plots (module docstring); ``units``: a Units for the axis labels."""
    from sphsim.units import Units
    units = Units() if units is None else units
    d = read_diagnostics(csv_path)
    os.makedirs(out_dir, exist_ok=True)
    t = d["time"]
    tlab = _ulab("time", units, "time")
    err = conservation_errors(d)
    pngs = []
    plt, fig, (a0, a1) = _fig(2)
    for k, style in (("e_kin", "-"), ("e_therm", "-"), ("e_pot", "-"), ("e_tot", "k-")):
        a0.plot(t, d[k], style, label=k)
    budget = "budget" in err
    if budget:   # what sinks took out and the gas radiated, added back
        a0.plot(t, d["e_tot"] + d["e_sinks"] + d["e_radiated"], "k--", lw=1.0,
                label="e_tot + e_sinks\n+ e_radiated")
    a0.set_ylabel(_ulab("energy", units, "energy"))
    # beside the curves, not over them
    a0.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
    a1.semilogy(t, _pos(err["energy"]), label="E = e_tot")
    if budget:
        a1.semilogy(t, _pos(err["budget"]), "k--", lw=1.0, label="E = e_tot + e_sinks + e_radiated")
        a1.legend(loc="lower right", fontsize=7, framealpha=0.8)
    a1.set_ylabel("|E - E0| / |E0|")
    a1.set_xlabel(tlab)
    pngs.append(_save(plt, fig, os.path.join(out_dir, "energy.png")))
    if "momentum" in err or "angular_momentum" in err:
        plt, fig, (a0, a1) = _fig(2)
        if "momentum" in err:
            a0.semilogy(t, _pos(err["momentum"]))
        a0.set_ylabel("|p - p0| / (M v)")
        if "angular_momentum" in err:
            a1.semilogy(t, _pos(err["angular_momentum"]))
        a1.set_ylabel("|L - L0| / |L0|" if err.get("angular_momentum_relative", True)
                      else _ulab("|L - L0|", units, "angular_momentum"))
        a1.set_xlabel(tlab)
        pngs.append(_save(plt, fig, os.path.join(out_dir, "momentum.png")))
    pngs.append(_plot_timesteps(d, t, tlab, units, out_dir))
    if "n_sink" in d and (np.any(d["n_sink"] > 0) or ("m_sink" in d and np.any(d["m_sink"] > 0))):
        from matplotlib.ticker import MaxNLocator
        has_m = "m_sink" in d
        plt, fig, axs = _fig(2 if has_m else 1)
        axs[0].step(t, d["n_sink"], where="post")
        axs[0].set_ylabel("number of sinks")
        axs[0].yaxis.set_major_locator(MaxNLocator(integer=True))
        axs[0].set_ylim(bottom=0)
        if has_m:
            axs[1].step(t, d["m_sink"], where="post", label="in sinks")
            if "mass" in d:
                axs[1].plot(t, d["mass"], "k--", lw=0.8, label="total (gas + sinks)")
            axs[1].set_ylabel(_ulab("mass", units, "mass"))
            axs[1].set_ylim(bottom=0)
            axs[1].legend(loc="center left", fontsize=8, framealpha=0.8)   # clear of the total at the top
        axs[-1].set_xlabel(tlab)
        pngs.append(_save(plt, fig, os.path.join(out_dir, "sinks.png")))
    return pngs


def _plot_timesteps(d, t, tlab, units, out_dir):
    dt = d["dt"]
    blocks = ("max_rung" in d and "n_substeps" in d and "n_active" in d
              and np.any(np.asarray(d["n_substeps"]) > 1))
    if not blocks:   # global steps: one step for all particles
        plt, fig, (a0,) = _fig(1)
        k = dt > 0   # (row 0, the initial state, has dt = 0)
        (a0.semilogy if np.any(k) else a0.plot)(t[k] if np.any(k) else t, dt[k] if np.any(k) else dt)
        a0.set_ylabel(_ulab("dt", units, "time"))
        a0.set_xlabel(tlab)
        return _save(plt, fig, os.path.join(out_dir, "timestep.png"))
    # individual (block) steps: rows after the first are blocks ending at t
    k = dt > 0
    rung = np.asarray(d["max_rung"], dtype=np.float64)
    plt, fig, (a0, a1) = _fig(2)
    a0.semilogy(t[k], dt[k], drawstyle="steps-pre", label="block length dt")
    a0.semilogy(t[k], dt[k] / 2.0 ** rung[k], drawstyle="steps-pre", label="deepest rung: dt / 2^max_rung")
    a0.set_ylabel(_ulab("step", units, "time"))
    a0.legend(loc="best", fontsize=8)
    upd = np.asarray(d["n_active"], dtype=np.float64)
    full = np.asarray(d["n_gas"], dtype=np.float64) * np.asarray(d["n_substeps"], dtype=np.float64)
    a1.semilogy(t[k], full[k], drawstyle="steps-pre", label="n_gas x substeps (every particle, every substep)")
    a1.semilogy(t[k], upd[k], drawstyle="steps-pre", label="particle updates")
    a1.set_ylabel("per block")
    a1.set_xlabel(tlab)
    a1.legend(loc="best", fontsize=8)
    tot, alln = float(upd[k].sum()), float(full[k].sum())
    if tot > 0:
        a1.set_title(f"{tot:,.0f} updates in all: {alln / tot:.1f}x fewer than every particle at every substep",
                     fontsize=9)
    return _save(plt, fig, os.path.join(out_dir, "timestep.png"))


def _num(s):
    try:
        return float(s)
    except (TypeError, ValueError):
        return None


def plot_summary(csv_path: str, out_dir: str) -> list[str]:
    try:
        with open(csv_path, newline="") as f:
            rows = list(csv.DictReader(f))
            fields = list(rows[0].keys()) if rows else []
    except OSError as e:
        raise ValueError(f"cannot read '{csv_path}': {e}")
    if not rows or "status" not in fields:
        raise ValueError(f"'{csv_path}' is not a sweep summary: it needs the grid keys, then "
                         f"{','.join(SUMMARY_TAIL)}")
    keys = fields[: fields.index("status")]
    if not keys:
        raise ValueError(f"'{csv_path}' has no grid-key columns before 'status'")
    os.makedirs(out_dir, exist_ok=True)
    # the x axis: the first grid key with numbers; the others label the lines (all of them,
    # so that points differing only in a third key do not share a line)
    numeric = [k for k in keys if any(_num(r[k]) is not None for r in rows)]
    if not numeric:
        raise ValueError(f"'{csv_path}': no grid key has numeric values ({', '.join(keys)}), so there is no "
                         f"axis to plot against; the table itself is summary.csv")
    x_key = numeric[0]
    g_keys = [k for k in keys if k != x_key]
    g_key = ",".join(g_keys) if g_keys else None
    pngs = []
    for metric in ("energy_error", "wall_s", "n_sink", "rho_max_ratio", "r_half_ratio"):
        if metric not in fields:
            continue
        groups = {}
        for r in rows:
            x, y = _num(r[x_key]), _num(r[metric])
            if x is None or y is None:
                continue
            groups.setdefault(",".join(r[k] for k in g_keys) if g_keys else "", []).append((x, y))
        if not groups:
            continue
        plt, fig, (ax,) = _fig(1, 3.6)
        for g, pts in sorted(groups.items()):
            pts.sort()
            xs, ys = zip(*pts)
            ax.plot(xs, np.abs(ys) if metric == "energy_error" else ys, "o-",
                    label=f"{g_key}={g}" if g_key else None)
        if metric in ("energy_error", "wall_s", "rho_max_ratio", "r_half_ratio") and \
                all(abs(y) > 0 for pts in groups.values() for _, y in pts):
            ax.set_yscale("log")
        xs_all = [x for pts in groups.values() for x, _ in pts]
        if min(xs_all) > 0 and max(xs_all) / min(xs_all) > 50:
            ax.set_xscale("log")
        ax.set_xlabel(x_key)
        ax.set_ylabel(metric)
        if g_key:
            ax.legend(fontsize=8)
        pngs.append(_save(plt, fig, os.path.join(out_dir, f"sweep_{metric}.png")))
    return pngs


def plot_dir(path: str) -> list[str]:
    """Plots for a run directory (diagnostics.csv) and/or a sweep directory (summary.csv)."""
    if not os.path.isdir(path):
        raise ValueError(f"'{path}' is not a directory: give a run directory holding diagnostics.csv "
                         f"(or a sweep directory holding summary.csv)")
    out = os.path.join(path, "plots")
    diag = os.path.join(path, "diagnostics.csv")
    summ = os.path.join(path, "summary.csv")
    if not os.path.exists(diag) and not os.path.exists(summ):
        raise ValueError(f"'{path}' holds neither diagnostics.csv nor summary.csv: run `sphsim run` "
                         f"(or `sphsim sweep`) into it first")
    pngs = []
    if os.path.exists(diag):
        pngs += plot_diagnostics(diag, out, run_units(path))
    if os.path.exists(summ):
        pngs += plot_summary(summ, out)
    return pngs
