"""Numerical stability at the extremes users push the code to, and 'model only what a scene needs'.

Every extreme run goes through the CLI (`python -m sphsim.cli run CFG --out DIR --quiet
--max-steps N`) with a tiny N and a step bound, and must end either with exit 0 and finite
output (diagnostics and the last snapshot) or with exit 3, a checkpoint, and a message that
names the step, the time and the particle (INTERFACE.md) -- never a hang, a traceback or
silent garbage.
"""
import csv
import glob
import math
import os
import re

import numpy as np
import pytest

from conftest import run_cli, write_yaml

# GNU OpenMP threads spin at every barrier; on an oversubscribed host that makes every
# parallel Numba region cost a scheduler slice (measured ~30 ms vs 0.5 ms). Passive waiting
# keeps these tiny runs at seconds and changes no result. Set before the OpenMP runtime
# loads (test collection), for the in-process runs too; a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "passive")
ENV = {"OMP_WAIT_POLICY": os.environ["OMP_WAIT_POLICY"]}

U_VIR = 0.3  # uniform sphere M = R = G = 1: E_grav = -3/5, virial E_therm = |E_grav| / 2 -> u = 0.3


def run_case(tmp_path, text, max_steps, *sets, quiet=True, name="case"):
    cfg = write_yaml(tmp_path / f"{name}.yaml", text)
    out = str(tmp_path / name)
    args = ["run", cfg, "--out", out, "--max-steps", str(max_steps)]
    for s in sets:
        args += ["--set", s]
    if quiet:
        args.append("--quiet")
    r = run_cli(*args, env=ENV, timeout=900)
    return r, out


def read_diag(out):
    with open(os.path.join(out, "diagnostics.csv")) as f:
        return list(csv.DictReader(f))


def last_snapshot(out):
    from sphsim.io.snapshot import read_snapshot
    snaps = sorted(glob.glob(os.path.join(out, "snapshots", "snapshot_*.hdf5")))
    assert snaps, "no snapshot written"
    return read_snapshot(snaps[-1], validate=False)


def check_outcome(r, out, allow_3=True):
    """exit 0 with finite output, or exit 3 with the documented message; returns the exit code."""
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.returncode in ((0, 3) if allow_3 else (0,)), (r.returncode, r.stdout[-2000:], r.stderr[-3000:])
    assert glob.glob(os.path.join(out, "checkpoints", "checkpoint_*.hdf5")), "no checkpoint at exit"
    rows = read_diag(out)
    assert rows
    if r.returncode == 0:
        for row in rows:
            for k in ("time", "dt", "mass", "e_kin", "e_therm", "e_pot", "e_tot", "px", "py", "pz", "lx", "ly", "lz"):
                assert math.isfinite(float(row[k])), (k, row)
        s = last_snapshot(out)
        for a in (s.gas.pos, s.gas.vel, s.gas.mass, s.gas.u, s.gas.h, s.gas.rho):
            assert np.all(np.isfinite(a))
        if s.sinks.n:
            assert np.all(np.isfinite(s.sinks.pos)) and np.all(np.isfinite(s.sinks.mass))
    else:
        msg = r.stderr
        assert "unphysical" in msg
        assert re.search(r"step \d+", msg), msg
        assert re.search(r"t = [-+0-9.eE]+", msg), msg
        assert re.search(r"particle id \d+", msg), msg
    return r.returncode


def sphere(n, u, extra=""):
    return f"""
scenario: uniform_sphere
units: code
initial_conditions: {{n_particles: {n}, internal_energy: {u}, placement: random, seed: 2}}
physics:
  gravity: {{theta: 0.7, softening: 0.01}}
  hydro: {{n_neighbours: 40}}
  eos: {{type: adiabatic, gamma: 1.6667}}
{extra}
time: {{t_end: 1.5}}
output: {{snapshot_dt: 0.25}}
"""


