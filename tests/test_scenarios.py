"""Initial-condition generators: stated masses, centre of mass, energy ratios, profiles,
reproducibility, 2D flatness, and the ready configs (small N, fast)."""
from __future__ import annotations

import glob
import math
import os

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sphsim.config import load_config
from sphsim.scenarios import placement as pl
from sphsim.scenarios.base import ScenarioContext, all_scenarios, get_scenario
from sphsim.units import make_units

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AU = make_units({"length": "au", "mass": "msun", "time": "yr"})
KPC = make_units({"length": "kpc", "mass": "msun", "time": "Myr"})
CODE = make_units("code")
HALO = {"type": "hernquist", "mass": 1.0e12, "a": 30.0}


def make(name, ndim=3, seed=1, physics=None, **kw):
    sc = get_scenario(name)
    units = KPC if name == "galaxy" else (AU if sc.category == "astro" else CODE)
    phys = {"hydro": {"n_neighbours": 50 if ndim == 3 else 20}}
    if name == "galaxy":
        phys["external_potential"] = HALO
    phys.update(physics or {})
    ctx = ScenarioContext(ndim=ndim, units=units, G=units.G, rng=np.random.default_rng(seed), physics=phys)
    kw.setdefault("n_particles", 1500)
    return sc.generate(sc.params(seed=seed, **kw), ctx), units


STATED_MASS = {"boss_bodenheimer": 1.0, "colliding_clouds": 2.0, "evrard": 1.0, "galaxy": 1e10,
               "plummer": 1.0, "polytrope": 1.0, "protostar": 1.0, "uniform_sphere": 1.0,
               "sedov": 1.0, "kelvin_helmholtz": 1.5, "sod": (1.0 + 0.125) * 1.0 * 0.01}
DIM = {"kelvin_helmholtz": 2}


def test_registry_lists_every_generator():
    names = set(all_scenarios())
    assert set(STATED_MASS) <= names
    for name, sc in all_scenarios().items():
        assert sc.description and sc.category in ("astro", "test", "input")
        for key, f in sc.params.model_fields.items():
            assert f.description, f"{name}.{key} has no description"


@pytest.mark.parametrize("name", sorted(STATED_MASS))
def test_mass_centre_of_mass_and_h(name):
    ic, _ = make(name, DIM.get(name, 3))
    g = ic.gas
    M = g.mass.sum()
    assert M == pytest.approx(STATED_MASS[name], rel=1e-9)
    assert np.all(g.mass > 0) and np.all(np.isfinite(g.pos)) and np.all(g.h > 0)
    p = (g.mass[:, None] * g.vel).sum(0) / M
    vscale = np.sqrt((g.mass * (g.vel ** 2).sum(1)).sum() / M) + 1e-30
    if name != "kelvin_helmholtz":  # KH keeps the standard set-up's net x momentum
        assert np.abs(p).max() < 1e-10 * max(vscale, 1e-10) + 1e-14
    if ic.box_size is None:
        com = (g.mass[:, None] * g.pos).sum(0) / M
        assert np.abs(com).max() < 1e-10 * np.abs(g.pos).max()
    else:
        L = np.asarray(ic.box_size)
        nd = DIM.get(name, 3)
        assert np.all(np.abs(g.pos[:, :nd]) <= 0.5 * L[:nd] + 1e-12)
    # no two particles coincident
    d, _ = cKDTree(g.pos).query(g.pos, k=2)
    assert d[:, 1].min() > 1e-8 * np.abs(g.pos).max()


@pytest.mark.parametrize("name", ["protostar", "galaxy", "plummer", "uniform_sphere", "colliding_clouds"])
def test_same_seed_same_particles(name):
    kw = {"placement": "glass"} if name in ("protostar", "uniform_sphere") else {}
    a, _ = make(name, seed=3, n_particles=800, **kw)
    b, _ = make(name, seed=3, n_particles=800, **kw)
    for f in ("pos", "vel", "mass", "u", "h"):
        assert np.array_equal(getattr(a.gas, f), getattr(b.gas, f)), f
    if name in ("plummer", "protostar", "uniform_sphere"):  # random draws: another seed differs
        c, _ = make(name, seed=4, n_particles=800, **kw)
        assert not np.array_equal(a.gas.pos, c.gas.pos)


@pytest.mark.parametrize("name,kw", [("protostar", {}), ("uniform_sphere", {"placement": "close_packed"}),
                                     ("galaxy", {}), ("kelvin_helmholtz", {}), ("sod", {}), ("sedov", {})])
