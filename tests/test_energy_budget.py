"""The energy budget of the diagnostics: e_sinks (energy taken out by sink events), e_radiated
(the viscous heat a barotropic or isothermal gas radiates) and energy_budget_error."""
from __future__ import annotations

import os

import numpy as np
import pytest

from sphsim.config import resolve
from sphsim.forces import ForceCalculator
from sphsim.physics.gravity import gravity_direct
from sphsim.physics.potentials import external_acceleration
from sphsim.state import ParticleState, SinkState


def _forces(**phys):
    cfg = resolve({"scenario": "uniform_sphere", "units": "code", "physics": phys})
    return ForceCalculator(cfg, 1.0, np.zeros(3))


def _energy(fc, pos, vel, mass, eps, w):
    """Total energy by one direct sum over all particles (the reference)."""
    e = 0.5 * np.sum(mass * np.sum(vel ** 2, axis=1)) + np.sum(mass * w)
    e += 0.5 * np.sum(mass * gravity_direct(pos, mass, eps, fc.G)[1])
    if fc.ext is not None:
        e += np.sum(mass * external_acceleration(fc.ext_id, fc.ext_params, pos, fc.G)[1])
    return e


@pytest.mark.parametrize("ext", [None, {"type": "hernquist", "mass": 3.0, "a": 0.5}])
def test_set_energy_is_the_total_energy_the_set_adds(ext):
    """E(R + X) - E(R) = set_energy(R; X): kinetic, thermal, external, the cross terms with R
    and the pairs inside X, each once, with the pair softening max(eps_i, eps_j)."""
    fc = _forces(gravity={"softening": 0.01}, hydro={"enabled": False}, external_potential=ext)
    rng = np.random.default_rng(4)
    n, k = 60, 7
    pos = rng.normal(size=(n + k, 3))
    vel = rng.normal(size=(n + k, 3))
    mass = rng.uniform(0.5, 1.5, n + k) / n
    eps = rng.uniform(0.01, 0.3, n + k)
    w = rng.uniform(0.0, 2.0, n + k)
    whole = _energy(fc, pos, vel, mass, eps, w)
    rest = _energy(fc, pos[:n], vel[:n], mass[:n], eps[:n], w[:n])
    ex = fc.set_energy(pos[:n], mass[:n], eps[:n], pos[n:], vel[n:], mass[n:], eps[n:], w[n:])
    assert abs((whole - rest) - ex) < 1e-12 * abs(whole)
    # and the set alone (no rest) is its own energy
    alone = fc.set_energy(np.zeros((0, 3)), np.zeros(0), np.zeros(0), pos[n:], vel[n:], mass[n:], eps[n:], w[n:])
    assert abs(alone - _energy(fc, pos[n:], vel[n:], mass[n:], eps[n:], w[n:])) < 1e-13


def _clump(n=400, seed=2):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1.0, 1.0, size=(3 * n, 3))
    pos = pos[np.sum(pos ** 2, axis=1) < 1.0][:n]
    vel = -0.8 * pos + 0.2 * rng.normal(size=pos.shape)   # converging, with noise: viscosity acts
    gas = ParticleState.from_arrays(pos, vel, np.full(pos.shape[0], 1.0 / pos.shape[0]),
                                    u=np.full(pos.shape[0], 0.1), h=np.full(pos.shape[0], 0.3))
    return gas


@pytest.mark.parametrize("eos", ["isothermal", "barotropic"])
def test_radiated_heat_is_the_work_viscosity_takes_from_the_motion(eos):
    """Viscosity conserves energy pairwise in continuous time: the kinetic energy it removes,
    -sum m v . a_visc, is the heat sum m_i D_i that ``heating`` counts (D = du/dt + (P/rho)
    div v); without viscosity D vanishes (du/dt is then the compressional term alone)."""
    sinks = SinkState.empty(0)
    acc, heat = {}, {}
    for alpha in (0.0, 1.0):
        fc = _forces(gravity={"enabled": False}, eos={"type": eos, "cs": 0.3, "rho_crit": 1.0},
                     viscosity={"alpha": alpha, "switch": "none"})
        gas = _clump()
        gas.alpha[:] = alpha   # the per-particle viscosity coefficient (the engine sets it)
        fc.compute(gas, sinks)
        acc[alpha] = gas.acc.copy()
        heat[alpha] = fc.heating(gas, slice(None))
        assert fc.radiates
    scale = np.sum(np.abs(gas.mass * gas.P / gas.rho * gas.divv))   # the compressional power
    assert np.max(np.abs(heat[0.0])) < 1e-10 * scale
    a_visc = acc[1.0] - acc[0.0]
    kin = float(np.sum(gas.mass * np.sum(gas.vel * a_visc, axis=1)))
    assert kin < 0 < float(np.sum(heat[1.0]))
    assert abs(kin + float(np.sum(heat[1.0]))) < 1e-9 * abs(kin)
    assert not _forces(gravity={"enabled": False}).radiates   # adiabatic gas keeps its heat in u