# ----------------------------------------------------------------------------- cold collapse
@pytest.mark.parametrize("sinks", [False, True], ids=["no_sinks", "sinks"])
def test_cold_collapse(tmp_path, sinks):
    """u = 1e-6 of virial: free fall through t_ff = 1.11 into a near-singular centre."""
    extra = ("  sinks: {enabled: true, density_threshold: 5.0, accretion_radius: 0.1, check_bound: false}"
             if sinks else "")
    r, out = run_case(tmp_path, sphere(300, 1e-6 * U_VIR, extra), 400)
    code = check_outcome(r, out)
    rows = read_diag(out)
    # it got deep into the collapse: the density grew by > 30 over the initial 0.24
    assert max(float(x["rho_max"]) for x in rows) > 30 * 0.24 or float(rows[-1]["time"]) > 1.0
    if code == 0:
        m0, m1 = float(rows[0]["mass"]), float(rows[-1]["mass"])
        assert m1 == pytest.approx(m0, rel=1e-12)  # accretion conserves gas + sink mass
        if sinks:
            assert int(rows[-1]["n_sink"]) >= 1


# ----------------------------------------------------------------------------- hot explosion
def test_hot_explosion_escapes_1e6_radii(tmp_path):
    """u = 1e3 x virial: the gas flies apart; the tree must cope with a 1e6-times larger box."""
    txt = sphere(200, 1e3 * U_VIR).replace("t_end: 1.5", "t_end: 2.0e5").replace("snapshot_dt: 0.25", "snapshot_dt: 2.0e4")
    r, out = run_case(tmp_path, txt, 3000)
    code = check_outcome(r, out, allow_3=False)
    assert code == 0
    s = last_snapshot(out)
    assert s.time == pytest.approx(2.0e5)
    rmax = np.max(np.linalg.norm(s.gas.pos, axis=1))
    assert rmax > 1e6, rmax
    rows = read_diag(out)
    # gravity is negligible against u = 300: energy is conserved by the hydro to a few 1e-3
    assert float(rows[-1]["energy_error"]) < 1e-2


# ----------------------------------------------------------------------------- gamma
@pytest.mark.parametrize("gamma", [1.0001, 3.0])
def test_gamma_extremes(tmp_path, gamma):
    txt = sphere(300, U_VIR, "").replace("gamma: 1.6667", f"gamma: {gamma}")
    r, out = run_case(tmp_path, txt, 40)
    code = check_outcome(r, out)
    if code == 0:
        rows = read_diag(out)
        assert len(rows) == 41
        # N = 300 random particles with viscosity at courant 0.3: a few 1e-2 (not gamma-specific;
        # the same set-up at gamma 5/3 gives 3.7e-2, at courant 0.1 4e-4); garbage would be O(1)
        assert float(rows[-1]["energy_error"]) < 0.1


# ----------------------------------------------------------------------------- tiny N
@pytest.mark.parametrize("n", [1, 2, 20], ids=["n1", "n2", "n20_lt_nngb"])
def test_few_particles(tmp_path, n):
    r, out = run_case(tmp_path, sphere(n, U_VIR), 20)
    code = check_outcome(r, out, allow_3=False)
    assert code == 0
    rows = read_diag(out)
    assert int(rows[-1]["n_gas"]) == n
    s = last_snapshot(out)
    assert np.all(s.gas.rho > 0) and np.all(s.gas.h > 0)
    if n == 1:  # a lone particle feels nothing and stays put
        assert np.allclose(s.gas.vel, 0.0) and np.allclose(s.gas.pos, 0.0, atol=1e-12)
    log = open(os.path.join(out, "log.txt")).read()
    assert (f"{n} gas particles are fewer than physics.hydro.n_neighbours = 40" in log) == (n < 40)


