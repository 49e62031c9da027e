"""The relative TDC in closed loop with the plant, and Theorem 1."""
import dataclasses
import math

import numpy as np
import pytest

from relsvc.core.step import StepInputs, StepParams, VehicleState, initial_state, step
from relsvc.core.relative import J_of, ObjectMotion, coupling, relative
from relsvc.core.so3 import exp_so3
from relsvc.core.tdc import TdcGains, TdcState, TdcTerms, rotation_error, tdc_law, theorem1_margin
from relsvc.core.trajectory import Circle, Hold
from sim.ocean import DriftingObject
from sim.runner import Scenario, run
from sim.vehicle import Plant, VehicleParams


def test_theorem1_margin_known_values():
    M = np.diag([17.0, 24.2, 26.07, 0.28, 0.28, 0.28])
    # diagonal case: max |1 - Mbar_ii / M_ii|
    mbar = np.array([10.0, 10, 10, 0.3, 0.3, 0.3])
    assert theorem1_margin(M, mbar) == pytest.approx(max(abs(1 - mbar / np.diag(M))))
    assert theorem1_margin(M, mbar) < 1
    assert theorem1_margin(M, 2.5 * np.diag(M)) == pytest.approx(1.5)     # Mbar > 2M fails
    assert theorem1_margin(M, np.diag(M)) == pytest.approx(0.0, abs=1e-12)
    # the full Wu M (with the m z_g couplings) still satisfies it with the paper's Mbar
    assert theorem1_margin(VehicleParams().M(), mbar) < 1


def test_error_follows_eq29_with_exact_model():
    """Mbar = M (diagonal plant: r_g = 0), no current: the position error in {C} obeys
    e'' + KD e' + KP e = 0 (eq. 29) up to the O(L) time-delay estimation error."""
    vp = dataclasses.replace(VehicleParams(), r_g=(0.0, 0.0, 0.0))
    M = vp.M()
    assert np.count_nonzero(M - np.diag(np.diag(M))) == 0
    gains = dataclasses.replace(TdcGains.paper(), Mbar=np.diag(M).copy())
    obj = DriftingObject()
    hold = Hold(P_m=(0.0, -3.0, -1.0))
    params = StepParams(gains=gains, reference=hold)
    plant = Plant(vp)
    o0 = obj.motion(0.0)
    e0 = np.array([0.3, -0.2, 0.15])
    P0 = np.array(hold.P_m) - e0
    # start with the desired relative attitude and the object's velocity, so that the initial
    # velocity error is exactly -R_CW v_C's residual computed by the controller itself
    plant.set_state(o0.p_WC + o0.R_WC @ P0, o0.R_WC, np.zeros(6))
    state = initial_state(params)
    dt, n = 0.01, 800
    errs, derrs = [], []
    for k in range(n):
        o = obj.motion(k * dt)
        state, out = step(params, state, StepInputs(k * dt, VehicleState(plant.p_WB, plant.R_WB, plant.nu), o))
        errs.append(out.terms.Cx_e.copy())
        derrs.append(out.terms.Cxdot_e.copy())
        plant.advance(out.tau_applied, dt)
    errs, derrs = np.array(errs), np.array(derrs)
    # analytic solution from the state after the first (unprimed) tick
    s1, s2 = -6 + math.sqrt(27), -6 - math.sqrt(27)       # roots of s^2 + 12 s + 9
    t = (np.arange(n) - 1) * dt
    for ax in range(3):
        x0, v0 = errs[1, ax], derrs[1, ax]
        B = (v0 - s1 * x0) / (s2 - s1)
        A = x0 - B
        ref = A * np.exp(s1 * t[1:]) + B * np.exp(s2 * t[1:])
        dev = np.abs(errs[1:, ax] - ref).max()
        assert dev < 0.02 * abs(e0[ax]), (ax, dev)
    # Attitude: eq. (29) is not literally the attitude loop (R_e of eq. 28 is about half the
    # angle while Cxdot_e is the full rate), and the object keeps rotating; the error kicked by
    # the initial relative angular velocity must stay small and decay.
    att = np.linalg.norm(errs[:, 3:], axis=1)
    assert att.max() < 5e-3 and att[-1] < 0.2 * att.max()


def test_proposed_beats_compared_by_a_wide_margin_short_run():
    sc = Scenario(duration_s=30.0)
    m_p = run(sc, StepParams(moving_object=True)).metrics(sc.control_dt_s)
    m_c = run(sc, StepParams(moving_object=False)).metrics(sc.control_dt_s)
    for ax in ("x_mm", "y_mm", "z_mm"):
        assert m_p["rmse"][ax] < 0.2 * m_c["rmse"][ax], (ax, m_p["rmse"][ax], m_c["rmse"][ax])
    assert m_p["mae_ori_deg"] < 0.5 * m_c["mae_ori_deg"]
    assert m_p["rmse"]["z_mm"] < 16.0          # the paper's proposed z RMSE, over the first 30 s


@pytest.mark.parametrize("primed", [False, True])
def test_law_on_floats_is_eq23_to_28(primed):
    """tdc_law (plain floats) against eq. (23)-(28) written with numpy on random inputs."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        g = TdcGains(rng.uniform(0.2, 20, 6), rng.uniform(1, 20, 6), rng.uniform(1, 20, 6), 0.01)
        obj = ObjectMotion(rng.normal(size=3), exp_so3(rng.normal(size=3)), *rng.normal(size=(4, 3)))
        nu = rng.normal(size=6)
        rel = relative(rng.normal(size=3), exp_so3(rng.normal(size=3)), nu, obj)
        coup = coupling(rel, nu, obj)
        st = TdcState(tuple(rng.normal(size=6)), tuple(rng.normal(size=6)), tuple(rng.normal(size=6)), primed)
        ref = Circle().sample(rng.uniform(0, 60))
        terms = TdcTerms(*tdc_law(g, st, rel.floats, tuple(nu), ref.floats, tuple(coup)))
        if primed:
            H = np.array(st.tau_prev) - g.Mbar * ((nu - np.array(st.nu_prev)) / g.L + np.array(st.coupling_prev))
        else:
            H = -g.Mbar * coup
        Cx_e = np.concatenate((ref.P_d - rel.P, rotation_error(rel.R_CB, ref.R_d)))
        Cxdot_e = ref.Cnu_d - rel.Cnu
        Cmu = ref.Cx_dd_d + g.KD * Cxdot_e + g.KP * Cx_e
        tau = H + g.Mbar * (J_of(rel.R_CB).T @ Cmu)
        for a, b in ((terms.H_hat, H), (terms.Cx_e, Cx_e), (terms.Cxdot_e, Cxdot_e), (terms.Cmu, Cmu),
                     (terms.tau, tau)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
