"""Frames: one PNG per snapshot (and optional ``.npz`` data), with fixed colour limits.

Pipeline per snapshot: read -> camera view -> map (projection, slice or particle discs,
:mod:`sphsim.render.interpolate` / :mod:`sphsim.render.particles`) -> PNG with colour bar,
scale bar, time label and sink markers.

* Maps are computed in the run's units (column density in mass/length^2); the ``.npz``
  holds exactly that, and the colour bar's scale (right side) and ``--vmin/--vmax`` are in
  them too (INTERFACE.md). Where the run has physical units, a second scale on the colour
  bar's left gives the same values in the units astronomers quote (g cm^-2 and g cm^-3, or
  Msun pc^-2 and Msun pc^-3 for pc/kpc runs; km/s; dyn cm^-2). Temperature is in K.
* Colour limits are the same for every frame of a run (no flicker): unless given, they come
  from a sample of snapshots that always includes the first and the last (at most 5, evenly
  spaced): vmax = the largest 99.9th percentile and vmin = the smallest 1st percentile of
  the positive pixels, floored at vmax * 1e-4 and then lowered by 8% of the log range, so
  gas at the floor is not the black of empty space (particles mode: the min and max particle
  density). The scale is logarithmic unless ``--vmin`` is <= 0.
* ``--jobs N`` renders frames in N processes (each running Numba with cores/N threads).
"""
from __future__ import annotations

import glob
import math
import os
import re
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from sphsim.io.snapshot import SnapshotError, read_snapshot
from sphsim.render import interpolate as interp
from sphsim.render.camera import Camera, View, make_camera
from sphsim.render.particles import SEED_CMAP, particle_map, seed_colormap
from sphsim.units import K_BOLTZMANN, LENGTH, M_PROTON, MASS, TIME

MODES = ("projection", "slice", "particles")
QUANTITIES = ("column_density", "density", "temperature", "pressure", "speed")
PC = LENGTH["pc"]
YR = TIME["yr"]
DEFAULT_MU = 2.38   # mean molecular weight for temperature labels when the config has none


@dataclass
class RenderOptions:
    mode: str = "projection"
    quantity: Optional[str] = None
    resolution: int = 512
    width: Optional[float] = None
    center: str = "com"
    axis: str = "z"
    rotate: Optional[str] = None
    zoom_to: Optional[float] = None
    cmap: Optional[str] = None
    vmin: Optional[float] = None
    vmax: Optional[float] = None
    jobs: int = 1
    data: bool = False
    mu: Optional[float] = None
    axes: bool = False
    aspect: Optional[float] = None

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"--mode '{self.mode}' is not valid: use one of {', '.join(MODES)}")
        if self.quantity is None:
            self.quantity = "column_density" if self.mode == "projection" else "density"
        if self.quantity not in QUANTITIES:
            raise ValueError(f"--quantity '{self.quantity}' is not valid: use one of {', '.join(QUANTITIES)}")
        if self.mode == "slice" and self.quantity == "column_density":
            raise ValueError("--quantity column_density is a projection: with --mode slice use "
                             "--quantity density (or --mode projection)")
        if self.mode == "particles" and self.quantity not in ("column_density", "density"):
            raise ValueError("--mode particles colours discs by density, as the seed did: drop "
                             f"--quantity {self.quantity} (or use --mode projection/slice)")
        if self.mode == "particles":
            self.quantity = "density"
        if int(self.resolution) < 16 or int(self.resolution) > 16384:
            raise ValueError(f"--resolution {self.resolution} is not valid: give a pixel count between 16 and 16384")
        if int(self.jobs) < 1:
            raise ValueError(f"--jobs {self.jobs} is not valid: give at least 1")
        for name, v in (("--vmin", self.vmin), ("--vmax", self.vmax)):
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} {v} is not a finite number")
        if self.vmin is not None and self.vmax is not None and not self.vmax > self.vmin:
            raise ValueError(f"--vmax {self.vmax} must be larger than --vmin {self.vmin}")
        if self.vmax is not None and self.vmax <= 0 and self.vmin is None:
            raise ValueError(f"--vmax {self.vmax} <= 0 needs an explicit --vmin below it (linear scale)")
        if self.cmap is not None:
            get_cmap(self.cmap)
        a = self.aspect
        if a is not None and math.isfinite(a) and a > 0 and int(self.resolution) * min(a, 1.0 / a) < 16:
            raise ValueError(f"--aspect {a:g} at --resolution {self.resolution} leaves the map "
                             f"{int(self.resolution) * min(a, 1.0 / a):.0f} px across: give a --resolution of at "
                             f"least {math.ceil(16 / min(a, 1.0 / a))} or an --aspect nearer 1")
        if self.mu is not None and not (math.isfinite(self.mu) and 0.1 <= self.mu <= 100):
            raise ValueError(f"--mu {self.mu} is not valid: give a mean molecular weight between 0.1 and 100 "
                             f"(2.38 for molecular gas, 0.6 for ionised gas)")

    @property
    def log(self) -> bool:
        return not (self.vmin is not None and self.vmin <= 0)


def get_cmap(name: Optional[str], mode: str = "projection"):
    import matplotlib
    if name is None:
        name = SEED_CMAP if mode == "particles" else "inferno"
    if name == SEED_CMAP:
        return seed_colormap()
    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        raise ValueError(f"--cmap '{name}' is not a matplotlib colour map: try gray, inferno, hot, "
                         f"magma, viridis or {SEED_CMAP} (red to yellow)")
    return cmap.with_extremes(bad=cmap(0.0))