# ----------------------------------------------------------------------------- scenario: file
def _file_ic(tmp_path, pos, mass, u, h):
    from sphsim.io.snapshot import write_snapshot
    from sphsim.state import ParticleState
    from sphsim.units import make_units
    n = pos.shape[0]
    gas = ParticleState.from_arrays(pos, np.zeros((n, 3)), mass, u=u, h=h)
    path = str(tmp_path / "ic.hdf5")
    write_snapshot(path, 0.0, gas, None, make_units("code"), 3, "file", "cubic_spline", "")
    return path


def _file_cfg(path):
    return f"""
scenario: file
units: code
initial_conditions: {{path: {path}}}
physics:
  gravity: {{theta: 0.7, softening: 0.02}}
  hydro: {{n_neighbours: 40}}
  eos: {{type: adiabatic, gamma: 1.6667}}
time: {{t_end: 0.5}}
output: {{snapshot_dt: 0.1}}
"""


def test_exact_duplicate_particles(tmp_path):
    rng = np.random.default_rng(5)
    p = rng.uniform(-1, 1, (150, 3))
    p = p[np.linalg.norm(p, axis=1) < 1][:100]
    pos = np.repeat(p, 2, axis=0)  # every position twice, bit-identical
    n = pos.shape[0]
    path = _file_ic(tmp_path, pos, np.full(n, 1.0 / n), np.full(n, U_VIR), np.full(n, 0.5))
    r, out = run_case(tmp_path, _file_cfg(path), 30)
    code = check_outcome(r, out)
    if code == 0:
        rows = read_diag(out)
        assert float(rows[-1]["energy_error"]) < 1e-2


def test_mass_ratio_1e6(tmp_path):
    rng = np.random.default_rng(6)
    p = rng.uniform(-1, 1, (600, 3))
    pos = p[np.linalg.norm(p, axis=1) < 1][:300]
    n = pos.shape[0]
    m = np.where(np.arange(n) % 2 == 0, 1.0, 1e-6)
    m /= m.sum()
    path = _file_ic(tmp_path, pos, m, np.full(n, U_VIR), np.full(n, 0.5))
    r, out = run_case(tmp_path, _file_cfg(path), 30)
    code = check_outcome(r, out)
    if code == 0:
        rows = read_diag(out)
        assert float(rows[-1]["mass"]) == pytest.approx(1.0, rel=1e-12)
        assert float(rows[-1]["energy_error"]) < 1e-2


# ----------------------------------------------------------------------------- long t_end
def test_t_end_1e6_dynamical_times_bounded_by_max_steps(tmp_path):
    """t_end = 1e6 t_dyn (t_dyn ~ 1 here) ends at --max-steps with exit 0; prints active modules.
    (Snapshots every 100 t_dyn: every 0.25 would be 4e6 files, which is refused as bad input.)"""
    txt = sphere(200, U_VIR).replace("t_end: 1.5", "t_end: 1.0e6")
    r0, _ = run_case(tmp_path, txt, 25, name="many")
    assert r0.returncode == 2 and "output.snapshot_dt" in r0.stderr and "4e+06 snapshots" in r0.stderr, r0.stderr
    r, out = run_case(tmp_path, txt, 25, "output.snapshot_dt=100.0", "integrator.dt_max=0.25", quiet=False)
    check_outcome(r, out, allow_3=False)
    rows = read_diag(out)
    assert int(rows[-1]["step"]) == 25
    assert float(rows[-1]["time"]) < 1e6
    assert "active modules: gravity (tree" in r.stdout and "hydro (" in r.stdout
    assert "max-steps 25" in r.stdout


# ----------------------------------------------------------------------------- N-body Plummer
def _plummer_energy(tmp_path, n, t_end, theta=0.5):
    from sphsim.config import load_config
    from sphsim.simulation import Simulation
    cfg = load_config(os.path.join(os.path.dirname(__file__), "..", "configs", "plummer.yaml"), [
        f"initial_conditions.n_particles={n}", f"physics.gravity.theta={theta}", "physics.gravity.softening=0.05",
        f"time.t_end={t_end}", f"output.snapshot_dt={t_end}", "integrator.dt_max=0.02",
        "integrator.eta_accel=0.02", "output.checkpoint_wall_s=1e9"])
    assert not cfg["physics"]["hydro"]["enabled"]
    sim = Simulation(cfg, str(tmp_path / "plummer"), progress=False, log_stdout=False)
    res = sim.run()
    assert res.exit_code == 0, res.message
    rows = read_diag(str(tmp_path / "plummer"))
    assert float(rows[-1]["time"]) == pytest.approx(t_end)
    assert sim.forces.calls["density"] == 0 and sim.forces.calls["hydro"] == 0
    return max(float(x["energy_error"]) for x in rows)


