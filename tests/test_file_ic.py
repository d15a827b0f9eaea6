"""`scenario: file` with files as other codes write them: units converted, what sphsim cannot
evolve or would misread stopped with exit 2 and the fix named (sphsim/scenarios/file.py)."""
import os

import h5py
import numpy as np
import pytest

from conftest import run_cli, write_yaml
from sphsim.config import ConfigError, load_config
from sphsim.io.snapshot import read_snapshot
from sphsim.units import LENGTH, MASS, TIME

ENV = {"OMP_WAIT_POLICY": "passive"}
N = 400


def sphere(n, seed=3):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (4 * n, 3))
    return x[(x ** 2).sum(1) < 1][:n]


def write_ic(path, n=N, masses=True, mass_table=0.0, u=0.05, ids=None, units=None, g4_units=None,
             header=None, types=(), coords=None, sinks=None, vel=None):
    x = sphere(n) if coords is None else coords
    n = x.shape[0]
    with h5py.File(path, "w") as f:
        h = f.create_group("Header")
        npart = np.zeros(6, dtype=np.int64)
        npart[0] = n
        for k, m in types:
            npart[k] = m
        if sinks is not None:
            npart[5] = len(sinks["Masses"])
        h.attrs["NumPart_ThisFile"] = npart
        h.attrs["NumPart_Total"] = npart.astype(np.uint32)
        mt = np.zeros(6)
        mt[0] = mass_table
        h.attrs["MassTable"] = mt
        h.attrs["Time"] = 0.0
        h.attrs["Redshift"] = 0.0
        h.attrs["NumFilesPerSnapshot"] = 1
        for k, v in (header or {}).items():
            h.attrs[k] = v
        g = f.create_group("PartType0")
        g["Coordinates"] = x.astype(np.float32)   # single precision, as many codes write
        g["Velocities"] = (np.zeros_like(x) if vel is None else vel).astype(np.float32)
        if masses:
            g["Masses"] = np.full(n, 1.0 / n)
        g["ParticleIDs"] = np.arange(1, n + 1, dtype=np.uint64) if ids is None else ids
        if u is not None:
            g["InternalEnergy"] = np.full(n, u)
        for k, m in types:
            t = f.create_group(f"PartType{k}")
            t["Coordinates"] = sphere(m, seed=k)
            t["Masses"] = np.full(m, 10.0 / m)
        if sinks is not None:
            s = f.create_group("PartType5")
            for k, v in sinks.items():
                s[k] = v
        if units is not None:
            un = f.create_group("Units")
            for k, v in units.items():
                un.attrs[k] = v
        if g4_units is not None:
            pa = f.create_group("Parameters")
            for k, v in g4_units.items():
                pa.attrs[k] = v
    return str(path)


BASE = """
scenario: file
units: {units}
initial_conditions: {{path: {path}{more}}}
physics:
  gravity: {{softening: 0.01}}
  hydro: {{n_neighbours: 40}}
  eos: {{type: isothermal, cs: 0.1}}
time: {{t_end: 1.0}}
output: {{snapshot_dt: 1.0, checkpoint_wall_s: 1.0e9}}
"""


def cfg_for(tmp_path, path, units="code", more="", sets=()):
    return load_config(write_yaml(tmp_path / "f.yaml", BASE.format(units=units, path=path, more=more)), list(sets))


def start(tmp_path, path, units="code", more="", sets=(), name="run"):
    """The initial state sphsim builds from the file (the Simulation, before any step)."""
    from sphsim.simulation import Simulation
    cfg = cfg_for(tmp_path, path, units, more, sets)
    return Simulation(cfg, str(tmp_path / name), progress=False, log_stdout=False)


def bad(tmp_path, path, *words, **kw):
    with pytest.raises(ConfigError) as e:
        start(tmp_path, path, **kw)
    msg = str(e.value)
    for w in words:
        assert w in msg, msg
    return msg