# ------------------------------------------------------------------ run directories
_NUM = re.compile(r"(\d+)(?=\D*$)")


def find_snapshots(path: str) -> list[str]:
    """Snapshot files of ``path``: a snapshot file itself, a run directory (its
    ``snapshots/snapshot_*.hdf5``) or a directory of ``*.hdf5`` files; sorted by number."""
    if not os.path.exists(path):
        raise SnapshotError(f"'{path}' does not exist: give a run directory (holding snapshots/) or a snapshot file")
    if os.path.isfile(path):
        return [path]
    sub = os.path.join(path, "snapshots")
    files = sorted(glob.glob(os.path.join(glob.escape(sub), "snapshot_*.hdf5")))
    if not files:
        files = sorted(glob.glob(os.path.join(glob.escape(path), "*.hdf5")) + glob.glob(os.path.join(glob.escape(path), "*.h5")))
    if not files:
        raise SnapshotError(f"'{path}' holds no snapshots (expected {sub}/snapshot_NNNN.hdf5): run "
                            f"`sphsim run` first or point to a snapshot file")

    def key(p):
        m = _NUM.search(os.path.splitext(os.path.basename(p))[0])
        return (int(m.group(1)) if m else -1, p)
    return sorted(files, key=key)


def frame_numbers(files: list[str]) -> list[int]:
    """Frame number of each snapshot: the number in its name (snapshot_0007 -> 7) when those
    are unique, else its position."""
    nums = []
    for p in files:
        m = _NUM.search(os.path.splitext(os.path.basename(p))[0])
        nums.append(int(m.group(1)) if m else -1)
    if len(set(nums)) != len(nums) or min(nums) < 0:
        nums = list(range(len(files)))
    return nums


def default_frames_dir(path: str) -> str:
    if os.path.isdir(path):
        return os.path.join(path, "frames")
    d = os.path.dirname(os.path.abspath(path))
    if os.path.basename(d) == "snapshots":
        d = os.path.dirname(d)
    return os.path.join(d, "frames")


def frame_path(out_dir: str, num: int, ext: str = "png") -> str:
    return os.path.join(out_dir, f"frame_{num:04d}.{ext}")


# ------------------------------------------------------------------------- quantities
def _gamma_mu(snap):
    gamma, mu = 5.0 / 3.0, DEFAULT_MU
    if snap.config_yaml:
        try:
            import yaml
            cfg = yaml.safe_load(snap.config_yaml) or {}
            eos = ((cfg.get("physics") or {}).get("eos") or {})
            gamma = float(eos.get("gamma", gamma))
            mu = float(eos.get("mu", mu))
        except Exception:
            pass
    return gamma, mu


def particle_values(snap, quantity: str, mu_override: Optional[float] = None) -> np.ndarray:
    """Per-particle values of ``quantity`` in the run's units (temperature: K in physical
    units with the mean molecular weight ``mu_override`` or DEFAULT_MU, P/rho in code units)."""
    g = snap.gas
    if quantity in ("density", "column_density"):
        return g.rho
    if quantity == "pressure":
        if g.n and not np.any(g.P > 0):
            raise ValueError("--quantity pressure: every pressure in this snapshot is 0 (a run without hydro, "
                             "or a cold gas); render density or speed instead")
        return g.P
    if quantity == "speed":
        return np.sqrt(np.sum(g.vel ** 2, axis=1))
    if quantity == "temperature":
        gamma, mu = _gamma_mu(snap)
        if mu_override is not None:
            mu = float(mu_override)
        # T = mu m_H P / (rho k_B) for every equation of state (an isothermal or barotropic gas
        # has no u of its own; for an adiabatic one P / rho = (gamma - 1) u)
        if np.any(g.P > 0):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(g.rho > 0, g.P / np.where(g.rho > 0, g.rho, 1.0), 0.0)
        elif np.any(g.u > 0):   # no pressures written: the ideal-gas u
            t = (gamma - 1.0) * g.u
        else:
            raise ValueError("--quantity temperature: this snapshot has neither pressures nor internal energies "
                             "(a run without hydro); render density or speed instead")
        if not snap.units.is_code:
            t = t * snap.units.U_v ** 2 * mu * M_PROTON / K_BOLTZMANN
        return t
    raise ValueError(f"unknown quantity {quantity}")


def _unit_tex(name: str) -> str:
    return r"M$_\odot$" if name == "msun" else name


def run_unit_label(units, quantity: str, surface: bool) -> str:
    """The run's unit of a map of ``quantity`` in mathtext (Msun au^-2 for a column density)."""
    M, L, T = _unit_tex(units.mass), _unit_tex(units.length), _unit_tex(units.time)
    if quantity in ("column_density", "density"):
        return f"{M} {L}$^{{-2}}$" if surface else f"{M} {L}$^{{-3}}$"
    if quantity == "speed":
        return f"{L} {T}$^{{-1}}$"
    if quantity == "pressure":
        return f"{M} {L}$^{{-1}}$ {T}$^{{-2}}$"
    return ""


