"""Tests of `sphsim plot`: diagnostics.csv and sweep summary.csv to PNGs."""
from __future__ import annotations

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from sphsim.render.commands import plot_cmd
from sphsim.render.plot import DIAG_COLUMNS, conservation_errors, read_diagnostics

app = typer.Typer()
app.command("plot")(plot_cmd)
app.command("noop")(lambda: None)  # two commands so `plot` stays a subcommand
runner = CliRunner()


def write_diag(path, n=50, sinks=True):
    t = np.linspace(0, 1, n)
    e_kin = 0.5 + 0.1 * t
    e_pot = -1.0 - 0.1 * t
    e_th = np.full(n, 0.2)
    e_tot = e_kin + e_pot + e_th
    e_tot[-1] *= 1.01  # 1% energy error at the end
    rows = []
    for i in range(n):
        px = 1e-3 * t[i]          # momentum drift
        lz = 2.0 * (1 + 1e-4 * t[i])
        rows.append([i, t[i], 0.02 * (1 + t[i]), 1000, int(3 * t[i]) if sinks else 0, 1.0, e_kin[i], e_th[i], e_pot[i],
                     e_tot[i], px, 0.0, 0.0, 0.0, 0.0, lz, 0.1 * i])
    with open(path, "w") as f:
        f.write(",".join(DIAG_COLUMNS) + "\n")
        for r in rows:
            f.write(",".join(str(x) for x in r) + "\n")


def test_conservation_errors(tmp_path):
    write_diag(tmp_path / "diagnostics.csv")
    d = read_diagnostics(str(tmp_path / "diagnostics.csv"))
    err = conservation_errors(d)
    assert err["energy"][0] == 0.0
    assert err["energy"][-1] == pytest.approx(0.01)
    # |p - p0| / (M sqrt(2 max e_kin / M)) with M = 1, max e_kin = 0.6
    assert err["momentum"][-1] == pytest.approx(1e-3 / np.sqrt(1.2))
    assert err["angular_momentum"][-1] == pytest.approx(1e-4)


def test_plot_run_dir(tmp_path):
    write_diag(tmp_path / "diagnostics.csv")
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 0, r.output
    for name in ("energy", "momentum", "timestep", "sinks"):
        p = tmp_path / "plots" / f"{name}.png"
        assert p.exists() and p.stat().st_size > 5000


def test_plot_sweep_summary(tmp_path):
    with open(tmp_path / "summary.csv", "w") as f:
        f.write("physics.gravity.theta,physics.hydro.n_neighbours,status,wall_s,time,steps,energy_error,n_sink\n")
        for th in (0.3, 0.5, 0.7, 1.0):
            for nn in (32, 64):
                f.write(f"{th},{nn},done,{10 / th},1.0,100,{1e-4 * th ** 2},0\n")
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "plots" / "sweep_energy_error.png").exists()
    assert (tmp_path / "plots" / "sweep_wall_s.png").exists()


def test_plot_sweep_collapse_metrics_and_a_non_numeric_grid(tmp_path):
    with open(tmp_path / "summary.csv", "w") as f:
        f.write("output.extra_fields,physics.eos.K,status,wall_s,time,steps,energy_error,n_sink,rho_max,"
                "rho_max_ratio,r_half,r_half_ratio\n")
        for ef in ("[]", "[Acceleration]"):
            for K in (0.1, 1.0, 10.0):
                f.write(f'"{ef}",{K},finished,1,1.0,10,1e-3,0,1,{1 / K},1,{K}\n')
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 0, r.output
    for m in ("rho_max_ratio", "r_half_ratio"):   # against K, the first numeric key
        assert (tmp_path / "plots" / f"sweep_{m}.png").exists()
    with open(tmp_path / "summary.csv", "w") as f:
        f.write("output.extra_fields,status,wall_s,time,steps,energy_error,n_sink\n\"[]\",finished,1,1,1,0,0\n")
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 2 and "no grid key has numeric values" in r.output, r.output


