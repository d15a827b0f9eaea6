"""Snapshot format: round trip of every field, GADGET header, string attributes as bytes, bad files."""
import h5py
import numpy as np
import pytest

from sphsim.io.snapshot import SnapshotError, read_snapshot, write_snapshot
from sphsim.state import ParticleState, SinkState
from sphsim.units import make_units


def _state(n=37, seed=3):
    rng = np.random.default_rng(seed)
    g = ParticleState.from_arrays(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.uniform(0.5, 1, n),
                                  u=rng.uniform(0, 1, n), h=rng.uniform(0.1, 0.2, n),
                                  ids=rng.permutation(n).astype(np.uint64) + 7)
    g.rho[:] = rng.uniform(1, 2, n)
    g.P[:] = rng.uniform(1, 2, n)
    g.acc[:] = rng.normal(size=(n, 3))
    g.pot[:] = rng.normal(size=n)
    s = SinkState.empty(0)
    s.append(rng.normal(size=(2, 3)), rng.normal(size=(2, 3)), [0.3, 0.4], [100, 101], [0.01, 0.02],
             spin=rng.normal(size=(2, 3)))
    return g, s


def test_round_trip_every_field(tmp_path):
    g, s = _state()
    u = make_units({"length": "au", "mass": "msun", "time": "yr"})
    p = str(tmp_path / "snap.hdf5")
    write_snapshot(p, 1.25, g, s, u, 3, "protostar", "cubic_spline", "a: 1\n",
                   extra_fields=["Acceleration", "Potential"])
    r = read_snapshot(p)
    assert r.time == 1.25 and r.ndim == 3 and r.scenario == "protostar" and r.kernel == "cubic_spline"
    for f in ("pos", "vel", "mass", "ids", "u", "h", "rho", "P", "acc", "pot"):
        np.testing.assert_array_equal(getattr(r.gas, f), getattr(g, f), err_msg=f)
    for f in ("pos", "vel", "mass", "ids", "racc", "spin"):
        np.testing.assert_array_equal(getattr(r.sinks, f), getattr(s, f), err_msg=f)
    assert r.units.U_L == u.U_L and r.units.length == "au" and r.config_yaml == "a: 1\n"
    with h5py.File(p) as f:
        hd = f["Header"].attrs
        assert list(hd["NumPart_ThisFile"]) == [37, 0, 0, 0, 0, 2]
        assert list(hd["MassTable"]) == [0.0] * 6
        assert isinstance(hd["Code"], np.bytes_) and hd["Code"] == b"sphsim"
        assert f["PartType0/ParticleIDs"].dtype == np.uint64
        assert f["PartType0/Coordinates"].shape == (37, 3)
        assert f["Units"].attrs["Unit mass in cgs (U_M)"] == pytest.approx(1.98841e33, rel=1e-4)
    assert not (tmp_path / "snap.hdf5.tmp").exists()


def test_bad_files(tmp_path):
    with pytest.raises(SnapshotError, match="does not exist"):
        read_snapshot(str(tmp_path / "none.hdf5"))
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(SnapshotError, match="junk.hdf5"):
        read_snapshot(str(junk))
    g, s = _state()
    p = str(tmp_path / "ok.hdf5")
    write_snapshot(p, 0.0, g, s, make_units("code"), 3, "x", "cubic_spline", "")
    trunc = tmp_path / "trunc.hdf5"
    trunc.write_bytes(open(p, "rb").read()[:2000])
    with pytest.raises(SnapshotError, match="trunc.hdf5"):
        read_snapshot(str(trunc))
    g.mass[3] = -1.0
    write_snapshot(p, 0.0, g, s, make_units("code"), 3, "x", "cubic_spline", "")
    with pytest.raises(SnapshotError, match="mass"):
        read_snapshot(p)
    g.mass[3] = 1.0
    g.pos[5, 1] = np.nan
    write_snapshot(p, 0.0, g, s, make_units("code"), 3, "x", "cubic_spline", "")
    with pytest.raises(SnapshotError, match="non-finite pos"):
        read_snapshot(p)


def _m4(r, H):
    """Cubic spline (M4) with support radius H, 3D normalisation (Price 2012, eq. 6-7)."""
    q = r / H
    w = np.where(q < 0.5, 1 - 6 * q ** 2 + 6 * q ** 3, np.where(q < 1, 2 * (1 - q) ** 3, 0.0))
    return 8.0 / (np.pi * H ** 3) * w


def _collapse_without_hydro(tmp_path, eos="isothermal"):
    from conftest import run_cli, write_yaml
    cfg = write_yaml(tmp_path / "nh.yaml", f"""
scenario: uniform_sphere
units: code
initial_conditions: {{n_particles: 1000, internal_energy: 0.0, seed: 2}}
physics:
  gravity: {{theta: 0.5, softening: 0.002}}
  hydro: {{enabled: false, n_neighbours: 50}}
time: {{t_end: 0.8}}
output: {{snapshot_dt: 0.8}}
""")
    out = str(tmp_path / "nh")
    r = run_cli("run", cfg, "--out", out, "--quiet", env={"OMP_WAIT_POLICY": "passive"})
    assert r.returncode == 0, r.stderr[-2000:]
    return [read_snapshot(f"{out}/snapshots/snapshot_000{k}.hdf5") for k in (0, 1)]


def test_snapshots_without_hydro_hold_the_density_of_the_current_positions(tmp_path):
    """With hydro off nothing in the steps computes densities; each snapshot solves H and rho for
    output. The written values must satisfy the SPH definitions at the written positions: rho_i
    = sum_j m_j W(r_ij, H_i) (brute force here) with (4 pi / 3) H_i^3 rho_i = N_ngb m (eta
    relation, 50 neighbours); before, the t = 0 H was written at every time (render blurred)."""
    s0, s1 = _collapse_without_hydro(tmp_path)
    g = s1.gas
    assert np.median(g.h) < 0.6 * np.median(s0.gas.h)   # the cloud has contracted
    for i in range(0, g.n, 97):
        r = np.linalg.norm(g.pos - g.pos[i], axis=1)
        rho = np.sum(g.mass * _m4(r, g.h[i]))
        assert rho == pytest.approx(g.rho[i], rel=1e-9)
        assert 4 * np.pi / 3 * g.h[i] ** 3 * g.rho[i] / g.mass[i] == pytest.approx(50.0, rel=1e-3)
    assert np.all(g.P == 0.0)   # no EOS is in play without hydro


def test_adiabatic_snapshot_pressure_is_the_eos_of_the_written_u_and_rho(tmp_path):
    """The force pass takes P from the predicted u (KDK); the snapshot's Pressure must be
    (gamma - 1) rho u of the Density and InternalEnergy written beside it (it was off by up to
    1.6e-3 relative in an Evrard run)."""
    import os
    from conftest import ROOT, run_cli
    out = str(tmp_path / "ev")
    r = run_cli("run", os.path.join(ROOT, "configs", "evrard.yaml"), "--out", out, "--quiet",
                "--set", "initial_conditions.n_particles=500", "--set", "time.t_end=0.3",
                "--set", "output.snapshot_dt=0.3", env={"OMP_WAIT_POLICY": "passive"})
    assert r.returncode == 0, r.stderr[-2000:]
    g = read_snapshot(f"{out}/snapshots/snapshot_0001.hdf5").gas
    np.testing.assert_allclose(g.P, (1.6667 - 1.0) * g.rho * g.u, rtol=1e-12)