def display_units(units, quantity: str, mode: str, ndim: int, mu: Optional[float] = None):
    """(factor, label, second): the colour bar shows factor * map value, labelled ``label``;
    factor is 1 (maps and colour bar are in the run's units; temperature maps are in K).
    ``second`` is None or (f2, label2): a second scale on the colour bar giving f2 * shown
    value in physical units."""
    names = {"column_density": "column density", "density": "density", "temperature": "temperature",
             "pressure": "pressure", "speed": "speed"}
    qname = names[quantity]
    if mode == "projection" and quantity != "column_density":
        qname = f"density-weighted {qname}"
    surface = quantity == "column_density" or (ndim == 2 and quantity == "density")
    if ndim == 2 and quantity in ("column_density", "density"):
        qname = "surface density"
    if units.is_code:
        return 1.0, f"{qname} [code units]", None
    if quantity == "temperature":
        return 1.0, f"{qname} [K]" + ("" if mu is None else f" ($\\mu$ = {mu:g})"), None
    label = f"{qname} [{run_unit_label(units, quantity, surface)}]"
    big = units.length in ("pc", "kpc")
    if quantity in ("column_density", "density"):
        if surface:
            if big:
                f2, l2 = units.U_M / units.U_L ** 2 / (MASS["msun"] / PC ** 2), "M$_\\odot$ pc$^{-2}$"
            else:
                f2, l2 = units.U_M / units.U_L ** 2, "g cm$^{-2}$"
        elif big:
            f2, l2 = units.U_M / units.U_L ** 3 / (MASS["msun"] / PC ** 3), "M$_\\odot$ pc$^{-3}$"
        else:
            f2, l2 = units.U_M / units.U_L ** 3, "g cm$^{-3}$"
    elif quantity == "speed":
        f2, l2 = units.U_v / 1e5, "km s$^{-1}$"
    else:   # pressure
        f2, l2 = units.U_M / (units.U_L * units.U_t ** 2), "dyn cm$^{-2}$"
    same = abs(f2 - 1.0) < 1e-12
    return 1.0, label, None if same else (f2, l2)


def periodic_images(pos: np.ndarray, h: np.ndarray, box: np.ndarray):
    """Indices and positions of the particles plus their periodic images that reach into the
    box: along each periodic axis (length L > 0, the box spanning [-L/2, L/2)) a particle within
    its support H of a face is copied one period across it (corners by doing the axes in turn).
    Returns ``(index, pos)``; without periodic axes ``(arange(N), pos)``."""
    idx = np.arange(pos.shape[0])
    p = pos
    for dim in range(3):
        L = float(box[dim])
        if not L > 0:
            continue
        x = p[:, dim]
        hh = h[idx]
        lo = x < -0.5 * L + hh
        hi = x > 0.5 * L - hh
        if not (lo.any() or hi.any()):
            continue
        add_lo, add_hi = p[lo].copy(), p[hi].copy()
        add_lo[:, dim] += L
        add_hi[:, dim] -= L
        p = np.vstack([p, add_lo, add_hi])
        idx = np.concatenate([idx, idx[lo], idx[hi]])
    return idx, p


def compute_map(snap, view: View, opts: RenderOptions):
    """The map of one snapshot: ``(image, extent_in_image_plane)`` in the run's units. In a
    periodic box the particles' periodic images near the faces are drawn too (no dark rims)."""
    from sphsim.render.camera import periodic_lengths
    g0 = snap.gas
    # images across the faces the image plane shows (not along the line of sight: a column
    # through the box is the box's own; not for a rotated view, which is not box-aligned)
    inplane = (np.abs(view.e[0]) > 1 - 1e-12) | (np.abs(view.e[1]) > 1 - 1e-12)
    idx, pos = periodic_images(g0.pos, g0.h, np.where(inplane, periodic_lengths(snap), 0.0))
    if idx.shape[0] != g0.n:
        g = type(g0)(**{name: getattr(g0, name)[idx] for name in g0.ARRAYS})
        g.pos = pos
        snap = replace(snap, gas=g)
    g = snap.gas
    u, v, d = view.project(g.pos)
    ext = view.extent
    q = opts.quantity
    kernel = snap.kernel if snap.kernel.lower() in interp.kernel_names() else "cubic_spline"
    ndim = 2 if snap.ndim == 2 else 3
    if opts.mode == "particles":
        img, ext = particle_map(u, v, d, g.h, g.rho, ext, opts.resolution, ndim)
    elif ndim == 2:  # 2D runs: the 2D kernel gives surface density directly (any mode)
        vals = None if q in ("column_density", "density") else particle_values(snap, q, opts.mu)
        img, ext = interp.project(u, v, g.h, g.mass, ext, opts.resolution, values=vals,
                                  kernel=kernel, ndim=2)
    elif opts.mode == "projection":
        vals = None if q == "column_density" else particle_values(snap, q, opts.mu)
        img, ext = interp.project(u, v, g.h, g.mass, ext, opts.resolution, values=vals,
                                  kernel=kernel, ndim=3)
    else:
        vals = None if q == "density" else particle_values(snap, q, opts.mu)
        img, ext = interp.slice_(u, v, d, g.h, g.mass, g.rho, ext, opts.resolution, values=vals,
                                 kernel=kernel, ndim=3)
    cu, cv = float(view.center @ view.e[0]), float(view.center @ view.e[1])
    ext_abs = (cu + ext[0], cu + ext[1], cv + ext[2], cv + ext[3])
    pb = periodic_lengths(snap)
    if np.any(pb > 0):
        # outside a periodic box there is only more of the same gas: show the box, with sharp
        # edges, instead of the fading images beyond its faces (image axes along box axes only)
        ny, nx = img.shape
        for k, (lo, hi, npx) in enumerate(((ext_abs[0], ext_abs[1], nx), (ext_abs[2], ext_abs[3], ny))):
            ax = np.flatnonzero(np.abs(view.e[k]) > 1 - 1e-12)
            if ax.size != 1 or not pb[ax[0]] > 0:
                continue
            L = float(pb[ax[0]])
            c = lo + (np.arange(npx) + 0.5) * (hi - lo) / npx   # pixel centres along the image axis
            out = np.abs(c) > 0.5 * L
            if out.any():
                img = img.copy()
                if k == 0:
                    img[:, out] = 0.0
                else:
                    img[out, :] = 0.0
    return img, ext_abs