T_CROSS = 16.0 / (3.0 * math.pi) / math.sqrt(1.0 / (2.0 * 16.0 / (3.0 * math.pi)))
# crossing time R_v / sigma, R_v = 16 a / (3 pi) the virial radius, sigma^2 = G M / (2 R_v)


@pytest.mark.slow
def test_plummer_nbody_energy_10_crossing_times(tmp_path):
    assert _plummer_energy(tmp_path, 1000, 10 * T_CROSS) < 1e-3


def test_plummer_nbody_energy_short(tmp_path):
    assert _plummer_energy(tmp_path, 400, 1.5 * T_CROSS) < 1e-3


# ----------------------------------------------------------------------------- only what is enabled
def _boom(*a, **k):
    raise AssertionError("called although the config disables it")


def _sim(tmp_path, cfg_text, name, sets=()):
    from sphsim.config import load_config
    from sphsim.simulation import Simulation
    cfg = load_config(write_yaml(tmp_path / f"{name}.yaml", cfg_text), ["output.checkpoint_wall_s=1e9", *sets])
    return Simulation(cfg, str(tmp_path / name), max_steps=5, progress=False, log_stdout=False)


def test_gravity_solver_not_called_when_gravity_off(tmp_path, monkeypatch):
    from sphsim.physics import gravity
    for fn in ("gravity_tree", "gravity_direct", "gravity_tree_at", "gravity_direct_at", "gravity"):
        monkeypatch.setattr(gravity, fn, _boom)
    for method in ("tree", "direct"):
        sim = _sim(tmp_path, sphere(200, U_VIR), f"nograv_{method}",
                   ["physics.gravity.enabled=false", f"physics.gravity.method={method}"])
        res = sim.run()
        assert res.exit_code == 0 and res.steps == 5, res.message
        assert sim.forces.calls["gravity"] == 0 and sim.forces.calls["density"] == 6
        assert "gravity" not in " ".join(sim.forces.active_modules())
        # with gravity off the gas expands under pressure alone: the potential energy is zero
        assert read_diag(sim.outdir)[-1]["e_pot"] in ("0.0", "0")


def _counting(monkeypatch, module, name):
    calls = []
    fn = getattr(module, name)

    def wrapped(*a, **k):
        calls.append(1)
        return fn(*a, **k)
    monkeypatch.setattr(module, name, wrapped)
    return calls


def test_density_and_hydro_not_called_when_hydro_off(tmp_path, monkeypatch):
    """Without hydro the steps run no density loop and no hydro; only each snapshot solves H
    and rho once, for output (so renders do not use the initial H; test_snapshot.py)."""
    from sphsim.physics import density, hydro, tree
    dens = _counting(monkeypatch, density, "compute_density")
    monkeypatch.setattr(hydro, "hydro_forces", _boom)
    sim = _sim(tmp_path, sphere(200, U_VIR), "nohydro", ["physics.hydro.enabled=false"])
    res = sim.run()
    assert res.exit_code == 0 and res.steps == 5, res.message
    assert sim.forces.calls["density"] == 0 and sim.forces.calls["hydro"] == 0
    assert sim.forces.calls["gravity"] == 6
    nsnap = len(glob.glob(os.path.join(sim.outdir, "snapshots", "snapshot_*.hdf5")))
    assert len(dens) == nsnap == 2   # t = 0 and the --max-steps stop
    # direct-summation gravity without hydro needs no tree in its steps (only at snapshots)
    trees = _counting(monkeypatch, tree, "build_tree")
    sim = _sim(tmp_path, sphere(200, U_VIR), "nohydro_direct",
               ["physics.hydro.enabled=false", "physics.gravity.method=direct"])
    res = sim.run()
    assert res.exit_code == 0 and res.steps == 5, res.message
    assert sim.forces.calls["tree"] == 0
    assert len(trees) == 2


