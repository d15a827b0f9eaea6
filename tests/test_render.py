"""Tests of sphsim.render: projections, slices, particles mode, frames, movies, CLI errors."""
from __future__ import annotations

import os

import numba
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from sphsim.io.snapshot import write_snapshot
from sphsim.render import interpolate as I
from sphsim.render.camera import basis, make_camera, parse_center, parse_rotate
from sphsim.render.commands import movie_cmd, plot_cmd, render_cmd
from sphsim.render.frames import RenderOptions, limits_note, plan_render, scale_bar, time_label
from sphsim.render.particles import colour, disc_map, particle_map
from sphsim.state import ParticleState, SinkState
from sphsim.units import Units, make_units

app = typer.Typer()
app.command("render")(render_cmd)
app.command("movie")(movie_cmd)
app.command("plot")(plot_cmd)
runner = CliRunner()


# ------------------------------------------------------------------ synthetic data
def plummer(n, seed=1, rmax=10.0):
    """Plummer sphere M = a = 1 with H = 2.4 (m/rho)^(1/3) from the analytic density."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(0, 1, 3 * n)
    r = 1.0 / np.sqrt(X ** (-2.0 / 3.0) - 1.0)
    r = r[r < rmax][:n]
    mu = rng.uniform(-1, 1, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - mu ** 2)
    pos = np.stack([r * s * np.cos(phi), r * s * np.sin(phi), r * mu], axis=1)
    m = np.full(n, 1.0 / n)
    rho = 3.0 / (4 * np.pi) * (1 + r ** 2) ** -2.5
    H = 2.4 * (m / rho) ** (1.0 / 3.0)
    return pos, m, rho, H


def lattice(nx, ny, nz, spacing, rho0, hfac=2.6):
    """Cubic lattice with cell centres in [0, n*spacing); H = hfac * spacing."""
    g = np.stack(np.meshgrid((np.arange(nx) + 0.5) * spacing, (np.arange(ny) + 0.5) * spacing,
                             (np.arange(nz) + 0.5) * spacing, indexing="ij"), axis=-1).reshape(-1, 3)
    n = g.shape[0]
    m = np.full(n, rho0 * spacing ** 3)
    return g, m, np.full(n, rho0), np.full(n, hfac * spacing)


def make_gas(pos, m, rho, H, u=None, vel=None):
    n = pos.shape[0]
    gas = ParticleState.from_arrays(pos, np.zeros((n, 3)) if vel is None else vel, m,
                                    u=np.full(n, 1.0) if u is None else u, h=H)
    gas.rho[:] = rho
    gas.P[:] = (2.0 / 3.0) * rho * gas.u
    return gas


def write(path, gas, time=0.0, sinks=None, units=None, ndim=3):
    write_snapshot(str(path), time, gas, sinks, units or Units(), ndim, "test", "cubic_spline", "", 0.0)


def make_run(tmp_path, n_snap=3, n=3000, units=None, sinks=False):
    """A run directory with n_snap snapshots of a slowly contracting Plummer sphere."""
    d = tmp_path / "run"
    (d / "snapshots").mkdir(parents=True)
    pos, m, rho, H = plummer(n)
    for k in range(n_snap):
        f = 1.0 - 0.2 * k / max(n_snap - 1, 1)
        s = None
        if sinks:
            s = SinkState.empty(0)
            s.append([0.1, 0.0, 0.0], [0, 0, 0], 0.01, 99, 0.05)
        write(d / "snapshots" / f"snapshot_{k:04d}.hdf5", make_gas(pos * f, m, rho / f ** 3, H * f),
              time=0.1 * k, sinks=s, units=units)
    return d


# ------------------------------------------------------------------ interpolation
def test_kernel_column_tables_normalised():
    for k in I.kernel_names():
        for nd in (2, 3):
            wn, F = I.kernel_tables(k, nd)
            u = np.linspace(0, 1, I.NTAB + 1)
            # int_0^1 F(s) 2 pi s ds = pi int_0^1 F du
            assert abs(np.trapezoid(F, u) * np.pi - 1) < 1e-5, (k, nd)
    # M4: F(0) = 3 / (2 pi h^2) with h = H/2  ->  6/pi per H^2
    assert I.kernel_tables("cubic_spline", 3)[1][0] == pytest.approx(6.0 / np.pi, rel=1e-9)


def test_projection_conserves_mass_in_field():
    pos, m, rho, H = plummer(20000)
    # field holding everything: sum of pixels x pixel area = total mass
    R = 1.01 * np.max(np.abs(pos[:, :2]) + H[:, None])
    img, ext = I.project(pos[:, 0], pos[:, 1], H, m, (-R, R, -R, R), 200)
    dx = (ext[1] - ext[0]) / img.shape[1]
    assert abs(img.sum() * dx * dx - m.sum()) < 1e-5
    # a sub-field: the gas mass whose centres lie inside it, to 1%
    L = 1.5
    img, ext = I.project(pos[:, 0], pos[:, 1], H, m, (-L, L, -L, L), 128)
    dx = (ext[1] - ext[0]) / img.shape[1]
    inside = (np.abs(pos[:, 0]) < L) & (np.abs(pos[:, 1]) < L)
    assert abs(img.sum() * dx * dx / m[inside].sum() - 1) < 0.01


@pytest.mark.parametrize("H", [1e-4, 0.03, 0.2, 3.0, 17.0, 40.0])
def test_projection_exact_mass_any_particle_size(H):
    """A particle of any size deposits its mass (exactly when smaller than 4 pixels, to
    < 7e-5 otherwise); half of it across an edge."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, y = rng.uniform(-5, 5, 2)
        img, ext = I.project([x], [y], [H], [2.0], (-100, 100, -100, 100), 50)
        assert img.sum() * (200 / 50) ** 2 == pytest.approx(2.0, rel=1e-12 if H < 16 else 7e-5)
    # straddling the left edge of the field symmetrically: half the mass inside
    img, ext = I.project([-100.0], [0.0], [H * 1e-3 + 5.0], [1.0], (-100, 100, -100, 100), 50)
    assert img.sum() * 16 == pytest.approx(0.5, abs=2e-3)