# --------------------------------------------------------------------- colour limits
def data_range(maps_and_snaps, opts: RenderOptions, factor: float):
    """(lowest 1st percentile, highest 99.9th percentile) of the positive values of sample
    maps in display units (particles mode: of the densities), or None without any."""
    his, los = [], []
    for img, snap in maps_and_snaps:
        vals = snap.gas.rho[snap.gas.rho > 0] * factor if opts.mode == "particles" else img[img > 0] * factor
        if vals.size:
            his.append(np.percentile(vals, 99.9))
            los.append(np.percentile(vals, 1.0))
    return (float(min(los)), float(max(his))) if his else None


def limits_note(rng, limits, opts: RenderOptions, unit: str) -> Optional[str]:
    """A note when a colour limit the user gave lies outside all of the sampled data: with
    ``--vmin`` above every pixel the frames are the colour map's bottom (black), with
    ``--vmax`` below every pixel they are saturated."""
    if rng is None:
        return None
    lo, hi = rng
    vmin, vmax = limits
    u = f" {unit}" if unit else ""
    if opts.vmin is not None and hi < vmin:
        return (f"--vmin {opts.vmin:g} lies above the data of every sampled frame (their 99.9th percentile is "
                f"at most {hi:.3g}{u}): the frames will show only the colour map's bottom; lower --vmin "
                f"(the data span {lo:.3g} to {hi:.3g}{u})")
    if opts.vmax is not None and lo > vmax:
        return (f"--vmax {opts.vmax:g} lies below the data of every sampled frame (their 1st percentile is "
                f"at least {lo:.3g}{u}): the frames will be saturated; raise --vmax "
                f"(the data span {lo:.3g} to {hi:.3g}{u})")
    return None


def auto_limits(maps_and_snaps, opts: RenderOptions, factor: float):
    """(vmin, vmax) in display units from sample maps, per the module docstring."""
    his, los = [], []
    for img, snap in maps_and_snaps:
        if opts.mode == "particles":
            vals = snap.gas.rho[snap.gas.rho > 0] * factor
            if vals.size:
                his.append(vals.max())
                los.append(vals.min())
            continue
        pos = img[img > 0] * factor
        if pos.size:
            his.append(np.percentile(pos, 99.9))
            los.append(np.percentile(pos, 1.0))
    if not his:
        return 1e-3, 1.0
    vmax = float(max(his))
    vmin = float(min(los))
    vmin = max(vmin, vmax * 1e-4)
    if not vmax > vmin * (1 + 1e-3):   # (nearly) uniform map: centre it in a factor-4 range
        vmin, vmax = vmax / 2.0, vmax * 2.0
    elif opts.mode != "particles":
        # 8% of the (log) range below the 1st percentile, so that gas at the floor (the
        # undisturbed side of a shock tube) is a dark colour, not the black of empty space
        vmin = vmin * (vmin / vmax) ** 0.08
    return vmin, vmax


def sample_indices(n: int, k: int = 5) -> list[int]:
    if n <= k:
        return list(range(n))
    return sorted({int(round(i * (n - 1) / (k - 1))) for i in range(k)})


# ------------------------------------------------------------------------- drawing
def _nice(x: float) -> float:
    if x <= 0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10 ** e <= x:
            return m * 10 ** e
    return 10 ** e


def scale_bar(width_run: float, units):
    """(length in run units, label) of a scale bar about a fifth of the image width."""
    target = width_run / 5.0
    if units.is_code:
        L = _nice(target)
        return L, f"{L:g}"
    cm = target * units.U_L
    if cm < 0.2 * PC:
        unit, f = "au", LENGTH["au"]
    elif cm < 2000 * PC:
        unit, f = "pc", PC
    else:
        unit, f = "kpc", LENGTH["kpc"]
    L = _nice(cm / f)
    return L * f / units.U_L, f"{L:g} {unit}"


def time_label(t: float, units) -> str:
    if units.is_code:
        return f"t = {t:.4g}"
    yr = t * units.U_t / YR
    if abs(yr) < 1e3:
        return f"t = {yr:.4g} yr"
    if abs(yr) < 1e6:
        return f"t = {yr / 1e3:.4g} kyr"
    return f"t = {yr / 1e6:.4g} Myr"