def test_dt_min_guard_stops_with_exit_3(tmp_path):
    """A step below integrator.dt_min (the collapsing centre) stops the run: exit 3, a
    checkpoint, and a message naming step, time, particle, the quantity and a fix."""
    r, out = run_case(tmp_path, sphere(300, 1e-6 * U_VIR), 400, "integrator.dt_min=0.01")
    assert check_outcome(r, out) == 3
    assert "integrator.dt_min" in r.stderr and "time step" in r.stderr
    assert "sinks" in r.stderr or "softening" in r.stderr  # a suggested fix
    rows = read_diag(out)
    assert 0 < float(rows[-1]["time"]) < 1.5
    ck = sorted(glob.glob(os.path.join(out, "checkpoints", "checkpoint_*.hdf5")))
    assert ck and ck[-1].endswith(f"{int(rows[-1]['step']):010d}.hdf5")
    # the message names how to go on with a fix: a new run --from the last snapshot
    m = re.search(r"--from (\S+snapshot_\d{4}\.hdf5)", r.stderr)
    assert m, r.stderr
    snap = m.group(1)
    t_snap = last_snapshot(out).time
    cfg = str(tmp_path / "case.yaml")
    out2 = str(tmp_path / "fixed")
    r2 = run_cli("run", cfg, "--from", snap, "--out", out2, "--max-steps", "3", "--set", "integrator.dt_min=1e-9",
                 env=ENV)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert "starting from" in r2.stdout
    rows2 = read_diag(out2)
    assert float(rows2[0]["time"]) == pytest.approx(t_snap) and len(rows2) == 4
    # and --resume refuses the changed dt_min, pointing to --from
    r3 = run_cli("run", cfg, "--out", out, "--resume", "--set", "integrator.dt_min=1e-9", env=ENV)
    assert r3.returncode == 2 and "--from" in r3.stderr, r3.stderr


def test_energy_noisy_ics_default_integrator(tmp_path):
    """Random-placed warm sphere, N = 300, softening 0.01 << h ~ 0.37, default integrator.

    Measured: |dE|/E = 3.7e-2 after 40 steps with eta_accel = 0.05; 6e-4 with eta_accel =
    0.005; 8e-5 with a lattice; 1.9e-3 with gravity off -- the energy error comes from pairs
    closer than h orbiting each other on the softening scale, which dt_a = sqrt(eta H/2 / |a|)
    does not resolve. Proposed fix: L = min(H/2, 2.8 eps_i) when gravity is on (GADGET-2 uses
    the softening for the acceleration criterion)."""
    r, out = run_case(tmp_path, sphere(300, U_VIR), 40)
    assert check_outcome(r, out) == 0
    assert float(read_diag(out)[-1]["energy_error"]) < 5e-3


# ----------------------------------------------------------------------------- periodic box too small for h
SEDOV = os.path.join(os.path.dirname(__file__), "..", "configs", "sedov.yaml")