def test_2d_variants_are_flat(name, kw):
    ic, _ = make(name, 2, **kw)
    assert np.all(ic.gas.pos[:, 2] == 0.0) and np.all(ic.gas.vel[:, 2] == 0.0)


def _ratios(g, G):
    W = pl.potential_energy_direct(g.pos, g.mass, G)
    ekin = 0.5 * np.sum(g.mass * np.sum(g.vel ** 2, axis=1))
    eth = np.sum(g.mass * g.u)
    return eth / abs(W), ekin / abs(W), W


@pytest.mark.parametrize("profile", ["uniform", "centrally_condensed"])
def test_protostar_energy_ratios_and_rotation(profile):
    ic, u = make("protostar", n_particles=3000, alpha_therm=0.3, beta_rot=0.1, profile=profile)
    g = ic.gas
    a, b, W = _ratios(g, u.G)
    assert a == pytest.approx(0.3, rel=0.01)
    assert b == pytest.approx(0.1, rel=0.01)
    if profile == "uniform":
        assert W == pytest.approx(-0.6 * u.G / 1000.0, rel=0.01)
    # solid-body rotation about +z: v = Omega z x r; L = Omega (-I_xz, -I_yz, I_zz)
    L = np.sum(g.mass[:, None] * np.cross(g.pos, g.vel), axis=0)
    assert L[2] > 0 and abs(L[0]) < 0.01 * L[2] and abs(L[1]) < 0.01 * L[2]
    omega = g.vel[:, 1] / np.where(np.abs(g.pos[:, 0]) > 1, g.pos[:, 0], np.nan)
    assert np.nanstd(omega) < 1e-8 * np.nanmean(omega)
    assert np.all(np.abs(g.vel[:, 2]) == 0)


def test_protostar_2d_ratios_exact():
    ic, u = make("protostar", 2, n_particles=2000, alpha_therm=0.25, beta_rot=0.12)
    a, b, _ = _ratios(ic.gas, u.G)
    assert a == pytest.approx(0.25, rel=1e-6) and b == pytest.approx(0.12, rel=1e-6)


def test_centrally_condensed_profile():
    ic, _ = make("protostar", n_particles=4000, profile="centrally_condensed", core_radius=0.25)
    r = np.sort(np.linalg.norm(ic.gas.pos, axis=1)) / 1000.0
    # M(<r) ~ r - c atan(r/c) for rho ~ 1/(1+(r/c)^2)
    c = 0.25
    m = lambda x: x - c * np.arctan(x / c)
    for x in (0.2, 0.5, 0.8):
        assert np.searchsorted(r, x) / r.size == pytest.approx(m(x) / m(1.0), abs=0.02)


def test_boss_bodenheimer_numbers_and_perturbation():
    from sphsim.scenarios.boss_bodenheimer import Params, derived
    d = derived(Params(), AU)
    assert d["radius"] * AU.U_L == pytest.approx(5e16, rel=1e-12)
    assert d["cs"] * AU.U_v == pytest.approx(1.66e4, rel=0.01)       # 0.166 km/s
    assert d["t_ff"] * AU.U_t == pytest.approx(1.078e12, rel=0.005)  # s
    assert d["rho_crit"] * AU.U_rho == pytest.approx(1e-14, rel=1e-12)
    for A in (0.1, 0.5):
        ic, u = make("boss_bodenheimer", n_particles=3000, perturbation_amplitude=A)
        g = ic.gas
        phi = np.arctan2(g.pos[:, 1], g.pos[:, 0])
        # rho ~ 1 + A cos 2 phi  =>  <cos 2 phi> = A / 2 over equal-mass particles
        assert np.mean(np.cos(2 * phi)) == pytest.approx(A / 2, abs=0.01)
        a, b, _ = _ratios(g, u.G)
        if A == 0.1:
            assert a == pytest.approx(0.26, rel=0.015) and b == pytest.approx(0.16, rel=0.015)


def test_colliding_clouds_orbit():
    ic, u = make("colliding_clouds", n_particles=3000, mass_2=0.5, relative_velocity=0.4,
                 impact_parameter=500.0, separation=2600.0, radius_2=800.0)
    g = ic.gas
    left = np.arange(g.n) < 2000  # cloud 1 comes first: 1.0 / (1.5 / 3000) particles
    m1, m2 = g.mass[left].sum(), g.mass[~left].sum()
    assert m1 == pytest.approx(1.0, rel=1e-9) and m2 == pytest.approx(0.5, rel=1e-9)
    x1 = (g.mass[left, None] * g.pos[left]).sum(0) / m1
    x2 = (g.mass[~left, None] * g.pos[~left]).sum(0) / m2
    v1 = (g.mass[left, None] * g.vel[left]).sum(0) / m1
    v2 = (g.mass[~left, None] * g.vel[~left]).sum(0) / m2
    assert (x2 - x1)[0] == pytest.approx(2600.0, rel=1e-6)
    assert (x2 - x1)[1] == pytest.approx(500.0, rel=1e-6)
    assert (v1 - v2)[0] == pytest.approx(0.4, rel=1e-9)
    mu = m1 * m2 / (m1 + m2)
    L = np.sum(g.mass[:, None] * np.cross(g.pos, g.vel), axis=0)
    assert abs(L[2]) == pytest.approx(mu * 0.4 * 500.0, rel=1e-6)
    assert np.all(g.u == g.u[0])  # one common temperature
    with pytest.raises(ValueError, match="separation"):
        make("colliding_clouds", separation=1500.0)