def draw_frame(path: str, img, extent, snap, view: View, opts: RenderOptions, limits, factor, label,
               second=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    ny, nx = img.shape
    dpi = 100
    cbar_px = max(120, int(0.24 * ny)) if second is None else max(200, int(0.42 * ny))
    vmin, vmax = limits
    if opts.log and vmin > 0 and vmax / vmin < 4.0 and not (1e-2 <= vmin and vmax < 1e3):
        cbar_px = int(cbar_px * 1.3)   # room for the longer "4.8 x 10^-7" tick labels
    W = nx + cbar_px
    W += W % 2
    small = ny < 128   # too few rows for text in the map: the labels go in a band below it
    H = max(ny, 128) if small else ny
    H += H % 2
    band = H - ny      # (rows of the band; 0 for frames of 128 rows or more)
    fig = plt.figure(figsize=(W / dpi, H / dpi), dpi=dpi, facecolor="black")
    ax = fig.add_axes([0, band / H, nx / W, ny / H])
    vmin, vmax = limits
    shown = img * factor
    cmap = get_cmap(opts.cmap, opts.mode)
    if opts.log:
        norm = LogNorm(vmin=vmin, vmax=vmax, clip=True)
        shown = np.where(shown > 0, shown, np.nan) if opts.mode == "particles" else np.maximum(shown, vmin * 1e-3)
    else:
        norm = Normalize(vmin=vmin, vmax=vmax, clip=True)
        if opts.mode == "particles":
            shown = np.where(shown > 0, shown, np.nan)
    if opts.mode == "particles":
        cmap = cmap.with_extremes(bad=(0, 0, 0))
    im = ax.imshow(shown, origin="lower", extent=extent, cmap=cmap, norm=norm, interpolation="nearest",
                   aspect="equal")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_axis_off()
    fs = max(8.0, ny / 45.0)
    if opts.axes:
        _draw_axes(ax, opts, view, snap.units, ny, nx, fs_time=fs, dpi=dpi)
    from matplotlib import patheffects
    halo = [patheffects.withStroke(linewidth=max(2.0, fs / 4), foreground="black")]
    # sinks
    if snap.sinks.n:
        su, sv, _ = view.project(snap.sinks.pos)
        cu, cv = float(view.center @ view.e[0]), float(view.center @ view.e[1])
        su, sv = su + cu, sv + cv
        ins = (su > extent[0]) & (su < extent[1]) & (sv > extent[2]) & (sv < extent[3])
        if np.any(ins):
            ms = min(fs * 0.9, ny / 40.0)
            lw = max(1.2, ny / 400.0)
            ax.scatter(su[ins], sv[ins], s=ms ** 2, marker="o", facecolors="none",
                       edgecolors="cyan", linewidths=lw, zorder=5)
            ax.scatter(su[ins], sv[ins], s=min(4.0, ms ** 2 / 4) * lw ** 2, c="cyan", zorder=6)
            # the accretion sphere, where it is larger than the marker (a dotted circle of
            # radius racc: the gas inside it is being swallowed, which is why the disk has a hole)
            from matplotlib.patches import Circle
            px = (extent[1] - extent[0]) / nx                 # run units per pixel
            for x_, y_, r_ in zip(su[ins], sv[ins], snap.sinks.racc[ins]):
                if r_ / px > 0.75 * ms * 100.0 / 72.0:         # radius beyond 1.5x the marker's
                    ax.add_patch(Circle((x_, y_), r_, fill=False, edgecolor="cyan", lw=max(0.8, lw / 2),
                                        linestyle=(0, (1, 2)), alpha=0.8, zorder=5))
    # time label and scale bar (white with a black outline, readable on bright maps too)
    txt = dict(color="white", fontsize=fs, transform=ax.transAxes, path_effects=halo)
    if not small:
        tl = time_label(snap.time, snap.units)
        fs_t = min(fs, 0.9 * nx / max(1, len(tl)) / (0.62 * dpi / 72.0))   # a narrow frame: smaller, inside it
        ax.text(0.03, 0.96, tl, va="top", ha="left", **dict(txt, fontsize=fs_t))
    L, lab = scale_bar(extent[1] - extent[0], snap.units)
    x0 = extent[0] + 0.05 * (extent[1] - extent[0])
    y0 = extent[2] + 0.05 * (extent[3] - extent[2])
    if not opts.axes:   # (coordinate axes replace the scale bar)
        ax.plot([x0, x0 + L], [y0, y0], color="white", lw=max(2.0, ny / 256.0), solid_capstyle="butt", zorder=7,
                path_effects=[patheffects.withStroke(linewidth=max(2.0, ny / 256.0) + 2, foreground="black")])
    if not small and not opts.axes:
        ax.text(x0 + 0.5 * L, y0 + 0.015 * (extent[3] - extent[2]), lab, color="white", fontsize=fs,
                ha="center", va="bottom", zorder=7, path_effects=halo)
    if small:   # the time label and the scale bar's length in the band below the map
        line = time_label(snap.time, snap.units) + ("" if opts.axes else f"   bar: {lab}")
        fs_b = min(10.0, 0.4 * band * 72.0 / dpi, 0.95 * nx / max(1, len(line)) / (0.6 * dpi / 72.0))
        fig.text(0.01, 0.5 * band / H, line, color="white", fontsize=fs_b, ha="left", va="center")
    # colour bar
    left = 0.12 if second is None else 0.47   # room for the second scale's labels
    cax = fig.add_axes([(nx + left * cbar_px) / W, 0.08, 0.12 * cbar_px / W * (1 if second is None else 0.75),
                        0.84])
    cb = fig.colorbar(im, cax=cax)
    axes = [cb.ax.yaxis]
    if second is not None:
        f2, label2 = second
        sec = cb.ax.secondary_yaxis("left", functions=(lambda x, f=f2: x * f, lambda x, f=f2: x / f))
        sec.set_ylabel(label2, color="white", fontsize=_fit(label2, fs, 0.84 * H))
        sec.tick_params(colors="white", labelsize=fs * 0.85)
        axes.append(sec.yaxis)
    if opts.log and vmin > 0 and vmax / vmin < 4.0:
        # under a factor 4 the 1-2-5 ticks leave one label or none: linear ticks, with as many
        # digits as it takes for their labels to differ
        from matplotlib.ticker import FuncFormatter, MaxNLocator, NullFormatter, NullLocator
        digits = max(1, int(math.ceil(-math.log10((vmax - vmin) / vmax))))
        for a in axes:
            a.set_major_locator(MaxNLocator(nbins=4, min_n_ticks=3))
            a.set_major_formatter(FuncFormatter(lambda v, _p=None, d=digits: _tick_label(v, d=d)))
            a.set_minor_locator(NullLocator())
            a.set_minor_formatter(NullFormatter())
    elif opts.log and vmin > 0 and vmax / vmin < 100.0:
        # under two decades the default log bar labels one tick or none: label 1, 2, 5 x 10^k
        from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
        for a in axes:
            a.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
            a.set_major_formatter(FuncFormatter(_tick_label))
            a.set_minor_formatter(NullFormatter())
    cb.set_label(label, color="white", fontsize=_fit(label, fs, 0.84 * H))
    cb.ax.tick_params(colors="white", labelsize=fs * 0.85)
    cb.outline.set_edgecolor("white")
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=dpi, facecolor="black")
    plt.close(fig)
    os.replace(tmp, path)


