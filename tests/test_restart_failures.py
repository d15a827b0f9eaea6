"""Stops that go wrong and the restarts after them: a step that turns non-finite (exit 3 with
the checkpoint of the state it started from), a second signal during a step's bookkeeping,
snapshots left by lost work, a damaged newest checkpoint or config.yaml, --overwrite."""
from __future__ import annotations

import glob
import os

import h5py
import numpy as np
import pytest

from sphsim.config import load_config
from sphsim.io import checkpoint as ckpt
from sphsim.io.diagnostics import read_diagnostics
from sphsim.simulation import Simulation
from conftest import write_yaml
from test_run import diag_equal, snapshots_equal

SCENE = """
scenario: uniform_sphere
initial_conditions: {{n_particles: 300, internal_energy: 0.2, seed: 4}}
physics:
  gravity: {{method: tree, theta: 0.6, softening: 0.02}}
  hydro: {{n_neighbours: 40}}
integrator: {{timesteps: {ts}, dt_max: {dt_max}}}
time: {{t_end: {t_end}}}
output: {{snapshot_dt: 0.025, checkpoint_wall_s: 1.0e-6}}
"""


def _sim(tmp_path, name, ts="global", t_end=0.1, dt_max="null", **kw):
    cfg = load_config(write_yaml(tmp_path / f"{name}.yaml", SCENE.format(ts=ts, t_end=t_end, dt_max=dt_max)))
    return Simulation(cfg, str(tmp_path / name), log_stdout=False, **kw)


def _finite(path):
    gas, sinks, sc, _ = ckpt.read_checkpoint(path)
    return all(np.all(np.isfinite(getattr(gas, f))) for f in gas.ARRAYS if getattr(gas, f).dtype.kind == "f"), sc


@pytest.mark.parametrize("how", ["nan", "kernel_error"])
@pytest.mark.parametrize("ts", ["global", "individual"])
def test_a_step_that_turns_non_finite_is_checkpointed_as_it_started(tmp_path, ts, how, monkeypatch):
    """NaN accelerations at the 3rd step's force evaluation, or the ValueError a kernel's
    input check raises on such values ("positions contains NaN or inf", as the tree build
    of the next substep of a block did): exit 3, no traceback, and the checkpoint is the
    finite state at the start of that step. The ValueError had ended the run with a
    traceback and exit 1; check_physical caught the NaN but the NaN state was
    checkpointed, and its --resume died in the tree build."""
    ref = _sim(tmp_path, "ref", ts)
    assert ref.run().exit_code == 0
    steps_ref = read_diagnostics(os.path.join(ref.outdir, "diagnostics.csv"))["step"]
    calls = {"n": 0, "step": None}
    orig = Simulation.compute_forces

    def poisoned(self, *a, **k):
        orig(self, *a, **k)
        if self.step == 2:   # inside the third step (or block)
            calls["n"] += 1
            if calls["n"] == 1:
                if how == "kernel_error":
                    raise ValueError("positions contains NaN or inf (particle 7)")
                self.gas.acc[:, 0] = np.nan
    monkeypatch.setattr(Simulation, "compute_forces", poisoned)
    sim = _sim(tmp_path, "bad", ts)
    res = sim.run()
    assert res.exit_code == 3, res.message
    assert "start of that step (step 2" in res.message
    ok, sc = _finite(ckpt.latest_checkpoint(sim.ckpt_dir))
    assert ok and sc["step"] == 2
    d = read_diagnostics(os.path.join(sim.outdir, "diagnostics.csv"))
    assert list(d["step"]) == [0, 1, 2]
    # the state it holds is the one the healthy run had there: the resume (without the
    # poison) continues as the uninterrupted run, bit for bit
    monkeypatch.setattr(Simulation, "compute_forces", orig)
    cfg = load_config(write_yaml(tmp_path / "bad.yaml", SCENE.format(ts=ts, t_end=0.1, dt_max="null")))
    assert Simulation(cfg, sim.outdir, resume=True, log_stdout=False).run().exit_code == 0
    assert diag_equal(ref.outdir, sim.outdir) == len(steps_ref)
    assert snapshots_equal(ref.outdir, sim.outdir) == 5


def test_resume_of_a_checkpoint_with_a_non_finite_state_is_exit_3_not_a_traceback(tmp_path, cli):
    """Checkpoints written by older code at an unphysical stop held the broken state."""
    sim = _sim(tmp_path, "run", max_steps=2)
    assert sim.run().exit_code == 0
    path = ckpt.latest_checkpoint(sim.ckpt_dir)
    with h5py.File(path, "r+") as f:
        f["gas/vel"][5, 1] = np.nan
    before = open(path, "rb").read()
    r = cli("run", str(tmp_path / "run.yaml"), "--out", sim.outdir, "--resume", "--quiet")
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr and "holds an unphysical state" in r.stderr and "--from" in r.stderr
    assert open(path, "rb").read() == before and ckpt.latest_checkpoint(sim.ckpt_dir) == path