COLD = """
scenario: uniform_sphere
units: code
initial_conditions: {{n_particles: {n}, seed: 3, internal_energy: 0.015, placement: close_packed}}
physics:
  gravity: {{softening: 0.01}}
  eos: {{type: isothermal, cs: 0.1}}
  sinks: {{enabled: true, density_threshold: 20.0, accretion_radius: 0.1, substep_forces: {sf}}}
integrator: {{timesteps: {ts}}}
time: {{t_end: 1.6}}
output: {{snapshot_dt: 0.2}}
"""


def _cold_run(tmp_path, n, ts, substep_forces=False):
    from sphsim.config import load_config
    from sphsim.simulation import Simulation
    p = tmp_path / f"cold_{ts}_{substep_forces}.yaml"
    p.write_text(COLD.format(n=n, ts=ts, sf=str(substep_forces).lower()))
    out = str(tmp_path / f"cold_{ts}_{substep_forces}")
    sim = Simulation(load_config(str(p)), out, log_stdout=False)
    assert sim.run().exit_code == 0
    return sim, np.genfromtxt(os.path.join(out, "diagnostics.csv"), delimiter=",", names=True)


@pytest.mark.parametrize("ts,substep_forces,limit", [("global", False, 0.02), ("individual", False, 0.05),
                                                     ("individual", True, 0.025)])
def test_cold_collapse_onto_a_sink_closes_its_energy_budget(tmp_path, ts, substep_forces, limit):
    """An isothermal cloud collapses and is accreted by one sink. The total energy is far from
    conserved (energy_error ~ 1: accretion takes out the binding energy of the gas inside
    the accretion sphere, the shocked gas radiates), but e_tot + e_sinks + e_radiated is,
    to the integration error: measured at N = 600 1.33% (global steps), 3.34% (individual
    steps) and 1.82% (individual steps with physics.sinks.substep_forces, which brings the
    forces up to date after accretion between synchronisation points). The bookkeeping of
    the neighbours' lost density between synchronisation points (``sinks.survivor_densities``:
    their density solved with and without the removed gas; 3.70% / 1.74% with the removed
    share at fixed H before) matters: without any of it the individual-step budget was off
    by 5.1%."""
    sim, d = _cold_run(tmp_path, 600, ts, substep_forces)
    assert sim.sinks.n == 1 and sim.gas.n < 60
    assert d["energy_error"][-1] > 0.5
    assert d["e_sinks"][-1] < -1.0 and d["e_radiated"][-1] > 1.0   # both large against E0 = -0.6
    assert np.max(d["energy_budget_error"]) < limit
    e0 = d["e_tot"][0]
    closed = d["e_tot"] + d["e_sinks"] + d["e_radiated"]
    np.testing.assert_allclose(np.abs(closed - e0) / abs(e0), d["energy_budget_error"], rtol=1e-12, atol=1e-15)
    assert d["e_sinks"][0] == 0 and d["e_radiated"][0] == 0


def test_removed_density_is_the_kernel_share_of_the_removed_particles():
    """d rho_i = sum_r m_r W(|x_i - x_r|, H_i): the density solve with and without the
    removed particles, at the same fixed H, differs by exactly that."""
    from sphsim.physics import density as D
    from sphsim.physics import tree as T
    from sphsim.physics.kernels import KERNELS
    from sphsim.physics.sinks import removed_density
    rng = np.random.default_rng(3)
    pos = rng.uniform(-1, 1, size=(400, 3))
    m = np.full(400, 1.0 / 400)
    H = np.full(400, 0.45)
    kid = KERNELS["cubic_spline"]
    gone = np.arange(390, 400)
    keep = np.arange(390)
    box = np.zeros(3)

    def rho_fixed(p, mm, h):
        tr = T.build_tree(p, mm, 3)
        return D.compute_density(tr, p, mm, h, 3, kid, 50, None, adaptive=False)[1]
    full = rho_fixed(pos, m, H)
    less = rho_fixed(pos[keep], m[keep], H[keep])
    dr = removed_density(pos[keep], H[keep], pos[gone], m[gone], box, 3, kid)
    np.testing.assert_allclose(full[keep] - less, dr, rtol=1e-10, atol=1e-14)
    assert np.count_nonzero(dr) > 50