def test_uniform_slab_column_density():
    rho0, sp, nz = 2.5, 0.1, 6
    pos, m, rho, H = lattice(40, 40, nz, sp, rho0)
    img, ext = I.project(pos[:, 0], pos[:, 1], H, m, (1.0, 3.0, 1.0, 3.0), 100)
    col = rho0 * nz * sp
    assert np.max(np.abs(img / col - 1)) < 0.01
    # density-weighted projection of a constant equals it
    wavg, _ = I.project(pos[:, 0], pos[:, 1], H, m, (1.0, 3.0, 1.0, 3.0), 64, values=np.full(len(m), 7.0))
    assert np.allclose(wavg, 7.0, rtol=1e-12)
    # seen edge-on (along y), the slab's column is rho0 * (its extent along y) inside it
    from sphsim.render.camera import View
    v = View(center=np.array([2.0, 2.0, 0.3]), width=1.0, height=0.2, e=basis("y"))
    u_, w_, _ = v.project(pos)
    img, _ = I.project(u_, w_, H, m, v.extent, 50)
    assert abs(np.median(img) / (rho0 * 40 * sp) - 1) < 0.01


def test_slice_of_uniform_box_gives_density():
    rho0, sp = 1.7, 0.1
    pos, m, rho, H = lattice(24, 24, 24, sp, rho0)
    for z0 in (1.2, 1.23):
        img, _ = I.slice_(pos[:, 0], pos[:, 1], pos[:, 2] - z0, H, m, rho, (0.8, 1.6, 0.8, 1.6), 64)
        assert np.max(np.abs(img / rho0 - 1)) < 0.01
    u = np.full(len(m), 3.0)
    img, _ = I.slice_(pos[:, 0], pos[:, 1], pos[:, 2] - 1.2, H, m, rho, (0.8, 1.6, 0.8, 1.6), 32, values=u)
    assert np.allclose(img, 3.0, rtol=1e-12)


def test_two_d_surface_density():
    sp, sig0 = 0.05, 0.8
    g = np.stack(np.meshgrid((np.arange(60) + 0.5) * sp, (np.arange(60) + 0.5) * sp, indexing="ij"), -1).reshape(-1, 2)
    m = np.full(len(g), sig0 * sp * sp)
    img, _ = I.project(g[:, 0], g[:, 1], np.full(len(g), 2.6 * sp), m, (0.8, 2.2, 0.8, 2.2), 80, ndim=2)
    assert np.max(np.abs(img / sig0 - 1)) < 0.01


def test_images_identical_for_any_thread_count():
    pos, m, rho, H = plummer(5000)
    nt = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a, _ = I.project(pos[:, 0], pos[:, 1], H, m, (-2, 2, -2, 2), 96, values=rho)
        s1, _ = I.slice_(pos[:, 0], pos[:, 1], pos[:, 2], H, m, rho, (-2, 2, -2, 2), 96)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        b, _ = I.project(pos[:, 0], pos[:, 1], H, m, (-2, 2, -2, 2), 96, values=rho)
        s2, _ = I.slice_(pos[:, 0], pos[:, 1], pos[:, 2], H, m, rho, (-2, 2, -2, 2), 96)
    finally:
        numba.set_num_threads(nt)
    assert np.array_equal(a, b) and np.array_equal(s1, s2)


def test_image_orientation_and_shape():
    # one particle in the upper-left quadrant -> high rows (row 0 at the bottom), low columns
    img, ext = I.project([-0.5], [0.5], [0.2], [1.0], (-1, 1, -0.5, 1), 60)
    assert img.shape == (45, 60)
    iy, ix = np.unravel_index(np.argmax(img), img.shape)
    assert ix < 30 and iy > 22
    with pytest.raises(ValueError, match="width"):
        I.project([0.0], [0.0], [1.0], [1.0], (1, 1, 0, 1), 10)


# ------------------------------------------------------------------ camera
def test_camera_views():
    assert list(parse_center("1,2,3")) == [1, 2, 3]
    assert parse_center("Densest") == "densest"
    with pytest.raises(ValueError, match="--center"):
        parse_center("middle")
    assert parse_rotate("0:90") == (0.0, 90.0)
    with pytest.raises(ValueError, match="--rotate"):
        parse_rotate("a:b")
    for ax in "xyz":
        e = basis(ax, 30.0)
        assert np.allclose(e @ e.T, np.eye(3))
        assert np.linalg.det(e) == pytest.approx(1.0)
    assert np.allclose(basis("y") @ np.array([0.0, 0.0, 1.0]), [0, 1, 0])  # z is up seen along y
    cam = make_camera("0,0,0", 8.0, "z", None, 0.5)

    class S:  # minimal snapshot stand-in
        ndim = 3
    views = [cam.view(S, k, 5) for k in range(5)]
    w = [v.width for v in views]
    assert w[0] == 8.0 and w[-1] == pytest.approx(0.5)
    assert np.allclose(np.diff(np.log(w)), np.log(0.5 / 8.0) / 4)