@pytest.mark.parametrize("where", ["write_snapshot", "diag_write"])
def test_a_second_signal_during_the_bookkeeping_keeps_the_last_checkpoint(tmp_path, where, monkeypatch):
    """A second Ctrl-C after a step but before its snapshot index or diagnostics row were
    updated had written a checkpoint of that half-done state: the resume then took a step
    of length 0 and every later snapshot differed. The bookkeeping is part of the step now:
    the abort keeps the last complete checkpoint, and the resume is bitwise."""
    ref = _sim(tmp_path, "ref")
    assert ref.run().exit_code == 0
    sim = _sim(tmp_path, "run")
    hits = {"n": 0}
    if where == "write_snapshot":
        orig = Simulation.write_snapshot

        def hook(self, index):
            if index == 2:
                self._interrupted = True
                raise KeyboardInterrupt   # what _on_sigint raises on the second signal
            return orig(self, index)
        monkeypatch.setattr(Simulation, "write_snapshot", hook)
    else:
        orig_row = Simulation.diagnostics_row

        def hook(self, dt):
            hits["n"] += 1
            if hits["n"] == 4:
                self._interrupted = True
                raise KeyboardInterrupt
            return orig_row(self, dt)
        monkeypatch.setattr(Simulation, "diagnostics_row", hook)
    res = sim.run()
    assert res.exit_code == 130 and "aborted inside a step" in res.message
    monkeypatch.undo()
    cfg = load_config(str(tmp_path / "run.yaml"))
    assert Simulation(cfg, sim.outdir, resume=True, log_stdout=False).run().exit_code == 0
    assert diag_equal(ref.outdir, sim.outdir) == len(read_diagnostics(os.path.join(ref.outdir, "diagnostics.csv"))["step"])
    assert snapshots_equal(ref.outdir, sim.outdir) == 5


def test_snapshots_of_lost_work_are_set_aside_on_resume(tmp_path):
    """A run killed after writing snapshots past its last checkpoint: the resume with a
    shorter t_end must not leave them in the series (times past t_end, out of order); they
    go to snapshots/lost_work/. The final snapshot of a --max-steps stop (written at the
    checkpoint's own time, with the next index) stays."""
    full = _sim(tmp_path, "full", dt_max=0.0125)   # two steps per snapshot interval
    assert full.run().exit_code == 0
    sim = _sim(tmp_path, "run", max_steps=3, dt_max=0.0125)
    assert sim.run().exit_code == 0
    snaps = lambda: sorted(os.path.basename(p) for p in glob.glob(os.path.join(sim.snap_dir, "snapshot_*.hdf5")))
    have = snaps()
    _, sc = _finite(ckpt.latest_checkpoint(sim.ckpt_dir))
    k = int(sc["snap_index"])
    assert have[-1] == f"snapshot_{k:04d}.hdf5"   # the --max-steps stop's final snapshot
    for j in range(k, 5):   # as the killed continuation wrote them
        src = os.path.join(full.snap_dir, f"snapshot_{j:04d}.hdf5")
        with open(src, "rb") as a, open(os.path.join(sim.snap_dir, os.path.basename(src)), "wb") as b:
            b.write(a.read())
    cfg = load_config(write_yaml(tmp_path / "run2.yaml", SCENE.format(ts="global", t_end=0.05, dt_max=0.0125)))
    res = Simulation(cfg, sim.outdir, resume=True, log_stdout=False).run()
    assert res.exit_code == 0
    times = []
    for p in sorted(glob.glob(os.path.join(sim.snap_dir, "snapshot_*.hdf5"))):
        with h5py.File(p) as f:
            times.append(float(f["Header"].attrs["Time"]))
    assert times == sorted(times) and times[-1] == pytest.approx(0.05)
    lost = sorted(os.listdir(os.path.join(sim.snap_dir, "lost_work")))
    assert lost == [f"snapshot_{j:04d}.hdf5" for j in range(k, 5)]   # snapshot k too: not at the checkpoint time now
    assert "lost_work" in open(os.path.join(sim.outdir, "log.txt")).read()
    # and a plain --max-steps stop resumed leaves nothing aside
    again = _sim(tmp_path, "again", max_steps=3, dt_max=0.0125)
    assert again.run().exit_code == 0
    cfg = load_config(str(tmp_path / "again.yaml"))
    assert Simulation(cfg, again.outdir, resume=True, log_stdout=False).run().exit_code == 0
    assert not os.path.exists(os.path.join(again.snap_dir, "lost_work"))
    assert snapshots_equal(full.outdir, again.outdir) == 5