def axis_names(view: View) -> list:
    """Names of the image's horizontal and vertical directions: the world axis each is along
    ('-y' if reversed), or 'u' / 'v' for a rotated view."""
    out = []
    for k in (0, 1):
        e = view.e[k]
        i = int(np.argmax(np.abs(e)))
        out.append(("-" if e[i] < 0 else "") + "xyz"[i] if abs(abs(e[i]) - 1) < 1e-12 else "uv"[k])
    return out


def _draw_axes(ax, opts: RenderOptions, view: View, units, ny: int, nx: int = 0, fs_time: float = 8.0,
               dpi: float = 100.0) -> None:
    """Coordinate axes inside the map (``--axes``): ticks and labels in the run's length unit
    along the image's two directions (x, y for --axis z; x, z for y; y, z for x; u, v when
    rotated), white with a black outline, so the frame keeps its size. Margins are laid out
    in pixels from the font sizes, so labels neither overlap each other nor the time label
    (drawn at the top left with font size ``fs_time``) in small or flat frames."""
    from matplotlib import patheffects
    from matplotlib.ticker import MaxNLocator
    nx = nx or ny
    lab = axis_names(view)
    unit = "code units" if units.is_code else units.length
    fs = max(7.0, min(ny, nx) / 60.0)
    th = fs * dpi / 72.0                      # text height [px]
    halo = [patheffects.withStroke(linewidth=2.0, foreground="black")]
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    wx, wy = x1 - x0, y1 - y0
    px, py = wx / nx, wy / ny                 # data units per pixel
    tick = max(4.0, 0.02 * min(nx, ny))      # tick length [px]
    line = dict(color="white", lw=1.0, zorder=8, path_effects=[patheffects.withStroke(linewidth=2.5, foreground="black")])
    txt = dict(color="white", fontsize=fs, zorder=8, path_effects=halo)

    def fmt(v, w):
        return f"{v if abs(v) > 1e-9 * w else 0.0:g}"

    yt = [v for v in MaxNLocator(nbins=6).tick_values(y0, y1) if y0 <= v <= y1]
    ylab_w = max([len(fmt(v, wy)) for v in yt] or [1]) * 0.62 * th
    # bottom: x tick labels, then the x axis label; left: y tick labels, then the y axis label
    xlab_y = tick + 2 + th + 3                            # bottom of the x axis label [px]
    ylab_x = tick + 3 + ylab_w + 4                        # left of the y axis label [px]
    top = 0.04 * ny + 1.25 * fs_time * dpi / 72.0         # the time label's band [px]
    # x ticks: as many as fit side by side (labels at least one character apart)
    for nb in (6, 5, 4, 3, 2, 1):
        xt = [v for v in MaxNLocator(nbins=nb).tick_values(x0, x1)
              if ylab_x + th + 0.31 * len(fmt(v, wx)) * th < (v - x0) / px < nx - 0.31 * len(fmt(v, wx)) * th - 2]
        us = [(v - x0) / px for v in xt]
        ws = [len(fmt(v, wx)) * 0.62 * th for v in xt]
        if all(us[k + 1] - us[k] >= 0.5 * (ws[k] + ws[k + 1]) + 0.62 * th for k in range(len(xt) - 1)):
            break
    for v in xt:
        ax.plot([v, v], [y0, y0 + tick * py], **line)
        ax.text(v, y0 + (tick + 2) * py, fmt(v, wx), ha="center", va="bottom", **txt)
    for v in yt:
        w = (v - y0) / py
        if xlab_y + 1.5 * th < w < ny - top - 0.6 * th:   # clear of the x labels and the time label
            ax.plot([x0, x0 + tick * px], [v, v], **line)
            ax.text(x0 + (tick + 3) * px, v, fmt(v, wy), ha="left", va="center", **txt)
    # axis names: with the unit where they fit, the bare name (the unit is on the other axis)
    # where not; none on an axis too short for even that
    def name(k, room):
        full = f"{lab[k]} [{unit}]"
        if len(full) * 0.62 * th <= room:
            return full
        return lab[k] if len(lab[k]) * 0.62 * th <= room else None
    xl = name(0, 0.8 * nx)
    # (none where it would stand in the middle of a narrow map)
    yl = name(1, 0.8 * ny - 2 * th) if ny >= 4 * th and ylab_x + th <= 0.25 * nx else None
    if xl is not None:
        ax.text(0.5, xlab_y / ny, xl, ha="center", va="bottom", transform=ax.transAxes, **txt)
    if yl is not None:
        ax.text(ylab_x / nx, 0.5, yl, ha="left", va="center", rotation=90, transform=ax.transAxes, **txt)