def test_galaxy_sub_centrifugal_rotation():
    ic, u = make("galaxy", n_particles=3000, rotation_fraction=0.6)
    g = ic.gas
    R = np.hypot(g.pos[:, 0], g.pos[:, 1])
    r = np.linalg.norm(g.pos, axis=1)
    vphi = (g.pos[:, 0] * g.vel[:, 1] - g.pos[:, 1] * g.vel[:, 0]) / R
    M, a = HALO["mass"], HALO["a"]
    menc = 1e10 * np.minimum(r / 20.0, 1.0) ** 3
    vc = np.sqrt(R * (u.G * M * R / (r * (r + a) ** 2) + u.G * menc * R / r ** 3))
    sel = R > 1.0
    assert np.allclose(vphi[sel] / vc[sel], 0.6, rtol=2e-3)  # up to the COM-velocity removal
    assert np.all(vphi[sel] > 0)
    # circular speed at 20 kpc in the midplane ~ 186 km/s
    assert math.sqrt(u.G * M * 20 / 50 ** 2) / (1e5 / u.U_v) == pytest.approx(186, rel=0.01)


def test_evrard_profile_and_energy():
    ic, u = make("evrard", n_particles=3000)
    g = ic.gas
    r = np.sort(np.linalg.norm(g.pos, axis=1))
    for x in (0.25, 0.5, 0.75):  # M(<r) = r^2
        assert np.searchsorted(r, x) / r.size == pytest.approx(x * x, abs=0.01)
    a, _, W = _ratios(g, 1.0)
    assert W == pytest.approx(-2.0 / 3.0, rel=0.015)
    assert W + np.sum(g.mass * g.u) == pytest.approx(-0.6167, rel=0.015)
    assert np.all(g.u == 0.05)


def test_polytrope_profile():
    from sphsim.scenarios.polytrope import enclosed_mass
    ic, _ = make("polytrope", n_particles=3000)
    g = ic.gas
    r = np.sort(np.linalg.norm(g.pos, axis=1))
    for x in (0.3, 0.5, 0.8):
        assert np.searchsorted(r, x) / r.size == pytest.approx(enclosed_mass(x), abs=0.01)
    assert enclosed_mass(1.0) == pytest.approx(1.0)
    # u = K rho with K = 2/pi, rho_c = pi/4: centre u = 0.5
    assert g.u.max() == pytest.approx(0.5, rel=0.02)


def test_plummer_equilibrium():
    ic, _ = make("plummer", n_particles=4000)
    g = ic.gas
    W = pl.potential_energy_direct(g.pos, g.mass, 1.0)
    K = 0.5 * np.sum(g.mass * np.sum(g.vel ** 2, axis=1))
    assert 2 * K / abs(W) == pytest.approx(1.0, abs=0.08)
    assert K + W == pytest.approx(-3 * math.pi / 64, rel=0.08)
    rh = np.median(np.linalg.norm(g.pos, axis=1))
    assert rh == pytest.approx(1.0 / math.sqrt(2 ** (2 / 3) - 1), rel=0.06)  # 1.305 a


def test_sod_states():
    ic, _ = make("sod", n_particles=2500)
    g = ic.gas
    assert ic.box_size == (2.0, 0.1, 0.1)
    left = g.pos[:, 0] < 0
    m = g.mass[0]
    assert np.all(g.mass == m)
    assert left.sum() * m / 0.01 == pytest.approx(1.0, rel=1e-9)       # rho_left * volume 1 x 0.01
    assert (~left).sum() * m / 0.01 == pytest.approx(0.125, rel=1e-9)
    gam = 5.0 / 3.0
    assert np.allclose((gam - 1) * 1.0 * g.u[left], 1.0) and np.allclose((gam - 1) * 0.125 * g.u[~left], 0.1)
    assert np.all(np.abs(g.vel) == 0)


