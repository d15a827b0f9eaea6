"""Command-line interface (Typer app ``sphsim``); see INTERFACE.md for the contract.

Bad input (config, options, files) exits with code 2 and a one-paragraph message naming the
key or file and the fix; no Python traceback.
"""
from __future__ import annotations

import os
import sys
from typing import List, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="sphsim: smoothed particle hydrodynamics for astrophysical gas dynamics.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: gravity, step, tradeoff.")
app.add_typer(bench_app, name="bench")


def fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code)


@app.command()
def run(config: str = typer.Argument(..., help="scenario YAML file, e.g. configs/protostar.yaml"),
        out: Optional[str] = typer.Option(None, "--out", help="run directory (default runs/<config stem>)"),
        set_: Optional[List[str]] = typer.Option(None, "--set", help="override KEY=VALUE (dotted keys, YAML values)"),
        resume: bool = typer.Option(False, "--resume", help="continue from the latest checkpoint in --out"),
        overwrite: bool = typer.Option(False, "--overwrite", help="replace a run already in --out"),
        max_steps: Optional[int] = typer.Option(None, "--max-steps", help="bound on the total number of steps"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress bar or log lines"),
        from_: Optional[str] = typer.Option(None, "--from", help="start from this snapshot (an earlier run's, e.g. "
                                            "after an exit 3, or a GADGET/SWIFT file) with CONFIG's physics, at "
                                            "the snapshot's time (with --resume: the run started so)")):
    """Run a scenario."""
    from sphsim.config import ConfigError, load_config
    if max_steps is not None and max_steps < 0:
        fail("--max-steps must be >= 0")
    if resume and overwrite:
        fail("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if from_ is not None and not os.path.isfile(from_) and not resume:
        fail(f"--from '{from_}' is not a file: give a snapshot, e.g. runs/NAME/snapshots/snapshot_0003.hdf5")
    try:
        cfg = load_config(config, set_, from_snapshot=from_)
        if not quiet:
            from sphsim.config import preset_note
            note = preset_note(config, set_)
            if note:
                typer.echo(note)
            from sphsim.config import unused_keys
            for w in unused_keys(config, set_, cfg):
                typer.echo("warning: " + w)
            if from_ is not None and not resume:
                typer.echo(f"note: starting from '{from_}' (scenario file) instead of the config's initial conditions")
        outdir = out or os.path.join("runs", os.path.splitext(os.path.basename(config))[0])
        if resume and os.path.isfile(os.path.join(outdir, "config.yaml")):
            from sphsim.config import legacy_conflict, load_yaml
            try:
                run_cfg = load_yaml(os.path.join(outdir, "config.yaml"))
            except ConfigError:
                run_cfg = None   # (Simulation names the unreadable file)
            msg = legacy_conflict(run_cfg, config, set_, cfg) if isinstance(run_cfg, dict) else None
            if msg:
                fail(msg)
        from sphsim.simulation import Simulation
        sim = Simulation(cfg, outdir, resume=resume, overwrite=overwrite, max_steps=max_steps,
                         progress=not quiet and sys.stderr.isatty(), log_stdout=not quiet)
    except ConfigError as e:
        fail(str(e))
    res = sim.run()
    try:   # the results are written: a Ctrl-C from here on must not turn the exit status into -2
        import signal
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        pass   # not the main thread
    if res.exit_code in (2, 3):
        typer.echo(f"error: {res.message}", err=True)
    raise typer.Exit(res.exit_code)


@app.command("config")
def config_cmd(config: str = typer.Argument(..., help="scenario YAML file"),
               set_: Optional[List[str]] = typer.Option(None, "--set", help="override KEY=VALUE"),
               explain: bool = typer.Option(False, "--explain", help="list every key with its default and description")):
    """Print the fully resolved config (all defaults filled in) as YAML."""
    from sphsim.config import ConfigError, describe_keys, dump_yaml, load_config
    try:
        cfg = load_config(config, set_)
    except ConfigError as e:
        fail(str(e))
    typer.echo(dump_yaml(cfg), nl=False)
    if explain:
        typer.echo("\n# keys: default -- description")
        rows = describe_keys()
        for i, (k, d, desc) in enumerate(rows):
            section = i + 1 < len(rows) and rows[i + 1][0].startswith(k + ".")
            shown = "null" if d is None else repr(d)   # (YAML's spelling)
            typer.echo(f"# {k} -- {desc}" if section else f"# {k}: {shown} -- {desc}")
        from sphsim.scenarios.base import all_scenarios
        sc = all_scenarios().get(cfg["scenario"])
        if sc is not None:
            typer.echo(f"# keys of initial_conditions for scenario {cfg['scenario']}:")
            for k, d, desc in describe_keys(sc.params, "initial_conditions."):
                typer.echo(f"# {k}: {'null' if d is None else repr(d)} -- {desc}")


@app.command()
def scenarios():
    """List the built-in scenarios, one line each: name  description."""
    from sphsim.scenarios.base import all_scenarios
    sc = all_scenarios()
    w = max(len(n) for n in sc)
    for name, s in sc.items():
        keys = ", ".join(s.params.model_fields)
        typer.echo(f"{name:<{w}}  {s.description} [keys: {keys}]")


def _register_optional():
    """Commands whose modules land with their own issues (render/movie/plot, sweep, bench)."""
    try:
        from sphsim.render.commands import movie_cmd, plot_cmd, render_cmd
        app.command("render", help="Render snapshots to PNG frames (projection, slice, particles).")(render_cmd)
        app.command("movie", help="Render missing frames, then encode an H.264 MP4.")(movie_cmd)
        app.command("plot", help="PNG plots of diagnostics.csv (or a sweep's summary.csv).")(plot_cmd)
    except ImportError:
        pass
    try:
        from sphsim.sweep import sweep_cmd
        app.command("sweep", help="Parameter sweep on a Dask cluster.")(sweep_cmd)
    except ImportError:
        pass
    from sphsim.bench_step import step_cmd
    bench_app.command("step", help="Per-phase step timings and particle updates per second.")(step_cmd)
    try:
        from sphsim.tradeoff import tradeoff_cmd
        bench_app.command("tradeoff", help="Speed-accuracy table over theta / courant / n_neighbours.")(tradeoff_cmd)
    except ImportError:
        pass
    try:
        from sphsim import bench
        fn = getattr(bench, "gravity_cmd", None)
        if fn is not None:
            bench_app.command("gravity")(fn)
        sub = getattr(bench, "bench_app", None)
        if sub is not None:
            for ci in sub.registered_commands:
                bench_app.registered_commands.append(ci)
    except ImportError:
        pass


_register_optional()


def main():
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