def _fit(label: str, fs: float, room_px: float) -> float:
    """A font size at most ``fs`` at which ``label`` (mathtext markup not counted) fits in
    ``room_px`` pixels at 100 dpi (~0.6 em a character)."""
    n = len(re.sub(r"[${}_^\\]|odot", "", label))
    return max(5.0, min(fs, room_px / (0.6 * max(n, 1)) * 72.0 / 100.0))


def _tick_label(v, _pos=None, d: int = 0) -> str:
    """A colour-bar label: 0.2, 5, 200 as they are; 2 x 10^-5 in mathtext otherwise; ``d``
    decimals of the mantissa (narrow ranges: 3.5, 4.0, 4.5 x 10^-7)."""
    if v <= 0:
        return ""
    if 1e-2 <= v < 1e3:
        return f"{v:.{d + 2}g}" if d else f"{v:g}"
    k = int(np.floor(np.log10(v) + 1e-9))
    m = v / 10.0 ** k
    if d == 0 and abs(m - 1.0) < 1e-6:
        return rf"$10^{{{k}}}$"
    return rf"${m:.{d}f}\times10^{{{k}}}$"


# ----------------------------------------------------------------------- rendering
@dataclass
class Plan:
    files: list
    nums: list
    out_dir: str
    camera: Camera
    opts: RenderOptions
    limits: tuple
    factor: float
    label: str
    n: int = field(default=0)
    second: Optional[tuple] = None


def _fix_vmin_vmax(opts, auto):
    vmin = opts.vmin if opts.vmin is not None else auto[0]
    vmax = opts.vmax if opts.vmax is not None else auto[1]
    if not vmax > vmin:
        if opts.vmax is not None:
            vmin = vmax / 1e3 if opts.log else vmax - 1.0
        else:
            vmax = vmin * 1e3 if opts.log else vmin + 1.0
    return float(vmin), float(vmax)


def plan_render(path: str, out_dir: Optional[str], opts: RenderOptions, only: Optional[list] = None,
                limits: Optional[tuple] = None, note=None) -> Plan:
    """Validate the input and options and fix camera width and colour limits for the run.

    ``only``: indices of the frames that will be rendered (limits still use the whole run);
    ``limits``: colour limits to use instead (those of frames already rendered).
    """
    opts.validate()
    files = find_snapshots(path)
    nums = frame_numbers(files)
    first = read_snapshot(files[0])
    cam = make_camera(opts.center, opts.width, opts.axis, opts.rotate, opts.zoom_to, ndim=first.ndim,
                      aspect=opts.aspect)
    cam.validate(first.ndim)
    cam.setup(first)
    n = len(files)
    factor, label, second = display_units(first.units, opts.quantity, opts.mode, first.ndim,
                                          mu=(opts.mu if opts.mu is not None else _gamma_mu(first)[1])
                                          if opts.quantity == "temperature" else None)
    auto = (1e-3, 1.0)
    samples = None
    # sample frames: the auto limits, and the check that given limits meet the data
    if limits is None and (only is None or len(only) > 0):
        samples = []
        for k in sample_indices(n):
            snap = first if k == 0 else read_snapshot(files[k])
            img = None
            if opts.mode != "particles":
                img, _ = compute_map(snap, cam.view(snap, k, n), opts)
            samples.append((img, snap))
        if opts.vmin is None or opts.vmax is None:
            auto = auto_limits(samples, opts, factor)
    limits = _fix_vmin_vmax(opts, auto) if limits is None else (float(limits[0]), float(limits[1]))
    if samples is not None and note is not None:
        msg = limits_note(data_range(samples, opts, factor), limits, opts, map_unit(first, opts))
        if msg:
            note(msg)
    return Plan(files=files, nums=nums, out_dir=out_dir or default_frames_dir(path), camera=cam, opts=opts,
                limits=limits, factor=factor, label=label, n=n, second=second)


def render_one(plan: Plan, k: int) -> str:
    snap = read_snapshot(plan.files[k])
    view = plan.camera.view(snap, k, plan.n)
    img, ext = compute_map(snap, view, plan.opts)
    png = frame_path(plan.out_dir, plan.nums[k])
    draw_frame(png, img, ext, snap, view, plan.opts, plan.limits, plan.factor, plan.label, plan.second)
    if plan.opts.data:
        npz = frame_path(plan.out_dir, plan.nums[k], "npz")
        tmp = npz + ".tmp.npz"
        np.savez_compressed(tmp, image=img, extent=np.asarray(ext, dtype=np.float64), time=float(snap.time),
                            mode=plan.opts.mode, quantity=plan.opts.quantity, units=map_unit(snap, plan.opts))
        os.replace(tmp, npz)
    return png


def map_unit(snap, opts: RenderOptions) -> str:
    """The unit of the ``.npz`` image (plain text, the run's units; K for temperature)."""
    q = opts.quantity
    if q == "temperature":
        return "code units" if snap.units.is_code else "K"
    if q in ("column_density", "density"):
        surface = q == "column_density" or snap.ndim == 2
        return snap.units.label("column_density" if surface else "density")
    return snap.units.label({"speed": "velocity", "pressure": "pressure"}[q])


def _worker_init(threads: int):
    import numba
    numba.set_num_threads(max(1, threads))