def test_sedov_energy():
    ic, _ = make("sedov", n_particles=3000)
    g = ic.gas
    eth = np.sum(g.mass * g.u)
    amb = 1e-6 / (2.0 / 3.0)
    assert eth - amb * g.mass.sum() == pytest.approx(1.0, rel=1e-9)
    hot = g.u > 10 * amb
    assert 1 < hot.sum() <= 60
    assert np.abs(g.pos[hot]).max() < 0.2


def test_kelvin_helmholtz_set_up():
    from sphsim.scenarios.kelvin_helmholtz import Params, profiles
    ic, _ = make("kelvin_helmholtz", 2, n_particles=4096)
    g = ic.gas
    rho, vx = profiles(g.pos[:, 1], Params())
    assert np.allclose((2.0 / 3.0) * rho * g.u, 2.5)  # uniform pressure
    assert np.allclose(g.vel[:, 0], vx)
    assert np.allclose(g.vel[:, 1], 0.01 * np.sin(4 * np.pi * g.pos[:, 0]))
    inner = np.abs(g.pos[:, 1]) < 0.2
    outer = np.abs(g.pos[:, 1]) > 0.3
    # equal masses: twice the particles per area in the dense strip
    assert (inner.sum() / 0.4) / (outer.sum() / 0.4) == pytest.approx(2.0, rel=0.05)
    with pytest.raises(ValueError, match="2D"):
        make("kelvin_helmholtz", 3)


@pytest.mark.parametrize("placement", ["cubic", "close_packed", "fcc", "random", "glass", "shells"])
def test_ball_placement_and_h_guess(placement):
    n = 3000
    x = pl.ball(n, 3, placement, np.random.default_rng(2), 2.0)
    assert x.shape == (n, 3)
    r = np.linalg.norm(x, axis=1)
    assert r.max() < 2.0 * 1.05
    # uniform: <(r/R)^3> = 1/2 (also for the shells, whose median is one shell's radius)
    assert np.mean((r / 2.0) ** 3) == pytest.approx(0.5, rel=0.02)
    h = pl.smoothing_guess(x, 50, 3)
    expect = 2.0 * (50 / n) ** (1 / 3)
    inner = r < 1.0
    assert np.median(h[inner]) == pytest.approx(expect, rel=0.1)


def test_shells_feel_the_uniform_sphere_force():
    """Concentric Fibonacci shells: every shell's mean radial force by direct summation is
    G M r / R^3 (the uniform sphere) to 2e-4 (shells >= 3), within 1.5% for the 4-point
    innermost shell; the own-shell pull tends to half the shell (shell theorem); a
    close-packed ball's outer layer feels > 2% less (the reason for the shells)."""
    from sphsim.physics.gravity import gravity_direct
    n = 8000
    for m in (1000, 3000):
        assert pl._own_shell_pull(m) == pytest.approx(0.5 * m, rel=0.05)
        assert pl._own_shell_pull(m) < 0.5 * m
    x = pl.shells_ball(n, np.random.default_rng(3), 1.0)
    assert x.shape == (n, 3)
    r = np.linalg.norm(x, axis=1)
    a, _ = gravity_direct(x, np.full(n, 1.0 / n), 1e-4, 1.0)
    ratio = -np.sum(a * x, axis=1) / r ** 2  # a_r / (G M r / R^3)
    radii = np.unique(np.round(r, 9))
    means = np.array([ratio[np.abs(r - rk) < 1e-8].mean() for rk in radii])
    assert abs(means[0] - 1.0) < 0.015 and np.all(np.abs(means[2:] - 1.0) < 2e-4), means
    xl = pl.ball(n, 3, "close_packed", np.random.default_rng(3), 1.0)
    rl = np.linalg.norm(xl, axis=1)
    al, _ = gravity_direct(xl, np.full(n, 1.0 / n), 1e-4, 1.0)
    outer = rl > np.quantile(rl, 0.99)
    assert np.mean(-np.sum(al * xl, axis=1)[outer] / rl[outer] ** 2) < 0.98
    with pytest.raises(ValueError, match="3D"):
        pl.ball(100, 2, "shells", np.random.default_rng(0))


def test_glass_is_quieter_than_random():
    L = [1.0, 1.0, 1.0]
    rng = np.random.default_rng(5)

    def noise(x):
        h = pl.smoothing_guess(x, 50, 3, box=L)
        return 3 * h.std() / h.mean()  # relative density noise
    n_rand = noise(pl.random_box(4000, np.array(L), 3, rng))
    n_glass = noise(pl.glass_box(4000, L, 3, rng))
    n_lat = noise(pl.lattice_in_box(4000, L, 3, "close_packed"))
    assert n_lat < 1e-6 < n_glass < 0.5 * n_rand