@pytest.mark.parametrize("case", ["missing_dir", "no_csv", "bad_header", "empty"])
def test_plot_bad_input_exit_2(tmp_path, case):
    target = tmp_path
    if case == "missing_dir":
        target = tmp_path / "nope"
    elif case == "bad_header":
        (tmp_path / "diagnostics.csv").write_text("a,b,c\n1,2,3\n")
    elif case == "empty":
        (tmp_path / "diagnostics.csv").write_text("")
    r = runner.invoke(app, ["plot", str(target)])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    assert ("diagnostics.csv" in r.output) or (str(target) in r.output)


def test_axes_carry_the_run_units(tmp_path, monkeypatch):
    """Labels come from DIR/config.yaml: 'time [yr]', 'energy [msun au^2/yr^2]'; code units
    without a config."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.axes import Axes

    from sphsim.render.plot import run_units
    labels = []
    orig = Axes.set_ylabel, Axes.set_xlabel
    monkeypatch.setattr(Axes, "set_ylabel", lambda self, s, *a, **k: (labels.append(s), orig[0](self, s, *a, **k))[1])
    monkeypatch.setattr(Axes, "set_xlabel", lambda self, s, *a, **k: (labels.append(s), orig[1](self, s, *a, **k))[1])
    write_diag(tmp_path / "diagnostics.csv")
    assert run_units(str(tmp_path)).is_code
    (tmp_path / "config.yaml").write_text("units: {length: au, mass: msun, time: yr}\n")
    assert run_units(str(tmp_path)).length == "au"
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "time [yr]" in labels and "energy [msun au^2/yr^2]" in labels and "dt [yr]" in labels
    (tmp_path / "config.yaml").write_text("units: [not, a, mapping\n")   # unreadable: code units
    assert run_units(str(tmp_path)).is_code


def test_timestep_plot_of_block_steps(tmp_path):
    """Individual steps: two panels (steps; updates per block), so a larger PNG than the
    one-panel global plot of the same times."""
    import csv
    write_diag(tmp_path / "diagnostics.csv")
    r = runner.invoke(app, ["plot", str(tmp_path)])
    one = (tmp_path / "plots" / "timestep.png").stat().st_size
    rows = list(csv.reader(open(tmp_path / "diagnostics.csv")))
    with open(tmp_path / "diagnostics.csv", "w") as f:
        f.write(",".join(rows[0] + ["n_active", "n_substeps", "max_rung"]) + "\n")
        for i, row in enumerate(rows[1:]):
            f.write(",".join(row + [str(300 + 10 * i), str(1 + i % 8), str(i % 4)]) + "\n")
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 0, r.output
    two = (tmp_path / "plots" / "timestep.png").stat().st_size
    assert two > 1.5 * one


def test_energy_budget_curve_and_no_sink_plot_without_sinks(tmp_path):
    """With e_sinks and e_radiated columns the energy plot adds the closed budget, whose
    error is |e_tot + e_sinks + e_radiated - E0| / |E0|; a run that never had a sink gets no
    sinks.png (its 'number of sinks' axis was all zeros with fractional ticks)."""
    write_diag(tmp_path / "diagnostics.csv", sinks=False)
    lines = open(tmp_path / "diagnostics.csv").read().splitlines()
    n = len(lines) - 1
    es = -0.3 * np.linspace(0, 1, n)
    er = 0.2 * np.linspace(0, 1, n)
    with open(tmp_path / "diagnostics.csv", "w") as f:
        f.write(lines[0] + ",e_sinks,e_radiated\n")
        for i, ln in enumerate(lines[1:]):
            f.write(ln + f",{float(es[i])!r},{float(er[i])!r}\n")
    d = read_diagnostics(str(tmp_path / "diagnostics.csv"))
    err = conservation_errors(d)
    E0 = d["e_tot"][0]
    np.testing.assert_allclose(err["budget"], np.abs(d["e_tot"] + es + er - E0) / abs(E0), rtol=1e-12)
    r = runner.invoke(app, ["plot", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "plots" / "energy.png").exists() and not (tmp_path / "plots" / "sinks.png").exists()
