"""The run loop: outputs, diagnostics columns, exact resume, kill -9 safety, thread determinism."""
import glob
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from sphsim.io.diagnostics import COLUMNS, read_diagnostics
from sphsim.io.snapshot import read_snapshot
from conftest import ROOT, write_yaml

CONTRACT = "step,time,dt,n_gas,n_sink,mass,e_kin,e_therm,e_pot,e_tot,px,py,pz,lx,ly,lz,wall_s".split(",")

SCENE = """
scenario: uniform_sphere
initial_conditions: {n_particles: 300, internal_energy: 0.2, seed: 4}
physics:
  gravity: {method: tree, theta: 0.6, softening: 0.02}
  hydro: {n_neighbours: 40}
time: {t_end: 0.1}
output: {snapshot_dt: 0.025}
"""


def snapshots_equal(d1, d2):
    f1 = sorted(glob.glob(os.path.join(d1, "snapshots", "*.hdf5")))
    f2 = sorted(glob.glob(os.path.join(d2, "snapshots", "*.hdf5")))
    assert [os.path.basename(f) for f in f1] == [os.path.basename(f) for f in f2]
    for a, b in zip(f1, f2):
        with h5py.File(a) as fa, h5py.File(b) as fb:
            assert fa["Header"].attrs["Time"] == fb["Header"].attrs["Time"]
            for part in ("PartType0", "PartType5"):
                assert (part in fa) == (part in fb), f"{a}:{part}"
                for k in (fa[part] if part in fa else ()):
                    np.testing.assert_array_equal(fa[part][k][...], fb[part][k][...], err_msg=f"{a}:{part}/{k}")
    return len(f1)


def diag_equal(d1, d2):
    a = read_diagnostics(os.path.join(d1, "diagnostics.csv"))
    b = read_diagnostics(os.path.join(d2, "diagnostics.csv"))
    for k in a:
        if k != "wall_s":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    return len(a["step"])


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    from conftest import run_cli
    d = tmp_path_factory.mktemp("ref")
    cfg = write_yaml(d / "scene.yaml", SCENE)
    r = run_cli("run", cfg, "--out", str(d / "run"), "--quiet")
    assert r.returncode == 0, r.stderr
    return cfg, str(d / "run")


def test_outputs_and_diagnostics(reference_run):
    cfg, run = reference_run
    snaps = sorted(glob.glob(os.path.join(run, "snapshots", "snapshot_*.hdf5")))
    times = [read_snapshot(s).time for s in snaps]
    np.testing.assert_allclose(times, [0, 0.025, 0.05, 0.075, 0.1], atol=1e-12)
    with open(os.path.join(run, "diagnostics.csv")) as f:
        head = f.readline().strip().split(",")
    assert head[: len(CONTRACT)] == CONTRACT and head == COLUMNS
    d = read_diagnostics(os.path.join(run, "diagnostics.csv"))
    assert d["step"][0] == 0 and np.all(np.diff(d["step"]) == 1)
    assert np.all(np.diff(d["time"]) > 0)
    np.testing.assert_allclose(d["mass"], 1.0, rtol=1e-12)
    # the potential energy of a uniform sphere -3/5 G M^2 / R (softened, finite N: within 5%)
    assert d["e_pot"][0] == pytest.approx(-0.6, rel=0.05)
    assert d["e_therm"][0] == pytest.approx(0.2, rel=1e-9)
    # momentum conserved by the symmetric hydro forces and the tree (to tree accuracy)
    assert np.max(np.abs(d["px"])) < 1e-3 and np.max(np.abs(d["pz"])) < 1e-3
    assert np.max(d["energy_error"]) < 5e-3
    assert os.path.exists(os.path.join(run, "checkpoints"))
    assert "active modules" in open(os.path.join(run, "log.txt")).read()


def test_resume_is_bitwise(reference_run, tmp_path, cli):
    cfg, ref = reference_run
    nsteps = int(read_diagnostics(os.path.join(ref, "diagnostics.csv"))["step"][-1])
    k = int(np.random.default_rng().integers(1, nsteps - 1))
    out = str(tmp_path / "run")
    r = cli("run", cfg, "--out", out, "--quiet", "--max-steps", str(k))
    assert r.returncode == 0, r.stderr
    assert int(read_diagnostics(os.path.join(out, "diagnostics.csv"))["step"][-1]) == k
    r = cli("run", cfg, "--out", out, "--quiet", "--resume")
    assert r.returncode == 0, r.stderr
    assert snapshots_equal(ref, out) == 5
    assert diag_equal(ref, out) == nsteps + 1


