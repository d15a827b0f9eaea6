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