def test_stretch_map_generic_profile():
    rho = lambda r: np.exp(-r / 0.2)
    r_g, m_g = pl.cumulative_mass(rho, 1.0, 3)
    x = pl.stretch_map(pl.ball(4000, 3, "close_packed", np.random.default_rng(0), 1.0), r_g, m_g, 3)
    r = np.sort(np.linalg.norm(x, axis=1))
    for q in (0.1, 0.5, 0.9):
        assert r[int(q * r.size)] == pytest.approx(np.interp(q, m_g / m_g[-1], r_g), rel=0.03)


CONFIGS = sorted(glob.glob(os.path.join(ROOT, "configs", "*.yaml")))


@pytest.mark.parametrize("path", CONFIGS, ids=[os.path.basename(p) for p in CONFIGS])
def test_configs_resolve(path):
    cfg = load_config(path)
    assert cfg["scenario"] in all_scenarios()
    with open(path) as f:  # every key line carries a comment
        for line in f:
            s = line.strip()
            if s and not s.startswith("#") and ":" in s and s.split(":", 1)[1].strip():  # a leaf key
                assert "#" in s, f"{os.path.basename(path)}: no comment on '{s}'"


def test_config_sound_speeds_match_generators():
    from sphsim.scenarios import boss_bodenheimer as bb
    from sphsim.scenarios import protostar as ps
    for name in ("protostar", "protostar_hires", "colliding_clouds"):
        cfg = load_config(os.path.join(ROOT, "configs", f"{name}.yaml"))
        ic = cfg["initial_conditions"]
        p = ps.Params(mass=ic.get("mass", ic.get("mass_1")), radius=ic.get("radius", ic.get("radius_1")),
                      alpha_therm=ic["alpha_therm"], profile=ic["profile"])
        assert cfg["physics"]["eos"]["cs"] == pytest.approx(ps.sound_speed(p, AU.G), rel=1e-5)
    cfg = load_config(os.path.join(ROOT, "configs", "boss_bodenheimer.yaml"))
    d = bb.derived(bb.Params(**cfg["initial_conditions"]), AU)
    assert cfg["physics"]["eos"]["cs"] == pytest.approx(d["cs"], rel=1e-5)
    assert cfg["physics"]["eos"]["rho_crit"] == pytest.approx(d["rho_crit"], rel=1e-4)
    assert cfg["time"]["t_end"] == pytest.approx(1.5 * d["t_ff"], rel=1e-4)
    # 2D protostar: c_s from the particles' pair-sum E_grav
    cfg = load_config(os.path.join(ROOT, "configs", "protostar_2d.yaml"))
    ic2, _ = make("protostar", 2, n_particles=cfg["initial_conditions"]["n_particles"], alpha_therm=0.25,
                  beta_rot=0.12)
    assert cfg["physics"]["eos"]["cs"] == pytest.approx(math.sqrt(ic2.gas.u[0] / 1.5), rel=1e-5)


def test_alpha_therm_that_disagrees_with_the_eos_sound_speed_warns(tmp_path):
    """alpha_therm sets u = (3/2) c_s^2; a barotropic gas ignores u and follows physics.eos.cs,
    so a changed alpha_therm alone changes nothing (an audit's sweep over it gave identical
    runs): the run says so, and a sweep over it alone is bad input (test_config.py)."""
    from sphsim.simulation import Simulation
    from sphsim.config import unused_key
    base = ["initial_conditions.n_particles=500", "output.checkpoint_wall_s=1e9"]
    logs = {}
    for name, extra in (("same", []), ("other", ["initial_conditions.alpha_therm=0.4"])):
        cfg = load_config(os.path.join(ROOT, "configs", "protostar.yaml"), base + extra)
        sim = Simulation(cfg, str(tmp_path / name), max_steps=0, progress=False, log_stdout=False)
        assert sim.run().exit_code == 0
        logs[name] = open(tmp_path / name / "log.txt").read()
    assert "alpha_therm" not in logs["same"]
    assert "alpha_therm = 0.4 means c_s = 0.0794" in logs["other"] and "physics.eos.cs: 0.0794" in logs["other"]
    cfg = load_config(os.path.join(ROOT, "configs", "protostar.yaml"))
    assert "no effect on the dynamics" in unused_key("initial_conditions.alpha_therm", cfg)
    assert unused_key("initial_conditions.alpha_therm",
                      load_config(os.path.join(ROOT, "configs", "protostar.yaml"), ["physics.eos.type=adiabatic"])) is None
