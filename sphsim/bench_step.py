"""`sphsim bench step`: per-phase wall time of full simulation steps.

Builds a scene (configs/<scene>.yaml with n_particles = N), runs a warm-up step (which also
pays any JIT compilation), then K timed steps, and prints per-phase seconds per step (tree
build, smoothing-length iteration + density, hydro forces, gravity walk, external
potential, sinks, integration, output) and the headline ``particle_updates_per_s``: active
particles updated per wall second, all phases included.
"""
from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from typing import Optional

import typer

PHASES = ["tree", "density", "hydro", "gravity", "external", "sinks", "integration", "output"]


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for ln in f:
                if ln.startswith("model name"):
                    return ln.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def bench_step(scene: str = "evrard", n: int = 10000, steps: int = 5, threads: Optional[int] = None,
               config: Optional[str] = None, sets: Optional[list] = None) -> dict:
    import numba

    from sphsim.config import load_config
    from sphsim.simulation import Simulation
    if threads is not None:
        numba.set_num_threads(int(threads))
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = config or os.path.join(here, "configs", f"{scene}.yaml")
    if not os.path.exists(path):
        path = os.path.join("configs", f"{scene}.yaml")
    t_cold = time.perf_counter()
    cfg = load_config(path, [f"initial_conditions.n_particles={n}", "output.checkpoint_wall_s=1e9"] + list(sets or []))
    with tempfile.TemporaryDirectory() as d:
        sim = Simulation(cfg, os.path.join(d, "run"), progress=False, log_stdout=False)
        sim._wall0 = time.perf_counter()
        sim._last_ckpt_wall = sim._wall0
        from sphsim.io.diagnostics import DiagnosticsWriter
        sim.diag = DiagnosticsWriter(os.path.join(d, "run", "diagnostics.csv"))
        sim.compute_forces()
        sim.diag.write(sim.diagnostics_row(0.0))
        sim.do_step(sim.choose_dt())  # warm-up: compilation / cache load
        first = time.perf_counter() - t_cold
        sim.forces.stats.seconds.clear()
        sim.phase_seconds = {}
        upd0 = sim.updates
        t0 = time.perf_counter()
        for _ in range(steps):
            dt = sim.choose_dt()
            sim.do_step(dt)
            to = time.perf_counter()
            sim.diag.write(sim.diagnostics_row(dt))
            sim.phase_seconds["output"] = sim.phase_seconds.get("output", 0.0) + time.perf_counter() - to
        wall = time.perf_counter() - t0
        sim.diag.close()
        sim._logf.close()
    ph = dict(sim.forces.stats.seconds)
    ph.update(sim.phase_seconds)
    out = {"scene": scene, "n": int(sim.gas.n), "steps": steps, "threads": numba.get_num_threads(),
           "cpu": cpu_model(), "seconds_per_step": wall / steps, "first_step_s_incl_startup": first,
           "particle_updates_per_s": (sim.updates - upd0) / wall}
    for p in PHASES:
        out[f"{p}_s"] = ph.get(p, 0.0) / steps
    out["other_s"] = max(wall / steps - sum(out[f"{p}_s"] for p in PHASES), 0.0)
    return out


def step_cmd(scene: str = typer.Option("evrard", "--scene", help="evrard | protostar | any configs/<name>.yaml"),
             n: int = typer.Option(10000, "--n", help="number of gas particles"),
             threads: Optional[int] = typer.Option(None, "--threads", help="Numba threads (default: all cores)"),
             steps: int = typer.Option(5, "--steps", help="timed steps after one warm-up step"),
             config: Optional[str] = typer.Option(None, "--config", help="a config file instead of configs/<scene>.yaml"),
             set_: Optional[list[str]] = typer.Option(None, "--set", help="override KEY=VALUE"),
             as_json: bool = typer.Option(False, "--json", help="print one JSON object")):
    """Per-phase wall time of full steps and particle updates per second."""
    from sphsim.config import ConfigError
    if n < 1 or steps < 1:
        typer.echo("error: --n and --steps must be >= 1", err=True)
        raise typer.Exit(2)
    if threads is not None:
        import numba
        if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
            typer.echo(f"error: --threads {threads}: give 1 to {numba.config.NUMBA_NUM_THREADS} (the threads Numba "
                       f"started with; NUMBA_NUM_THREADS raises the limit)", err=True)
            raise typer.Exit(2)
    try:
        r = bench_step(scene, n, steps, threads, config, set_)
    except ConfigError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(r))
        return
    typer.echo(f"cpu: {r['cpu']}  threads: {r['threads']}  scene: {scene}  n: {r['n']}  steps: {steps}")
    for p in PHASES + ["other"]:
        s = r[f"{p}_s"]
        typer.echo(f"{p + '_s_per_step:':<28}{s:.4g}   ({100 * s / r['seconds_per_step']:.1f}%)")
    typer.echo(f"seconds_per_step: {r['seconds_per_step']:.4g}")
    typer.echo(f"first_step_s_incl_startup: {r['first_step_s_incl_startup']:.3g}")
    typer.echo(f"particle_updates_per_s: {r['particle_updates_per_s']:.4g}")
