"""Particle placement for initial conditions: lattices, stretch mapping, random, glass.

All positions are ``(N, 3)`` float64 with ``z = 0`` in 2D.  Every function is deterministic;
the random ones draw only from the ``numpy.random.Generator`` they are given.

Placements and their noise trade-off
------------------------------------
``random``
    Poisson-distributed points.  Cheapest and perfectly isotropic, but the SPH density has
    relative noise ~ 1/sqrt(N_ngb) (~15 % for 50 neighbours): the first steps turn that into
    spurious pressure forces, velocity noise and a heating transient.  Acceptable for
    collisionless N-body (Plummer) and for cold clouds where gravity dominates.
``cubic`` (alias ``lattice``)
    Simple cubic (square in 2D) lattice.  Zero density noise in the interior, but a cubic
    lattice is not a minimum-energy SPH configuration: under pressure it slowly rearranges,
    and it imprints preferred directions (grid-aligned artefacts in shocks).
``close_packed``
    hcp in 3D, hexagonal in 2D: the stable minimum-energy arrangement for most kernels, no
    interior noise, fewer directional artefacts than cubic.  Recommended default for
    hydrodynamic test problems.
``fcc``
    face-centred cubic (3D), close-packed like hcp, convenient in cubes.
``glass``
    random points relaxed with a short-range repulsion in a periodic box (a cheap stand-in
    for the usual SPH glass made by evolving with damping).  Isotropic like random, with
    density noise well below random (a few %), though above a lattice.  Costs ~20 neighbour
    passes at set-up.

Radial profiles use the *stretch mapping* of a uniform ball (Herant 1994, Price 2004 sec.
4.2, Rosswog 2009 sec. 5): a point at radius r0 of a uniform unit ball holds the enclosed
mass fraction q = r0^d (d = 3, or 2 for a disc); it is moved radially to the r where the
target cumulative profile reaches M(r)/M(R) = q.  Equal-mass particles then sample rho(r)
with the local order of the lattice kept (no noise beyond the lattice's own), which is how
the Evrard and polytrope set-ups are usually made.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

PLACEMENTS = ("cubic", "lattice", "close_packed", "fcc", "random", "glass")


# --------------------------------------------------------------------------------- lattices
def cubic_lattice(counts, spacing: float, ndim: int = 3) -> np.ndarray:
    """Simple cubic lattice with ``counts`` cells per axis, points at (i + 1/2) * spacing."""
    c = [int(counts[d]) if d < ndim else 1 for d in range(3)]
    axes = [(np.arange(c[d]) + 0.5) * spacing if d < ndim else np.zeros(1) for d in range(3)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def close_packed_lattice(counts, spacing: float, ndim: int = 3):
    """Hexagonal (2D) or hcp (3D) lattice with nearest-neighbour distance ``spacing``.

    ``counts`` = points per row, rows per layer, layers.  Returns (positions, box lengths);
    the pattern is periodic in that box when the row and layer counts are even.
    """
    nx, ny = int(counts[0]), int(counts[1])
    nz = int(counts[2]) if ndim == 3 else 1
    dy = spacing * math.sqrt(3.0) / 2.0
    dz = spacing * math.sqrt(6.0) / 3.0
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    x = (i + 0.25 + 0.5 * (j % 2)) * spacing
    y = (j + 0.25) * dy
    z = np.zeros_like(x)
    if ndim == 3:
        # B layers shifted by (1/2, 1/(2 sqrt 3)) spacing: ABAB stacking (hcp)
        x = x + (k % 2) * 0.5 * spacing
        y = y + (k % 2) * spacing / (2.0 * math.sqrt(3.0))
        z = (k + 0.5) * dz
    box = np.array([nx * spacing, ny * dy, nz * dz if ndim == 3 else 0.0])
    pos = np.stack([x, y, z], axis=1)
    return pos, box


def fcc_lattice(cells: int, a: float):
    """Face-centred cubic lattice of ``cells``^3 cubic cells of side ``a`` (4 points each)."""
    base = np.array([[0.25, 0.25, 0.25], [0.75, 0.75, 0.25], [0.75, 0.25, 0.75], [0.25, 0.75, 0.75]])
    g = cubic_lattice((cells, cells, cells), 1.0, 3) - 0.5
    pos = (g[:, None, :] + base[None, :, :]).reshape(-1, 3) * a
    return pos, np.full(3, cells * a)


def lattice_in_box(n_target: int, box, ndim: int = 3, kind: str = "close_packed") -> np.ndarray:
    """About ``n_target`` lattice points filling the box ``box`` (centred on the origin).

    The integer counts per axis are chosen to match the box's aspect, then the lattice is
    scaled per axis to fit the box exactly (a few per cent anisotropy at most), so that it is
    periodic in that box.  Close-packed counts are rounded to even row/layer numbers.
    """
    L = np.asarray(box, dtype=np.float64)[:3].copy()
    vol = float(np.prod(L[:ndim]))
    if kind in ("cubic", "lattice"):
        dx = (vol / n_target) ** (1.0 / ndim)
        counts = [max(1, int(round(L[d] / dx))) for d in range(ndim)]
        pos = cubic_lattice(counts, 1.0, ndim)
        native = np.array([counts[d] if d < ndim else 0.0 for d in range(3)], dtype=np.float64)
    elif kind == "close_packed":
        # number density: 2/(sqrt3 s^2) in 2D, sqrt2/s^3 in 3D
        s = (vol * (2.0 / math.sqrt(3.0) if ndim == 2 else math.sqrt(2.0)) / n_target) ** (1.0 / ndim)
        step = [s, s * math.sqrt(3.0) / 2.0, s * math.sqrt(6.0) / 3.0]
        counts = [max(1, int(round(L[0] / step[0])))]
        for d in range(1, ndim):
            counts.append(max(2, 2 * int(round(L[d] / step[d] / 2.0))))
        pos, native = close_packed_lattice(counts + [1] * (3 - len(counts)), 1.0, ndim)
    elif kind == "fcc":
        if ndim != 3:
            raise ValueError("placement 'fcc' is 3D only: use close_packed (hexagonal) in 2D")
        cells = max(1, int(round((n_target / 4.0) ** (1.0 / 3.0))))
        pos, native = fcc_lattice(cells, 1.0)
    else:
        raise ValueError(f"unknown lattice kind '{kind}': choose cubic, close_packed or fcc")
    scale = np.where(native > 0, L / np.where(native > 0, native, 1.0), 0.0)
    pos = pos * scale[None, :] - 0.5 * L[None, :] * (native > 0)[None, :]
    per = L > 0
    pos[:, per] -= L[per] * np.round(pos[:, per] / L[per])  # wrap into the box
    if ndim == 2:
        pos[:, 2] = 0.0
    return np.ascontiguousarray(pos)


# ----------------------------------------------------------------------------------- random
def random_box(n: int, box, ndim: int, rng: np.random.Generator) -> np.ndarray:
    """n uniform random points in the box centred on the origin (z = 0 in 2D)."""
    L = np.asarray(box, dtype=np.float64)
    out = np.zeros((n, 3))
    out[:, :ndim] = (rng.random((n, ndim)) - 0.5) * L[:ndim]
    return out


def random_ball(n: int, ndim: int, rng: np.random.Generator, radius: float = 1.0) -> np.ndarray:
    """n uniform random points in the ball (disc in 2D) of ``radius`` by rejection."""
    out = np.zeros((n, 3))
    got = 0
    while got < n:
        m = max(2 * (n - got), 16)
        x = rng.uniform(-1.0, 1.0, size=(m, ndim))
        x = x[np.sum(x * x, axis=1) < 1.0][: n - got]
        out[got:got + x.shape[0], :ndim] = x
        got += x.shape[0]
    return out * radius


# ------------------------------------------------------------------ neighbour search (cells)
@njit(cache=True)
def _axis_range(c, s, n, periodic):
    """Cells to visit along one axis around cell c at half-width s: (first, count)."""
    if n == 1:
        return 0, 1
    if periodic:
        if 2 * s + 1 >= n:
            return 0, n
        return c - s, 2 * s + 1
    a = max(c - s, 0)
    b = min(c + s, n - 1)
    return a, b - a + 1


@njit(cache=True)
def _flat(ix, iy, iz, nc):
    return (ix * nc[1] + iy) * nc[2] + iz


@njit(parallel=True, cache=True)
def _kth_distance(pos, order, start, nc, idx3, cell, k, box, periodic):
    n = pos.shape[0]
    out = np.empty(n)
    kk = min(k, n)
    smax = int(nc.max())
    for i in prange(n):
        best = np.full(kk, np.inf)
        s = 1
        while True:
            for d in range(kk):
                best[d] = np.inf
            ax, nx = _axis_range(idx3[i, 0], s, nc[0], periodic)
            ay, ny = _axis_range(idx3[i, 1], s, nc[1], periodic)
            az, nz = _axis_range(idx3[i, 2], s, nc[2], periodic)
            for a in range(nx):
                cx = (ax + a) % nc[0]
                for b in range(ny):
                    cy = (ay + b) % nc[1]
                    for c in range(nz):
                        cz = (az + c) % nc[2]
                        f = _flat(cx, cy, cz, nc)
                        for q in range(start[f], start[f + 1]):
                            j = order[q]
                            r2 = 0.0
                            for d in range(3):
                                dx = pos[i, d] - pos[j, d]
                                if periodic and box[d] > 0:
                                    dx -= box[d] * np.round(dx / box[d])
                                r2 += dx * dx
                            if r2 < best[kk - 1]:
                                m = kk - 1
                                while m > 0 and best[m - 1] > r2:
                                    best[m] = best[m - 1]
                                    m -= 1
                                best[m] = r2
            if (best[kk - 1] <= (s * cell) ** 2) or s >= smax:
                break
            s += 1
        out[i] = math.sqrt(best[kk - 1])
    return out


def kth_neighbour_distance(pos, k: int, ndim: int, box=None) -> np.ndarray:
    """Distance from each point to its k-th nearest point (itself counted as the first).

    ``box``: periodic box lengths (minimum-image distances), or None for open boundaries.
    """
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    n = pos.shape[0]
    periodic = box is not None
    if periodic:
        L = np.zeros(3)
        L[:ndim] = np.asarray(box, dtype=np.float64)[:ndim]
        lo = -0.5 * L
        ext = L.copy()
    else:
        lo = pos.min(axis=0)
        ext = pos.max(axis=0) - lo
        L = np.zeros(3)
    vol = float(np.prod(np.maximum(ext[:ndim], 1e-300)))
    cell = (vol * max(k, 1) / max(n, 1)) ** (1.0 / ndim) * 0.6
    cell = max(cell, float(ext[:ndim].max()) / 256.0, 1e-300)
    nc = np.maximum(np.ceil(ext / cell).astype(np.int64), 1)
    if periodic:  # cells must tile the box exactly
        nc[:ndim] = np.maximum(np.floor(L[:ndim] / cell).astype(np.int64), 1)
        cell = float(np.min(L[:ndim] / nc[:ndim]))
        cellv = L[:ndim] / nc[:ndim]
    else:
        cellv = np.full(ndim, cell)
    order, start, full, idx3 = _cells_v(pos, ndim, cellv, lo, nc)
    return _kth_distance(pos, order, start, full, idx3, float(np.min(cellv)), int(k), L, periodic)


def _cells_v(pos, ndim, cellv, lo, nc):
    idx = np.floor((pos[:, :ndim] - lo[:ndim]) / cellv[None, :]).astype(np.int64)
    idx = np.clip(idx, 0, nc[:ndim] - 1)
    key = idx[:, 0].copy()
    for d in range(1, ndim):
        key = key * nc[d] + idx[:, d]
    order = np.argsort(key, kind="stable")
    ncell = int(np.prod(nc[:ndim]))
    start = np.searchsorted(key[order], np.arange(ncell + 1)).astype(np.int64)
    full = np.ones(3, dtype=np.int64)
    full[:ndim] = nc[:ndim]
    idx3 = np.zeros((pos.shape[0], 3), dtype=np.int64)
    idx3[:, :ndim] = idx
    return order.astype(np.int64), start, full, idx3


@njit(parallel=True, cache=True)
def _repulsion(pos, order, start, nc, idx3, radius, box):
    n = pos.shape[0]
    disp = np.zeros((n, 3))
    for i in prange(n):
        ax, nx = _axis_range(idx3[i, 0], 1, nc[0], True)
        ay, ny = _axis_range(idx3[i, 1], 1, nc[1], True)
        az, nz = _axis_range(idx3[i, 2], 1, nc[2], True)
        for a in range(nx):
            cx = (ax + a) % nc[0]
            for b in range(ny):
                cy = (ay + b) % nc[1]
                for c in range(nz):
                    cz = (az + c) % nc[2]
                    f = _flat(cx, cy, cz, nc)
                    for q in range(start[f], start[f + 1]):
                        j = order[q]
                        if j == i:
                            continue
                        dv = np.zeros(3)
                        r2 = 0.0
                        for d in range(3):
                            dx = pos[i, d] - pos[j, d]
                            if box[d] > 0:
                                dx -= box[d] * np.round(dx / box[d])
                            dv[d] = dx
                            r2 += dx * dx
                        if r2 < radius * radius and r2 > 0.0:
                            r = math.sqrt(r2)
                            w = (1.0 - r / radius) ** 2
                            for d in range(3):
                                disp[i, d] += w * dv[d] / r
    return disp


def glass_box(n: int, box, ndim: int, rng: np.random.Generator, n_iter: int = 30) -> np.ndarray:
    """A cheap glass: random points in a periodic box relaxed by a short-range repulsion.

    Each iteration moves every point by ``step * sum_j (1 - r/R)^2 r_hat_ij`` over the
    neighbours within R ~ 2 mean spacings (a softened 'Coulomb' relaxation, cf. White 1994's
    glass); the step shrinks from 0.2 to 0.05 of the spacing.  The result has no lattice
    directions and a density noise of a few per cent.
    """
    L = np.zeros(3)
    L[:ndim] = np.asarray(box, dtype=np.float64)[:ndim]
    pos = random_box(n, L, ndim, rng)
    spacing = (float(np.prod(L[:ndim])) / n) ** (1.0 / ndim)
    radius = 2.0 * spacing
    nc = np.ones(3, dtype=np.int64)
    nc[:ndim] = np.maximum(np.floor(L[:ndim] / radius).astype(np.int64), 1)
    cellv = L[:ndim] / nc[:ndim]
    lo = -0.5 * L
    for it in range(n_iter):
        order, start, full, idx3 = _cells_v(pos, ndim, cellv, lo, nc)
        disp = _repulsion(pos, order, start, full, idx3, radius, L)
        norm = np.sqrt(np.sum(disp * disp, axis=1))
        scale = np.median(norm) + 1e-300
        step = spacing * (0.2 - 0.15 * it / max(n_iter - 1, 1))
        disp *= step / scale
        # limit any single move to half a spacing
        big = np.sqrt(np.sum(disp * disp, axis=1)) > 0.5 * spacing
        disp[big] *= (0.5 * spacing / np.sqrt(np.sum(disp[big] ** 2, axis=1)))[:, None]
        pos = pos + disp
        pos[:, :ndim] -= L[:ndim] * np.round(pos[:, :ndim] / L[:ndim])
    if ndim == 2:
        pos[:, 2] = 0.0
    return pos


# -------------------------------------------------------------------------------- balls
def _ball_volume(ndim: int) -> float:
    return 4.0 / 3.0 * math.pi if ndim == 3 else math.pi


def fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly equal-area points on the unit sphere (golden-angle spiral; Gonzalez 2010)."""
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    s = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def _own_shell_pull(m: int, m_direct: int = 3000) -> float:
    """Radial pull of a Fibonacci shell of m points on one of its own points, in units of
    G (one point's mass) / R^2, averaged over the points:  S = <sum_j 1 / (4 sin(psi_ij / 2))>
    (psi_ij the angle between points i and j).  A smooth shell gives m / 2 (half its
    mass); a discrete one a little less, S ~ m / 2 - c sqrt(m), because the point's own
    cell is empty.  Direct sum for m <= m_direct, else the fitted c from m_direct."""
    if m <= 1:
        return 0.0
    mm = min(m, m_direct)
    p = fibonacci_sphere(mm)
    tot = 0.0
    for a in range(0, mm, 500):  # chunks of rows (memory), not a loop over particles
        blk = p[a:a + 500]
        d2 = np.sum((blk[:, None, :] - p[None, :, :]) ** 2, axis=2)  # chord^2 = 4 sin^2(psi/2)
        rows = np.arange(blk.shape[0])
        d2[rows, a + rows] = np.inf  # no self pair
        tot += float(np.sum(0.5 / np.sqrt(d2)))  # 1 / (4 sin(psi/2)) = 1 / (2 chord)
    S = tot / mm
    if m == mm:
        return S
    c = (0.5 * mm - S) / math.sqrt(mm)
    return 0.5 * m - c * math.sqrt(m)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    a, b, c, d = q / np.linalg.norm(q)
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def shells_ball(n: int, rng: np.random.Generator, radius: float = 1.0) -> np.ndarray:
    """Exactly n points of a uniform ball on concentric spherical shells (3D).

    Shells are about one mean spacing d = R (4 pi / 3 n)^(1/3) apart; shell k holds the
    n_k points of the slab [(k-1) d', k d'] (largest remainders, so sum n_k = n), placed as
    a Fibonacci sphere under a random rotation (seeded), at the radius where the mass
    inside it plus half of its own mass is the uniform-sphere value:

        r_k = R ((N_<k + n_k / 2) / n)^(1/3).

    A point on a thin shell feels half the shell's own mass (shell theorem), so every
    particle feels G M(<r) / r^2 with M(<r) = M (r/R)^3 to within the shells' graininess:
    the whole ball, surface included, falls together in a cold collapse.  A lattice ball
    does not: its surface particles sit on nearly tangent lattice planes that pull them
    only sideways, a deficit ~ 0.75 d / R (4% at n = 3e4) that makes the outer radii lag.
    """
    if n <= 0:
        return np.zeros((0, 3))
    d = (4.0 * math.pi / (3.0 * n)) ** (1.0 / 3.0)
    K = max(1, int(round(1.0 / d)))
    edges = np.linspace(0.0, 1.0, K + 1) ** 3 * n
    ideal = np.diff(edges)
    nk = np.floor(ideal).astype(np.int64)
    short = n - int(nk.sum())
    if short > 0:
        nk[np.argsort(-(ideal - nk), kind="stable")[:short]] += 1
    out = np.empty((n, 3))
    below = 0
    o = 0
    for k in range(K):  # a loop over shells (~ n^(1/3) of them), not particles
        m = int(nk[k])
        if m == 0:
            continue
        rk = radius * ((below + _own_shell_pull(m)) / n) ** (1.0 / 3.0)
        pts = fibonacci_sphere(m) @ _random_rotation(rng).T if m > 1 else rng.normal(size=(1, 3))
        pts /= np.linalg.norm(pts, axis=1)[:, None]
        out[o:o + m] = rk * pts
        o += m
        below += m
    return out