def test_centre_follows_densest_and_sink(tmp_path):
    pos, m, rho, H = plummer(2000)
    pos = pos + np.array([5.0, -3.0, 1.0])
    gas = make_gas(pos, m, rho, H)
    sinks = SinkState.empty(0)
    sinks.append([1.0, 2.0, 3.0], [0, 0, 0], 0.5, 7, 0.01)
    sinks.append([4.0, 2.0, 3.0], [0, 0, 0], 0.8, 8, 0.01)
    write(tmp_path / "s.hdf5", gas, sinks=sinks)
    from sphsim.io.snapshot import read_snapshot
    from sphsim.render.camera import find_center
    snap = read_snapshot(str(tmp_path / "s.hdf5"))
    # densest: the mass-weighted centre of the densest 1% (>= 32): the Plummer centre
    c = find_center(snap, "densest")
    assert np.linalg.norm(c - [5.0, -3.0, 1.0]) < 0.05, c
    assert np.allclose(find_center(snap, "sink"), [4, 2, 3])
    com = (np.sum(m[:, None] * pos, 0) + 0.5 * np.array([1, 2, 3]) + 0.8 * np.array([4, 2, 3])) / (m.sum() + 1.3)
    assert np.allclose(find_center(snap, "com"), com)
    # in a periodic box (BoxSize > 0) "com" is the box centre, even when the gas streams
    rng = np.random.default_rng(3)
    box = rng.uniform(-0.5, 0.5, (4000, 3))
    m2 = np.where(box[:, 0] > 0, 3.0, 1.0) / 4000
    write_snapshot(str(tmp_path / "p.hdf5"), 0.0, make_gas(box, m2, np.ones(4000), np.full(4000, 0.05)), None,
                   Units(), 3, "test", "cubic_spline", "", 1.0)
    c = find_center(read_snapshot(str(tmp_path / "p.hdf5")), "com")
    assert np.allclose(c, 0.0, atol=2e-3)   # the mass-weighted centre would sit at x = +0.125


def test_centre_is_steady_in_a_uniform_cloud_before_a_sink_forms(tmp_path):
    """In a near-uniform cloud the densest particle is an arbitrary one anywhere in it (an
    audit's --center sink movie jumped by ~1000 au between frames); 'sink' without a sink is
    the centre of mass, and 'densest' the centre of the densest 1%, both near the centre."""
    from sphsim.io.snapshot import read_snapshot
    from sphsim.render.camera import find_center
    rng = np.random.default_rng(5)
    for k in range(3):
        x = rng.uniform(-1, 1, (20000, 3))
        x = x[(x ** 2).sum(1) < 1][:4000] + np.array([2.0, 0.0, 0.0])
        rho = 1.0 + 0.05 * rng.standard_normal(4000)
        write(tmp_path / f"u{k}.hdf5", make_gas(x, np.full(4000, 1 / 4000), rho, np.full(4000, 0.2)))
        snap = read_snapshot(str(tmp_path / f"u{k}.hdf5"))
        assert np.linalg.norm(find_center(snap, "sink") - [2.0, 0, 0]) < 0.05
        assert np.linalg.norm(find_center(snap, "densest") - [2.0, 0, 0]) < 0.25