def _worker(args):
    plan, k = args
    return render_one(plan, k)


def render_frames(plan: Plan, indices: Optional[list] = None, jobs: int = 1, progress: bool = True) -> list[str]:
    """Render frames ``indices`` (default all) of ``plan``; returns the PNG paths."""
    os.makedirs(plan.out_dir, exist_ok=True)
    idx = list(range(plan.n)) if indices is None else list(indices)
    if not idx:
        return []
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    console = Console(stderr=True)
    out = []
    with Progress(TextColumn("rendering"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, disable=not progress, transient=False) as bar:
        task = bar.add_task("frames", total=len(idx))
        jobs = max(1, min(int(jobs), len(idx)))
        if jobs == 1:
            for k in idx:
                out.append(render_one(plan, k))
                bar.advance(task)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            threads = max(1, (os.cpu_count() or 1) // jobs)
            with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(threads,)) as ex:
                for png in ex.map(_worker, [(plan, k) for k in idx]):
                    out.append(png)
                    bar.advance(task)
    return out


STATE_FILE = "render.json"
STATE_FORMAT = 3   # 2: colour bars in the run's units; 3 (2026-12-15): accretion-sphere circles, the elongated-3D
# aspect and the --axes layout (frames of an older format are rendered again, not mixed in)
_STATE_KEYS = ("mode", "quantity", "resolution", "width", "center", "axis", "rotate", "zoom_to", "cmap",
               "vmin", "vmax", "mu", "axes", "aspect")


def _state_options(opts: RenderOptions, n_frames: Optional[int] = None) -> dict:
    """The options that decide what a frame looks like; with a schedule over the frames
    (``--zoom-to``, ``--rotate A0:A1``) also their number, since frame k of n depends on n."""
    st = {k: getattr(opts, k) for k in _STATE_KEYS}
    if st["aspect"] is None:   # (frames of older versions, which had no --aspect, still match)
        del st["aspect"]
    r = opts.rotate
    spins = r is not None and ":" in str(r) and len(set(str(r).split(":"))) > 1
    if (opts.zoom_to is not None or spins) and n_frames is not None:
        st["n_frames"] = int(n_frames)
    return st


def read_render_state(out_dir: str) -> Optional[dict]:
    """The options and colour limits the frames in ``out_dir`` were rendered with (None:
    no state file, or one of another format)."""
    import json
    try:
        with open(os.path.join(out_dir, STATE_FILE)) as f:
            st = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(st, dict) or st.get("format") != STATE_FORMAT or "options" not in st or "limits" not in st:
        return None
    return st


def _write_render_state(plan: Plan) -> None:
    import json
    path = os.path.join(plan.out_dir, STATE_FILE)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump({"format": STATE_FORMAT, "options": _state_options(plan.opts, len(plan.nums)),
                   "limits": list(plan.limits)}, f,
                  indent=1)
    os.replace(tmp, path)


def render(path: str, out_dir: Optional[str] = None, opts: Optional[RenderOptions] = None,
           missing_only: bool = False, progress: bool = True, note=None) -> list[str]:
    """Render every snapshot of ``path``, or with ``missing_only`` only those without a PNG.

    The frames directory keeps the options and colour limits of its frames (``render.json``).
    With ``missing_only`` the missing frames get the same colour limits as those already
    there, so a movie of a run that was extended keeps one colour scale. Frames rendered with
    other options (another ``--width``, ``--center``, ...), or without a state file, are not
    the frames asked for: then all are rendered again (``note`` is called with a message)."""
    opts = opts or RenderOptions()
    opts.validate()
    files = find_snapshots(path)
    out = out_dir or default_frames_dir(path)
    todo = None
    limits = None
    if missing_only:
        nums = frame_numbers(files)
        have = [os.path.exists(frame_path(out, nm)) for nm in nums]
        st = read_render_state(out)
        if st is not None and st["options"] == _state_options(opts, len(nums)):
            limits = tuple(st["limits"])
            todo = [k for k, nm in enumerate(nums) if not have[k]
                    or (opts.data and not os.path.exists(frame_path(out, nm, "npz")))]
        elif any(have):
            if note is not None:
                why = "other options" if st is not None else "an unknown or older set of options (no render.json of this sphsim version)"
                if st is not None and "n_frames" in st["options"] and st["options"]["n_frames"] != len(nums):
                    why = (f"a --zoom-to/--rotate schedule over {st['options']['n_frames']} frames (the run now "
                           f"has {len(nums)})")
                note(f"the frames in {out} were rendered with {why}: rendering all {len(nums)} again")
            todo = None
    plan = plan_render(path, out, opts, only=todo, limits=limits, note=note)
    state_path = os.path.join(plan.out_dir, STATE_FILE)
    if not os.path.isdir(path) and os.path.exists(state_path):
        # a single snapshot's frame has options and limits of its own: written among a run's
        # frames it no longer matches their render.json, which must not keep vouching for the
        # set (sphsim movie would encode the odd frame)
        try:
            os.remove(state_path)
        except OSError:
            pass
        if note is not None:
            note(f"{plan.out_dir} held a run's frame set: with this frame rendered on its own, the next "
                 f"sphsim movie renders the set again")
    render_frames(plan, todo, jobs=opts.jobs, progress=progress)
    if os.path.isdir(path) and (todo is None or todo):
        # (a single snapshot's frame has limits of its own: it leaves no state behind)
        _write_render_state(plan)
    return [frame_path(plan.out_dir, nm) for nm in plan.nums]