def ball(n: int, ndim: int, placement: str, rng: np.random.Generator, radius: float = 1.0) -> np.ndarray:
    """Exactly n points filling the ball (disc) of ``radius`` uniformly.

    ``shells``: concentric Fibonacci shells (see :func:`shells_ball`), 3D only.
    Lattice and glass: a block of the pattern with number density n / V_ball is cut to the
    n points closest to the centre (ties broken by a fixed order), so the outline is a
    sphere to within a spacing.
    """
    if placement == "random":
        return random_ball(n, ndim, rng, radius)
    if placement == "shells":
        if ndim != 3:
            raise ValueError("placement 'shells' is 3D only (the shell theorem): use close_packed in 2D")
        return shells_ball(n, rng, radius)
    if placement not in PLACEMENTS:
        raise ValueError(f"unknown placement '{placement}': choose one of {', '.join(PLACEMENTS)}")
    # block of side 2.3 R holds (2.3^d / V_ball) n points at the ball's density
    side = 2.3
    n_block = int(math.ceil(n * side ** ndim / _ball_volume(ndim)))
    box = np.array([side, side, side if ndim == 3 else 0.0])
    if placement == "glass":
        pts = glass_box(n_block, box, ndim, rng)
    else:
        kind = "cubic" if placement == "lattice" else placement
        pts = lattice_in_box(n_block, box, ndim, kind)
        # shift by a fraction of a spacing so no point sits exactly at the centre
        pts[:, :ndim] += 1e-3 * (side ** ndim / n_block) ** (1.0 / ndim)
    # rescale so the point density is exactly n / V_ball
    dens = pts.shape[0] / side ** ndim
    pts *= (dens / (n / _ball_volume(ndim))) ** (1.0 / ndim)
    r = np.sqrt(np.sum(pts * pts, axis=1))
    keep = np.argsort(np.round(r, 12), kind="stable")[:n]
    out = pts[keep] * radius
    if ndim == 2:
        out[:, 2] = 0.0
    return np.ascontiguousarray(out)