# ------------------------------------------------------------------ particles mode
def test_particles_mode_seed_colouring_and_depth_order():
    # the seed's colour map: red at the lowest density, yellow at the highest, green rising
    c = colour([1.0, 10.0, 100.0], 1.0, 100.0)
    assert np.allclose(c[0, :3], [1, 0, 0], atol=1e-2)
    assert np.allclose(c[2, :3], [1, 1, 0], atol=1e-2)
    assert 0.4 < c[1, 1] < 0.6 and c[1, 2] == 0 and c[1, 0] == 1
    # two overlapping discs: the nearer (larger depth) one is drawn on top
    img, owner, ext = disc_map([0.0, 0.1], [0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [5.0, 9.0], (-1, 1, -1, 1), 40)
    assert img[20, 21] == 9.0 and owner[20, 21] == 1
    img, owner, _ = disc_map([0.0, 0.1], [0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [5.0, 9.0], (-1, 1, -1, 1), 40)
    assert img[20, 21] == 5.0
    # disc radius H/2; tiny particles still show in one pixel
    assert img[20, 20 + 12] == 0.0 and img[20, 20 + 8] > 0
    img, _, _ = disc_map([0.33], [0.0], [0.0], [1e-6], [3.0], (-1, 1, -1, 1), 40)
    assert np.count_nonzero(img) == 1
    # 3D: solid spheres of radius H/2 cut by the plane d = 0; a sphere entirely in front is not drawn
    img, _ = particle_map([0.0, 0.0, 0.5], [0.0, 0.0, 0.0], [0.3, 2.0, 0.0], [1.0, 1.0, 0.4], [2.0, 8.0, 4.0],
                          (-1, 1, -1, 1), 40, ndim=3)
    assert img[20, 20] == 2.0 and 8.0 not in img and img[20, 30] == 4.0
    assert img[20, 11] == 0.0 and img[20, 13] == 2.0   # cut radius sqrt(0.25 - 0.09) = 0.4


def test_particles_frame_red_to_yellow(tmp_path):
    import imageio.v2 as iio
    # a dense clump in the lower left, a diffuse clump in the upper right
    rng = np.random.default_rng(2)
    a = rng.normal([-1, -1, 0], 0.1, (300, 3))
    b = rng.normal([1, 1, 0], 0.1, (300, 3))
    pos = np.vstack([a, b])
    rho = np.r_[np.full(300, 100.0), np.full(300, 1.0)]
    gas = make_gas(pos, np.full(600, 1e-3), rho, np.full(600, 0.1))
    write(tmp_path / "snap_0000.hdf5", gas)
    out = tmp_path / "fr"
    r = runner.invoke(app, ["render", str(tmp_path / "snap_0000.hdf5"), "--out", str(out), "--mode", "particles",
                            "--resolution", "100", "--width", "4", "--center", "0,0,0"])
    assert r.exit_code == 0, r.output
    png = iio.imread(out / "frame_0000.png")[..., :3].astype(float) / 255
    # image occupies the left 100x100 pixels; row 0 of the PNG is the top
    dense = png[100 - 25, 25]    # world (-1, -1)
    thin = png[100 - 75, 75]     # world (1, 1)
    assert np.allclose(dense, [1, 1, 0], atol=0.05)
    assert np.allclose(thin, [1, 0, 0], atol=0.05)
    assert np.allclose(png[50, 50], [0, 0, 0], atol=0.05)  # background black


# ------------------------------------------------------------------ frames, CLI, movie
def test_render_writes_frames_and_data(tmp_path):
    d = make_run(tmp_path, n_snap=3, units=make_units({"length": "au", "mass": "msun", "time": "yr"}), sinks=True)
    r = runner.invoke(app, ["render", str(d), "--resolution", "64", "--data", "--center", "0,0,0", "--width", "6"])
    assert r.exit_code == 0, r.output
    for k in range(3):
        assert (d / "frames" / f"frame_{k:04d}.png").exists()
        z = np.load(d / "frames" / f"frame_{k:04d}.npz")
        assert z["image"].shape == (64, 64)
        assert np.allclose(z["extent"], [-3, 3, -3, 3])
        assert float(z["time"]) == pytest.approx(0.1 * k)
        # the map is in the run's units (Msun/au^2): the field holds ~ the Plummer mass within it
        assert 0.5 < z["image"].sum() * (6 / 64) ** 2 < 1.0
    # colour limits are fixed for the run and cover first and last frames
    opts = RenderOptions(resolution=64, center="0,0,0", width=6.0)
    plan = plan_render(str(d), None, opts)
    assert plan.limits[0] < plan.limits[1]
    assert "au$^{-2}$" in plan.label and "g cm" in plan.second[1]
    z = np.load(d / "frames" / "frame_0000.npz")
    assert str(z["units"]) == "msun/au^2"
    # slice and a density-weighted projection of temperature, zoom and rotation
    for extra in (["--mode", "slice"], ["--quantity", "temperature", "--rotate", "0:90", "--zoom-to", "1"],
                  ["--mode", "projection", "--quantity", "speed", "--axis", "x", "--cmap", "gray", "--jobs", "2"]):
        r = runner.invoke(app, ["render", str(d), "--resolution", "48", "--out", str(tmp_path / "o"), *extra])
        assert r.exit_code == 0, (extra, r.output)


def test_movie_frame_count_equals_snapshots(tmp_path):
    import imageio.v2 as iio
    d = make_run(tmp_path, n_snap=4)
    # frames of the run already there with the same options: kept, only missing ones rendered
    r = runner.invoke(app, ["render", str(d), "--resolution", "40"])
    assert r.exit_code == 0, r.output
    os.remove(d / "frames" / "frame_0002.png")
    kept = os.path.getmtime(d / "frames" / "frame_0001.png")
    r = runner.invoke(app, ["movie", str(d), "--resolution", "40", "--fps", "5"])
    assert r.exit_code == 0, r.output
    assert os.path.getmtime(d / "frames" / "frame_0001.png") == kept
    assert (d / "frames" / "frame_0002.png").exists()
    rd = iio.get_reader(str(d / "movie.mp4"))
    try:
        assert rd.count_frames() == 4
        fr = rd.get_data(0)
        assert fr.shape[0] % 2 == 0 and fr.shape[1] % 2 == 0
    finally:
        rd.close()


def test_movie_keeps_one_colour_scale_and_one_view(tmp_path):
    """Frames already there are kept only when they were rendered with the options asked
    for; frames added for new snapshots (an extended run) get the old frames' colour
    limits; other options (here --width) or frames without a state file are rendered again."""
    import json
    import shutil
    from sphsim.render.frames import STATE_FILE
    d = make_run(tmp_path, n_snap=4)
    last = d / "snapshots" / "snapshot_0003.hdf5"
    shutil.move(last, tmp_path / "later.hdf5")       # the run so far: 3 snapshots
    r = runner.invoke(app, ["movie", str(d), "--resolution", "40"])
    assert r.exit_code == 0, r.output
    st = json.loads((d / "frames" / STATE_FILE).read_text())
    times = {k: os.path.getmtime(d / "frames" / f"frame_{k:04d}.png") for k in range(3)}
    shutil.move(tmp_path / "later.hdf5", last)       # the run was extended
    r = runner.invoke(app, ["movie", str(d), "--resolution", "40"])
    assert r.exit_code == 0, r.output
    assert all(os.path.getmtime(d / "frames" / f"frame_{k:04d}.png") == t for k, t in times.items())
    assert (d / "frames" / "frame_0003.png").exists()
    assert json.loads((d / "frames" / STATE_FILE).read_text())["limits"] == st["limits"]
    # the whole run's own limits differ (the last snapshot is the densest): kept fixed above
    assert plan_render(str(d), None, RenderOptions(resolution=40)).limits[1] != st["limits"][1]
    r = runner.invoke(app, ["movie", str(d), "--resolution", "40", "--width", "3"])
    assert r.exit_code == 0, r.output
    assert "rendering all 4 again" in r.output
    assert all(os.path.getmtime(d / "frames" / f"frame_{k:04d}.png") > t for k, t in times.items())
    assert json.loads((d / "frames" / STATE_FILE).read_text())["options"]["width"] == 3.0
    os.remove(d / "frames" / STATE_FILE)             # frames of an older sphsim: no state
    r = runner.invoke(app, ["movie", str(d), "--resolution", "40", "--width", "3"])
    assert r.exit_code == 0 and "no render.json" in r.output, r.output


def test_colour_bar_in_the_run_units_with_a_physical_second_scale():
    """INTERFACE.md: the colour bar is in the run's units (as the --data maps are); a second
    scale gives cgs (or Msun pc^-2 for pc / kpc runs) where the run has physical units."""
    from sphsim.render.frames import display_units
    au = make_units({"length": "au", "mass": "msun", "time": "yr"})
    f, lab, (f2, lab2) = display_units(au, "column_density", "projection", 3)
    assert f == 1.0 and "M$_\\odot$ au$^{-2}$" in lab and "g cm$^{-2}$" in lab2
    assert f2 == pytest.approx(1.988409870698051e33 / 1.495978707e13 ** 2)
    f, lab, (f2, lab2) = display_units(au, "density", "slice", 3)
    assert "au$^{-3}$" in lab and f2 == pytest.approx(1.988409870698051e33 / 1.495978707e13 ** 3)
    f, lab, (f2, lab2) = display_units(au, "speed", "slice", 3)
    assert "au yr$^{-1}$" in lab and f2 == pytest.approx(1.495978707e13 / 3.15576e7 / 1e5) and "km" in lab2
    kpc = make_units({"length": "kpc", "mass": "msun", "time": "Myr"})
    f, lab, (f2, lab2) = display_units(kpc, "column_density", "projection", 3)
    assert "kpc$^{-2}$" in lab and "pc$^{-2}$" in lab2 and f2 == pytest.approx(1e-6)
    assert display_units(au, "temperature", "slice", 3) == (1.0, "temperature [K]", None)
    assert display_units(Units(), "column_density", "projection", 3) == (1.0, "column density [code units]", None)
    cgs = make_units({"length": "cm", "mass": "g", "time": "s"})
    assert display_units(cgs, "density", "slice", 3)[2] is None   # the run's units are cgs


def test_unwritable_out_paths_exit_2_before_rendering(tmp_path):
    d = make_run(tmp_path, n_snap=2)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for args in (["movie", str(d), "--out", str(blocker / "m.mp4")], ["render", str(d), "--out", str(blocker / "f")],
                 ["movie", str(d), "--out", str(tmp_path)]):
        r = runner.invoke(app, [*args, "--resolution", "32"])
        assert r.exit_code == 2, (args, r.output)
        assert "Traceback" not in r.output and ("a_file" in r.output or "is a directory" in r.output), r.output
    assert not (d / "frames").exists()   # the movie's bad --out was found before any frame


def test_labels():
    au = make_units({"length": "au", "mass": "msun", "time": "yr"})
    assert time_label(2.5e4, au) == "t = 25 kyr"
    assert time_label(3e6, au) == "t = 3 Myr"
    assert time_label(0.25, Units()) == "t = 0.25"
    L, lab = scale_bar(1000.0, au)
    assert lab == "200 au" and L == pytest.approx(200.0)
    pc = make_units({"length": "pc", "mass": "msun", "time": "Myr"})
    assert scale_bar(10.0, pc)[1] == "2 pc"
    assert scale_bar(20000.0, pc)[1] == "2 kpc"


@pytest.mark.parametrize("case", ["missing", "truncated", "not_hdf5", "no_gas", "empty_dir"])
def test_bad_files_exit_2(tmp_path, case):
    import h5py
    d = make_run(tmp_path, n_snap=1, n=200)
    f = d / "snapshots" / "snapshot_0000.hdf5"
    target = str(f)
    if case == "missing":
        target = str(tmp_path / "nope.hdf5")
    elif case == "truncated":
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 3])
    elif case == "not_hdf5":
        f.write_text("hello")
    elif case == "no_gas":
        with h5py.File(f, "w") as h:
            h.create_group("Header")
    elif case == "empty_dir":
        target = str(tmp_path / "emptydir")
        os.mkdir(target)
    r = runner.invoke(app, ["render", target, "--resolution", "32"])
    assert r.exit_code == 2
    out = r.output
    assert "Traceback" not in out
    assert os.path.basename(target) in out