def test_resume_is_bitwise_with_individual_steps(tmp_path, cli):
    """Block steps with the limiter, wake-up and stored Balsara factors (curl v is in the
    checkpoint): a run stopped after two blocks and resumed equals the uninterrupted one."""
    base = ["--quiet", "--set", "initial_conditions.n_particles=600", "--set", "time.t_end=0.6",
            "--set", "output.snapshot_dt=0.15", "--set", "integrator.timesteps=individual"]
    cfg = f"{ROOT}/configs/evrard.yaml"
    ref, out = str(tmp_path / "ref"), str(tmp_path / "run")
    r = cli("run", cfg, "--out", ref, *base)
    assert r.returncode == 0, r.stderr
    d = read_diagnostics(os.path.join(ref, "diagnostics.csv"))
    assert d["max_rung"].max() >= 2
    r = cli("run", cfg, "--out", out, *base, "--max-steps", "2")
    assert r.returncode == 0, r.stderr
    r = cli("run", cfg, "--out", out, *base, "--resume")
    assert r.returncode == 0, r.stderr
    assert snapshots_equal(ref, out) == 5
    assert diag_equal(ref, out) == len(d["step"])


def test_resume_is_bitwise_in_a_collapse_with_sinks_and_the_limiter(tmp_path, cli):
    """The protostar collapse (individual steps, hierarchy 4-6 rungs deep, a sink from step
    15): stopped after 13, 14 or 15 blocks and resumed, it equals the uninterrupted run.
    The first block after a restart used to start without the Saitoh & Makino limiter (no
    tree to take its neighbour lists from), which moved every later snapshot."""
    base = ["--quiet", "--set", "initial_conditions.n_particles=600", "--set", "time.t_end=8000"]
    cfg = f"{ROOT}/configs/protostar.yaml"
    ref = str(tmp_path / "ref")
    r = cli("run", cfg, "--out", ref, *base)
    assert r.returncode == 0, r.stderr
    d = read_diagnostics(os.path.join(ref, "diagnostics.csv"))
    assert d["max_rung"][13:].min() >= 4 and d["n_sink"][-1] >= 1
    for k in (13, 14, 15):
        out = str(tmp_path / f"stop{k}")
        r = cli("run", cfg, "--out", out, *base, "--max-steps", str(k))
        assert r.returncode == 0, r.stderr
        r = cli("run", cfg, "--out", out, *base, "--resume")
        assert r.returncode == 0, r.stderr
        assert snapshots_equal(ref, out) == 17
        assert diag_equal(ref, out) == len(d["step"])


@pytest.mark.parametrize("stop", [3, 2], ids=["at_a_snapshot", "between_snapshots"])
def test_resume_with_a_new_snapshot_interval_keeps_time_increasing(tmp_path, cli, stop):
    """INTERFACE.md lets output.* change on --resume. A new output.snapshot_dt used to be applied
    to the old snapshot numbers (t = index x new interval), so time ran backwards (0.1 -> 0.04).
    Now the next snapshot is the first multiple of the new interval after the last snapshot
    written that lies after the current time, and the numbering stays consecutive."""
    cfg = f"{ROOT}/configs/evrard.yaml"
    out = str(tmp_path / "run")
    base = ["--quiet", "--set", "initial_conditions.n_particles=500"]
    r = cli("run", cfg, "--out", out, *base, "--max-steps", str(stop))
    assert r.returncode == 0, r.stderr
    t_stop = float(read_diagnostics(os.path.join(out, "diagnostics.csv"))["time"][-1])
    r = cli("run", cfg, "--out", out, *base, "--resume", "--max-steps", "8", "--set", "output.snapshot_dt=0.02")
    assert r.returncode == 0, r.stderr
    t = read_diagnostics(os.path.join(out, "diagnostics.csv"))["time"]
    assert np.all(np.diff(t) > 0), t
    files = sorted(glob.glob(os.path.join(out, "snapshots", "snapshot_*.hdf5")))
    assert [int(f[-9:-5]) for f in files] == list(range(len(files)))
    times = np.array([read_snapshot(f).time for f in files])
    assert np.all(np.diff(times) > 0), times
    after = times[times > t_stop + 1e-12]
    assert after.size >= 3
    # the new snapshots lie on the 0.02 grid counted from the last snapshot before the stop (0.1 or 0)
    t_prev = times[times <= t_stop + 1e-12].max()
    k = (after - t_prev) / 0.02
    np.testing.assert_allclose(k[:-1], np.round(k[:-1]), atol=1e-9)