def test_swift_units_in_au_are_converted_to_a_pc_run(tmp_path):
    au = {"Unit length in cgs (U_L)": LENGTH["au"], "Unit mass in cgs (U_M)": MASS["msun"],
          "Unit time in cgs (U_t)": TIME["yr"]}
    x = sphere(N)
    v = np.full_like(x, 0.2)   # au / yr
    p = write_ic(tmp_path / "au.hdf5", coords=x, vel=v, units=au)
    sim = start(tmp_path, p, units="{length: pc, mass: msun, time: Myr}")
    fl = LENGTH["au"] / LENGTH["pc"]
    np.testing.assert_allclose(sim.gas.pos, x.astype(np.float32).astype(np.float64) * fl, rtol=1e-12)
    np.testing.assert_allclose(sim.gas.vel, 0.2 * fl * 1e6, rtol=1e-6)   # au/yr -> pc/Myr
    assert any("converted from the file's units" in n for n in sim._ic_notes)


def test_gadget4_parameters_units_kpc_1e10msun_kms(tmp_path):
    g4 = {"UnitLength_in_cm": LENGTH["kpc"], "UnitMass_in_g": 1e10 * MASS["msun"], "UnitVelocity_in_cm_per_s": 1e5}
    p = write_ic(tmp_path / "g4.hdf5", g4_units=g4, vel=np.full((N, 3), 100.0))  # 100 km/s
    sim = start(tmp_path, p, units="{length: kpc, mass: msun, time: Myr}")
    assert sim.gas.mass.sum() == pytest.approx(1e10, rel=1e-12)
    kms_in_kpc_per_myr = 1e5 * TIME["Myr"] / LENGTH["kpc"]   # 1.0227
    np.testing.assert_allclose(sim.gas.vel, 100.0 * kms_in_kpc_per_myr, rtol=1e-6)


def test_code_units_and_physical_units_do_not_mix(tmp_path):
    au = {"Unit length in cgs (U_L)": LENGTH["au"], "Unit mass in cgs (U_M)": MASS["msun"],
          "Unit time in cgs (U_t)": TIME["yr"]}
    p = write_ic(tmp_path / "au.hdf5", units=au)
    bad(tmp_path, p, "cannot be converted", "units: {length: au, mass: msun, time: yr}")
    # an sphsim code-unit snapshot into a physical run
    code = {"Unit length in cgs (U_L)": 1.0, "Unit mass in cgs (U_M)": 1.0, "Unit time in cgs (U_t)": 1.0}
    p2 = write_ic(tmp_path / "code.hdf5", units=code, header={"Code": np.bytes_("sphsim")})   # as sphsim wrote it
    bad(tmp_path, p2, "code units", "units: code", units="{length: au, mass: msun, time: yr}")


def test_file_without_units_is_taken_in_the_run_units_with_a_note(tmp_path):
    x = sphere(N)
    sim = start(tmp_path, write_ic(tmp_path / "nounits.hdf5", coords=x), units="{length: pc, mass: msun, time: Myr}")
    np.testing.assert_array_equal(sim.gas.pos, x.astype(np.float32).astype(np.float64))
    assert any("gives no units" in n for n in sim._ic_notes)


def test_dark_matter_and_stars_stop_unless_dropped(tmp_path):
    p = write_ic(tmp_path / "dm.hdf5", types=[(1, 100), (4, 50)])
    bad(tmp_path, p, "PartType1: 100 particles, mass 10", "PartType4: 50 particles", "ignore_other_types")
    sim = start(tmp_path, p, more=", ignore_other_types: true")
    assert sim.gas.n == N
    assert any("dropped PartType1" in n for n in sim._ic_notes)


def test_multi_file_and_inconsistent_counts_and_comoving_files_stop(tmp_path):
    bad(tmp_path, write_ic(tmp_path / "m.0.hdf5", header={"NumFilesPerSnapshot": 2}), "one of 2 files")
    p = write_ic(tmp_path / "np.hdf5")
    with h5py.File(p, "a") as f:
        f["Header"].attrs["NumPart_ThisFile"] = np.array([N - 10, 0, 0, 0, 0, 0])
    bad(tmp_path, p, f"NumPart_ThisFile[0] = {N - 10}", f"holds {N} particles")
    p = write_ic(tmp_path / "tot.hdf5")
    with h5py.File(p, "a") as f:
        f["Header"].attrs["NumPart_Total"] = np.array([2 * N, 0, 0, 0, 0, 0], dtype=np.uint32)
    bad(tmp_path, p, "NumPart_Total[0]", "multi-file")
    bad(tmp_path, write_ic(tmp_path / "z.hdf5", header={"Redshift": 2.0}), "cosmological", "Redshift = 2")