def test_radiated_heat_integral_mirrors_every_kick_of_u_including_the_wake_ups(tmp_path, monkeypatch):
    """e_radiated integrates the heating as the KDK kicks would integrate u. Checked on an
    adiabatic blast with individual steps, where the kicks do integrate u: with the heating
    replaced by m du/dt, the integral must equal sum m (u_end - u_0) to round-off. The
    blast wakes particles up (Saitoh & Makino 2009), whose opening kicks are then cut short
    (``integrate.wake_up``): without mirroring those cuts the integral missed the change of
    u by 1.0e-9 of it here (21 particles woken), 1e3 times the round-off (7e-16)."""
    from sphsim.config import load_config
    from sphsim.simulation import Simulation
    monkeypatch.setattr(ForceCalculator, "radiates", property(lambda self: True))
    monkeypatch.setattr(ForceCalculator, "heating", lambda self, gas, idx: gas.mass[idx] * gas.dudt[idx])
    p = tmp_path / "blast.yaml"
    p.write_text("""scenario: sedov
dimensions: 2
units: code
domain: {periodic: true}
initial_conditions: {n_particles: 900, seed: 1, pressure: 0.01}
physics:
  gravity: {enabled: false}
  eos: {type: adiabatic, gamma: 1.6667}
integrator: {timesteps: individual, courant: 0.2}
time: {t_end: 0.02}
output: {snapshot_dt: 0.01}
""")
    sim = Simulation(load_config(str(p)), str(tmp_path / "blast"), log_stdout=False)
    e_u0 = float(np.sum(sim.gas.mass * sim.gas.u))
    assert sim.run().exit_code == 0
    assert sim.woken > 0
    du = float(np.sum(sim.gas.mass * sim.gas.u)) - e_u0   # < 0: heat becomes motion
    assert abs(du) > 0.1
    assert abs(sim.e_radiated - du) < 1e-12 * abs(du)


def test_softening_change_energy_is_the_direct_sum_difference():
    """gravity.softening_change_energy (the budget's booking of the survivors' softening
    growth after substep accretion) equals E_pot(eps1) - E_pot(eps0) by two full direct sums
    with the sinks (pair softening max(eps_i, eps_j)); measured agreement 5e-13."""
    from sphsim.physics.gravity import softening_change_energy
    rng = np.random.default_rng(1)
    n = 400
    for _ in range(3):
        pos = rng.normal(size=(n, 3))
        m = rng.uniform(0.5, 1.5, n) / n
        eps0 = rng.uniform(0.05, 0.3, n)
        eps1 = eps0.copy()
        x = np.sort(rng.choice(n, 40, replace=False))
        eps1[x] *= rng.uniform(0.8, 1.5, 40)
        spos, sm, se = rng.normal(size=(2, 3)), np.array([0.3, 0.2]), np.array([0.1, 0.2])
        P, M = np.vstack([pos, spos]), np.r_[m, sm]

        def epot(e):
            return 0.5 * np.sum(M * gravity_direct(P, M, np.r_[e, se], 1.0)[1])

        ref = epot(eps1) - epot(eps0)
        assert abs(softening_change_energy(x, pos, m, eps0, eps1, spos, sm, se, 1.0) - ref) < 1e-9 * abs(ref)


def test_survivor_densities_are_the_density_solves_with_and_without_the_removed_gas():
    """sinks.survivor_densities: H and rho of the survivors near removed gas equal those of
    the full density solve (tree gather) with all particles and with the removed ones
    taken out, at the same positions, to the solver's tolerance."""
    from sphsim.physics import density as D
    from sphsim.physics import tree as T
    from sphsim.physics.kernels import eta_for
    from sphsim.physics.sinks import removed_density, survivor_densities
    rng = np.random.default_rng(5)
    n = 1500
    pos = rng.normal(size=(n, 3)) * np.where(rng.uniform(size=(n, 1)) < 0.3, 0.3, 1.0)
    m = np.full(n, 1.0 / n)
    tol = 1e-10

    def solve(p, mm):
        tr = T.build_tree(p, mm, 3, leaf_size=16)
        return D.compute_density(tr, p, mm, np.zeros(p.shape[0]), 3, 0, 50.0, None, tol=tol)[:2]

    h, rho = solve(pos, m)
    gone = np.zeros(n, dtype=np.bool_)
    gone[np.argsort(np.sum(pos ** 2, axis=1))[:12]] = True        # the 12 innermost particles leave
    keep = np.flatnonzero(~gone)
    h2, rho2 = solve(pos[keep], m[keep])
    aff = np.flatnonzero(removed_density(pos[keep], h[keep], pos[gone], m[gone], np.zeros(3), 3, 0) > 0)
    assert aff.size > 50
    idx = keep[aff]
    cur = np.zeros(idx.size, dtype=np.bool_)
    hw, rw, hx, rx, ok = survivor_densities(pos, m, h, rho, cur, gone, idx, eta_for(50.0, 3, 0) ** 3, 3, 0,
                                            np.zeros(3), tol, np.inf, 1.6)
    assert ok.all()
    cur[::2] = True   # particles whose h and rho are current: taken as they are
    hw2, rw2, hx2, rx2, ok2 = survivor_densities(pos, m, h, rho, cur, gone, idx, eta_for(50.0, 3, 0) ** 3, 3, 0,
                                                 np.zeros(3), tol, np.inf, 1.6)
    assert ok2.all() and np.array_equal(hw2[cur], h[idx[cur]]) and np.array_equal(rw2[cur], rho[idx[cur]])
    np.testing.assert_allclose(hx2, hx, rtol=1e-8)
    np.testing.assert_allclose(hw, h[keep[aff]], rtol=1e-8)
    np.testing.assert_allclose(rw, rho[keep[aff]], rtol=1e-8)
    np.testing.assert_allclose(hx, h2[aff], rtol=1e-8)
    np.testing.assert_allclose(rx, rho2[aff], rtol=1e-8)
    assert np.all(hx > hw) and np.all(rx < rw)
