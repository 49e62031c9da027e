"""The sensing chain in the closed loop: the same core.step with the estimator in it, the
plant and the object truth behind the sensors, errors against the truth."""
import numpy as np

from relsvc.core.estimator import EstimatorParams
from relsvc.core.samples import AttitudeSample, PositionSample
from relsvc.core.step import StepInputs, StepParams, initial_state, step
from sim.object_models import KF, raw_estimator
from sim.runner import Scenario, run
from sim.sensors import SensingConfig
from sim.vehicle import VehicleParams

M_DIAG = tuple(float(v) for v in np.diag(VehicleParams().M()))


def _params(moving=True, est=None):
    return StepParams(moving_object=moving, estimator=est or EstimatorParams(model_inertia=M_DIAG))


def test_sensing_runs_are_reproducible_bit_for_bit():
    a = run(Scenario(duration_s=3.0, sensing=SensingConfig(seed=11)), _params())
    b = run(Scenario(duration_s=3.0, sensing=SensingConfig(seed=11)), _params())
    c = run(Scenario(duration_s=3.0, sensing=SensingConfig(seed=12)), _params())
    assert np.array_equal(a.tau_req, b.tau_req) and np.array_equal(a.pos_err_m, b.pos_err_m)
    assert a.estimator == b.estimator
    assert not np.array_equal(a.tau_req, c.tau_req)


def test_sensing_chain_tracks_and_beats_the_compared_controller():
    # 20 s of the paper's mission under the default sensing (120 s numbers: see the report);
    # bounds with margin over what the 120 s run gives, against the TRUE object
    sc = Scenario(duration_s=20.0, sensing=SensingConfig())
    prop = run(sc, _params()).metrics(0.01)
    comp = run(sc, _params(moving=False)).metrics(0.01)
    for ax in ("x_mm", "y_mm", "z_mm"):
        assert prop["rmse"][ax] < 40.0
        assert comp["rmse"][ax] > 4.0 * prop["rmse"][ax]
    for ax in ("roll_deg", "pitch_deg", "yaw_deg"):
        assert prop["rmse"][ax] < 1.0
    assert prop["mti_pos_N_per_s"] < 800.0


def test_raw_estimator_is_much_noisier():
    sc = Scenario(duration_s=10.0, sensing=SensingConfig())
    kf = run(sc, _params()).metrics(0.01)
    raw = run(sc, _params(est=raw_estimator())).metrics(0.01)
    # unfiltered telemetry differenced by the TDE: the issue's ~1700 N/s regime
    assert raw["mti_pos_N_per_s"] > 3.0 * kf["mti_pos_N_per_s"]
    assert raw["mti_pos_N_per_s"] > 1000.0


def test_step_waits_for_the_estimator_and_commands_nothing():
    p = _params()
    st = initial_state(p)
    st, o = step(p, st, StepInputs(0.0, t=0.0))
    assert not o.estimate.ready and o.terms is None and o.rel is None
    assert np.array_equal(o.tau_req, np.zeros(6)) and np.array_equal(o.tau_applied, np.zeros(6))
    assert not st.tdc.primed
    # telemetry alone: the vehicle is estimated, still no wrench without the object
    st, o = step(p, st, StepInputs(0.01, t=0.01,
                                   attitude=(AttitudeSample(0.0, 0.01, np.array([1.0, 0, 0, 0]), np.zeros(3)),),
                                   position=(PositionSample(0.0, 0.01, np.zeros(3), np.zeros(3)),)))
    assert not o.estimate.ready and o.estimate.nu is not None
    assert np.array_equal(o.tau_req, np.zeros(6))


def test_wave_object_model_is_quieter_than_constant_acceleration():
    # 20 s of the mission (120 s: MTI 209 vs 468 N/s, w error 0.023 vs 0.048 rad/s): the
    # oscillator's angular velocity is less noisy and so is the force
    sc = Scenario(duration_s=20.0, sensing=SensingConfig())
    wave = run(sc, _params(est=EstimatorParams(model_inertia=M_DIAG)))
    kf = run(sc, _params(est=EstimatorParams(object_model=KF, model_inertia=M_DIAG)))
    assert wave.metrics(0.01)["mti_pos_N_per_s"] < 0.8 * kf.metrics(0.01)["mti_pos_N_per_s"]
    assert wave.estimator["angvel_rmse_rad_s"] < 0.8 * kf.estimator["angvel_rmse_rad_s"]