@pytest.mark.parametrize("args,word", [(["--mode", "fancy"], "--mode"), (["--quantity", "mass"], "--quantity"),
                                       (["--center", "here"], "--center"), (["--axis", "w"], "--axis"),
                                       (["--cmap", "nosuchmap"], "--cmap"), (["--resolution", "1"], "--resolution"),
                                       (["--width", "-1"], "--width"), (["--vmin", "5", "--vmax", "1"], "--vmax"),
                                       (["--mode", "slice", "--quantity", "column_density"], "column_density"),
                                       (["--rotate", "x"], "--rotate"), (["--center", "1,2"], "--center"),
                                       (["--mu", "0"], "--mu"), (["--aspect", "0"], "--aspect"),
                                       (["--aspect", "nan"], "--aspect"),
                                       (["--aspect", "20", "--resolution", "100"], "px across")])
def test_bad_options_exit_2(tmp_path, args, word):
    d = make_run(tmp_path, n_snap=1, n=200)
    r = runner.invoke(app, ["render", str(d), "--resolution", "32", *args] if "--resolution" not in args
                      else ["render", str(d), *args])
    assert r.exit_code == 2, r.output
    assert word in r.output and "Traceback" not in r.output


@pytest.mark.slow  # sarracen JIT-compiles its kernels on every run (~1.5 min)
def test_matches_sarracen_if_installed():
    """Bench extra: same column density as sarracen (median relative difference < 2%)."""
    sarracen = pytest.importorskip("sarracen")
    import pandas as pd
    pos, m, rho, H = plummer(5000)
    img, _ = I.project(pos[:, 0], pos[:, 1], H, m, (-2, 2, -2, 2), 64)
    sdf = sarracen.SarracenDataFrame(pd.DataFrame({"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2], "h": H / 2,
                                                   "rho": rho, "m": m}), params={"hfact": 1.2})
    sdf.kernel = sarracen.kernels.CubicSplineKernel()
    ref = sarracen.interpolate.interpolate_3d_proj(sdf, "rho", x_pixels=64, y_pixels=64, xlim=(-2, 2),
                                                   ylim=(-2, 2), normalize=False, backend="cpu")
    both = (img > 0) & (ref > 0)
    assert np.median(np.abs(img[both] / ref[both] - 1)) < 0.02


