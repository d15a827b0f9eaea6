"""Analytic references: exact Riemann solver (Toro), Sedov-Taylor, Lane-Emden."""
import math

import numpy as np
import pytest

from sphsim.analytic import (exact_riemann, lane_emden, lane_emden_n1, polytrope_density,
                             sedov_profile, sedov_radius, sedov_xi0, sod_profile)
from sphsim.analytic.lane_emden import polytrope_constants

trap = getattr(np, "trapezoid", None) or np.trapz


def test_sod_star_state_gamma_5_3():
    s = exact_riemann(1.0, 0.0, 1.0, 0.125, 0.0, 0.1, gamma=5 / 3)
    assert s.p_star == pytest.approx(0.29395, abs=5e-6)
    assert s.u_star == pytest.approx(0.84119, abs=5e-6)
    assert s.rho_star_L == pytest.approx(0.47969, abs=5e-6)
    assert s.rho_star_R == pytest.approx(0.22981, abs=5e-6)
    kind, speed = s.wave_speeds()["R"]
    assert kind == "shock" and 0.2 * speed == pytest.approx(0.3689, abs=5e-5)


def test_toro_tests_gamma_1_4():
    # Toro (2009) table 4.3: tests 1, 2 (two rarefactions), 3, 5 (two shocks)
    cases = [((1.0, 0.0, 1.0, 0.125, 0.0, 0.1), 0.30313, 0.92745),
             ((1.0, -2.0, 0.4, 1.0, 2.0, 0.4), 0.00189, 0.00000),
             ((1.0, 0.0, 1000.0, 1.0, 0.0, 0.01), 460.894, 19.5975),
             ((5.99924, 19.5975, 460.894, 5.99242, -6.19633, 46.0950), 1691.64, 8.68975)]
    for args, p, u in cases:
        s = exact_riemann(*args, gamma=1.4)
        assert s.p_star == pytest.approx(p, rel=2e-5, abs=1e-5)
        assert s.u_star == pytest.approx(u, rel=2e-5, abs=1e-5)


def test_sod_profile_sampling():
    x = np.linspace(-0.5, 0.5, 2001)
    rho, u, p = sod_profile(x, 0.2)
    assert rho[0] == 1.0 and p[0] == 1.0 and rho[-1] == 0.125 and p[-1] == 0.1
    plateau = (x > 0.2) & (x < 0.36)
    assert np.allclose(rho[plateau], 0.22981, atol=1e-5)
    assert np.allclose(p[(x > 0.0) & (x < 0.36)], 0.29395, atol=1e-5)
    # the rarefaction fan is continuous
    fan = (x > -0.27) & (x < -0.02)
    assert np.max(np.abs(np.diff(rho[fan]))) < 5e-3
    assert np.all(np.diff(rho[x < 0.1]) <= 1e-12)


def test_vacuum_is_value_error():
    with pytest.raises(ValueError, match="vacuum"):
        exact_riemann(1.0, -10.0, 0.1, 1.0, 10.0, 0.1)


def test_sedov_constants_and_integrals():
    assert sedov_xi0(5 / 3) == pytest.approx(1.15166, abs=2e-5)
    assert sedov_xi0(1.4) == pytest.approx(1.0328, abs=3e-4)
    t = np.array([0.01, 0.05, 0.1])
    R = sedov_radius(t)
    assert np.allclose(R, 1.15166 * t ** 0.4, rtol=2e-5)
    # mass inside the shock = swept-up mass; energy integral = E
    E, rho0, g = 2.0, 1.5, 5 / 3
    tt = 0.1
    Rs = float(sedov_radius(tt, E, rho0, g))
    r = np.linspace(0, Rs * (1 - 1e-9), 200001)
    rho, v, p = sedov_profile(r, tt, E, rho0, g)
    dm = 4 * np.pi * r ** 2
    mass = trap(rho * dm, r)
    assert mass == pytest.approx(4 / 3 * np.pi * Rs ** 3 * rho0, rel=2e-3)
    energy = trap((0.5 * rho * v ** 2 + p / (g - 1)) * dm, r)
    assert energy == pytest.approx(E, rel=2e-3)
    # strong-shock jump conditions just behind the front
    D = 0.4 * Rs / tt
    rho2, v2, p2 = sedov_profile(np.array([Rs * (1 - 1e-7)]), tt, E, rho0, g)
    assert rho2[0] == pytest.approx(4 * rho0, rel=1e-4)
    assert v2[0] == pytest.approx(0.75 * D, rel=1e-4)
    assert p2[0] == pytest.approx(0.75 * rho0 * D ** 2, rel=1e-4)
    out = sedov_profile(np.array([2 * Rs]), tt, E, rho0, g, p0=1e-6)
    assert out[0][0] == rho0 and out[1][0] == 0 and out[2][0] == 1e-6


def test_lane_emden():
    xi, th, dth, xi1, d1 = lane_emden(1.0)
    assert np.max(np.abs(th - lane_emden_n1(xi))) < 1e-7
    assert xi1 == pytest.approx(math.pi, abs=1e-6) and d1 == pytest.approx(-1 / math.pi, abs=1e-6)
    xi, th, dth, xi1, d1 = lane_emden(0.0)
    assert np.allclose(th, 1 - xi ** 2 / 6, atol=1e-8) and xi1 == pytest.approx(math.sqrt(6), abs=1e-6)
    xi, th, *_ = lane_emden(5.0, xi_max=20.0)
    assert np.allclose(th, 1 / np.sqrt(1 + xi ** 2 / 3), atol=1e-7)
    _, _, _, xi1, d1 = lane_emden(1.5)
    assert xi1 == pytest.approx(3.65375, abs=1e-4) and d1 == pytest.approx(-0.20330, abs=1e-4)
    _, _, _, xi1, d1 = lane_emden(3.0)
    assert xi1 == pytest.approx(6.89685, abs=1e-4) and d1 == pytest.approx(-0.04243, abs=1e-4)
    assert lane_emden_n1(0.0) == 1.0


@pytest.mark.parametrize("n", [1.0, 1.5])
def test_polytrope_profile(n):
    rho_c, K, xi1, d1 = polytrope_constants(n)
    if n == 1.0:
        assert rho_c == pytest.approx(math.pi / 4) and K == pytest.approx(2 / math.pi)
    r = np.linspace(0, 1, 20001)
    rho = polytrope_density(r, n)
    assert rho[0] == pytest.approx(rho_c) and rho[-1] == 0.0
    assert trap(4 * np.pi * r ** 2 * rho, r) == pytest.approx(1.0, rel=1e-4)
