"""The step loop: owns the state, the output cadence, checkpoints and the stop conditions.

One way through: the resolved config builds the initial conditions (or a checkpoint restores
them), the :class:`~sphsim.forces.ForceCalculator` evaluates only the physics the config
enables, :mod:`sphsim.integrate` advances the state with a KDK leapfrog, and snapshots,
checkpoints and diagnostics are written at the edges.

Exit codes (INTERFACE.md): 0 done (t_end or --max-steps), 3 unphysical (after a checkpoint),
130 interrupted (after a checkpoint).
"""
from __future__ import annotations

import math
import os
import shutil
import signal
import sys
import time as _time
from dataclasses import dataclass

import numpy as np
import yaml

from sphsim import integrate
from sphsim.config import ConfigError, dump_yaml, fill_legacy, physics_hash, resume_mismatch
from sphsim.forces import ForceCalculator
from sphsim.io import checkpoint as ckpt
from sphsim.io.diagnostics import DiagnosticsWriter, conserved
from sphsim.io.snapshot import SnapshotError, write_snapshot
from sphsim.physics.parallel import SMALL_SUBSTEP, one_thread
from sphsim.physics.sinks import near_removed, removed_density, survivor_densities
from sphsim.state import ParticleState, SinkState
from sphsim.units import make_units


class _BlockAbort(Exception):
    """A signal arrived inside a long block of individual time steps: the block is dropped
    and the state it started from is checkpointed."""


class Unphysical(Exception):
    """The state became unphysical (NaN/inf, negative density or energy, dt < dt_min)."""


def _rng_state(rng: np.random.Generator):
    return rng.bit_generator.state


@dataclass
class RunResult:
    exit_code: int
    message: str
    steps: int
    time: float