def test_colour_limits_given_and_linear(tmp_path):
    d = make_run(tmp_path, n_snap=2, n=500)
    plan = plan_render(str(d), None, RenderOptions(resolution=32, vmin=1e-3, vmax=2.0))
    assert plan.limits == (1e-3, 2.0) and plan.opts.log
    plan = plan_render(str(d), None, RenderOptions(resolution=32, vmin=0.0, vmax=2.0))
    assert plan.limits == (0.0, 2.0) and not plan.opts.log
    r = runner.invoke(app, ["render", str(d), "--resolution", "32", "--vmin", "0", "--vmax", "2"])
    assert r.exit_code == 0, r.output
    # automatic limits are the same for every frame whichever frames are rendered
    a = plan_render(str(d), None, RenderOptions(resolution=32)).limits
    b = plan_render(str(d), None, RenderOptions(resolution=32), only=[1]).limits
    assert a == b and a[0] < a[1]


def test_colour_bar_tick_labels_under_two_decades():
    """A log colour bar spanning under two decades labels 1, 2, 5 x 10^k (the default would
    label one tick or none): plain numbers from 0.01 to 1000, mathtext powers outside."""
    from sphsim.render.frames import _tick_label
    assert [_tick_label(v) for v in (0.2, 0.5, 1.0, 2.0, 5.0, 200.0)] == ["0.2", "0.5", "1", "2", "5", "200"]
    assert _tick_label(2e-5) == r"$2\times10^{-5}$" and _tick_label(1e4) == r"$10^{4}$"
    assert _tick_label(0.0) == ""


def test_every_physics_kernel_is_known_to_the_renderer():
    """A snapshot names its kernel (physics.hydro.kernel); the renderer falls back to the
    cubic spline for names it does not know, so every physics kernel must be one of its
    names (the quintic runs were rendered with the cubic spline before)."""
    from sphsim.physics.kernels import KERNELS
    from sphsim.render.interpolate import kernel_names
    assert set(KERNELS) <= set(kernel_names())


def test_colour_bar_ticks_in_a_narrow_range_differ():
    """Under a factor 4 the bar gets linear ticks labelled with enough digits to differ (an audit
    saw '4 x 10^-7' three times on a 3e-7 .. 5.5e-7 bar)."""
    from sphsim.render.frames import _tick_label
    labels = [_tick_label(v, d=1) for v in (3.5e-7, 4e-7, 4.5e-7)]
    assert labels == [r"$3.5\times10^{-7}$", r"$4.0\times10^{-7}$", r"$4.5\times10^{-7}$"]
    assert len({_tick_label(v, d=1) for v in (1.2, 1.4, 1.6, 1.8)}) == 4


def test_movie_rejects_bad_fps_and_non_mp4_out(tmp_path):
    d = make_run(tmp_path, n_snap=2, n=200)
    for fps in ("inf", "0.01", "1000"):
        r = runner.invoke(app, ["movie", str(d), "--resolution", "32", "--fps", fps])
        assert r.exit_code == 2 and "--fps" in r.output and "Traceback" not in r.output, r.output
    r = runner.invoke(app, ["movie", str(d), "--resolution", "32", "--out", str(tmp_path / "m.gif")])
    assert r.exit_code == 2 and ".mp4" in r.output, r.output


def _periodic_box_snapshot(path, n=16, L=1.0):
    pos, m, rho, H = lattice(n, n, n, L / n, 1.0, hfac=2.6)
    pos = pos - 0.5 * L
    write_snapshot(str(path), 0.0, make_gas(pos, m, rho, H), None, Units(), 3, "test", "cubic_spline", "",
                   L, periodic_box=np.array([L, L, L]))


def test_periodic_box_renders_to_its_edges(tmp_path):
    """A uniform periodic box (rho = 1, L = 1): the column density is L rho = 1 at every pixel,
    the edges included (the particles' periodic images fill them; before, it fell to 0 over one
    H and the auto colour limits spanned four decades), and the default view is the box."""
    from sphsim.io.snapshot import read_snapshot
    from sphsim.render.frames import compute_map
    f = tmp_path / "box.hdf5"
    _periodic_box_snapshot(f)
    snap = read_snapshot(str(f))
    for mode, q in (("projection", "column_density"), ("slice", "density")):
        opts = RenderOptions(mode=mode, quantity=q, resolution=64)
        opts.validate()
        cam = make_camera("com")
        cam.setup(snap)
        assert cam.width == pytest.approx(1.0) and cam.aspect == 1.0
        img, ext = compute_map(snap, cam.view(snap, 0, 1), opts)
        assert ext == pytest.approx((-0.5, 0.5, -0.5, 0.5))
        assert np.all(np.abs(img - 1.0) < 0.02), (mode, img.min(), img.max())