def test_resume_of_a_run_with_fewer_diagnostics_columns_keeps_its_columns(tmp_path, cli):
    """A run started before a column was added (m_sink) goes on with its own header: rows
    with more fields than the header would be dropped by CSV readers (read_diagnostics too)."""
    cfg = f"{ROOT}/configs/evrard.yaml"
    out = str(tmp_path / "run")
    base = ["--quiet", "--set", "initial_conditions.n_particles=300"]
    r = cli("run", cfg, "--out", out, *base, "--max-steps", "3")
    assert r.returncode == 0, r.stderr
    path = os.path.join(out, "diagnostics.csv")
    lines = open(path).read().splitlines()
    assert lines[0].endswith(",m_sink,e_sinks,e_radiated,energy_budget_error")
    with open(path, "w") as f:   # as an older sphsim wrote it (without these four)
        f.write("\n".join(",".join(ln.split(",")[:-4]) for ln in lines) + "\n")
    r = cli("run", cfg, "--out", out, *base, "--resume", "--max-steps", "6")
    assert r.returncode == 0, r.stderr
    rows = open(path).read().splitlines()
    assert all(len(x.split(",")) == len(rows[0].split(",")) for x in rows)
    d = read_diagnostics(path)
    assert "m_sink" not in d and "e_sinks" not in d and list(d["step"]) == list(range(7))


def test_resume_of_a_run_that_predates_a_key_continues_as_it_started(tmp_path, cli):
    """A run made before integrator.predict existed (its config.yaml lacks the key) resumes
    with the legacy value (no prediction) and ends bitwise on the uninterrupted such run."""
    import yaml
    base = ["--quiet", "--set", "initial_conditions.n_particles=600", "--set", "time.t_end=0.6",
            "--set", "output.snapshot_dt=0.15", "--set", "integrator.timesteps=individual"]
    cfg = f"{ROOT}/configs/evrard.yaml"
    ref, out = str(tmp_path / "ref"), str(tmp_path / "run")
    r = cli("run", cfg, "--out", ref, *base, "--set", "integrator.predict=false")
    assert r.returncode == 0, r.stderr
    r = cli("run", cfg, "--out", out, *base, "--set", "integrator.predict=false", "--max-steps", "2")
    assert r.returncode == 0, r.stderr
    path = os.path.join(out, "config.yaml")
    old = yaml.safe_load(open(path))
    del old["integrator"]["predict"]
    yaml.safe_dump(old, open(path, "w"))
    r = cli("run", cfg, "--out", out, *base, "--resume", "--max-steps", "3")
    assert r.returncode == 0, r.stderr
    assert "predates integrator.predict" in open(os.path.join(out, "log.txt")).read()
    assert yaml.safe_load(open(path))["integrator"]["predict"] is False
    # a second resume with the same command: the stored legacy value is not a mismatch
    r = cli("run", cfg, "--out", out, *base, "--resume")
    assert r.returncode == 0, r.stderr
    assert snapshots_equal(ref, out) == 5


def test_max_steps_zero_writes_initial_snapshot(tmp_path, cli):
    cfg = write_yaml(tmp_path / "s.yaml", SCENE)
    r = cli("run", cfg, "--out", str(tmp_path / "r"), "--quiet", "--max-steps", "0")
    assert r.returncode == 0, r.stderr
    assert [os.path.basename(p) for p in glob.glob(str(tmp_path / "r/snapshots/*"))] == ["snapshot_0000.hdf5"]
    assert len(glob.glob(str(tmp_path / "r/checkpoints/checkpoint_*.hdf5"))) == 1


