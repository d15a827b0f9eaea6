"""Mistakes a new user makes (found by the 2026-12-15 walk-through audit): each is exit 2
with a message naming the thing and the fix, or a result that stays consistent."""
from __future__ import annotations

import os

import numpy as np

import pytest
from typer.testing import CliRunner

from sphsim.cli import app
from conftest import ROOT, write_yaml

runner = CliRunner()

TINY = """
scenario: uniform_sphere
initial_conditions: {n_particles: 200, internal_energy: 0.2, seed: 4}
physics:
  gravity: {softening: 0.02}
  hydro: {n_neighbours: 40}
time: {t_end: 0.05}
output: {snapshot_dt: 0.025}
"""

GRAVITY_ONLY = """
scenario: plummer
initial_conditions: {n_particles: 200, seed: 1}
physics:
  gravity: {softening: 0.05}
  hydro: {enabled: false}
time: {t_end: 0.02}
output: {snapshot_dt: 0.01}
"""


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    cfg = write_yaml(d / "tiny.yaml", TINY)
    r = runner.invoke(app, ["run", cfg, "--out", str(d / "run"), "--quiet"])
    assert r.exit_code == 0, r.output
    return cfg, str(d / "run")


def _err(r):
    return r.output + (r.stderr if r.stderr_bytes is not None else "")


@pytest.mark.parametrize("threads", ["0", "-1", "999"])
def test_bench_step_threads_out_of_range(threads):
    r = runner.invoke(app, ["bench", "step", "--scene", "evrard", "--n", "100", "--steps", "1", "--threads", threads])
    assert r.exit_code == 2 and "--threads" in _err(r)


def test_movie_of_a_snapshot_file_names_the_run_directory(tiny_run):
    _, run = tiny_run
    snap = os.path.join(run, "snapshots", "snapshot_0001.hdf5")
    r = runner.invoke(app, ["movie", snap])
    assert r.exit_code == 2 and "takes a run directory" in _err(r) and f"sphsim movie {run}" in _err(r)
    assert not os.path.exists(os.path.join(run, "snapshots", "movie.mp4"))


def test_runs_and_sweeps_do_not_share_a_directory(tiny_run, tmp_path):
    cfg, run = tiny_run
    r = runner.invoke(app, ["sweep", cfg, "--grid", "physics.gravity.theta=0.5,0.7", "--out", run, "--workers", "1"])
    assert r.exit_code == 2 and "holds a run" in _err(r)
    assert not os.path.exists(os.path.join(run, "summary.csv"))
    sw = tmp_path / "sw"
    sw.mkdir()
    (sw / "summary.csv").write_text("physics.gravity.theta,status\n")
    r = runner.invoke(app, ["run", cfg, "--out", str(sw), "--overwrite"])
    assert r.exit_code == 2 and "parameter sweep" in _err(r)
    assert not (sw / "snapshots").exists()


def test_an_unknown_scheduler_address_is_exit_2_before_any_point(tiny_run, tmp_path):
    cfg, _ = tiny_run
    out = tmp_path / "sw"
    r = runner.invoke(app, ["sweep", cfg, "--grid", "physics.gravity.theta=0.5,0.7", "--out", str(out),
                            "--scheduler", "foo://bar:1"])
    assert r.exit_code == 2 and "--scheduler foo://bar:1" in _err(r) and "cannot write" not in _err(r)
    assert not any(p.is_dir() for p in out.iterdir())


@pytest.mark.parametrize("key,value", [("scenario", "foo"), ("preset", "turbo")])
def test_a_bad_value_given_with_set_is_named_as_from_set(tiny_run, key, value):
    cfg, _ = tiny_run
    r = runner.invoke(app, ["config", cfg, "--set", f"{key}={value}"])
    assert r.exit_code == 2 and f"key '{key}' in --set" in _err(r)


def test_a_snapshot_or_a_directory_given_as_the_config(tiny_run):
    _, run = tiny_run
    snap = os.path.join(run, "snapshots", "snapshot_0000.hdf5")
    r = runner.invoke(app, ["run", snap])
    assert r.exit_code == 2 and "HDF5" in _err(r) and f"--from {snap}" in _err(r)
    r = runner.invoke(app, ["run", run])
    assert r.exit_code == 2 and "is a directory" in _err(r) and os.path.join(run, "config.yaml") in _err(r)


def test_resume_with_max_steps_below_the_runs_step_says_no_step_was_taken(tiny_run):
    cfg, run = tiny_run
    r = runner.invoke(app, ["run", cfg, "--out", run, "--resume", "--max-steps", "1"])
    assert r.exit_code == 0 and "past --max-steps 1: no step taken" in _err(r)


def test_pressure_of_a_run_without_hydro_is_refused(tmp_path):
    cfg = write_yaml(tmp_path / "g.yaml", GRAVITY_ONLY)
    r = runner.invoke(app, ["run", cfg, "--out", str(tmp_path / "g"), "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["render", str(tmp_path / "g"), "--quantity", "pressure", "--mode", "slice",
                            "--resolution", "32"])
    assert r.exit_code == 2 and "every pressure in this snapshot is 0" in _err(r)


def test_one_snapshot_rendered_among_a_runs_frames_invalidates_their_state(tiny_run, tmp_path):
    """frame_0001.png re-rendered on its own (other width, its own colour limits) had kept
    the run's render.json, so sphsim movie encoded the odd frame without rendering it again."""
    import shutil
    _, run = tiny_run
    d = str(tmp_path / "r")
    shutil.copytree(run, d)
    assert runner.invoke(app, ["render", d, "--resolution", "32"]).exit_code == 0
    state = os.path.join(d, "frames", "render.json")
    assert os.path.exists(state)
    snap = os.path.join(d, "snapshots", "snapshot_0001.hdf5")
    r = runner.invoke(app, ["render", snap, "--resolution", "32", "--width", "0.5"])
    assert r.exit_code == 0 and "renders the set again" in _err(r)
    assert not os.path.exists(state)
    r = runner.invoke(app, ["movie", d, "--resolution", "32"])
    assert r.exit_code == 0 and "rendering all 3 again" in _err(r)
    assert os.path.exists(state)


def test_resume_with_another_scenario_names_the_scenario_key():
    """Another scenario differs in many keys; the --resume refusal names `scenario`, not the
    first differing key in alphabetical order (initial_conditions.internal_energy)."""
    from sphsim.config import resolve, resume_mismatch
    old = resolve({"scenario": "evrard", "units": "code"})
    new = resolve({"scenario": "plummer", "units": "code"})
    assert resume_mismatch(old, new) == "scenario"
    assert resume_mismatch(old, resolve({"scenario": "evrard", "units": "code",
                                         "physics": {"gravity": {"theta": 0.5}}})) == "physics.gravity.theta"


def test_bad_particle_in_an_initial_conditions_file_names_the_fix(tmp_path):
    from sphsim.io.snapshot import SnapshotError, validate_particles
    from sphsim.state import ParticleState
    g = ParticleState.from_arrays(np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3), u=np.ones(3), h=np.ones(3))
    g.u[1] = -1.0
    with pytest.raises(SnapshotError, match=r"particle index 1 .*fix or remove that particle"):
        validate_particles(g, "ic.hdf5")