def test_temperature_is_mu_mh_p_over_rho_k_for_an_isothermal_gas(tmp_path):
    """T = mu m_H P / (rho k_B): for an isothermal gas with c_s = 0.2 km/s that is 11.53 K at mu =
    2.38 whatever u holds (the map used (gamma - 1) u: 15 K where the gas was at 26 K)."""
    from sphsim.io.snapshot import read_snapshot
    from sphsim.render.frames import particle_values
    from sphsim.units import K_BOLTZMANN, M_PROTON
    au = make_units({"length": "au", "mass": "msun", "time": "yr"})
    pos, m, rho, H = plummer(500)
    gas = make_gas(pos, m, rho, H, u=np.full(500, 123.0))
    cs = 0.2e5 / au.U_v   # 0.2 km/s in au/yr
    gas.P[:] = cs ** 2 * gas.rho
    write(tmp_path / "iso.hdf5", gas, units=au)
    snap = read_snapshot(str(tmp_path / "iso.hdf5"))
    T = 2.38 * M_PROTON * 0.2e5 ** 2 / K_BOLTZMANN
    assert T == pytest.approx(11.53, rel=1e-3)
    np.testing.assert_allclose(particle_values(snap, "temperature"), T, rtol=1e-10)
    np.testing.assert_allclose(particle_values(snap, "temperature", 0.6), T * 0.6 / 2.38, rtol=1e-10)