def test_periodic_box_too_small_at_start_is_bad_input_exit_2(tmp_path):
    """Too few particles for the periodic cube: the smoothing length would exceed half the
    period, where minimum-image sums are wrong. Nothing was simulated, so it is bad input:
    exit 2, a message naming the keys to change, no traceback, no snapshot; and the failed
    start does not block the next start in the same directory."""
    out = str(tmp_path / "run")
    r = run_cli("run", SEDOV, "--out", out, "--quiet", "--set", "initial_conditions.n_particles=200",
                "--set", "physics.hydro.n_neighbours=100", env=ENV)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    assert "half the periodic period (0.5)" in r.stderr
    assert "initial_conditions.n_particles" in r.stderr and "domain.box_size" in r.stderr
    assert not glob.glob(os.path.join(out, "snapshots", "*")) and not glob.glob(os.path.join(out, "checkpoints", "*"))
    r = run_cli("run", SEDOV, "--out", out, "--quiet", "--max-steps", "0",
                "--set", "initial_conditions.n_particles=250", "--set", "physics.hydro.n_neighbours=100", env=ENV)
    assert r.returncode == 0, r.stderr[-2000:]
    r = run_cli("run", SEDOV, "--out", out, "--quiet", "--max-steps", "0", env=ENV)
    assert r.returncode == 2 and "already holds a run" in r.stderr   # a real run is kept


def test_periodic_h_cap_reached_mid_run_stops_with_exit_3(tmp_path):
    """Sedov in the periodic unit cube, 250 particles with 100 neighbours: H starts below
    half the period (0.5), but the blast empties the centre and its H grows to the cap.
    The run finishes that step with H capped, then stops: exit 3, the documented message
    (step, time, particle id, the fix) and a checkpoint of the state that step started from
    (every exit 3 checkpoints that: a resume repeats the step, bit for bit)."""
    out = str(tmp_path / "run")
    r = run_cli("run", SEDOV, "--out", out, "--quiet", "--set", "initial_conditions.n_particles=250",
                "--set", "physics.hydro.n_neighbours=100", "--set", "time.t_end=0.2", env=ENV)
    assert check_outcome(r, out) == 3
    assert "half the periodic period (0.5)" in r.stderr and "initial_conditions.n_particles" in r.stderr
    rows = read_diag(out)
    assert int(rows[-1]["step"]) > 0 and 0 < float(rows[-1]["time"]) < 0.2
    ck = sorted(glob.glob(os.path.join(out, "checkpoints", "checkpoint_*.hdf5")))
    # the checkpoint holds the start of the step that hit the cap (whose row is not written)
    assert ck[-1].endswith(f"{int(rows[-1]['step']):010d}.hdf5")
    assert "start of that step" in r.stderr
    s = last_snapshot(out)
    assert np.all(np.isfinite(s.gas.h)) and np.all(s.gas.h <= 0.5)


# ----------------------------------------------------------------------------- strong viscosity
def test_courant_number_shrinks_with_viscosity_and_conductivity_above_one():
    from sphsim.integrate import courant_number
    assert courant_number(0.3, 1.0) == 0.3
    assert courant_number(0.3, 0.5, conductivity=1.0) == 0.3
    assert courant_number(0.3, 10.0) == pytest.approx(0.03)
    assert courant_number(0.3, 0.2, alpha_max=4.0, time_dependent=True) == pytest.approx(0.075)
    assert courant_number(0.3, 0.2, alpha_max=4.0, time_dependent=False) == 0.3
    assert courant_number(0.3, 1.0, conductivity=5.0) == pytest.approx(0.06)


def test_alpha_10_sod_stays_stable_and_conserves_energy(tmp_path):
    """Viscosity relaxes velocity differences at a rate ~ alpha v_sig / h, so the explicit step
    must shrink as 1/alpha (Monaghan 1992): with the plain Courant step this 2D Sod tube at alpha
    = 10 ran to t = 0.1 with exit 0 and an energy error of 4.6e3; with the scaled step 7e-7."""
    cfg = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "sod.yaml")
    out = str(tmp_path / "sod_a10")
    r = run_cli("run", cfg, "--out", out, "--quiet", "--set", "dimensions=2",
                "--set", "initial_conditions.n_particles=3000", "--set", "physics.hydro.n_neighbours=30",
                "--set", "physics.viscosity.alpha=10", "--set", "time.t_end=0.1", env=ENV)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = read_diag(out)
    assert float(rows[-1]["time"]) == pytest.approx(0.1)
    assert abs(float(rows[-1]["energy_error"])) < 1e-4


