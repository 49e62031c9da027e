"""Physics checks of the Fossen BlueROV2 model (sim/vehicle.py)."""
import dataclasses
import math

import numpy as np
import pytest

from relsvc.core.so3 import euler_to_R, exp_so3
from sim.vehicle import Plant, VehicleParams, coriolis, damping, restoring

rng = np.random.default_rng(3)


def test_mass_matrix_matches_reference_diagonal_and_coupling():
    M = VehicleParams().M()
    np.testing.assert_allclose(np.diag(M), [17.0, 24.2, 26.07, 0.28, 0.28, 0.28])
    assert M[0, 4] == pytest.approx(0.23) and M[1, 3] == pytest.approx(-0.23)
    np.testing.assert_allclose(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)


def test_coriolis_does_no_work():
    p = VehicleParams()
    for _ in range(100):
        nu = rng.normal(size=6)
        assert abs(nu @ coriolis(p.M_RB(), nu)) < 1e-12
        assert abs(nu @ coriolis(p.M_A(), nu)) < 1e-12


def test_inlined_derivative_equals_the_matrix_form():
    """The plain-float derivative against the equation written with matrices:
    M nu_dot = tau - C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r - g + M_A nu_c_dot."""
    p = VehicleParams()
    for _ in range(50):
        cur = rng.normal(size=3) * 0.3
        plant = Plant(p, current_W=tuple(cur))
        R = exp_so3(rng.normal(size=3))
        nu = rng.normal(size=6)
        tau = rng.normal(size=6) * 10
        plant.set_state(rng.normal(size=3), R, nu)
        v_cB = R.T @ cur
        nu_r = nu - np.concatenate((v_cB, np.zeros(3)))
        nu_c_dot = np.concatenate((np.cross(v_cB, nu[3:]), np.zeros(3)))
        rhs = (tau - coriolis(p.M_RB(), nu) - coriolis(p.M_A(), nu_r) - damping(p, nu_r)
               - restoring(p, R) + p.M_A() @ nu_c_dot)
        np.testing.assert_allclose(plant.accel(tau), np.linalg.solve(p.M(), rhs), rtol=1e-10, atol=1e-10)


def test_unforced_neutral_vehicle_loses_kinetic_energy():
    """W = B and r_g = r_b: no restoring energy; with no input and no current the kinetic
    energy 1/2 nu^T M nu can only decay (damping dissipates, Coriolis does no work)."""
    p = dataclasses.replace(VehicleParams(), B=112.8, r_g=(0.0, 0.0, 0.0))
    plant = Plant(p)
    plant.set_state([0, 0, 0], exp_so3([0.2, -0.1, 0.4]), [0.5, -0.3, 0.2, 0.4, -0.5, 0.6])
    M = p.M()
    E = [0.5 * plant.nu @ M @ plant.nu]
    for _ in range(400):
        plant.advance(np.zeros(6), 0.01)
        E.append(0.5 * plant.nu @ M @ plant.nu)
    dE = np.diff(E)
    assert np.all(dE <= 1e-12) and E[-1] < 0.05 * E[0]


def test_neutral_vehicle_at_rest_stays_at_rest():
    p = dataclasses.replace(VehicleParams(), B=112.8)
    plant = Plant(p)
    plant.set_state([1, 2, 3], euler_to_R(0, 0, 1.0), np.zeros(6))
    plant.advance(np.zeros(6), 5.0)
    np.testing.assert_allclose(plant.p_WB, [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(plant.nu, 0, atol=1e-12)


def test_buoyant_vehicle_rises_at_the_damping_terminal_speed():
    """+2 N net buoyancy: terminal heave speed w solves (Z_w + Z_w|w| |w|) w = B - W."""
    p = VehicleParams()
    net = p.B - p.W
    a, b = p.quad_damping[2], p.lin_damping[2]
    w_term = (-b + math.sqrt(b * b + 4 * a * net)) / (2 * a)
    plant = Plant(p)
    plant.set_state([0, 0, 10], np.eye(3), np.zeros(6))
    plant.advance(np.zeros(6), 20.0)
    assert plant.nu[2] == pytest.approx(-w_term, rel=1e-4)      # NED: rising is -z
    np.testing.assert_allclose(plant.nu[[0, 1, 3, 4, 5]], 0, atol=1e-9)


def test_neutral_vehicle_drifts_with_the_current():
    """With no thrust, damping drives the water-relative velocity to zero: the vehicle ends up
    moving with the current in W."""
    p = dataclasses.replace(VehicleParams(), B=112.8)
    cur = (0.2 * math.cos(math.pi / 4), 0.2 * math.sin(math.pi / 4), 0.0)
    plant = Plant(p, current_W=cur)
    plant.set_state([0, 0, 0], euler_to_R(0, 0, math.pi / 2), np.zeros(6))
    plant.advance(np.zeros(6), 60.0)
    np.testing.assert_allclose(plant.R_WB @ plant.nu[:3], cur, atol=2e-3)


def test_rk4_converges_at_fourth_order():
    # |nu| in the quadratic damping is not smooth where a velocity crosses zero, which caps the
    # observed order; without it the system is smooth and RK4 must show its fourth order.
    p = dataclasses.replace(VehicleParams(), quad_damping=(0.0,) * 6)
    tau = np.array([20.0, -10.0, 5.0, 0.5, -0.3, 0.8])

    def final(dt):
        plant = Plant(p, current_W=(0.1, 0.2, 0.0), dt_max=dt)
        plant.set_state([0, 0, 0], exp_so3([0.3, 0.2, 0.1]), [0.3, 0.1, 0.0, 0.2, 0.0, 0.5])
        plant.advance(tau, 1.0)
        return np.array(plant.x)
    ref = final(0.0005)
    e1 = np.abs(final(0.01) - ref).max()
    e2 = np.abs(final(0.005) - ref).max()
    assert e1 / e2 > 10          # fourth order: ~16