def test_zoom_schedule_is_rendered_again_when_the_run_grows(tmp_path):
    """Frame k of a --zoom-to schedule depends on the frame count: after the run gains a
    snapshot, the movie renders every frame again instead of appending a frame that zooms out."""
    d = make_run(tmp_path, n_snap=3, n=300)
    args = ["movie", str(d), "--resolution", "32", "--width", "4", "--zoom-to", "1", "--data"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    pos, m, rho, H = plummer(300)
    write(d / "snapshots" / "snapshot_0003.hdf5", make_gas(pos * 0.7, m, rho / 0.343, H * 0.7), time=0.3)
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "schedule over 3 frames" in r.output
    w = [float(np.diff(np.load(d / "frames" / f"frame_{k:04d}.npz")["extent"][:2])[0]) for k in range(4)]
    assert np.all(np.diff(w) < 0) and w[-1] == pytest.approx(1.0), w


def test_axes_names_follow_the_view_and_the_option_renders(tmp_path):
    from sphsim.render.camera import View
    from sphsim.render.frames import axis_names
    for axis, names in (("z", ["x", "y"]), ("y", ["x", "z"]), ("x", ["y", "z"])):
        assert axis_names(View(np.zeros(3), 1.0, 1.0, basis(axis))) == names
    assert axis_names(View(np.zeros(3), 1.0, 1.0, basis("z", 30.0))) == ["u", "y"]
    d = make_run(tmp_path, n_snap=1, n=300)
    r = runner.invoke(app, ["render", str(d), "--resolution", "128", "--axes", "--axis", "y"])
    assert r.exit_code == 0, r.output
    import json
    assert json.load(open(d / "frames" / "render.json"))["options"]["axes"] is True


def test_colour_limits_outside_all_data_are_noted(tmp_path):
    """A --vmin above every pixel gives frames of the colour map's bottom colour only, and a
    --vmax below every pixel saturated ones: the command says so, naming the data's range."""
    d = make_run(tmp_path, n_snap=2, n=500)
    notes = []
    plan = plan_render(str(d), None, RenderOptions(resolution=32), note=notes.append)
    lo, hi = plan.limits
    assert notes == []   # automatic limits meet the data
    plan_render(str(d), None, RenderOptions(resolution=32, vmin=hi * 100), note=notes.append)
    assert len(notes) == 1 and "--vmin" in notes[0] and "lower --vmin" in notes[0]
    notes.clear()
    # (a map's kernel tails reach far below its auto floor: the saturated case on a given range)
    o = RenderOptions(resolution=32, vmin=1e-6, vmax=1e-3)
    assert "saturated" in limits_note((2e-3, 5.0), (1e-6, 1e-3), o, "Msun au^-2")
    assert limits_note((5e-4, 5.0), (1e-6, 1e-3), o, "") is None
    plan_render(str(d), None, RenderOptions(resolution=32, vmin=lo, vmax=hi), note=notes.append)
    assert notes == []
    r = runner.invoke(app, ["render", str(d), "--resolution", "32", "--vmin", f"{hi * 100:g}"])
    assert r.exit_code == 0 and "lies above the data" in r.output, r.output


def test_aspect_option_and_elongated_3d_data(tmp_path):
    """--aspect sets height / width and the default width then fits the data in that frame;
    3D data much longer than wide (an open tube) keep their shape, round clouds stay square."""
    from sphsim.io.snapshot import read_snapshot
    from sphsim.render.frames import compute_map
    d = make_run(tmp_path, n_snap=1, n=1000)
    snap = read_snapshot(str(d / "snapshots" / "snapshot_0000.hdf5"))
    cam = make_camera("com")
    cam.setup(snap)
    assert cam.aspect == 1.0                                   # a round Plummer cloud
    for a in (0.5625, 2.0):
        cam16 = make_camera("com", aspect=a)
        cam16.setup(snap)
        v = cam16.view(snap, 0, 1)
        assert v.height == pytest.approx(a * v.width)
        q = snap.gas.pos - v.center
        ru = np.max(np.abs(q[:, 0]) + snap.gas.h)
        rv = np.max(np.abs(q[:, 1]) + snap.gas.h)
        assert v.width >= 2 * ru * (1 - 1e-12) and v.height >= 2 * rv * (1 - 1e-12)   # the cloud fits
        assert min(v.width / (2 * ru), v.height / (2 * rv)) == pytest.approx(1.0)       # and fills it
        opts = RenderOptions(resolution=64, aspect=a)
        opts.validate()
        img, _ = compute_map(snap, v, opts)
        assert img.shape == ((64, round(64 / a)) if a > 1 else (round(64 * a), 64))
    # an open 3D tube, 40 x 4 x 4 spacings: its own aspect (clipped at 1:4), not a square
    pos, m, rho, H = lattice(40, 4, 4, 0.05, 1.0)
    tube = tmp_path / "tube"
    tube.mkdir()
    write(str(tube / "snapshot_0000.hdf5"), make_gas(pos, m, rho, H))
    cam = make_camera("com")
    cam.setup(read_snapshot(str(tube / "snapshot_0000.hdf5")))
    assert 0.25 <= cam.aspect < 0.35
    r = runner.invoke(app, ["render", str(tube), "--resolution", "64", "--aspect", "0.5", "--data"])
    assert r.exit_code == 0, r.output
    import imageio.v3 as iio
    assert np.load(str(tube / "frames" / "frame_0000.npz"))["image"].shape == (32, 64)
    # a map under 128 rows gets a band below it for the labels (the frame is 128 rows)
    assert iio.imread(str(tube / "frames" / "frame_0000.png")).shape[0] == 128


@pytest.mark.parametrize("res", [64, 400])
def test_small_and_flat_frames_keep_time_scale_and_colour_bar_labels(tmp_path, monkeypatch, res):
    """Frames with fewer than 128 rows of map (small, or flat as a Sod tube at 400 x 100)
    still carry the time label, the scale bar's length and the colour-bar label (they had
    been dropped), in a band below the map."""
    import matplotlib.figure
    pos, m, rho, H = lattice(40, 4, 4, 0.05, 1.0)
    tube = tmp_path / "tube"
    tube.mkdir()
    write(str(tube / "snapshot_0000.hdf5"), make_gas(pos, m, rho, H))
    texts = []
    orig = matplotlib.figure.Figure.savefig

    def spy(fig, *a, **k):
        texts.extend(t.get_text() for t in fig.texts)
        texts.extend(ax.get_ylabel() for ax in fig.axes)
        return orig(fig, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    r = runner.invoke(app, ["render", str(tube), "--resolution", str(res), "--aspect", "0.25"])
    assert r.exit_code == 0, r.output
    assert any(t.startswith("t = ") and "bar: " in t for t in texts), texts
    assert any("density" in t for t in texts), texts


@pytest.mark.parametrize("aspect,res", [(0.5625, 256), (1.0, 128), (2.0, 256), (1.0, 2048), (3.0, 300), (0.2, 500)])
def test_axes_labels_do_not_overlap(tmp_path, monkeypatch, aspect, res):
    """--axes: no two texts of the map (tick labels, axis names, time label) overlap, in flat,
    tall, small and large frames (the labels had crowded at small and large sizes)."""
    import matplotlib.figure
    d = make_run(tmp_path, n_snap=1, n=500)
    boxes = []
    orig = matplotlib.figure.Figure.savefig

    def spy(fig, *a, **k):
        r = fig.canvas.get_renderer()
        ax = fig.axes[0]
        boxes.extend(t.get_window_extent(r) for t in ax.texts if t.get_text())
        return orig(fig, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    from sphsim.render.frames import render
    render(str(d), str(tmp_path / "f"), RenderOptions(resolution=res, aspect=aspect, axes=True), progress=False)
    assert len(boxes) >= 5   # time label, two axis names, ticks on both axes
    for i in range(len(boxes)):
        for j in range(i):
            assert not boxes[i].overlaps(boxes[j]), (ax_text := (i, j, boxes[i], boxes[j]))


def test_accretion_sphere_is_drawn_where_it_is_larger_than_the_marker(tmp_path, monkeypatch):
    """A sink's accretion radius is drawn as a dotted circle of that radius (in the run's
    units) when it spans more than the marker; a small one shows the marker only."""
    import matplotlib.figure
    from matplotlib.patches import Circle
    from sphsim.render.frames import render
    circles = []
    orig = matplotlib.figure.Figure.savefig

    def spy(fig, *a, **k):
        circles.extend(p for p in fig.axes[0].patches if isinstance(p, Circle))
        return orig(fig, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    for racc, want in ((1.5, 1), (0.01, 0)):
        circles.clear()
        d = tmp_path / f"r{racc}"
        d.mkdir()
        pos, m, rho, H = plummer(500)
        s = SinkState.empty(0)
        s.append([0.5, 0.0, 0.0], [0, 0, 0], 0.1, 7, racc)
        write(d / "snapshot_0000.hdf5", make_gas(pos, m, rho, H), sinks=s)
        render(str(d), str(d / "f"), RenderOptions(resolution=256, width=20.0, center="0,0,0"), progress=False)
        assert len(circles) == want
        if want:
            assert circles[0].get_radius() == pytest.approx(racc) and circles[0].center == pytest.approx((0.5, 0.0))