def test_two_column_coordinates_in_a_3d_run_stop(tmp_path):
    x = sphere(N)[:, :2]
    bad(tmp_path, write_ic(tmp_path / "c2.hdf5", coords=x), "2D positions", "dimensions: 2")


def test_duplicate_and_negative_ids_stop_unless_renumbered(tmp_path):
    ids = np.arange(1, N + 1, dtype=np.uint64)
    ids[5] = ids[4]
    p = write_ic(tmp_path / "dup.hdf5", ids=ids)
    bad(tmp_path, p, "not unique", "renumber_ids")
    sim = start(tmp_path, p, more=", renumber_ids: true")
    assert np.unique(sim.gas.ids).size == N
    neg = np.arange(-200, N - 200, dtype=np.int32)
    bad(tmp_path, write_ic(tmp_path / "neg.hdf5", ids=neg), "negative values (min -200)")


def test_mass_table_gives_equal_masses(tmp_path):
    sim = start(tmp_path, write_ic(tmp_path / "mt.hdf5", masses=False, mass_table=2.0 / N))
    np.testing.assert_allclose(sim.gas.mass, 2.0 / N, rtol=0)
    bad(tmp_path, write_ic(tmp_path / "nomass.hdf5", masses=False), "Masses is missing", "MassTable[0]")


def test_sinks_without_accretion_radius_take_the_config_radius(tmp_path):
    s = {"Coordinates": np.zeros((1, 3)), "Velocities": np.zeros((1, 3)), "Masses": np.array([0.5]),
         "ParticleIDs": np.array([10 ** 6], dtype=np.uint64)}
    p = write_ic(tmp_path / "bh.hdf5", sinks=s)
    sim = start(tmp_path, p, sets=["physics.sinks.accretion_radius=0.05"], name="bh")
    assert sim.sinks.n == 1 and sim.sinks.racc[0] == 0.05
    sim.max_steps = 3
    res = sim.run()   # the zero radius used to give a zero sink time step (exit 3 at t = 0)
    assert res.exit_code == 0 and res.steps == 3, res.message
    from sphsim.io.diagnostics import read_diagnostics
    d = read_diagnostics(str(tmp_path / "bh" / "diagnostics.csv"))
    assert d["m_sink"][0] == 0.5 and d["m_sink"][-1] == pytest.approx(float(sim.sinks.mass.sum()), rel=1e-15)
    # no Velocities: the message names the dataset
    del s["Velocities"]
    bad(tmp_path, write_ic(tmp_path / "bh2.hdf5", sinks=s), "/PartType5/Velocities is missing")


def test_adiabatic_gas_without_internal_energy_stops_unless_given(tmp_path):
    p = write_ic(tmp_path / "nou.hdf5", u=None)
    bad(tmp_path, p, "InternalEnergy", "initial_conditions.internal_energy", sets=["physics.eos.type=adiabatic"])
    sim = start(tmp_path, p, more=", internal_energy: 0.07", sets=["physics.eos.type=adiabatic"])
    assert np.all(sim.gas.u == 0.07)
    # isothermal gas does not need it
    assert start(tmp_path, p, name="iso").gas.n == N


def test_n_particles_must_match_the_file_if_given(tmp_path):
    p = write_ic(tmp_path / "n.hdf5")
    bad(tmp_path, p, f"n_particles = 999 but", f"holds {N} gas particles", more=", n_particles: 999")
    assert start(tmp_path, p, more=f", n_particles: {N}").gas.n == N