class Simulation:
    def __init__(self, cfg: dict, outdir: str, resume: bool = False, overwrite: bool = False,
                 max_steps: int | None = None, progress: bool = False, log_stdout: bool = True):
        self.cfg = cfg
        self.outdir = outdir
        self.max_steps = max_steps
        self.progress = progress
        self.log_stdout = log_stdout
        self.units = make_units(cfg["units"])
        self.G = self.units.G
        self.ndim = int(cfg["dimensions"])
        self.snap_dir = os.path.join(outdir, "snapshots")
        self.ckpt_dir = os.path.join(outdir, "checkpoints")
        self.config_yaml = dump_yaml(cfg)
        self.phash = physics_hash(cfg)
        self._interrupted = False
        self._in_step = False
        self._pre = None
        self.phase_seconds: dict = {}
        self.adiabatic = cfg["physics"]["eos"]["type"] == "adiabatic"
        self.hydro = cfg["physics"]["hydro"]["enabled"]
        self.sinks_on = cfg["physics"]["sinks"]["enabled"]
        self.tdep_alpha = cfg["physics"]["viscosity"]["time_dependent"]
        self.individual = cfg["integrator"]["timesteps"] == "individual"
        v = cfg["physics"]["viscosity"]
        # (conductivity diffuses u, which only an adiabatic gas has)
        self.courant = integrate.courant_number(cfg["integrator"]["courant"], v["alpha"], v["alpha_max"],
                                                v["time_dependent"], v["conductivity"] if self.adiabatic else 0.0)
        self._block_info = None
        if resume:
            self._prepare_dir(resume, overwrite)
            self._logf = open(os.path.join(outdir, "log.txt"), "a")
            self._restore()
        else:
            # the initial conditions first: a start that fails on them (exit 2) must not have
            # replaced the run in --out (--overwrite), nor the file it was to start from
            self._check_fresh_dir(overwrite)
            self._initialise()
            self._prepare_dir(resume, overwrite)
            self._logf = open(os.path.join(outdir, "log.txt"), "a")
        self.forces = ForceCalculator(cfg, self.G, self.box)
        if getattr(self, "_no_stored_curl", False):
            self.forces.stored_balsara = False
        self.sink_model = None
        if self.sinks_on:
            from sphsim.physics import sinks as S
            self.sink_model = S.SinkModel(cfg["physics"]["sinks"], self.G, self.ndim)

    # ------------------------------------------------------------------ setup
    def log(self, msg: str, echo: bool = True) -> None:
        """A line in log.txt, and (``echo``, unless quiet) on the terminal."""
        try:
            self._logf.write(msg + "\n")
            self._logf.flush()
        except OSError as e:
            if e.filename:
                raise
            raise OSError(e.errno, e.strerror or str(e), self._logf.name) from e
        if self.log_stdout and echo:
            print(msg, file=sys.stderr if self.progress else sys.stdout, flush=True)

    def _holds_run(self) -> bool:
        return any(os.path.isdir(p) and any(os.scandir(p)) for p in (self.snap_dir, self.ckpt_dir))

    def _check_fresh_dir(self, overwrite: bool) -> None:
        if self._holds_run() and not overwrite:
            raise ConfigError(f"output directory '{self.outdir}' already holds a run; use --resume to continue it, "
                              f"--overwrite to replace it, or --out to choose another directory")

    def _prepare_dir(self, resume: bool, overwrite: bool) -> None:
        d = self.outdir
        if any(os.path.isfile(os.path.join(d, f)) for f in ("summary.csv", "sweep.log")):
            raise ConfigError(f"output directory '{d}' holds a parameter sweep (summary.csv, sweep.log), not a run; "
                              f"choose another --out (a sweep's points are its subdirectories)")
        # a run is there once it wrote a snapshot or a checkpoint; a start that failed on its
        # initial state (exit 2) left only config.yaml and logs, which a new start replaces
        holds_run = any(os.path.isdir(p) and any(os.scandir(p)) for p in (self.snap_dir, self.ckpt_dir))
        if resume:
            if not os.path.exists(os.path.join(d, "config.yaml")):
                raise ConfigError(f"--resume: '{d}' holds no run (no config.yaml); start it without --resume")
            cpath = os.path.join(d, "config.yaml")
            try:
                with open(cpath) as f:
                    old = yaml.safe_load(f)
            except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
                raise ConfigError(f"--resume: '{cpath}' (the run's record of its settings) cannot be read "
                                  f"({str(e).splitlines()[0]}); restore it, or rerun with --overwrite to start again")
            if not isinstance(old, dict):
                raise ConfigError(f"--resume: '{cpath}' (the run's record of its settings) holds no settings; "
                                  f"restore it, or rerun with --overwrite to start again")
            self._legacy = fill_legacy(old, self.cfg)
            if self._legacy:   # the run predates these keys: it continues as it started
                self.config_yaml = dump_yaml(self.cfg)
                self.phash = physics_hash(self.cfg)
            key = resume_mismatch(old, self.cfg)
            if key is not None and (old or {}).get("scenario") == "file" and self.cfg["scenario"] != "file":
                raise ConfigError(f"--resume: the run in '{d}' started from a file (scenario file, e.g. with --from), "
                                  f"not from this config's initial conditions: resume it with the --from it started "
                                  f"with, or with its own config: sphsim run {os.path.join(d, 'config.yaml')} --out "
                                  f"{d} --resume")
            if key is not None:
                raise ConfigError(f"--resume: key '{key}' differs from the run in '{d}' "
                                  f"(was {self._get(old, key)!r}, now {self._get(self.cfg, key)!r}); only time.t_end "
                                  f"and output.* may change on resume. Use the run's config, or a new --out DIR; to "
                                  f"go on from this run's last snapshot with the new settings: sphsim run CONFIG "
                                  f"--from {self._last_snapshot_hint(d)} --out NEW_DIR")
            last = ckpt.latest_checkpoint(self.ckpt_dir)
            if last is None:
                raise ConfigError(f"--resume: '{self.ckpt_dir}' holds no checkpoint to continue from; "
                                  f"rerun with --overwrite to start again")
            try:
                t_now = float(ckpt.checkpoint_scalars(last)["t"])
            except (OSError, KeyError, ValueError):
                t_now = None   # unreadable: _restore names the file
            t_end = float(self.cfg["time"]["t_end"])
            if t_now is not None and t_end < t_now - 1e-12 * max(abs(t_now), 1.0):
                raise ConfigError(f"--resume: time.t_end = {t_end:g} lies before the run's time t = {t_now:.6g} "
                                  f"in '{d}'; give a later time.t_end (--set time.t_end=...) to extend the run")
        elif holds_run or os.path.exists(os.path.join(d, "config.yaml")):
            if holds_run and not overwrite:
                raise ConfigError(f"output directory '{d}' already holds a run; use --resume to continue it, "
                                  f"--overwrite to replace it, or --out to choose another directory")
            # the old run's outputs, and what render, movie and plot made of them
            for sub in ("snapshots", "checkpoints", "frames", "plots") if holds_run else ():
                shutil.rmtree(os.path.join(d, sub), ignore_errors=True)
            for fn in ("diagnostics.csv", "log.txt", "config.yaml") + (("movie.mp4",) if holds_run else ()):
                if os.path.exists(os.path.join(d, fn)):
                    os.remove(os.path.join(d, fn))
        try:
            os.makedirs(self.snap_dir, exist_ok=True)
            os.makedirs(self.ckpt_dir, exist_ok=True)
            tmp = self.outdir + "/config.yaml.tmp"
            with open(tmp, "w") as f:
                f.write(self.config_yaml)
            os.replace(tmp, os.path.join(d, "config.yaml"))
        except OSError as e:
            where = f" ('{e.filename}')" if e.filename else ""
            raise ConfigError(f"output directory '{d}' cannot be created or written{where}: {e.strerror or e}; "
                              f"choose another --out DIR")

    @staticmethod
    def _get(d, key):
        for p in key.split("."):
            if not isinstance(d, dict):
                return None
            d = d.get(p)
        return d

    def _box(self, ic_box) -> np.ndarray:
        dom = self.cfg["domain"]
        if not dom["periodic"]:
            return np.zeros(3)
        b = dom["box_size"] or ic_box
        if b is None:
            raise ConfigError("domain.periodic is true but no box size is known: set domain.box_size: [Lx, Ly, Lz]")
        b = np.array(b, dtype=np.float64)
        if self.ndim == 2:
            b[2] = 0.0
        return b

    def _check_initial_conditions(self, ic) -> None:
        """Bad input that the physics would not catch, or would catch as something else."""
        cfg, g, box = self.cfg, self.gas, self.box
        t0 = float(ic.time)
        if not math.isfinite(t0):
            raise ConfigError(f"initial_conditions: the initial time is {t0} (the file's /Header Time?); "
                              f"set initial_conditions.reset_time: true to start at t = 0")
        t_end = float(cfg["time"]["t_end"])
        if t0 >= t_end:
            raise ConfigError(f"the initial time t = {t0:g} is not before time.t_end = {t_end:g}: set a later "
                              f"time.t_end, or initial_conditions.reset_time: true for a file")
        dt_probe = 1e-6 * min(float(cfg["output"]["snapshot_dt"]), float(cfg["integrator"]["dt_max"] or math.inf))
        if t0 + dt_probe == t0:
            raise ConfigError(f"the initial time t = {t0:g} is too large for steps to advance the clock before "
                              f"time.t_end = {t_end:g}; set initial_conditions.reset_time: true for a file")
        per = box > 0
        if np.any(per) and g.n:
            nn = float(cfg["physics"]["hydro"]["n_neighbours"])
            if cfg["physics"]["hydro"]["enabled"] and g.n < nn:
                raise ConfigError(f"{g.n} gas particles in the periodic box are fewer than physics.hydro.n_neighbours "
                                  f"= {nn:g}: each smoothing length would wrap the box; use more particles "
                                  f"(initial_conditions.n_particles) or fewer neighbours")
            span = np.abs(g.pos[:, per]).max(axis=0)
            if np.any(span > 0.51 * box[per]) and cfg["domain"]["box_size"] is not None:
                raise ConfigError(f"the initial conditions reach {2 * span.max():.4g} across, beyond the periodic "
                                  f"domain.box_size {cfg['domain']['box_size']}: the particles would be folded "
                                  f"into the box; set domain.box_size: null (the scenario's box) or a larger box")

    def _initialise(self) -> None:
        from sphsim.scenarios.base import ScenarioContext, get_scenario
        cfg = self.cfg
        ic_cfg = cfg["initial_conditions"]
        self.rng = np.random.default_rng(int(ic_cfg.get("seed", 1)))
        ctx = ScenarioContext(ndim=self.ndim, units=self.units, G=self.G, rng=self.rng,
                              physics=cfg["physics"], domain=cfg["domain"])
        if cfg["scenario"] == "file":
            from sphsim.scenarios.file import Params, generate
        else:
            sc = get_scenario(cfg["scenario"])
            Params, generate = sc.params, sc.generate
        try:
            ic = generate(Params.model_validate(ic_cfg), ctx)
        except SnapshotError as e:
            raise ConfigError(f"initial_conditions.path: {e}")
        except ValueError as e:
            raise ConfigError(f"initial_conditions ({cfg['scenario']}): {e}")
        self.gas = ic.gas
        self._ic_notes = list(ic.notes)
        self.sinks = ic.sinks if ic.sinks is not None else SinkState.empty(0)
        self.box = self._box(ic.box_size)
        self._check_initial_conditions(ic)
        if self.ndim == 2:
            self.gas.pos[:, 2] = 0.0
            self.gas.vel[:, 2] = 0.0
        self.gas.alpha[:] = cfg["physics"]["viscosity"]["alpha"]
        h_fixed = cfg["physics"]["hydro"]["h_fixed"]
        if h_fixed is not None:
            self.gas.h[:] = h_fixed
        if np.any(self.box > 0):
            integrate.wrap_periodic(self.gas.pos, self.box)
        self.t = float(ic.time)
        self.t_start = self.t
        self.step = 0
        self.snap_index = 0
        self.snap_t0, self.snap_k0 = self.t_start, 0
        self._snap_dt = float(cfg["output"]["snapshot_dt"])
        self.last_snap_t = self.t_start
        self.dt_last = 0.0
        self.next_id = int(max(self.gas.ids.max(initial=0), self.sinks.ids.max(initial=0))) + 1
        self.e0 = None
        self.wall_before = 0.0
        self.updates = 0
        # criterion bound: the particle updates a scheme advancing every particle with exactly
        # its own criterion step (no power-of-two rounding, no limiter) would need over the
        # same steps, sum over steps of L / dt_i (a diagnostic; docs/performance.md, #8)
        self.updates_bound = 0.0
        self._bound_updates0 = 0  # updates before the bound was counted (old checkpoints)
        self._dts_last = None
        self.woken = 0  # particles woken by the time-step limiter (this process)
        self.resumed = False
        # the energy budget (diagnostics e_sinks, e_radiated): the energy taken out by sink
        # events, and the heat a barotropic or isothermal gas radiates away
        self.e_sinks = 0.0
        self.e_radiated = 0.0
        self.e_scale = None   # |E_kin| + |E_pot| + |E_therm| at step 0 (the energy runaway guard)
        self._event_updates = 0  # re-evaluated neighbours of gas accreted between synchronisation points

    def _restore(self) -> None:
        ckpt.remove_stale_tmp(self.ckpt_dir, self.snap_dir)
        # the newest readable checkpoint (the previous one is kept for when the newest was
        # damaged, e.g. by a disk that failed after its rename)
        bad = []
        for path in reversed(ckpt.all_checkpoints(self.ckpt_dir)):
            try:
                gas, sinks, sc, old_yaml = ckpt.read_checkpoint(path)
                break
            except (OSError, KeyError, ValueError) as e:
                bad.append((path, e))
        else:
            if not bad:
                raise ConfigError(f"--resume: '{self.ckpt_dir}' holds no checkpoint to continue from; "
                                  f"rerun with --overwrite to start again")
            path, e = bad[0]
            raise ConfigError(f"--resume: checkpoint '{path}' cannot be read ({e})"
                              + (" and neither can the older ones" if len(bad) > 1 else "")
                              + "; rerun with --overwrite")
        self._restore_notes = [f"checkpoint {os.path.relpath(p, self.outdir)} cannot be read ({e}); resumed from the "
                               f"older {os.path.relpath(path, self.outdir)}" for p, e in bad]
        self.gas, self.sinks = gas, sinks
        if gas.n and not np.any(gas.curlv):
            # a checkpoint from before curl v was stored: recompute the inactive neighbours'
            # Balsara factors until the next full force evaluation
            self._no_stored_curl = True
        self.t, self.t_start, self.step = sc["t"], sc["t_start"], sc["step"]
        self.snap_index, self.dt_last, self.next_id = sc["snap_index"], sc["dt_last"], sc["next_id"]
        self.e0, self.wall_before, self.updates = sc["e0"], sc["wall"], sc.get("updates", 0)
        # checkpoints from before the bound existed: count it from this resume on
        self.updates_bound = float(sc.get("updates_bound", 0.0))
        self.e_sinks = float(sc.get("e_sinks", 0.0))
        self.e_radiated = float(sc.get("e_radiated", 0.0))
        self.e_scale = sc.get("e_scale")
        self._bound_updates0 = int(sc.get("updates_bound_from", 0)) if "updates_bound" in sc else self.updates
        self.box = np.array(sc["box"])
        self._restore_snapshot_schedule(sc, old_yaml)
        self._set_aside_lost_snapshots()
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = sc["rng"]
        self.woken = 0
        self.resumed = True

    def _set_aside_lost_snapshots(self) -> None:
        """Snapshots numbered from the checkpoint's next index on were written after it, by
        work that was then lost (a SIGKILL, a crash): the resumed run writes its own. They are
        moved to ``snapshots/lost_work/`` rather than deleted, so that a resume with another
        schedule or t_end cannot leave them in the series (times past t_end, or out of order)."""
        import glob
        lost = []
        for p in glob.glob(os.path.join(glob.escape(self.snap_dir), "snapshot_*.hdf5")):
            try:
                k = int(os.path.basename(p)[9:-5])
            except ValueError:
                continue
            if k > self.snap_index or (k == self.snap_index and not self._is_final_snapshot(p)):
                lost.append(p)
        if not lost:
            return
        dest = os.path.join(self.snap_dir, "lost_work")
        try:
            os.makedirs(dest, exist_ok=True)
            for p in sorted(lost):
                os.replace(p, os.path.join(dest, os.path.basename(p)))
        except OSError as e:
            raise ConfigError(f"--resume: could not move the snapshots written after the last checkpoint to "
                              f"'{dest}' ({e.strerror or e}); move or remove {', '.join(sorted(lost))} and resume again")
        self._restore_notes = getattr(self, "_restore_notes", []) + [
            f"{len(lost)} snapshot(s) written after the checkpoint (work lost when the run stopped) moved to "
            f"{os.path.relpath(dest, self.outdir)}/"]

    def _is_final_snapshot(self, path: str) -> bool:
        """Is ``path`` the snapshot written at the checkpoint's own time when the run stopped
        (``_final_snapshot_if_needed``: it keeps the next index, which the resumed run
        overwrites)?"""
        import h5py
        try:
            with h5py.File(path, "r") as f:
                t = float(f["Header"].attrs["Time"])
        except (OSError, KeyError, ValueError, TypeError):
            return False
        return abs(t - self.t) <= 1e-12 * max(abs(self.t), 1.0)

    def _restore_snapshot_schedule(self, sc: dict, old_yaml) -> None:
        """The snapshot times after a resume. Snapshot k is at snap_t0 + (k - snap_k0) *
        snapshot_dt (at first t_start + k snapshot_dt). ``output.snapshot_dt`` may change on a
        resume (INTERFACE.md): then the schedule is re-anchored so that the next snapshot is the
        first multiple of the new interval after the last snapshot written that lies after the
        current time; the files keep their consecutive numbers and times only increase."""
        dt_new = float(self.cfg["output"]["snapshot_dt"])
        dt_old = sc.get("snap_dt")
        if dt_old is None:   # checkpoints from before the schedule was stored
            try:
                dt_old = float((yaml.safe_load(old_yaml) or {})["output"]["snapshot_dt"])
            except (TypeError, KeyError, ValueError, yaml.YAMLError):
                dt_old = dt_new
        self.snap_t0 = float(sc.get("snap_t0", self.t_start))
        self.snap_k0 = int(sc.get("snap_k0", 0))
        self._snap_dt = float(dt_old)
        self.last_snap_t = (float(sc["last_snap_t"]) if "last_snap_t" in sc
                            else self.snapshot_time(self.snap_index - 1))
        if dt_old != dt_new:
            t_prev = self.last_snap_t
            m = max(1, math.ceil((self.t - t_prev) / dt_new))
            while t_prev + m * dt_new <= self.t + 1e-12 * max(abs(self.t), 1.0):
                m += 1
            self.snap_t0, self.snap_k0, self._snap_dt = t_prev + m * dt_new, self.snap_index, dt_new
            self._schedule_note = (f"output.snapshot_dt changed from {dt_old:g} to {dt_new:g}: snapshot "
                                   f"{self.snap_index:04d} at t = {self.snap_t0:.6g}, then every {dt_new:g}")

    # ------------------------------------------------------------------ outputs
    def snapshot_time(self, k: int) -> float:
        if self.snap_k0 == 0 and self.snap_t0 == self.t_start:
            return self.t_start + k * self._snap_dt   # the original schedule (bitwise as before)
        return self.snap_t0 + (k - self.snap_k0) * self._snap_dt

    def write_snapshot(self, index: int) -> str:
        path = os.path.join(self.snap_dir, f"snapshot_{index:04d}.hdf5")
        extra = self.cfg["output"]["extra_fields"]
        gas = self.gas
        h, rho, P = self.forces.output_fields(gas)
        if h is not gas.h or rho is not gas.rho or P is not gas.P:
            gas = gas.copy()
            gas.h, gas.rho, gas.P = h, rho, P
        if "Potential" in extra and self.forces.pot_ext is not None:
            gas = gas.copy()
            gas.pot = gas.pot + self.forces.pot_ext
        write_snapshot(path, self.t, gas, self.sinks, self.units, self.ndim, self.cfg["scenario"],
                       self.cfg["physics"]["hydro"]["kernel"], self.config_yaml,
                       box_size=float(self.box[0]) if self.box[0] > 0 else 0.0, extra_fields=extra,
                       periodic_box=self.box)
        return path

    def consistent_state(self):
        """What a checkpoint holds, copied: ``(gas, sinks, scalars)``.  Taken at the start of
        every step, so that a step that fails (a non-finite value, a negative density) is
        checkpointed as the state it started from, which resumes bit for bit, rather than
        as the broken state it left."""
        return self.gas.copy(), self.sinks.copy(), self._ckpt_scalars()

    def _ckpt_scalars(self) -> dict:
        return dict(t=self.t, t_start=self.t_start, step=self.step, snap_index=self.snap_index,
                    snap_t0=self.snap_t0, snap_k0=self.snap_k0, snap_dt=self._snap_dt, last_snap_t=self.last_snap_t,
                    dt_last=self.dt_last, next_id=self.next_id, e0=self.e0, wall=self.wall(),
                    updates=self.updates, updates_bound=self.updates_bound,
                    updates_bound_from=self._bound_updates0, e_sinks=self.e_sinks, e_radiated=self.e_radiated,
                    e_scale=self.e_scale, box=self.box.tolist(), rng=_rng_state(self.rng), physics_hash=self.phash)

    def write_checkpoint(self, state=None) -> str:
        """Checkpoint the current state, or ``state`` (from ``consistent_state``)."""
        if state is None:
            gas, sinks, sc = self.gas, self.sinks, self._ckpt_scalars()
        else:
            gas, sinks, sc = state
        self.diag.flush()
        p = ckpt.write_checkpoint(self.ckpt_dir, int(sc["step"]), gas, sinks, sc, self.config_yaml)
        self._last_ckpt_wall = _time.perf_counter()
        return p

    def wall(self) -> float:
        return self.wall_before + (_time.perf_counter() - self._wall0)

    def diagnostics_row(self, dt: float) -> dict:
        eth = self.forces.thermal_specific(self.gas)
        epot = self.forces.potential_energy(self.gas, self.sinks)
        c = conserved(self.gas, self.sinks, eth, epot)
        if self.e0 is None:
            self.e0 = c["e_tot"]
        if self.e_scale is None:   # (at step 0, or the first row after resuming an older checkpoint)
            self.e_scale = abs(c["e_kin"]) + abs(c["e_pot"]) + abs(c["e_therm"])
        err = abs(c["e_tot"] - self.e0) / abs(self.e0) if self.e0 != 0 else abs(c["e_tot"])
        closed = c["e_tot"] + self.e_sinks + self.e_radiated
        err_b = abs(closed - self.e0) / abs(self.e0) if self.e0 != 0 else abs(closed)
        self._budget_drift = abs(closed - self.e0)
        row = dict(step=self.step, time=self.t, dt=dt, n_gas=self.gas.n, n_sink=self.sinks.n, wall_s=self.wall(),
                   energy_error=err, n_active=self.gas.n if self._block_info is None else self._block_info[0],
                   n_substeps=1 if self._block_info is None else self._block_info[1],
                   max_rung=0 if self._block_info is None else self._block_info[2],
                   rho_max=float(self.gas.rho.max()) if self.gas.n else 0.0,
                   h_min=float(self.gas.h.min()) if self.gas.n else 0.0,
                   m_sink=float(self.sinks.mass.sum()), e_sinks=self.e_sinks, e_radiated=self.e_radiated,
                   energy_budget_error=err_b)
        row.update(c)
        return row

    # ------------------------------------------------------------------ checks
    def check_physical(self) -> None:
        g = self.gas
        for name, arr in (("position", g.pos), ("velocity", g.vel), ("acceleration", g.acc),
                          ("internal energy", g.u), ("density", g.rho), ("smoothing length", g.h)):
            bad = ~np.isfinite(arr if arr.ndim == 1 else arr.sum(axis=1))
            if bad.any():
                i = int(np.argmax(bad))
                raise Unphysical(f"non-finite {name} of particle id {int(g.ids[i])} at step {self.step}, "
                                 f"t = {self.t:.6g}. Try a smaller integrator.courant, a larger "
                                 f"physics.gravity.softening, or check the initial conditions.")
        if self.hydro and self.forces.capped is not None:
            from sphsim.physics.density import PERIODIC_FIX
            pid, cap = self.forces.capped
            raise Unphysical(f"the smoothing length of particle id {pid} reached half the periodic "
                             f"period ({cap:.4g}) at step {self.step}, t = {self.t:.6g}, where "
                             f"minimum-image neighbour sums become wrong; {PERIODIC_FIX}")
        if self.hydro:
            if np.any(g.rho <= 0):
                i = int(np.argmax(g.rho <= 0))
                raise Unphysical(f"non-positive density {g.rho[i]:.3g} of particle id {int(g.ids[i])} at step "
                                 f"{self.step}, t = {self.t:.6g}. Check physics.hydro settings.")
            if self.adiabatic and np.any(g.u < 0):
                i = int(np.argmax(g.u < 0))
                raise Unphysical(f"negative internal energy {g.u[i]:.3g} of particle id {int(g.ids[i])} at step "
                                 f"{self.step}, t = {self.t:.6g}. Try a smaller integrator.courant or more "
                                 f"viscosity (physics.viscosity.alpha).")

    # ------------------------------------------------------------------ stepping
    def compute_forces(self, vel=None, u=None, active=None, since=None, refit=False) -> None:
        self.forces.compute(self.gas, self.sinks, vel=vel, u=u, active=active, since=since, refit=refit)

    @property
    def _sink_pair_length(self) -> bool:
        """Sink steps resolve close sink pairs (with the Newtonian sink model)."""
        return self.cfg["physics"]["sinks"].get("gravity_softening", "newtonian") == "newtonian"

    def choose_dt(self) -> float:
        ic = self.cfg["integrator"]
        soft = self.forces.softening(self.gas) if self.forces.gravity else np.full(self.gas.n, 1.0)
        dts = self._particle_timesteps(self.gas, self.courant, ic["eta_accel"], soft, self.hydro, self.adiabatic,
                                               self.forces.gravity)
        dt = float(dts.min()) if self.gas.n else np.inf
        self._dts_last = dts
        self._dt_argmin = int(np.argmin(dts)) if self.gas.n else -1
        if self.sinks.n:
            dt = min(dt, float(integrate.sink_timesteps(self.sinks, ic["eta_accel"], self.box, self._sink_pair_length).min()))
        dt_max = ic["dt_max"] or float(self.cfg["output"]["snapshot_dt"])
        dt = min(dt, dt_max)
        if self.t + dt == self.t:
            raise Unphysical(f"time step {dt:.6g} no longer advances the clock at t = {self.t:.17g} (step "
                             f"{self.step}); start the run nearer t = 0 (initial_conditions.reset_time: true "
                             f"for a file)")
        if dt < ic["dt_min"]:
            what, fix = self.step_limiter()
            raise Unphysical(f"time step {dt:.6g} fell below integrator.dt_min = {ic['dt_min']:.6g} at step {self.step}, "
                             f"t = {self.t:.6g}, set by {what}. {fix}, or lower integrator.dt_min.")
        return dt

    CRAWL_S = 86400.0      # projected wall time to t_end above which a run says what slows it
    CRAWL_AFTER_S = 60.0   # judged after this much wall time in the process,
    CRAWL_EVERY_S = 30.0   # and again at this interval until it warns

    def _check_pace(self, t_end: float) -> None:
        """Once per process: if the pace of the last interval projects more than a day of wall
        time to t_end, say so and name what sets the smallest step (a run can crawl without
        ever reaching integrator.dt_min, e.g. sinks with a tiny accretion radius)."""
        now = _time.perf_counter()
        if self._pace_warned or now - self._wall0 < self.CRAWL_AFTER_S or now - self._pace_checked < self.CRAWL_EVERY_S:
            return
        # the pace of the last interval, not since the start: the first minute of a cold start
        # is mostly JIT compilation, which would project a crawl that is not there
        t_prev, w_prev = self._pace_mark
        self._pace_checked, self._pace_mark = now, (self.t, now)
        if w_prev is None:
            return
        done = self.t - t_prev
        remain = (t_end - self.t) * (now - w_prev) / done if done > 0 else math.inf
        if remain > self.CRAWL_S:
            self._pace_warned = True
            what, fix = self.step_limiter()
            hours = "more than 1e6" if not math.isfinite(remain) or remain > 3.6e9 else f"~{remain / 3600:.3g}"
            u = "" if self.units.is_code else f" {self.units.time}"
            self.log(f"warning: at the pace of the last {now - w_prev:.0f} s ({done / (now - w_prev):.3g}{u} of simulated time per wall "
                     f"second) reaching time.t_end = {t_end:g}{u} takes {hours} hours; the smallest step "
                     f"({self.dt_last:.3g}{u}) is set by {what}. {fix}.")

    def _particle_timesteps(self, g, courant, eta, soft, use_hydro, adiabatic, use_grav, index=None):
        """``integrate.particle_timesteps``, and near an unsoftened point-mass external
        potential the acceleration criterion with the distance r to it as the length,
        dt <= sqrt(eta_accel r / |a|) (= sqrt(eta_accel r^3 / G M) there: ~28 steps per
        circular orbit at eta_accel = 0.05): its pull has no softening length, and with the
        particle's own (gas softening or H / 2) a radial plunge leapt across the singularity
        and gained orders of magnitude in energy (the 2026-12-15 extremes audit: e_tot -2.1
        -> +8.2e4, exit 0). A particle driven onto the centre then stops the run at
        integrator.dt_min (exit 3) instead."""
        dts = integrate.particle_timesteps(g, courant, eta, soft, use_hydro, adiabatic, use_grav, index=index)
        if self.forces.ext is not None and self.forces.ext["type"] == "point_mass" and g.n:
            sel = slice(None) if index is None else np.asarray(index, dtype=np.int64)
            r = np.sqrt(np.sum(g.pos[sel] ** 2, axis=1))
            a = np.sqrt(np.sum(g.acc[sel] ** 2, axis=1))
            with np.errstate(divide="ignore", invalid="ignore"):
                cap = np.where(a > 0.0, np.sqrt(float(eta) * r / np.where(a > 0.0, a, 1.0)), np.inf)
            dts = np.minimum(dts, cap)
        return dts

    def step_limiter(self) -> tuple[str, str]:
        """What sets the smallest time step now, and the usual fix: ``(description, fix)``.
        The description names the particle (gas or sink), the criterion and its inputs."""
        ic = self.cfg["integrator"]
        g = self.gas
        best = (np.inf, "nothing", "")
        if g.n:
            soft = self.forces.softening(g) if self.forces.gravity else np.full(g.n, 1.0)
            dts = self._particle_timesteps(g, self.courant, ic["eta_accel"], soft, self.hydro, self.adiabatic,
                                               self.forces.gravity)
            i = int(np.argmin(dts))
            a = float(np.sqrt(np.sum(g.acc[i] ** 2)))
            dt_c = self.courant * 0.5 * g.h[i] / g.vsig[i] if self.hydro and g.vsig[i] > 0 else np.inf
            crit = ("the Courant criterion" if dt_c <= dts[i] * (1 + 1e-12) else
                    "the energy criterion (u falling)" if self.adiabatic and g.dudt[i] < 0
                    and 0.3 * g.u[i] / -g.dudt[i] <= dts[i] * (1 + 1e-12) else "the acceleration criterion")
            where = (f"gas particle id {int(g.ids[i])} ({crit}: h = {g.h[i]:.3g}, rho = {g.rho[i]:.3g}, "
                     f"v_sig = {g.vsig[i]:.3g}, |a| = {a:.3g})" if self.hydro else
                     f"particle id {int(g.ids[i])} (the acceleration criterion sqrt(eta_accel eps / |a|): eps = "
                     f"{soft[i]:.3g}, |a| = {a:.3g})")
            if self.forces.gravity and not self.hydro:
                fix = ("Close encounters set this step (no hydro): increase physics.gravity.softening, or raise "
                       "integrator.eta_accel if accuracy allows"
                       + (", or check physics.external_potential" if self.forces.ext is not None else ""))
            elif self.forces.gravity:
                sink_fix = ("lower physics.sinks.density_threshold so that collapsing gas becomes a sink sooner"
                            if self.sinks_on else "enable sinks (physics.sinks.enabled) for collapsing gas")
                fix = (sink_fix[0].upper() + sink_fix[1:] + ", or increase physics.gravity.softening"
                       + (", or check physics.external_potential" if crit == "the acceleration criterion"
                          and self.forces.ext is not None else ""))
            elif crit == "the acceleration criterion" and self.forces.ext is not None:
                fix = "Check physics.external_potential (its acceleration sets the step)"
            else:
                fix = ("The gas itself sets this step (no gravity): use fewer particles (larger h), a larger "
                       "integrator.courant if accuracy allows, or a shorter time.t_end; check the initial "
                       "conditions for very hot or fast gas")
            best = (float(dts[i]), where, fix)
        if self.sinks.n:
            st = integrate.sink_timesteps(self.sinks, ic["eta_accel"], self.box, self._sink_pair_length)
            k = int(np.argmin(st))
            if st[k] < best[0]:
                a = float(np.sqrt(np.sum(self.sinks.acc[k] ** 2)))
                best = (float(st[k]), f"sink id {int(self.sinks.ids[k])} (its acceleration criterion, "
                        f"sqrt(eta_accel r_acc / |a|): r_acc = {self.sinks.racc[k]:.3g}, |a| = {a:.3g})",
                        "Raise physics.sinks.accretion_radius (the sink step's length), or let close sinks "
                        "merge (physics.sinks.merge: true)" if self.sinks_on else
                        "The sinks of the initial conditions keep their own AccretionRadius (the sink step's "
                        "length): give them larger radii in the file")
        cap = ic["dt_max"] or float(self.cfg["output"]["snapshot_dt"])
        if cap <= best[0]:
            src = "integrator.dt_max" if ic["dt_max"] else "output.snapshot_dt (integrator.dt_max is null)"
            return (f"the largest step allowed, {src} = {cap:.3g}, not by a particle",
                    f"Raise {src.split(' ')[0]} if accuracy allows, or lower time.t_end")
        return best[1], best[2]

    def do_step(self, dt: float) -> None:
        g, nd = self.gas, self.ndim
        t_int = _time.perf_counter()
        rad = self.forces.radiates
        if rad:   # the radiated heat, integrated as the KDK kicks integrate u (trapezoidal)
            self.e_radiated += 0.5 * dt * float(np.sum(self.forces.heating(g, slice(None))))
        integrate.kick(g.vel, g.acc, 0.5 * dt, nd)
        if self.adiabatic and self.hydro:
            g.u += 0.5 * dt * g.dudt
        if self.sinks.n:
            integrate.kick(self.sinks.vel, self.sinks.acc, 0.5 * dt, nd)
        integrate.drift(g.pos, g.vel, dt, nd)
        if self.sinks.n:
            integrate.drift(self.sinks.pos, self.sinks.vel, dt, nd)
        if np.any(self.box > 0):
            integrate.wrap_periodic(g.pos, self.box)
        vpred = g.vel + 0.5 * dt * g.acc
        upred = g.u + 0.5 * dt * g.dudt if (self.adiabatic and self.hydro) else g.u
        if self.adiabatic and self.hydro:
            upred = np.maximum(upred, 0.0)
        t_int = _time.perf_counter() - t_int
        self.compute_forces(vel=vpred, u=upred)
        t1 = _time.perf_counter()
        if rad:
            self.e_radiated += 0.5 * dt * float(np.sum(self.forces.heating(g, slice(None))))
        integrate.kick(g.vel, g.acc, 0.5 * dt, nd)
        if self.adiabatic and self.hydro:
            g.u += 0.5 * dt * g.dudt
        if self.sinks.n:
            integrate.kick(self.sinks.vel, self.sinks.acc, 0.5 * dt, nd)
        if self.hydro and self.tdep_alpha:
            from sphsim.physics import hydro
            v = self.cfg["physics"]["viscosity"]
            g.alpha = hydro.alpha_update(g.alpha, g.divv, g.h, g.cs, dt, v["alpha_min"], v["alpha_max"])
        self.t += dt
        self.step += 1
        self.dt_last = dt
        self.updates += g.n
        if self._dts_last is not None and self._dts_last.shape[0] == g.n:
            self.updates_bound += _bound_sum(dt, self._dts_last)
        self._dts_last = None
        t_int += _time.perf_counter() - t1
        self.phase_seconds["integration"] = self.phase_seconds.get("integration", 0.0) + t_int
        self._apply_sinks()
        self._reorder()

    # ------------------------------------------------------------------ individual steps
    def do_block(self, block_dt: float) -> None:
        """One block of individual power-of-two time steps (KDK; Springel 2005 sec. 5, Quinn
        et al. 1997).  Starts and ends with every particle synchronised.  Each particle i has a
        rung r_i and step block_dt / 2^r_i; at each substep all particles are drifted, the ones
        whose step ends ('active') get new forces (density, hydro, gravity for active targets;
        the inactive neighbours enter with predicted v, u, and h and rho from div v),
        their closing half kick, a new rung (longer steps only where the new step stays aligned;
        Saitoh & Makino 2009 limiter) and their opening half kick."""
        ic = self.cfg["integrator"]
        g, nd = self.gas, self.ndim
        if g.n == 0:  # only sinks left: global steps with the sinks' own criterion through the block
            step0, t_end_block, nsub = self.step, self.t + block_dt, 0
            while True:
                left = t_end_block - self.t
                dt = self.choose_dt()
                if dt >= left * (1 - 1e-12):
                    dt, last = left, True
                else:
                    last = False
                self.do_step(dt)
                nsub += 1
                if last:
                    break
            self.t = t_end_block              # (do_step advanced it; exactly the block's end)
            self.step = step0 + 1             # one step per block, as for any block
            self._block_info = (0, nsub, 0)
            return
        R = int(ic["max_rungs"])
        nt = 1 << R
        tau = block_dt / nt
        hyd_u = self.adiabatic and self.hydro
        soft = self.forces.softening(g) if self.forces.gravity else np.full(g.n, 1.0)
        dts = self._particle_timesteps(g, self.courant, ic["eta_accel"], soft, self.hydro, self.adiabatic,
                                               self.forces.gravity)
        rung = integrate.rungs_for(dts, block_dt, R, int(ic["min_rung"]))
        rung = self._limit(rung, np.arange(g.n))
        length = np.left_shift(np.int64(1), (R - rung)).astype(np.int64)
        bound = _bound_sum(length * tau, dts)
        tbeg = np.zeros(g.n, dtype=np.int64)
        ssteps = integrate.sink_timesteps(self.sinks, ic["eta_accel"], self.box, self._sink_pair_length) if self.sinks.n else None
        sink_len = nt if ssteps is None else int(1 << (R - int(integrate.rungs_for(
            np.array([ssteps.min()]), block_dt, R)[0])))
        allmask = np.ones(g.n, dtype=np.bool_)
        dt_i = length * tau
        integrate.kick_active(g.vel, g.acc, 0.5 * dt_i, allmask, nd)
        if hyd_u:
            g.u += 0.5 * dt_i * g.dudt
        # the radiated heat (barotropic / isothermal gas), integrated as the kicks integrate u
        # (the wake-up's correction of an opening kick is mirrored below)
        rad = self.forces.radiates
        if rad:
            self.e_radiated += float(np.sum(self.forces.heating(g, slice(None)) * (0.5 * dt_i)))
        tick, nsub, upd = 0, 0, 0
        self._event_updates = 0
        w_block = _time.perf_counter()
        while tick < nt:
            if self._interrupted and tick > 0:
                # a signal inside the block: finish it when that is near, else drop it (the
                # state at its start is checkpointed); blocks can run for minutes, longer
                # than a batch system's grace before SIGKILL
                left = (_time.perf_counter() - w_block) * (nt - tick) / tick
                if left > self.BLOCK_FINISH_S:
                    raise _BlockAbort(f"tick {tick}/{nt}, about {left:.0f} s from the block's end")
            tend = tbeg + length
            nxt = int(min(int(tend.min()), tick + sink_len))
            dt_sub = (nxt - tick) * tau
            active = tend == nxt
            # a substep with few active particles runs on one thread: waking the pool's
            # worker for its walks costs more than it saves
            # (physics.parallel.SMALL_SUBSTEP; results do not depend on the thread count)
            with one_thread(int(np.count_nonzero(active)) < SMALL_SUBSTEP):
                if self.sinks.n:
                    integrate.kick(self.sinks.vel, self.sinks.acc, 0.5 * dt_sub, nd)
                t1 = _time.perf_counter()
                integrate.drift(g.pos, g.vel, dt_sub, nd)
                if self.sinks.n:
                    integrate.drift(self.sinks.pos, self.sinks.vel, dt_sub, nd)
                if np.any(self.box > 0):
                    integrate.wrap_periodic(g.pos, self.box)
                # predicted v, u at the force time: stored values are half-kicked (mid-step) ones
                vpred, upred = integrate.predict_inactive(g.vel, g.acc, g.u, g.dudt, None, tbeg, length, nxt, tau,
                                                          hyd_u)
                if not hyd_u:
                    upred = g.u
                self.phase_seconds["integration"] = self.phase_seconds.get("integration", 0.0) + _time.perf_counter() - t1
                # after the block's first substep a small subset may refit the tree (ForceCalculator._tree_for)
                self.compute_forces(vel=vpred, u=upred, active=None if active.all() else active,
                                    since=(nxt - tbeg) * tau if ic["predict"] else None, refit=nsub > 0)
                t1 = _time.perf_counter()
                half = 0.5 * length * tau
                integrate.kick_active(g.vel, g.acc, half, active, nd)
                if hyd_u:
                    g.u[active] += half[active] * g.dudt[active]
                if rad:
                    ai = np.flatnonzero(active)
                    self.e_radiated += float(np.sum(self.forces.heating(g, ai) * half[ai]))
                if self.sinks.n:
                    integrate.kick(self.sinks.vel, self.sinks.acc, 0.5 * dt_sub, nd)
                if self.hydro and self.tdep_alpha:
                    from sphsim.physics import hydro
                    v = self.cfg["physics"]["viscosity"]
                    a_new = hydro.alpha_update(g.alpha, g.divv, g.h, g.cs, 2 * half, v["alpha_min"], v["alpha_max"])
                    g.alpha[active] = a_new[active]
                tbeg[active] = nxt
                nact = int(active.sum())
                upd += nact
                nsub += 1
                if self.log_stdout and not self.progress and _time.perf_counter() - getattr(self, "_last_status", 0.0) > 10.0:
                    # long blocks (deep hierarchies): a status line inside the block too
                    self._last_status = _time.perf_counter()
                    self.log(f"    t={self.t + nxt * tau:.4g} in block {self.t:.4g}+{block_dt:.3g}: tick {nxt}/{nt}, substep {nsub}, "
                             f"{nact} active, N={self.gas.n}, sinks={self.sinks.n} (wall {self.wall():.0f} s)")
                if nxt < nt:
                    if self.sink_model is not None:
                        keep = self._sinks_at_substep(active, tbeg, length, tau, nxt, hyd_u)
                        if keep is not None:
                            g = self.gas
                            rung, length, tbeg, active = rung[keep], length[keep], tbeg[keep], active[keep]
                    idx = np.flatnonzero(active)
                    soft = self.forces.softening(g) if self.forces.gravity else np.full(g.n, 1.0)
                    dts_a = self._particle_timesteps(g, self.courant, ic["eta_accel"], soft, self.hydro,
                                                         self.adiabatic, self.forces.gravity, index=idx)
                    rnew = integrate.rungs_for(dts_a, block_dt, R, int(ic["min_rung"]))
                    # a longer step must start on a multiple of its own length
                    integrate.settle_rungs(rnew, rung, idx, np.int64(nxt), np.int64(R))
                    lists = self._neighbour_lists(idx)
                    rung = self._limit(rung, idx, lists)
                    # new lengths, the bound's share and the opening half kicks of the active
                    # particles (before the wake-up, which changes only inactive ones)
                    bound += integrate.open_steps(idx, rung, length, dts_a, tau, R, g.vel, g.acc, g.u,
                                                  g.dudt, hyd_u, nd)
                    if rad:
                        self.e_radiated += float(np.sum(self.forces.heating(g, idx) * (0.5 * tau * length[idx])))
                    if ic["wakeup"] and lists is not None:
                        cuts = [] if rad else None
                        self.woken += integrate.wake_up(rung, length, tbeg, idx, active, lists, nxt, R, tau,
                                                        g.vel, g.acc, g.u if hyd_u else None, g.dudt, nd,
                                                        cuts_out=cuts)
                        if cuts:   # the shortened opening kicks integrate less heat
                            wk, cut = cuts[0]
                            self.e_radiated -= float(np.sum(self.forces.heating(g, wk) * cut))
                    if self.sinks.n:
                        ssteps = integrate.sink_timesteps(self.sinks, ic["eta_accel"], self.box, self._sink_pair_length)
                        sink_len = int(1 << (R - int(integrate.rungs_for(np.array([ssteps.min()]), block_dt, R)[0])))
                        while sink_len > 1 and nxt % sink_len:
                            sink_len //= 2
                self.phase_seconds["integration"] = self.phase_seconds.get("integration", 0.0) + _time.perf_counter() - t1
                tick = nxt
        self.t += block_dt
        self.step += 1
        self.dt_last = block_dt
        upd += self._event_updates   # they cost force evaluations too
        self.updates += upd
        self.updates_bound += bound
        self._block_info = (upd, nsub, int(rung.max()) if g.n else 0)
        self._apply_sinks()
        self._reorder()

    def _reorder(self) -> None:
        """Put the gas in the Morton order of the tree built at the last force evaluation (at
        the end of every step or block, so a checkpoint holds the order the run continues
        with): neighbours then sit close in memory, which makes the density and hydro
        neighbour loops ~30% faster at N = 1e5.  Particles keep their ids; the tree is
        relabelled (its sorted slot k is now particle k) so the limiter can still use it."""
        tree = getattr(self.forces, "tree", None)
        if not self.cfg["integrator"]["reorder"] or tree is None or tree.order.shape[0] != self.gas.n:
            return
        t1 = _time.perf_counter()
        order = tree.order
        self.gas.permute(order)
        self.forces.permute_particles(order)
        self.phase_seconds["integration"] = self.phase_seconds.get("integration", 0.0) + _time.perf_counter() - t1

    def _apply_sinks(self) -> None:
        """Sink creation/accretion at a synchronised time; forces again if anything changed."""
        if self.sink_model is None:
            return
        t1 = _time.perf_counter()
        sm = self.sink_model
        ids0, counters = self.sinks.ids.copy(), (sm.n_created, sm.n_accreted, sm.n_merged)
        gas0, sinks0 = self.gas, self.sinks
        self.gas, self.sinks, self.next_id, changed = self.sink_model.apply(
            self.gas, self.sinks, self.next_id, self.forces, self.box)
        if changed:
            # the energy the event took out, as the diagnostics measure it: E of the old state
            # (its forces are fresh) minus E after the forces below
            e_before = self.total_energy(gas0, sinks0)
            self._log_sink_events(ids0, counters, self.sinks, self.t)
        self.phase_seconds["sinks"] = self.phase_seconds.get("sinks", 0.0) + _time.perf_counter() - t1
        if changed:
            self.compute_forces()
            self.e_sinks += e_before - self.total_energy(self.gas, self.sinks)

    def total_energy(self, gas, sinks) -> float:
        """E_kin + E_therm + E_pot of the diagnostics (the potentials of the last force
        evaluation, which must be that of ``gas``)."""
        return conserved(gas, sinks, self.forces.thermal_specific(gas),
                         self.forces.potential_energy(gas, sinks))["e_tot"]

    def _sink_event_energy(self, gas, sinks, keep, sinks_new) -> float:
        """Energy a sink event took out of the system (diagnostics ``e_sinks``): E_X before
        minus E_X after (``ForceCalculator.set_energy``), X = the gas particles the event
        removed and all sinks, the rest being the surviving gas (``keep``: their indices into
        ``gas``; None: none removed).  Accretion is inelastic (the kinetic energy of the
        relative motion, the accreted thermal energy and the binding inside the accretion
        radius leave), so this is mostly positive.  ``gas`` holds the velocities and
        energies the event used (predicted ones between synchronisation points)."""
        F = self.forces
        n = gas.n
        if keep is None:
            keep = np.arange(n, dtype=np.int64)
        gone = np.ones(n, dtype=np.bool_)
        gone[keep] = False
        rem = np.flatnonzero(gone)
        eps = F.softening(gas) if F.gravity else np.zeros(n)
        w = F.thermal_specific(gas)
        rest = (gas.pos[keep], gas.mass[keep], eps[keep])
        ss0 = F.sink_softening(sinks) if sinks.n else np.zeros(0)
        before = F.set_energy(*rest, np.concatenate([gas.pos[rem], sinks.pos]),
                              np.concatenate([gas.vel[rem], sinks.vel]),
                              np.concatenate([gas.mass[rem], sinks.mass]), np.concatenate([eps[rem], ss0]),
                              np.concatenate([w[rem], np.zeros(sinks.n)]))
        after = F.set_energy(*rest, sinks_new.pos, sinks_new.vel, sinks_new.mass,
                             F.sink_softening(sinks_new) if sinks_new.n else np.zeros(0),
                             np.zeros(sinks_new.n))
        return before - after

    def _log_sink_events(self, ids0, counters, sinks, t: float) -> None:
        """A log line for each sink formed and each merger, at the time it happened (the
        diagnostics have one row per step, or per block with individual steps)."""
        sm = self.sink_model
        old = set(int(i) for i in ids0)
        u = self.units
        ut, um, ul = ("", "", "") if u.is_code else (f" {u.time}", f" {u.mass}", f" {u.length}")
        for k in range(sinks.n):
            if int(sinks.ids[k]) not in old:
                x = sinks.pos[k]
                self.log(f"sink {int(sinks.ids[k])} formed at t = {t:.6g}{ut}: mass {sinks.mass[k]:.4g}{um}, "
                         f"at ({x[0]:.4g}, {x[1]:.4g}, {x[2]:.4g}){ul}")
        merged = sm.n_merged - counters[2]
        if merged > 0:
            self.log(f"{merged} sink merger(s) at t = {t:.6g}{ut}: {sinks.n} sinks now")

    def _sinks_at_substep(self, active, tbeg, length, tau, nxt, hyd_u):
        """Sink accretion and creation between synchronisation points (individual steps).

        The active particles and the sinks are synchronised at tick ``nxt``; the others carry
        half-kicked values, so they enter the sink tests with velocities (and u) predicted to
        that time, v + (t - t_mid) a.  Only active particles can seed a sink.  Gas that falls
        inside an accretion radius is removed at once rather than orbiting deep in the sink's
        potential on short steps until the block ends.  Returns the surviving particles' old
        indices, or None when nothing changed."""
        sm = self.sink_model
        g = self.gas
        if not sm.may_act(g, self.sinks, active, self.box, self.forces):
            return None
        t1 = _time.perf_counter()
        n_old = g.n
        # a view of the gas with its own vel and u (apply reads the rest and never writes it)
        gp = ParticleState(**{f: getattr(g, f) for f in ParticleState.ARRAYS})
        gp.vel, gp.u = integrate.predict_inactive(g.vel, g.acc, g.u, g.dudt, active, tbeg, length, nxt,
                                                  tau, hyd_u)
        counters = (sm.n_created, sm.n_accreted, sm.n_merged)
        ids0 = self.sinks.ids.copy()
        sinks0 = self.sinks
        gas, sinks, next_id, changed = sm.apply(gp, self.sinks, self.next_id, self.forces, self.box,
                                                active=active)
        keep = sm.last_keep
        if changed and keep is not None and keep.size == 0:  # the last gas: left to the block's end
            sm.n_created, sm.n_accreted, sm.n_merged = counters
            changed = False
        if changed:
            self.e_sinks += self._sink_event_energy(gp, self.sinks, keep, sinks)
            self._log_sink_events(ids0, counters, sinks, self.t + nxt * tau)
            if keep is None:
                keep = np.arange(n_old)
            gas.vel = np.ascontiguousarray(g.vel[keep])   # survivors keep their half-kicked values
            gas.u = np.ascontiguousarray(g.u[keep])
            self.gas, self.sinks, self.next_id = gas, sinks, next_id
            self.forces.drop_particles(keep, n_old, gas)
            self._after_substep_event(g, gp, gas, keep, active, sinks0, sinks, tbeg, nxt, tau)
        self.phase_seconds["sinks"] = self.phase_seconds.get("sinks", 0.0) + _time.perf_counter() - t1
        return keep if changed else None

    def _after_substep_event(self, g, gp, gas, keep, active, sinks0, sinks, tbeg, nxt, tau) -> None:
        """What follows a sink event between synchronisation points (individual steps).

        Always, for the energy budget: the survivors whose density sums held removed gas
        lose its share, at fixed H (``sinks.removed_density``), and with it thermal energy
        (barotropic w(rho), or nothing for adiabatic u); that goes to ``e_sinks``, as the
        full evaluation after a synchronised event measures it (``_apply_sinks``).

        With ``physics.sinks.substep_forces: true`` the forces are also brought up to date
        before the active survivors' opening kicks and the sinks' next kick, as global steps
        do by evaluating every force after an event: (i) the gravity of every active
        survivor and of the sinks is corrected by direct sums for the gas removed and the
        sinks changed (``ForceCalculator.sink_event_gravity``), and (ii) the active
        survivors that had removed gas in their SPH sums (``sinks.near_removed``) get
        density, hydro and gravity evaluated again (counted as particle updates). Without
        it the pressure and pull of the just-accreted gas act on its neighbours for the rest
        of their half step. Measured (docs/sinks.md): the cold collapse of
        tests/test_energy_budget.py (N = 600) closes its budget to 3.7% without, 1.7% with
        (global steps 1.3%), for 19% more updates; configs/protostar.yaml to 2.0% without,
        1.6% with (global steps 1.9%), for 3.5% more updates and ~20% more wall time, hence
        off by default.  ``g``: the gas before the event, ``gp``: it with the velocities and
        energies predicted to now, ``gas``: the survivors (``keep``: their indices into
        ``g``)."""
        n_old = g.n
        gone = np.ones(n_old, dtype=np.bool_)
        gone[keep] = False
        rem = np.flatnonzero(gone)
        F = self.forces
        update = bool(self.cfg["physics"]["sinks"].get("substep_forces", False))
        sel = np.zeros(0, dtype=np.int64)
        if update:
            eps_old = F.softening(g) if F.gravity else np.zeros(n_old)
            act_new = np.flatnonzero(active[keep])
            F.sink_event_gravity(gas, act_new, (g.pos[rem], g.mass[rem], eps_old[rem]), sinks0, sinks)
            if self.hydro and rem.size and act_new.size:
                near = near_removed(gas.pos[act_new], gas.h[act_new], g.pos[rem], g.h[rem], self.box)
                sel = act_new[near]
        if not (self.hydro and rem.size and gas.n):
            return
        # the thermal energy the survivors lose with the removed gas's share of their density
        drho = removed_density(gas.pos, gas.h, g.pos[rem], g.mass[rem], self.box, self.ndim, F.kid)
        aff = np.flatnonzero(drho > 0.0)
        w0 = F.thermal_specific(gas)
        adapt = F.gravity and bool(F.gcfg["adaptive_softening"])
        if adapt:
            eps0 = F.softening(gas)
        if sel.size:
            m = np.zeros(gas.n, dtype=np.bool_)
            m[sel] = True
            self._event_updates += int(sel.size)
            self.compute_forces(vel=np.ascontiguousarray(gp.vel[keep]), u=np.ascontiguousarray(gp.u[keep]),
                                active=m, since=(nxt - tbeg[keep]) * tau if self.cfg["integrator"]["predict"]
                                else None, refit=True)
            # the re-evaluated ones: their actual new density and thermal energy
            self.e_sinks += float(np.sum(gas.mass[sel] * (w0[sel] - F.thermal_specific(gas)[sel])))
            aff = aff[~m[aff]]
        if aff.size:
            # the survivors whose sums held the removed gas (and were not evaluated again):
            # their H and rho solved at these positions with and without it
            # (``sinks.survivor_densities``), as the evaluation after a synchronised event
            # measures them; the thermal energy they lose goes to e_sinks
            from sphsim.physics.kernels import eta_for
            per = [b for b in self.box if b > 0]
            # (the active ones were solved at these positions at this substep)
            hw, rw, hx, rx, ok = survivor_densities(
                g.pos, g.mass, g.h, g.rho, np.ascontiguousarray(active[keep[aff]], dtype=np.bool_), gone,
                np.ascontiguousarray(keep[aff], dtype=np.int64),
                eta_for(float(F.hcfg["n_neighbours"]), self.ndim, F.kid) ** self.ndim, self.ndim, F.kid,
                np.asarray(self.box, dtype=np.float64), float(F.hcfg["h_tolerance"]),
                0.5 * min(per) if per else np.inf, 1.6)
            w_w = F.thermal_specific_at(np.where(ok, rw, 1.0), gas.u[aff])
            w_x = F.thermal_specific_at(np.where(ok, rx, 1.0), gas.u[aff])
            # (where a root lay beyond the candidates: the removed share at fixed H)
            w_f = F.thermal_specific_at(np.maximum(gas.rho[aff] - drho[aff], 1e-300), gas.u[aff])
            self.e_sinks += float(np.sum(gas.mass[aff] * np.where(ok, w_w - w_x, w0[aff] - w_f)))
        if adapt:
            # adaptive softening: the survivors' softening grows with their H as the gas
            # leaves their kernels; its potential energy goes to e_sinks too (global steps
            # measure it in the evaluation after the event)
            eps1 = eps0.copy()
            if aff.size:
                fl = float(F.gcfg["softening"])
                eps0[aff[ok]] = np.maximum(fl, hw[ok] / 2.8)
                eps1[aff[ok]] = np.maximum(fl, hx[ok] / 2.8)
                bad = aff[~ok]   # first-order estimate: one Newton step of the density solve
                if bad.size:
                    with np.errstate(divide="ignore", invalid="ignore"):
                        grow = np.where(gas.rho[bad] > 0.0, drho[bad] / (self.ndim * gas.omega[bad] * gas.rho[bad]), 0.0)
                    eps1[bad] = np.maximum(fl, gas.h[bad] * (1.0 + np.clip(grow, 0.0, 1.0)) / 2.8)
            if sel.size:
                eps1[sel] = np.maximum(float(F.gcfg["softening"]), gas.h[sel] / 2.8)
            x = np.flatnonzero(eps1 != eps0)
            if x.size:
                from sphsim.physics.gravity import softening_change_energy
                seps = F.sink_softening(sinks) if sinks.n else np.zeros(0)
                self.e_sinks -= softening_change_energy(x, gas.pos, gas.mass, eps0, eps1, sinks.pos, sinks.mass,
                                                        seps, F.G)

    def _neighbour_lists(self, query):
        """Gather lists (r < H_i) of particles ``query`` from the current tree, or None when
        the limiter is off, hydro is off or there is no tree."""
        if not (self.cfg["integrator"]["limiter"] and self.hydro) or query.size == 0:
            return None
        from sphsim.physics import tree as T
        c = getattr(self.forces, "candidates", None)
        if c is not None and c[0].shape[0] == query.shape[0] and np.array_equal(c[0], query):
            # the density solver's gather rows of these particles, at the same positions and h
            return c[1], c[2]
        tree = self.forces.current_tree(self.gas)
        if tree is None:
            return None
        return T.neighbours_gather(tree, self.gas.pos, self.gas.pos[query], self.gas.h[query], self.box)

    def _limit(self, rung, query, lists=None):
        """Apply the Saitoh & Makino limiter to particles ``query`` using the current tree."""
        if lists is None:
            lists = self._neighbour_lists(query)
        if lists is None:
            return rung
        offs, idx = lists
        return integrate.limit_rungs(rung, query, offs, idx)

    def block_length(self, t_next: float) -> float:
        """Base step of a block: dt_max (or snapshot_dt), shortened so that the deepest rung
        resolves the smallest particle step, and to land on the next output time."""
        ic = self.cfg["integrator"]
        dt_max = ic["dt_max"] or float(self.cfg["output"]["snapshot_dt"])
        dt_min_particle = self.choose_dt()  # global minimum; also applies the dt_min guard
        D = min(dt_max, dt_min_particle * (1 << int(ic["max_rungs"])))
        return D

    # ------------------------------------------------------------------ main loop
    def _on_sigint(self, signum, frame):
        """SIGINT (Ctrl-C) or SIGTERM (batch schedulers, ``kill``): stop after the current
        step, with a checkpoint; a second signal aborts at once."""
        if self._interrupted:
            raise KeyboardInterrupt
        self._interrupted = True
        self._signal_name = signal.Signals(signum).name

    def run(self) -> RunResult:
        cfg = self.cfg
        self._wall0 = _time.perf_counter()
        self._last_ckpt_wall = self._wall0
        self._last_status = self._wall0
        self._pace_warned, self._pace_checked, self._pace_mark = False, self._wall0, (self.t, None)
        t_end = float(cfg["time"]["t_end"])
        ck_wall = float(cfg["output"]["checkpoint_wall_s"])
        self.diag = DiagnosticsWriter(os.path.join(self.outdir, "diagnostics.csv"),
                                      resume_step=self.step if self.resumed else None)
        old_handlers = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old_handlers[sig] = signal.signal(sig, self._on_sigint)
            except ValueError:
                pass  # not in the main thread (e.g. a Dask worker)
        try:
            return self._loop(t_end, ck_wall)
        except OSError as e:
            return self._write_failed(e)
        finally:
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
            for close in (self.diag.close, self._logf.close):
                try:
                    close()
                except OSError:
                    pass   # (the disk that stopped the run may refuse the last bytes too)

    def _write_failed(self, e: OSError) -> RunResult:
        """An output file could not be written (disk full, quota, a directory removed): exit 2
        naming the file, without a traceback. No new checkpoint is attempted: the error may have
        come between a step and its snapshot's bookkeeping, and the last checkpoint written is
        a complete, consistent state (files are written to ``*.tmp`` and renamed, so no earlier
        snapshot or checkpoint is damaged); ``--resume`` continues from it bit for bit."""
        where = f"'{e.filename}'" if e.filename else "an output file"
        last = ckpt.latest_checkpoint(self.ckpt_dir)
        if last is not None:
            how = (f"the last complete checkpoint is {os.path.relpath(last, self.outdir)}: free disk space (or "
                   f"fix the path) and resume with --resume")
        else:
            how = "no checkpoint had been written yet: free disk space (or choose another --out) and rerun with --overwrite"
        msg = (f"could not write {where}: {e.strerror or e}; the run stopped at step {self.step}, "
               f"t = {self.t:.6g}; {how}")
        try:
            self.log("error: " + msg, echo=False)
        except OSError:
            pass
        return RunResult(2, msg, self.step, self.t)

    def _loop(self, t_end: float, ck_wall: float) -> RunResult:
        mods = self.forces.active_modules() + (["sinks"] if self.sinks_on else [])
        self.log(f"sphsim: scenario {self.cfg['scenario']}, {self.gas.n} gas particles, {self.sinks.n} sinks, "
                 f"{self.ndim}D, " + ("code units" if self.units.is_code else
                                      f"units {self.units.length}/{self.units.mass}/{self.units.time}")
                 + f", G = {self.G:.6g}")
        self.log("active modules: " + (", ".join(mods) if mods else "none (ballistic drift)"))
        for note in getattr(self, "_ic_notes", []):
            self.log("note: " + note)
        if self.forces.gravity and self.cfg["physics"]["gravity"]["method"] == "tree":
            from sphsim.physics.gravity import theta_warning
            w = theta_warning(float(self.cfg["physics"]["gravity"]["theta"]))
            if w:
                self.log("warning: " + w)
        if not self.resumed:
            try:
                self.compute_forces()
                self.check_physical_or_stop()
                self._check_fixed_h()
            except (Unphysical, ValueError) as e:
                # nothing simulated yet: the input is at fault (exit 2, no checkpoint); the
                # physics modules raise ValueError naming the key for settings they cannot use
                msg = f"the initial conditions are not a valid state: {e}"
                self.log("error: " + msg, echo=False)   # the CLI prints it (stderr, exit 2)
                return RunResult(2, msg, self.step, self.t)
            self._initial_warnings()
            self.write_snapshot(0)
            self.snap_index = 1
            self.diag.write(self.diagnostics_row(0.0))
        else:
            self.log(f"resumed from step {self.step}, t = {self.t:.6g}")
            for note in getattr(self, "_restore_notes", []):
                self.log("note: " + note)
            if getattr(self, "_schedule_note", None):
                self.log("note: " + self._schedule_note)
            for key in getattr(self, "_legacy", []):
                if key.startswith("physics.sinks.") and not self.sinks_on:
                    continue   # (a run without sinks: the sink model it takes changes nothing)
                self.log(f"note: the run predates {key}; it continues with {key} = "
                         f"{self._get(self.cfg, key)!r}, as it started")
            self.compute_forces_if_needed()
            try:
                self.check_physical()
            except Unphysical as e:
                # (a checkpoint an older sphsim wrote of the state its run stopped on)
                msg = (f"the checkpoint to resume from holds an unphysical state: {e}. Go on from the last good "
                       f"snapshot with changed settings: sphsim run CONFIG --from {self._last_snapshot_hint(self.outdir)} "
                       f"--out NEW_DIR --set KEY=VALUE")
                self.log("error: " + msg, echo=False)
                return RunResult(3, msg, self.step, self.t)
        prog = self._progress(t_end)
        code, msg = 0, ""
        fail_state = None
        try:
            while True:
                if self.max_steps is not None and self.step >= self.max_steps:
                    msg = (f"stopped at --max-steps {self.max_steps} (t = {self.t:.6g})" if self.step == self.max_steps
                           else f"the run is at step {self.step} (t = {self.t:.6g}), past --max-steps "
                                f"{self.max_steps}: no step taken")
                    self._final_snapshot_if_needed()
                    break
                if self.t >= t_end * (1 - 1e-12):
                    msg = f"reached t_end = {t_end:g} after {self.step} steps"
                    self._final_snapshot_if_needed()
                    break
                if self._interrupted:
                    code, msg = 130, f"interrupted at step {self.step}, t = {self.t:.6g}; resume with --resume"
                    break
                # the state this step starts from: what a failing step is checkpointed as
                self._pre = self.consistent_state()
                t_next = min(self.snapshot_time(self.snap_index), t_end)
                dt = self.block_length(t_next) if self.individual else self.choose_dt()
                if self.t + dt >= t_next - 1e-12 * max(abs(t_next), 1.0):
                    dt = t_next - self.t
                    land = True
                else:
                    land = False
                # the step and its bookkeeping (time, diagnostics row, snapshot and its index)
                # are one unit: a second signal anywhere in it keeps the last checkpoint
                self._in_step = True
                t0, step0 = self.t, self.step
                try:
                    if self.individual:
                        self.do_block(dt)
                    else:
                        self.do_step(dt)
                except ValueError as e:
                    # a kernel's own checks met a value the step made non-finite (e.g. the
                    # tree build: "positions contains NaN or inf")
                    raise Unphysical(f"step {step0 + 1} from t = {t0:.6g} failed: {e}") from e
                if land:
                    self.t = t_next
                self.check_physical_or_stop()
                self.diag.write(self.diagnostics_row(dt))
                self._check_energy_runaway()
                if land and abs(self.t - self.snapshot_time(self.snap_index)) <= 1e-12 * max(abs(self.t), 1.0):
                    self.write_snapshot(self.snap_index)
                    self.last_snap_t = self.t
                    self.snap_index += 1
                self._in_step = False
                self._pre = None
                if _time.perf_counter() - self._last_ckpt_wall > ck_wall:
                    self.write_checkpoint()
                if prog is not None:
                    prog.update(self._task, completed=min(self.t - self.t_start, t_end - self.t_start),
                                description=self._desc())
                elif self.log_stdout and _time.perf_counter() - self._last_status > 10.0:
                    self._last_status = _time.perf_counter()
                    self.log(f"  {self._desc()} dt={self.dt_last:.3g} ({100 * (self.t - self.t_start) / max(t_end - self.t_start, 1e-300):.1f}%, "
                             f"wall {self.wall():.0f} s)")
                self._check_pace(t_end)
        except Unphysical as e:
            code, msg = 3, f"unphysical state: {e}"
            if self._pre is not None:
                # checkpoint the state the failed step started from, not the one it left
                # (a resume from it repeats the step, bit for bit)
                fail_state, self._pre = self._pre, None
                self._in_step = False
                msg = msg.rstrip(".") + (f". The checkpoint holds the state at the start of that step (step "
                                         f"{int(fail_state[2]['step'])}, t = {fail_state[2]['t']:.6g})")
            else:
                fail_state = None
            last = self._last_snapshot_hint(self.outdir)
            if last:
                msg = msg.rstrip(".") + (f". To go on with changed settings from the last snapshot: sphsim run CONFIG --from {last} "
                        f"--out NEW_DIR --set KEY=VALUE")
        except _BlockAbort as e:
            code, fail_state = 130, self._pre
            self._pre, self._in_step = None, False
            msg = (f"interrupted inside block {int(fail_state[2]['step']) + 1} ({e}): the block was dropped and the "
                   f"state at its start (step {int(fail_state[2]['step'])}, t = {fail_state[2]['t']:.6g}) "
                   f"checkpointed; resume with --resume")
        except KeyboardInterrupt:
            code, msg = 130, f"interrupted at step {self.step}, t = {self.t:.6g}; resume with --resume"
            if self._in_step:
                # aborted inside a step: the state is not synchronised, so the checkpoint
                # written last (a consistent one) is kept instead of writing this one
                last = ckpt.latest_checkpoint(self.ckpt_dir)
                kept = (f"kept the last complete checkpoint {os.path.relpath(last, self.outdir)}; resume with "
                        f"--resume" if last is not None else "no checkpoint had been written yet: rerun")
                self.log(f"aborted inside step {self.step + 1} by a second signal; {kept}")
                return RunResult(130, f"aborted inside a step; {kept}", self.step, self.t)
        finally:
            if prog is not None:
                prog.stop()
        path = self.write_checkpoint(fail_state if code == 3 or (code == 130 and fail_state is not None) else None)
        self.log(msg + f"; checkpoint {os.path.relpath(path, self.outdir)}; wall {self.wall():.1f} s")
        upd = self.updates - self._bound_updates0
        if upd and self.updates_bound > 0:
            since = " since the resume" if self._bound_updates0 else ""
            b = self.updates_bound
            bs = f"{b:,.0f}" if b >= 100 else f"{b:.3g}"
            hint = ("" if self.individual or upd / b < 2.0 else
                    f"; integrator.timesteps: individual can save up to that factor")
            self.log(f"particle updates{since} {upd:,}; criterion bound {bs} (every particle "
                     f"at exactly its own step: {upd / b:.2f}x fewer{hint})")
        return RunResult(code, msg, self.step, self.t)

    def _check_fixed_h(self) -> None:
        """With ``smoothing: fixed``, an ``h_fixed`` holding no neighbour for most particles
        makes every density the particle's own (the audit's h_fixed = 1e-9: rho ~ 1e25 and a
        crawl at dt ~ 1e-9 with advice about sinks): bad input, named."""
        hc = self.cfg["physics"]["hydro"]
        nn = getattr(self.forces, "last_nneigh", None)
        if not self.hydro or hc["smoothing"] != "fixed" or nn is None or self.gas.n < 2:
            return
        med = float(np.median(nn))
        if med < 2.0:
            raise ValueError(f"physics.hydro.h_fixed = {self.gas.h[0]:.3g} holds no other particle for most particles "
                             f"(median count {med:g}, itself included): use an h_fixed of a few times the "
                             f"interparticle spacing, or smoothing: adaptive" if hc["h_fixed"] is not None else
                             f"smoothing: fixed keeps the initial conditions' H, which holds no other particle for "
                             f"most particles (median count {med:g}): set physics.hydro.h_fixed or use "
                             f"smoothing: adaptive")

    ENERGY_RUNAWAY = 100.0
    BLOCK_FINISH_S = 5.0   # a signal inside a block waits for its end only if it is this near

    def _check_energy_runaway(self) -> None:
        """Stop (exit 3) when the energy budget (e_tot + e_sinks + e_radiated) has moved by more
        than ENERGY_RUNAWAY = 100 times the initial energy content |E_kin| + |E_pot| + |E_therm|:
        no integration error of a working run comes near that (the shipped scenes stay below
        1x, docs/sinks.md), and a run that gains orders of magnitude of energy (a particle
        kicked across a singular potential) is no longer physics, whatever else looks finite."""
        scale = self.e_scale or 0.0
        drift = getattr(self, "_budget_drift", 0.0)
        if scale > 0.0 and drift > self.ENERGY_RUNAWAY * scale:
            raise Unphysical(f"the total energy (with what sinks took out and the gas radiated) moved by "
                             f"{drift:.3g}, {drift / scale:.3g} times the initial energy content {scale:.3g}, by "
                             f"step {self.step}, t = {self.t:.6g}: the integration ran away (a particle kicked "
                             f"across an unsoftened potential, or steps far too long). Try a smaller "
                             f"integrator.eta_accel or integrator.courant, or a softer potential")

    def check_physical_or_stop(self) -> None:
        self.check_physical()

    def compute_forces_if_needed(self) -> None:
        # the checkpoint holds the accelerations of the last force evaluation; the potential
        # energy bookkeeping for the external potential needs recomputing without touching state
        if self.forces.ext is not None:
            from sphsim.physics import potentials
            _, self.forces.pot_ext = potentials.external_acceleration(self.forces.ext_id, self.forces.ext_params,
                                                                      self.gas.pos, self.G)
            if self.sinks.n:
                _, self.forces.pot_ext_sinks = potentials.external_acceleration(
                    self.forces.ext_id, self.forces.ext_params, self.sinks.pos, self.G)

    @staticmethod
    def _last_snapshot_hint(d: str) -> str:
        import glob
        snaps = sorted(glob.glob(os.path.join(glob.escape(d), "snapshots", "snapshot_*.hdf5")))
        return snaps[-1] if snaps else os.path.join(d, "snapshots", "snapshot_NNNN.hdf5")

    def _initial_warnings(self) -> None:
        """Settings that run, but probably not as meant (checked once, on the initial state)."""
        sk = self.cfg["physics"]["sinks"]
        if self.sinks_on and self.gas.n and self.cfg["scenario"] != "file":
            # (not for a file start: a collapse continued from a snapshot has such gas by design)
            thr = float(sk["density_threshold"])
            k = int(np.count_nonzero(self.gas.rho > thr))
            if k:
                self.log(f"warning: {k} of {self.gas.n} gas particles already exceed physics.sinks.density_threshold "
                         f"= {thr:g} at the start (max density {self.gas.rho.max():.4g}); sinks may form at once "
                         f"wherever the other checks pass: raise the threshold above the initial densities")
        if self.hydro and self.gas.n > 1:
            # SPH cannot part particles at r = 0 (their pair force vanishes there): a pair stays
            # glued, and many at one point make a density without bound (the run then stops at
            # integrator.dt_min, whose advice is about sinks and softening)
            g = self.gas
            order = np.lexsort(g.pos.T[::-1])
            sp = g.pos[order]
            same = np.all(sp[1:] == sp[:-1], axis=1)
            if np.any(same):
                k = int(np.argmax(same))
                i, j = int(order[k]), int(order[k + 1])
                self.log(f"warning: {int(same.sum())} gas particle(s) sit exactly on another one (e.g. ids "
                         f"{int(g.ids[i])} and {int(g.ids[j])} at ({', '.join(f'{x:.6g}' for x in g.pos[i])})): SPH "
                         f"cannot separate particles at zero distance (they move as one); displace them in the "
                         f"initial conditions")
        if self.gas.n > 1:
            # float64 keeps ~16 digits of a coordinate: far from the origin, the separations
            # between neighbours lose theirs (the audit's positions + 1e15: 1.8% of the energy
            # in 8 steps)
            far = float(np.max(np.abs(self.gas.pos)))
            ext = float(np.max(np.ptp(self.gas.pos, axis=0)))
            scale = float(np.min(self.gas.h[self.gas.h > 0])) if self.hydro and np.any(self.gas.h > 0) else \
                ext / max(self.gas.n, 1) ** (1.0 / self.ndim)
            if scale > 0 and far / scale > 1e10:
                self.log(f"warning: the particles lie up to {far:.3g} from the origin, {far / scale:.2g} times their "
                         f"{'smallest smoothing length' if self.hydro else 'mean spacing'} ({scale:.3g}): float64 keeps "
                         f"about {max(0.0, 15.9 - math.log10(far / scale)):.0f} digits of the separations between "
                         f"neighbours; move the initial conditions to the origin")
        nn = float(self.cfg["physics"]["hydro"]["n_neighbours"])
        if self.hydro and 0 < self.gas.n < nn and self.cfg["physics"]["hydro"]["smoothing"] == "adaptive":
            self.log(f"warning: {self.gas.n} gas particles are fewer than physics.hydro.n_neighbours = {nn:g}: every "
                     f"smoothing length spans the whole cloud (densities and pressures are those of one smeared "
                     f"blob); use more particles or fewer neighbours")
        e = self.cfg["physics"]["eos"]
        ic = self.cfg["initial_conditions"]
        if (self.hydro and e["type"] in ("isothermal", "barotropic") and "alpha_therm" in ic and self.gas.n
                and np.all(self.gas.u > 0) and self.gas.u.max() <= self.gas.u.min() * (1 + 1e-9)):
            # the generator puts E_therm = alpha_therm |E_grav| into u = (3/2) c_s^2; this gas
            # follows physics.eos.cs instead, so the two had better agree
            cs_ic = math.sqrt(float(self.gas.u[0]) / 1.5)
            tol = 0.02 if self.ndim == 3 else 0.05   # (a 2D E_grav is the particles' pair sum: ~3% at N = 300)
            if abs(float(e["cs"]) / cs_ic - 1.0) > tol:
                self.log(f"warning: initial_conditions.alpha_therm = {ic['alpha_therm']:g} means c_s = {cs_ic:.6g}, "
                         f"but the {e['type']} gas follows physics.eos.cs = {float(e['cs']):.6g} (alpha_therm sets "
                         f"only u, which this EOS does not read): set physics.eos.cs: {cs_ic:.6g} for the "
                         f"alpha_therm you gave")
        cond = float(self.cfg["physics"]["viscosity"]["conductivity"])
        if cond > 0 and self.hydro and self.forces.gravity and e["type"] == "adiabatic":
            # Price 2008's v_sig^u = sqrt(|P_i - P_j| / rhobar) acts on any pressure difference,
            # also the gradient that holds self-gravitating gas up (Price et al. 2018, Wadsley
            # et al. 2008: with gravity, v_sig^u = |v_ij . r_hat| instead)
            self.log(f"warning: physics.viscosity.conductivity = {cond:g} with self-gravity: its signal speed "
                     f"sqrt(|dP| / rho) conducts heat across the pressure gradient that holds gas in hydrostatic "
                     f"equilibrium, not only at contact discontinuities, so bound cores lose their entropy "
                     f"structure; set it to 0 for self-gravitating runs unless that is measured to be harmless")
        if not self.sinks_on and self.sinks.n:
            self.log(f"note: the initial conditions hold {self.sinks.n} sink particles; with physics.sinks.enabled "
                     f"false they stay as point masses (gravity only, no accretion)")

    def _final_snapshot_if_needed(self) -> None:
        # the last regular snapshot was written at t_prev = snapshot_time(snap_index - 1);
        # write one at the final time unless it coincides; the index is not advanced, so a
        # resumed run overwrites it with the next regular snapshot (same files as one run).
        if self.snap_index == 0 or abs(self.t - self.last_snap_t) > 1e-12 * max(abs(self.t), 1):
            self.write_snapshot(self.snap_index)

    def _desc(self) -> str:
        return f"t={self.t:.4g} step {self.step} N={self.gas.n} sinks={self.sinks.n}"

    def _progress(self, t_end):
        if not self.progress:
            return None
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        sps = _Rate(self)
        prog = Progress(TextColumn("{task.description}"), BarColumn(),
                        TextColumn("{task.completed:.4g}/{task.total:.4g} " + (self.units.time if not self.units.is_code else "")),
                        TextColumn("[cyan]{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                        transient=False)
        self._task = prog.add_task(self._desc(), total=t_end - self.t_start, completed=self.t - self.t_start,
                                   rate="")
        prog.start()
        orig_update = prog.update

        def update(task, **kw):
            kw["rate"] = sps()
            orig_update(task, **kw)
        prog.update = update
        return prog


def _bound_sum(steps, dts) -> float:
    """sum_i min(L_i / dt_i, 1): the fraction of its own criterion step dt_i that each step
    L_i covers (1 for particles without a finite criterion)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(np.isfinite(dts) & (dts > 0), np.asarray(steps, dtype=np.float64) / dts, 1.0)
    return float(np.sum(np.minimum(f, 1.0)))


class _Rate:
    def __init__(self, sim):
        self.sim = sim
        self.t0 = _time.perf_counter()
        self.s0 = sim.step

    def __call__(self):
        el = _time.perf_counter() - self.t0
        return f"{(self.sim.step - self.s0) / el:.1f} steps/s" if el > 0 else ""