def stretch_map(pos_unit: np.ndarray, r_grid: np.ndarray, m_grid: np.ndarray, ndim: int = 3) -> np.ndarray:
    """Radially stretch a uniform unit ball to the cumulative mass profile ``m_grid(r_grid)``.

    Herant (1994) / Price (2004): a point at r0 (uniform ball, r0 <= ~1) has enclosed mass
    fraction q = r0^d; it moves to r = M^-1(q M(R)) along its own direction (inverse by
    linear interpolation on the monotonic table).  ``m_grid`` need not be normalised.
    """
    r0 = np.sqrt(np.sum(pos_unit * pos_unit, axis=1))
    q = np.minimum(r0, 1.0) ** ndim
    frac = np.asarray(m_grid, dtype=np.float64) / float(m_grid[-1])
    r_new = np.interp(q, frac, r_grid)
    scale = np.where(r0 > 0, r_new / np.where(r0 > 0, r0, 1.0), 0.0)
    return pos_unit * scale[:, None]


def cumulative_mass(rho, R: float, ndim: int = 3, n_grid: int = 4096):
    """(r, M(r)) table of a radial density rho(r) (vectorised callable) on [0, R].

    3D: dM = 4 pi r^2 rho dr; 2D: dM = 2 pi r Sigma dr (rho is then a surface density).
    Midpoint-rule cells on a grid refined towards the centre (r ~ x^2).
    """
    x = np.linspace(0.0, 1.0, n_grid + 1)
    r = R * x * x
    rm = 0.5 * (r[1:] + r[:-1])
    shell = 4.0 * math.pi * rm ** 2 if ndim == 3 else 2.0 * math.pi * rm
    dm = shell * rho(rm) * np.diff(r)
    return r, np.concatenate([[0.0], np.cumsum(dm)])