def test_a_damaged_newest_checkpoint_resumes_from_the_older_one(tmp_path):
    ref = _sim(tmp_path, "ref")
    assert ref.run().exit_code == 0
    sim = _sim(tmp_path, "run", max_steps=4)
    assert sim.run().exit_code == 0
    files = ckpt.all_checkpoints(sim.ckpt_dir)
    assert len(files) == 2
    with open(files[-1], "r+b") as f:
        f.truncate(1000)
    cfg = load_config(str(tmp_path / "run.yaml"))
    assert Simulation(cfg, sim.outdir, resume=True, log_stdout=False).run().exit_code == 0
    assert "resumed from the older" in open(os.path.join(sim.outdir, "log.txt")).read()
    assert diag_equal(ref.outdir, sim.outdir) == len(read_diagnostics(os.path.join(ref.outdir, "diagnostics.csv"))["step"])
    assert snapshots_equal(ref.outdir, sim.outdir) == 5


def test_a_damaged_config_yaml_is_exit_2_naming_it(tmp_path, cli):
    sim = _sim(tmp_path, "run", max_steps=1)
    assert sim.run().exit_code == 0
    with open(os.path.join(sim.outdir, "config.yaml"), "w") as f:
        f.write("a: [\n")
    r = cli("run", str(tmp_path / "run.yaml"), "--out", sim.outdir, "--resume", "--quiet")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "config.yaml" in r.stderr and "--overwrite" in r.stderr


def test_overwrite_removes_what_was_made_of_the_old_run(tmp_path):
    sim = _sim(tmp_path, "run", max_steps=1)
    assert sim.run().exit_code == 0
    os.makedirs(os.path.join(sim.outdir, "plots"))
    open(os.path.join(sim.outdir, "plots", "energy.png"), "wb").close()
    open(os.path.join(sim.outdir, "movie.mp4"), "wb").close()
    cfg = load_config(str(tmp_path / "run.yaml"))
    assert Simulation(cfg, sim.outdir, overwrite=True, max_steps=1, log_stdout=False).run().exit_code == 0
    assert not os.path.exists(os.path.join(sim.outdir, "plots")) and not os.path.exists(os.path.join(sim.outdir, "movie.mp4"))


def test_a_signal_inside_a_long_block_drops_it_and_checkpoints_its_start(tmp_path, monkeypatch):
    """Individual steps: a signal was honoured only at the end of the block, which can take
    minutes (a batch system's SIGKILL follows its SIGTERM sooner). Now a block whose end is
    more than BLOCK_FINISH_S away is dropped: exit 130, the checkpoint holds the block's
    start, and the resume equals the uninterrupted run bit for bit."""
    from conftest import ROOT
    sets = ["initial_conditions.n_particles=600", "time.t_end=0.6", "output.snapshot_dt=0.15",
            "integrator.timesteps=individual", "output.checkpoint_wall_s=1e-6"]

    def make(name):
        return Simulation(load_config(os.path.join(ROOT, "configs", "evrard.yaml"), sets), str(tmp_path / name),
                          log_stdout=False)
    ref = make("ref")
    assert ref.run().exit_code == 0
    d = read_diagnostics(os.path.join(ref.outdir, "diagnostics.csv"))
    assert d["n_substeps"][3] > 2
    orig = Simulation.compute_forces
    seen = {"n": 0}

    def signalled(self, *a, **k):
        orig(self, *a, **k)
        if self.step == 2:
            seen["n"] += 1
            if seen["n"] == 2:   # (the second substep of block 3): as _on_sigint does
                self._interrupted = True
                self._signal_name = "SIGTERM"
    monkeypatch.setattr(Simulation, "compute_forces", signalled)
    monkeypatch.setattr(Simulation, "BLOCK_FINISH_S", 0.0)
    sim = make("run")
    res = sim.run()
    assert res.exit_code == 130 and "the block was dropped" in res.message, res.message
    ok, sc = _finite(ckpt.latest_checkpoint(sim.ckpt_dir))
    assert ok and sc["step"] == 2
    monkeypatch.undo()
    again = Simulation(load_config(os.path.join(ROOT, "configs", "evrard.yaml"), sets), sim.outdir, resume=True,
                       log_stdout=False)
    assert again.run().exit_code == 0
    assert diag_equal(ref.outdir, sim.outdir) == len(d["step"])
    assert snapshots_equal(ref.outdir, sim.outdir) == 5