def test_viscosity_above_its_bound_is_bad_input(tmp_path):
    cfg = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "sod.yaml")
    r = run_cli("run", cfg, "--out", str(tmp_path / "x"), "--quiet", "--set", "physics.viscosity.alpha=1e6",
                env=ENV)
    assert r.returncode == 2 and "physics.viscosity.alpha" in r.stderr and "10" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_step_limiter_names_dt_max_and_fits_a_run_without_hydro(tmp_path):
    sim = _sim(tmp_path, sphere(200, U_VIR), "cap", ["integrator.dt_max=1e-6"])
    sim.run()
    what, fix = sim.step_limiter()
    assert "integrator.dt_max = 1e-06" in what and "Raise integrator.dt_max" in fix
    sim = _sim(tmp_path, sphere(200, U_VIR), "nbody", ["physics.hydro.enabled=false"])
    sim.run()
    what, fix = sim.step_limiter()
    assert what.startswith("particle id") and "sinks" not in fix and "softening" in fix


PM = """
scenario: file
units: code
initial_conditions: {{path: {path}}}
physics:
  gravity: {{softening: {soft}}}
  hydro: {{enabled: false}}
  external_potential: {{type: point_mass, mass: 1.0}}
integrator: {{eta_accel: 0.05}}
time: {{t_end: {t_end}}}
output: {{snapshot_dt: {t_end}, checkpoint_wall_s: 1.0e9}}
"""


def _pm_run(tmp_path, pos, vel, soft, t_end, name):
    from sphsim.config import load_config
    from sphsim.io.snapshot import write_snapshot
    from sphsim.simulation import Simulation
    from sphsim.state import ParticleState
    from sphsim.units import make_units
    pos = np.atleast_2d(np.asarray(pos, dtype=float))
    g = ParticleState.from_arrays(pos, np.atleast_2d(np.asarray(vel, dtype=float)), np.full(pos.shape[0], 1e-9))
    path = str(tmp_path / f"{name}.hdf5")
    write_snapshot(path, 0.0, g, None, make_units("code"), 3, "test", "cubic_spline", "")
    cfg = load_config(write_yaml(tmp_path / f"{name}.yaml", PM.format(path=path, soft=soft, t_end=t_end)))
    sim = Simulation(cfg, str(tmp_path / name), log_stdout=False)
    res = sim.run()
    return res, read_diag(str(tmp_path / name))


def test_an_eccentric_kepler_orbit_about_a_point_mass_keeps_its_energy(tmp_path):
    """e = 0.5 about an unsoftened point mass (G M = 1, a = 1, pericentre 0.5) with a
    softening of 2, larger than the orbit, that knows nothing of the point mass: the step's
    length is also the distance to it, dt <= sqrt(eta r / |a|). Two orbits (t = 4 pi) keep
    the energy to 5% (measured 2.9%; with the softening as the only length 10.3%: the same
    KDK in numpy gives both figures, and 2.4% with softening 0.5, where r sets nothing)."""
    e = 0.5
    ra = 1.0 + e
    va = np.sqrt((1.0 - e) / ra)          # apocentre speed for a = 1, G M = 1
    res, rows = _pm_run(tmp_path, [ra, 0.0, 0.0], [0.0, va, 0.0], 2.0, 4 * np.pi, "kepler")
    assert res.exit_code == 0, res.message
    e_tot = np.array([float(r["e_tot"]) for r in rows])
    assert e_tot[0] == pytest.approx(-0.5 * 1e-9, rel=1e-12)
    err = np.max(np.abs(e_tot / e_tot[0] - 1.0))
    assert 0.02 < err < 0.05