def test_periodic_box_is_taken_from_an_sphsim_snapshot(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = str(tmp_path / "sod")
    r = run_cli("run", os.path.join(root, "configs", "sod.yaml"), "--out", out, "--quiet", "--max-steps", "1",
                "--set", "time.t_end=0.001", "--set", "output.snapshot_dt=0.001", env=ENV)
    assert r.returncode == 0, r.stderr[-2000:]
    snap = os.path.join(out, "snapshots", "snapshot_0000.hdf5")
    sets = ["physics.gravity.enabled=false", "domain.periodic=true", "physics.eos.type=adiabatic",
            "physics.hydro.n_neighbours=120"]
    sim = start(tmp_path, snap, sets=sets)
    np.testing.assert_allclose(sim.box, [2.0, 0.14, 0.14])
    assert any("periodic box 2 x 0.14 x 0.14 from the file" in n for n in sim._ic_notes)
    sim = start(tmp_path, snap, sets=["physics.gravity.enabled=false", "physics.eos.type=adiabatic"], name="open")
    assert np.all(sim.box == 0) and any("comes from a periodic box" in n for n in sim._ic_notes)


def test_bad_file_is_exit_2_through_the_cli(tmp_path):
    p = write_ic(tmp_path / "dm.hdf5", types=[(1, 10)])
    cfg = write_yaml(tmp_path / "f.yaml", BASE.format(units="code", path=p, more=""))
    r = run_cli("run", cfg, "--out", str(tmp_path / "o"), "--quiet", env=ENV)
    assert r.returncode == 2 and "ignore_other_types" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_sinks_need_hydro(tmp_path):
    p = write_ic(tmp_path / "s.hdf5")
    with pytest.raises(ConfigError, match="physics.sinks.enabled needs physics.hydro.enabled"):
        cfg_for(tmp_path, p, sets=["physics.sinks.enabled=true", "physics.hydro.enabled=false"])


def test_read_back_snapshot_units_are_declared(tmp_path):
    au = {"Unit length in cgs (U_L)": LENGTH["au"], "Unit mass in cgs (U_M)": MASS["msun"],
          "Unit time in cgs (U_t)": TIME["yr"]}
    assert read_snapshot(write_ic(tmp_path / "a.hdf5", units=au)).units_declared
    assert not read_snapshot(write_ic(tmp_path / "b.hdf5")).units_declared


def test_a_crawling_run_names_what_sets_its_step(tmp_path, monkeypatch):
    """A sink with a tiny accretion radius takes steps sqrt(eta r_acc / |a|) that never reach
    integrator.dt_min but make t_end unreachable; the run says what sets the step."""
    from sphsim.simulation import Simulation
    monkeypatch.setattr(Simulation, "CRAWL_AFTER_S", 0.0)
    monkeypatch.setattr(Simulation, "CRAWL_EVERY_S", 0.0)
    monkeypatch.setattr(Simulation, "CRAWL_S", 1.0)   # t_end needs ~2e5 such steps: far beyond 1 s
    s = {"Coordinates": np.array([[0.3, 0.0, 0.0]]), "Velocities": np.zeros((1, 3)), "Masses": np.array([0.5]),
         "ParticleIDs": np.array([10 ** 6], dtype=np.uint64), "AccretionRadius": np.array([1e-9])}
    sim = start(tmp_path, write_ic(tmp_path / "tiny.hdf5", sinks=s), name="crawl")
    sim.max_steps = 3
    assert sim.run().exit_code == 0
    log = open(tmp_path / "crawl" / "log.txt").read()
    assert "warning: at the pace of the last" in log and "set by sink id 1000000" in log, log
    assert "give them larger radii in the file" in log   # (sinks are off: the config radius does not apply)


def test_overwrite_with_a_bad_start_keeps_the_run(tmp_path):
    """--overwrite replaces a run only once the new start is valid: a --from file that cannot be
    read used to leave the old run's snapshots and checkpoints deleted (and a --from snapshot
    inside --out was deleted before it was read)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = os.path.join(root, "configs", "evrard.yaml")
    out = str(tmp_path / "run")
    base = ["--quiet", "--set", "initial_conditions.n_particles=300"]
    assert run_cli("run", cfg, "--out", out, *base, "--max-steps", "2", env=ENV).returncode == 0
    before = sorted(os.listdir(os.path.join(out, "snapshots"))) + sorted(os.listdir(os.path.join(out, "checkpoints")))
    (tmp_path / "notes.txt").write_text("not a snapshot")
    r = run_cli("run", cfg, "--out", out, *base, "--overwrite", "--from", str(tmp_path / "notes.txt"), env=ENV)
    assert r.returncode == 2
    after = sorted(os.listdir(os.path.join(out, "snapshots"))) + sorted(os.listdir(os.path.join(out, "checkpoints")))
    assert after == before and before
    # starting over from its own snapshot, in place: read first, then replaced
    snap = os.path.join(out, "snapshots", "snapshot_0001.hdf5")
    r = run_cli("run", cfg, "--out", out, *base, "--overwrite", "--from", snap, "--max-steps", "1", env=ENV)
    assert r.returncode == 0, r.stderr[-2000:]
    # and the run started with --from resumes with the same command plus --resume
    r = run_cli("run", cfg, "--out", out, *base, "--from", snap, "--resume", "--max-steps", "3", env=ENV)
    assert r.returncode == 0, r.stderr[-2000:]
    r = run_cli("run", cfg, "--out", out, *base, "--resume", env=ENV)
    assert r.returncode == 2 and "config.yaml --out" in r.stderr, r.stderr


def test_swift_style_array_attributes_are_read(tmp_path):
    """SWIFT writes every attribute as a 1-element array (and BoxSize as 3 lengths)."""
    au = {"Unit length in cgs (U_L)": np.array([LENGTH["au"]]), "Unit mass in cgs (U_M)": np.array([MASS["msun"]]),
          "Unit time in cgs (U_t)": np.array([TIME["yr"]])}
    p = write_ic(tmp_path / "sw.hdf5", units=au, header={"Time": np.array([0.0]), "Redshift": np.array([0.0]),
                                                          "Dimension": np.array([3]), "BoxSize": np.array([4.0, 4.0, 4.0])})
    sim = start(tmp_path, p, units="{length: au, mass: msun, time: yr}")
    assert sim.gas.n == N and sim.t == 0.0


def test_two_dimensional_snapshot_into_a_3d_run_stops(tmp_path):
    p = write_ic(tmp_path / "d2.hdf5", coords=np.column_stack([sphere(N)[:, :2], np.zeros(N)]),
                 header={"Dimension": 2})
    bad(tmp_path, p, "2D snapshot", "dimensions: 2")


def test_a_cgs_run_restarts_from_its_own_snapshot(tmp_path):
    """Unit factors of 1 are code units in sphsim's files only when they say so: a cgs run's
    snapshot used to read back as code units, and its --from restart was refused."""
    from sphsim.io.snapshot import write_snapshot
    from sphsim.state import ParticleState
    from sphsim.units import make_units
    cgs = make_units({"length": "cm", "mass": "g", "time": "s"})
    x = sphere(N)
    g = ParticleState.from_arrays(x, np.zeros_like(x), np.full(N, 1.0 / N), u=np.full(N, 0.05))
    write_snapshot(str(tmp_path / "c.hdf5"), 0.0, g, None, cgs, 3, "test", "cubic_spline", "")
    s = read_snapshot(str(tmp_path / "c.hdf5"))
    assert not s.units.is_code and s.units.length == "cm"
    sim = start(tmp_path, str(tmp_path / "c.hdf5"), units="{length: cm, mass: g, time: s}")
    np.testing.assert_array_equal(sim.gas.pos, x)
    write_snapshot(str(tmp_path / "k.hdf5"), 0.0, g, None, make_units("code"), 3, "test", "cubic_spline", "")
    assert read_snapshot(str(tmp_path / "k.hdf5")).units.is_code


def test_accretion_radius_matters_for_file_sinks_with_sinks_off(tmp_path):
    from sphsim.config import unused_key
    cfg = cfg_for(tmp_path, "x.hdf5", sets=["physics.sinks.accretion_radius=5"])
    assert unused_key("physics.sinks.accretion_radius", cfg) is None
    assert "sinks.enabled is false" in unused_key("physics.sinks.density_threshold", cfg)
    assert unused_key("physics.gravity.leaf_size", cfg_for(tmp_path, "x.hdf5", sets=["physics.gravity.enabled=false"])) is None