def test_thread_count_determinism(reference_run, tmp_path, cli):
    cfg, ref = reference_run
    out = str(tmp_path / "one")
    r = cli("run", cfg, "--out", out, "--quiet", env={"NUMBA_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    snapshots_equal(ref, out)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_signal_checkpoints_and_exit_130(tmp_path, sig):
    """Ctrl-C (SIGINT) and batch schedulers' SIGTERM: checkpoint at the end of the step, exit
    130, and the checkpoint is the last step in diagnostics.csv."""
    cfg = write_yaml(tmp_path / "s.yaml", SCENE.replace("t_end: 0.1", "t_end: 100.0"))
    out = str(tmp_path / "r")
    p = subprocess.Popen([sys.executable, "-m", "sphsim.cli", "run", cfg, "--out", out, "--quiet"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not os.path.exists(os.path.join(out, "snapshots", "snapshot_0001.hdf5")):
        time.sleep(0.2)
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    from sphsim.io.checkpoint import latest_checkpoint, read_checkpoint
    gas, sinks, sc, _ = read_checkpoint(latest_checkpoint(os.path.join(out, "checkpoints")))
    assert sc["step"] == int(read_diagnostics(os.path.join(out, "diagnostics.csv"))["step"][-1]) > 0
    assert "interrupted" in open(os.path.join(out, "log.txt")).read()


def test_abort_inside_a_step_keeps_the_last_consistent_checkpoint(tmp_path):
    """A second Ctrl-C raises inside a step, where positions are drifted but velocities are
    not yet kicked: that state must not become the checkpoint a resume continues from."""
    from sphsim.config import load_config
    from sphsim.io.checkpoint import latest_checkpoint, read_checkpoint
    from sphsim.simulation import Simulation
    cfg = load_config(write_yaml(tmp_path / "s.yaml", SCENE), ["output.checkpoint_wall_s=1e-9"])
    sim = Simulation(cfg, str(tmp_path / "r"), progress=False, log_stdout=False)
    orig, calls = sim.do_step, []

    def do_step(dt):
        calls.append(dt)
        if len(calls) == 3:
            sim.gas.pos += 1.0          # a half-done update ...
            raise KeyboardInterrupt     # ... interrupted
        orig(dt)
    sim.do_step = do_step
    res = sim.run()
    assert res.exit_code == 130 and res.steps == 2
    gas, _, sc, _ = read_checkpoint(latest_checkpoint(str(tmp_path / "r" / "checkpoints")))
    assert sc["step"] == 2
    assert np.max(np.abs(gas.pos)) < 1.5       # not the shifted positions
    assert "kept the last complete checkpoint" in open(tmp_path / "r" / "log.txt").read()


def test_kill9_leaves_only_complete_files(tmp_path, cli):
    cfg = write_yaml(tmp_path / "s.yaml", SCENE.replace("t_end: 0.1", "t_end: 100.0").replace(
        "snapshot_dt: 0.025", "snapshot_dt: 0.002, checkpoint_wall_s: 0.05"))
    out = str(tmp_path / "r")
    rng = np.random.default_rng()
    p = subprocess.Popen([sys.executable, "-m", "sphsim.cli", "run", cfg, "--out", out, "--quiet"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(glob.glob(os.path.join(out, "snapshots", "*.hdf5"))) < 3:
        time.sleep(0.05)
    time.sleep(float(rng.uniform(0, 1.0)))
    p.kill()
    p.wait()
    for f in glob.glob(os.path.join(out, "snapshots", "*.hdf5")) + glob.glob(os.path.join(out, "checkpoints", "*.hdf5")):
        with h5py.File(f) as h:  # every file under its final name is complete and readable
            assert len(h.keys()) > 0
    for f in glob.glob(os.path.join(out, "snapshots", "*.hdf5")):
        read_snapshot(f)
    # and the run resumes from what is there
    r = cli("run", cfg, "--out", out, "--quiet", "--resume", "--max-steps", "5", "--set", "time.t_end=100.0")
    assert r.returncode == 0, r.stderr
    assert not glob.glob(os.path.join(out, "checkpoints", "*.tmp"))


def test_conserved_totals_equal_the_direct_sums():
    """Diagnostics totals (one compiled pass, 8 partial sums) against the numpy expressions
    (mass, E_kin, E_therm, momentum, angular momentum) on a cloud with a bulk flow and spin,
    with sinks added; and each total changes when one particle's value does."""
    from types import SimpleNamespace as NS

    from sphsim.io.diagnostics import conserved
    rng = np.random.default_rng(4)
    n = 10007
    pos = rng.normal(size=(n, 3)) + [3.0, -1.0, 0.5]
    vel = rng.normal(size=(n, 3)) + np.cross([0.0, 0.0, 2.0], pos)
    m = rng.uniform(0.5, 1.5, n)
    u = rng.uniform(0.1, 2.0, n)
    sinks = NS(n=2, mass=np.array([3.0, 1.0]), pos=rng.normal(size=(2, 3)), vel=rng.normal(size=(2, 3)),
               spin=rng.normal(size=(2, 3)))
    c = conserved(NS(mass=m, pos=pos, vel=vel), sinks, u, -2.5)
    ms = sinks.mass
    ref = dict(mass=m.sum() + ms.sum(), e_kin=0.5 * (np.sum(m * np.sum(vel ** 2, 1)) + np.sum(ms * np.sum(sinks.vel ** 2, 1))),
               e_therm=np.sum(m * u), e_pot=-2.5)
    ref["e_tot"] = ref["e_kin"] + ref["e_therm"] - 2.5
    p = np.sum(m[:, None] * vel, 0) + np.sum(ms[:, None] * sinks.vel, 0)
    L = (np.sum(m[:, None] * np.cross(pos, vel), 0) + np.sum(ms[:, None] * np.cross(sinks.pos, sinks.vel), 0)
         + sinks.spin.sum(0))
    for k, a in list(zip(("px", "py", "pz"), p)) + list(zip(("lx", "ly", "lz"), L)):
        ref[k] = a
    for k, v in ref.items():
        assert c[k] == pytest.approx(v, rel=1e-12, abs=1e-12 * np.abs(list(ref.values())).max()), k
    vel2 = vel.copy()
    vel2[n // 2] += [1.0, 2.0, 3.0]
    c2 = conserved(NS(mass=m, pos=pos, vel=vel2), None, u, 0.0)
    c1 = conserved(NS(mass=m, pos=pos, vel=vel), None, u, 0.0)
    assert c2["e_kin"] != c1["e_kin"] and c2["px"] != c1["px"] and c2["lz"] != c1["lz"]
    assert c2["mass"] == c1["mass"] and c2["e_therm"] == c1["e_therm"]
    # empty gas: zeros
    c0 = conserved(NS(mass=np.zeros(0), pos=np.zeros((0, 3)), vel=np.zeros((0, 3))), None, np.zeros(0), 0.0)
    assert c0["mass"] == 0.0 and c0["e_kin"] == 0.0 and c0["lx"] == 0.0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning is Linux-only")
def test_freed_memory_is_reused_without_page_faults():
    """Importing sphsim keeps freed heap memory for reuse (glibc mallopt): allocating,
    filling and freeing a 40 MB array again costs (almost) no page faults, against ~570
    per round with SPHSIM_MALLOC=system (fresh mmaps each time, in 2 MB huge pages where
    numpy asks for them)."""
    code = ("import resource, numpy as np, sphsim\n"
            "a = np.empty(5_000_000); a[:] = 1.0; del a\n"
            "f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
            "for _ in range(5):\n"
            "    a = np.empty(5_000_000); a[:] = 1.0; del a\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}

    def faults(mode):
        out = subprocess.run([sys.executable, "-c", code], env=dict(env, SPHSIM_MALLOC=mode),
                             capture_output=True, text=True, check=True)
        return int(out.stdout.split()[-1])
    sysf = faults("system")
    if sysf < 500:   # this libc reuses the memory by itself: nothing to compare
        pytest.skip(f"the C library already reuses freed blocks ({sysf} faults)")
    assert faults("default") <= max(10, 0.05 * sysf)


def test_openmp_wait_settings_made_at_import():
    """`import sphsim` lets the OpenMP worker spin ~0.1 ms and then sleep
    (GOMP_SPINCOUNT=10000, OMP_WAIT_POLICY=PASSIVE); SPHSIM_SPIN=0 leaves it purely
    passive, and a user's OMP_WAIT_POLICY or GOMP_SPINCOUNT is left as set."""
    code = "import os, sphsim; print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('GOMP_SPINCOUNT'))"
    base = {k: v for k, v in os.environ.items()
            if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "SPHSIM_SPIN")}

    def run(**extra):
        out = subprocess.run([sys.executable, "-c", code], env=dict(base, **extra),
                             capture_output=True, text=True, check=True)
        return out.stdout.split()
    assert run() == ["PASSIVE", "10000"]
    assert run(SPHSIM_SPIN="0") == ["PASSIVE", "None"]
    assert run(OMP_WAIT_POLICY="ACTIVE") == ["ACTIVE", "None"]
    assert run(GOMP_SPINCOUNT="500") == ["PASSIVE", "500"]


@pytest.mark.parametrize("checkpointed", [True, False])
def test_a_full_disk_stops_with_exit_2_and_the_run_resumes_bitwise(reference_run, tmp_path, cli, monkeypatch,
                                                                     checkpointed):
    """ENOSPC while a snapshot's bytes go to disk (the third): exit 2 naming the file and what
    to do, no traceback, no `.tmp` left behind, the snapshots already written intact; once
    there is space, --resume (from the last checkpoint) reproduces the uninterrupted run bit
    for bit. (HDF5 itself never meets the full disk: files are built in memory, so a real
    full tmpfs gives the same OSError from os.write, checked by hand on a 3 MiB tmpfs.)"""
    import errno
    from typer.testing import CliRunner
    from sphsim.cli import app
    from sphsim.io import snapshot as S
    cfg, ref = reference_run
    if checkpointed:   # a checkpoint every step, so one precedes the failure
        cfg = write_yaml(tmp_path / "scene.yaml", SCENE.replace("output: {snapshot_dt: 0.025}",
                                                                "output: {snapshot_dt: 0.025, checkpoint_wall_s: 1e-9}"))
    real_write = os.write

    def full_disk(fd, data):   # the disk fills while the third snapshot's bytes are written
        try:
            name = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            name = ""
        if name.endswith("snapshot_0002.hdf5.tmp"):
            n = real_write(fd, bytes(data[: len(data) // 2]))   # half of it fits
            assert n > 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd to tell the snapshot's file descriptor")
    monkeypatch.setattr(S.os, "write", full_disk)
    out = str(tmp_path / "run")
    r = CliRunner().invoke(app, ["run", cfg, "--out", out, "--quiet"])
    assert r.exit_code == 2, r.output
    assert "No space left on device" in r.output and "snapshot_0002.hdf5" in r.output
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit)
    assert ("--resume" in r.output) == checkpointed and ("--overwrite" in r.output) != checkpointed
    assert not glob.glob(os.path.join(out, "*", "*.tmp"))
    names = sorted(os.path.basename(p) for p in glob.glob(os.path.join(out, "snapshots", "*.hdf5")))
    assert names == ["snapshot_0000.hdf5", "snapshot_0001.hdf5"]
    for n in names:
        assert read_snapshot(os.path.join(out, "snapshots", n)).time == read_snapshot(os.path.join(ref, "snapshots", n)).time
    monkeypatch.setattr(S.os, "write", real_write)
    r = cli("run", cfg, "--out", out, "--quiet", *(["--resume"] if checkpointed else ["--overwrite"]))
    assert r.returncode == 0, r.stderr
    assert snapshots_equal(ref, out) == 5
    diag_equal(ref, out)


def test_a_run_from_before_newtonian_sinks_resumes_with_its_own_sink_softening(tmp_path, cli):
    """A run started before sinks' gravity became Newtonian outside racc (its config.yaml has
    no physics.sinks.gravity_softening) resumes with the old softening (legacy value
    accretion_radius), says so, and continues bit for bit the run the old model gives."""
    cfg = write_yaml(tmp_path / "s.yaml", """
scenario: uniform_sphere
units: code
initial_conditions: {n_particles: 600, seed: 3, internal_energy: 0.015, placement: close_packed}
physics:
  gravity: {softening: 0.01}
  eos: {type: isothermal, cs: 0.1}
  sinks: {enabled: true, density_threshold: 20.0, accretion_radius: 0.1}
time: {t_end: 1.6}
output: {snapshot_dt: 0.2}
""")
    old = write_yaml(tmp_path / "old.yaml", open(cfg).read().replace(
        "accretion_radius: 0.1}", "accretion_radius: 0.1, gravity_softening: accretion_radius}"))
    ref = str(tmp_path / "ref")
    r = cli("run", old, "--out", ref, "--quiet")
    assert r.returncode == 0, r.stderr
    assert read_diagnostics(os.path.join(ref, "diagnostics.csv"))["n_sink"].max() >= 1   # sinks matter here
    out = str(tmp_path / "run")
    r = cli("run", old, "--out", out, "--quiet", "--max-steps", "2")
    assert r.returncode == 0, r.stderr
    y = open(os.path.join(out, "config.yaml")).read()
    assert "gravity_softening: accretion_radius" in y
    with open(os.path.join(out, "config.yaml"), "w") as f:   # as the older code wrote it
        f.write(y.replace("    gravity_softening: accretion_radius\n", ""))
    # asking for the new model explicitly on resume is refused, not overridden in silence
    r = cli("run", cfg, "--out", out, "--quiet", "--resume", "--set", "physics.sinks.gravity_softening=newtonian")
    assert r.returncode == 2 and "predates physics.sinks.gravity_softening" in r.stderr and "--from" in r.stderr
    assert "Traceback" not in r.stderr
    r = cli("run", cfg, "--out", out, "--quiet", "--resume")
    assert r.returncode == 0, r.stderr
    log = open(os.path.join(out, "log.txt")).read()
    assert "predates physics.sinks.gravity_softening" in log and "'accretion_radius'" in log
    snapshots_equal(ref, out)
    diag_equal(ref, out)


def test_diagnostics_write_errors_name_the_file(tmp_path):
    """Python's write errors carry no file name: the diagnostics writer adds it, so a full
    disk hit while writing diagnostics.csv is reported with the file (exit 2 message)."""
    import errno
    from sphsim.io.diagnostics import DiagnosticsWriter

    class Full:
        closed = False

        def write(self, s):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def flush(self):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    w = DiagnosticsWriter(str(tmp_path / "diagnostics.csv"))
    w._f.close()
    w._f = Full()
    for call in (lambda: w.write({"step": 1}), w.flush):
        with pytest.raises(OSError) as e:
            call()
        assert e.value.filename == str(tmp_path / "diagnostics.csv") and e.value.errno == errno.ENOSPC


def test_a_run_from_before_the_softening_term_resumes_without_it(tmp_path, cli):
    """A run with adaptive softening made before its force term existed (config.yaml without
    physics.gravity.softening_correction, checkpoints without the zsoft array) resumes with
    the legacy value (no term), says so, and ends bitwise on the uninterrupted such run."""
    import h5py
    import yaml
    cfg = write_yaml(tmp_path / "s.yaml", """
scenario: uniform_sphere
units: code
initial_conditions: {n_particles: 500, seed: 2, internal_energy: 0.02, placement: close_packed}
physics:
  gravity: {softening: 0.005, adaptive_softening: true}
  eos: {type: isothermal, cs: 0.12}
time: {t_end: 0.3}
output: {snapshot_dt: 0.1}
""")
    base = ["--quiet", "--set", "physics.gravity.softening_correction=false"]
    ref, out = str(tmp_path / "ref"), str(tmp_path / "run")
    assert cli("run", cfg, "--out", ref, *base).returncode == 0
    r = cli("run", cfg, "--out", out, *base, "--max-steps", "6")
    assert r.returncode == 0, r.stderr
    path = os.path.join(out, "config.yaml")
    old = yaml.safe_load(open(path))
    del old["physics"]["gravity"]["softening_correction"]
    yaml.safe_dump(old, open(path, "w"))
    for ck in glob.glob(os.path.join(out, "checkpoints", "*.hdf5")):
        with h5py.File(ck, "a") as f:
            del f["gas"]["zsoft"]
    r = cli("run", cfg, "--out", out, "--quiet", "--resume")
    assert r.returncode == 0, r.stderr
    assert "predates physics.gravity.softening_correction" in open(os.path.join(out, "log.txt")).read()
    assert yaml.safe_load(open(path))["physics"]["gravity"]["softening_correction"] is False
    assert snapshots_equal(ref, out) == 4
    # the term changes this run: with it the trajectory differs
    on = str(tmp_path / "on")
    assert cli("run", cfg, "--out", on, "--quiet").returncode == 0
    with h5py.File(os.path.join(ref, "snapshots", "snapshot_0003.hdf5")) as a, \
            h5py.File(os.path.join(on, "snapshots", "snapshot_0003.hdf5")) as b:
        assert not np.array_equal(a["PartType0/Coordinates"][...], b["PartType0/Coordinates"][...])
