"""The seed's look: every particle a solid disc of radius h = H/2 (the classic smoothing
length, half the kernel support), coloured from red to yellow by density, nearer particles
drawn over farther ones (depth-ordered).

The disc layer is rasterised with a depth buffer: each pixel shows the particle of largest
depth coordinate (closest to the viewer) whose disc covers the pixel centre; discs smaller
than a pixel still cover the pixel holding their centre, so every particle in the field
shows. The map holds that particle's density (0 where no disc falls) and is coloured like
the other modes, with the ``seed`` colour map (pure red (1, 0, 0) at the lowest density to
pure yellow (1, 1, 0) at the highest, on a log scale by default) and a black background.
Ties in depth go to the lower particle index, so the image does not depend on threads.

2D runs (the seed's own set-up) have no depth: there the denser particle is drawn on top.
3D runs: opaque discs would only show the cloud's outer surface, so the particles are drawn
as the seed's solid spheres (radius h = H/2) cut by the image plane through the camera
centre: a sphere at depth d shows as a disc of radius sqrt(h^2 - d^2), the one nearer to
the viewer on top where cuts overlap.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from sphsim.render.interpolate import _bands, _grid

SEED_CMAP = "seed"
DISC_RADIUS_FACTOR = 0.5   # disc radius / H


def seed_colormap():
    """Red (low density) to yellow (high density), as the seed coloured its spheres."""
    from matplotlib.colors import LinearSegmentedColormap
    cmap = LinearSegmentedColormap.from_list(SEED_CMAP, [(1.0, 0.0, 0.0), (1.0, 1.0, 0.0)], N=256)
    return cmap.with_extremes(bad=(0.0, 0.0, 0.0), under=(1.0, 0.0, 0.0), over=(1.0, 1.0, 0.0))


@njit(cache=True, parallel=True)
def _zbuffer(x, y, d, r, val, xmin, ymin, dx, nx, ny, band_rows, nbands, start, idx):
    img = np.zeros((ny, nx))
    zb = np.full((ny, nx), -np.inf)
    owner = np.full((ny, nx), -1, dtype=np.int64)
    for b in prange(nbands):
        row0 = b * band_rows
        row1 = min(row0 + band_rows, ny)
        for k in range(start[b], start[b + 1]):
            i = idx[k]
            ri = r[i]
            pcx = int(math.floor((x[i] - xmin) / dx))
            pcy = int(math.floor((y[i] - ymin) / dx))
            py0 = max(int(math.floor((y[i] - ri - ymin) / dx)), row0)
            py1 = min(int(math.floor((y[i] + ri - ymin) / dx)), row1 - 1)
            px0 = max(int(math.floor((x[i] - ri - xmin) / dx)), 0)
            px1 = min(int(math.floor((x[i] + ri - xmin) / dx)), nx - 1)
            r2 = ri * ri
            for py in range(py0, py1 + 1):
                ddy = ymin + (py + 0.5) * dx - y[i]
                for px in range(px0, px1 + 1):
                    ddx = xmin + (px + 0.5) * dx - x[i]
                    if ddx * ddx + ddy * ddy <= r2 or (px == pcx and py == pcy):
                        if d[i] > zb[py, px]:
                            zb[py, px] = d[i]
                            img[py, px] = val[i]
                            owner[py, px] = i
    return img, owner


def disc_map(u, v, depth, h, values, extent, resolution):
    """Depth-buffered disc map: ``(image, owner, extent)``; ``owner`` is the particle index
    seen at each pixel (-1 where none)."""
    ext, nx, ny, dx = _grid(extent, resolution)
    u, v, depth = (np.ascontiguousarray(a, dtype=np.float64) for a in (u, v, depth))
    r = DISC_RADIUS_FACTOR * np.ascontiguousarray(h, dtype=np.float64)
    vals = np.ascontiguousarray(values, dtype=np.float64)
    # discs smaller than a pixel: give the band search a footprint of one pixel
    r_band = np.maximum(r, 0.5 * dx)
    band_rows, nbands, start, idx = _bands(v, r_band, ext[2], dx, ny)
    img, owner = _zbuffer(u, v, depth, r, vals, ext[0], ext[2], dx, nx, ny, band_rows, nbands, start, idx)
    return img, owner, ext


def colour(values, vmin, vmax, log=True):
    """RGBA colours of densities with the seed map (for tests and the legend)."""
    from matplotlib.colors import LogNorm, Normalize
    norm = LogNorm(vmin, vmax, clip=True) if log else Normalize(vmin, vmax, clip=True)
    return seed_colormap()(norm(np.asarray(values, dtype=np.float64)))


def particle_map(u, v, depth, H, rho, extent, resolution, ndim=3):
    """The particles-mode map (see module docstring): ``(image, extent)``."""
    u, v, depth, H, rho = (np.ascontiguousarray(a, dtype=np.float64) for a in (u, v, depth, H, rho))
    if ndim == 2:
        img, _, ext = disc_map(u, v, rho, H, rho, extent, resolution)
        return img, ext
    r = DISC_RADIUS_FACTOR * H
    cut = np.abs(depth) < r
    rc = np.sqrt(np.maximum(r[cut] ** 2 - depth[cut] ** 2, 0.0))
    img, _, ext = disc_map(u[cut], v[cut], depth[cut], rc / DISC_RADIUS_FACTOR, rho[cut], extent, resolution)
    return img, ext