# ------------------------------------------------------------------------------- helpers
def recentre(pos: np.ndarray, vel: np.ndarray, mass: np.ndarray, ndim: int = 3):
    """Shift to the centre-of-mass frame: COM at the origin and at rest (in place)."""
    M = mass.sum()
    pos[:, :ndim] -= (mass[:, None] * pos[:, :ndim]).sum(axis=0) / M
    vel[:, :ndim] -= (mass[:, None] * vel[:, :ndim]).sum(axis=0) / M
    return pos, vel


def smoothing_guess(pos: np.ndarray, n_neighbours: float, ndim: int, box=None) -> np.ndarray:
    """Initial support radius H: distance to the n_neighbours-th nearest particle."""
    k = max(2, int(round(n_neighbours)))
    return kth_neighbour_distance(pos, k, ndim, box)


def n_neighbours(ctx, default: float = 50.0) -> float:
    """physics.hydro.n_neighbours from the scenario context (default if absent)."""
    try:
        return float((ctx.physics or {}).get("hydro", {}).get("n_neighbours", default))
    except AttributeError:
        return default


def potential_energy_direct(pos: np.ndarray, mass: np.ndarray, G: float, eps: float = 0.0) -> float:
    """-G sum_{i<j} m_i m_j / sqrt(r_ij^2 + eps^2), direct double sum in row blocks (numpy)."""
    n = pos.shape[0]
    tot = 0.0
    blk = max(1, 4_000_000 // max(n, 1))
    for a in range(0, n, blk):
        b = min(n, a + blk)
        d = pos[a:b, None, :] - pos[None, :, :]
        r = np.sqrt(np.sum(d * d, axis=2) + eps * eps)
        ii = np.arange(a, b)[:, None]
        jj = np.arange(n)[None, :]
        w = np.where(jj > ii, mass[a:b, None] * mass[None, :] / np.where(r > 0, r, 1.0), 0.0)
        tot += w.sum()
    return -G * tot


def make_gas(pos, vel, mass, u, ctx, box=None, h=None, remove_bulk=True):
    """Finish a gas set-up: z = 0 in 2D, centre of mass at rest (at the origin unless
    periodic), an initial support-radius guess, and a ParticleState."""
    from sphsim.state import ParticleState
    ndim = ctx.ndim
    pos = np.array(pos, dtype=np.float64)
    vel = np.array(vel, dtype=np.float64)
    n = pos.shape[0]
    mass = np.broadcast_to(np.asarray(mass, dtype=np.float64), (n,)).copy()
    if ndim == 2:
        pos[:, 2] = 0.0
        vel[:, 2] = 0.0
    if box is None:
        recentre(pos, vel, mass, ndim)
    elif remove_bulk:  # periodic: only remove the bulk velocity
        vel[:, :ndim] -= (mass[:, None] * vel[:, :ndim]).sum(axis=0) / mass.sum()
    if h is None:
        h = smoothing_guess(pos, n_neighbours(ctx, 50.0 if ndim == 3 else 20.0), ndim, box)
    return ParticleState.from_arrays(pos, vel, mass, u=np.broadcast_to(u, (n,)).copy(), h=h)