def test_a_radial_plunge_into_a_point_mass_is_exit_3_not_an_energy_runaway(tmp_path):
    """A cold cloud falling radially onto an unsoftened point mass (the extremes audit):
    the energy had gone from -2.1 to +8.2e4 and the run exited 0. Now the steps shrink with
    the distance to the mass and the energy-runaway guard (100 x the initial energy
    content) stops the run: exit 3 with a checkpoint."""
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, size=(400, 3))
    x = x[np.sum(x ** 2, axis=1) < 1.0][:200]
    res, rows = _pm_run(tmp_path, x, np.zeros_like(x), 0.01, 1.0, "plunge")
    assert res.exit_code == 3, res.message
    assert "energy" in res.message or "dt_min" in res.message
    e0 = float(rows[0]["e_tot"])
    assert all(abs(float(r["e_tot"]) - e0) < 101 * 2.5 * abs(e0) for r in rows)
    assert glob.glob(str(tmp_path / "plunge" / "checkpoints" / "checkpoint_*.hdf5"))


def _ball(n, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(4 * n, 3))
    return np.ascontiguousarray(x[np.sum(x ** 2, axis=1) < 1.0][:n])


def _file_start(tmp_path, pos, name, text=None, sets=()):
    from sphsim.config import load_config
    from sphsim.io.snapshot import write_snapshot
    from sphsim.simulation import Simulation
    from sphsim.state import ParticleState
    from sphsim.units import make_units
    g = ParticleState.from_arrays(pos, np.zeros_like(pos), np.full(pos.shape[0], 1.0 / pos.shape[0]),
                                  u=np.full(pos.shape[0], 0.05))
    path = str(tmp_path / f"{name}.hdf5")
    write_snapshot(path, 0.0, g, None, make_units("code"), 3, "test", "cubic_spline", "")
    text = text or ("scenario: file\nunits: code\ninitial_conditions: {{path: {path}}}\n"
                    "physics: {{gravity: {{softening: 0.01}}, hydro: {{n_neighbours: 40}}}}\n"
                    "time: {{t_end: 0.01}}\noutput: {{snapshot_dt: 0.01, checkpoint_wall_s: 1.0e9}}\n")
    cfg = load_config(write_yaml(tmp_path / f"{name}.yaml", text.format(path=path)), list(sets))
    return Simulation(cfg, str(tmp_path / name), log_stdout=False)


def test_coincident_gas_particles_are_named_in_a_warning(tmp_path):
    """100 particles at one point (the extremes audit): the run stops at dt_min (exit 3,
    with a checkpoint) advising sinks and softening; the log now names the cause at the
    start. (Duplicate pairs still run: test_exact_duplicate_particles.)"""
    x = _ball(300)
    x[:100] = x[0]
    res = _file_start(tmp_path, x, "dup").run()
    assert res.exit_code in (0, 3)
    log = open(tmp_path / "dup" / "log.txt").read()
    assert "99 gas particle(s) sit exactly on another one" in log
    res = _file_start(tmp_path, _ball(300), "nodup").run()
    assert "sit exactly on another" not in open(tmp_path / "nodup" / "log.txt").read()


def test_a_fixed_h_without_neighbours_is_bad_input(tmp_path):
    res = _sim(tmp_path, sphere(300, U_VIR), "hf", ["physics.hydro.smoothing=fixed", "physics.hydro.h_fixed=1e-9"]).run()
    assert res.exit_code == 2 and "physics.hydro.h_fixed" in res.message
    ok = _sim(tmp_path, sphere(300, U_VIR), "hf_ok", ["physics.hydro.smoothing=fixed", "physics.hydro.h_fixed=0.4"]).run()
    assert ok.exit_code == 0, ok.message


def test_positions_far_from_the_origin_warn(tmp_path):
    sim = _file_start(tmp_path, _ball(300) + 1e12, "far")   # (at 1e15 they round onto each other)
    sim.run()
    assert "from the origin" in open(tmp_path / "far" / "log.txt").read()
    sim = _file_start(tmp_path, _ball(300) + 10.0, "near")
    sim.run()
    assert "from the origin" not in open(tmp_path / "near" / "log.txt").read()
