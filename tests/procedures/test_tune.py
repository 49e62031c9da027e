"""The tune procedure (relsvc/tune.py): its excitation reference against finite differences,
its decisions on scripted observations, offline on a vehicle with three times the model's
rotational authority, and through the daemon's loop on loopback (replayed bit for bit)."""
import math
from dataclasses import replace

import numpy as np
import pytest

from relsvc.core.trajectory import Excite
from relsvc.tune import TuneSettings, Tuner, toml_fragment

PAPER_MBAR = (10.0, 10.0, 10.0, 0.3, 0.3, 0.3)


# -- the excitation ----------------------------------------------------------------------------
def test_excite_derivatives_match_finite_differences():
    R0 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    ref = Excite(P_m=(0.5, -3.0, -1.0), R_d=tuple(map(tuple, R0)), amplitude_m=0.2, amplitude_rad=0.3,
                 periods_s=(3.0, 4.0, 5.0, 2.0, 2.5, 3.5))
    s0 = ref.sample(0.0)
    np.testing.assert_allclose(s0.P_d, [0.5, -3.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(s0.R_d, R0, atol=1e-15)
    h = 1e-5
    for t in (0.3, 1.7, 4.2):
        a, b, c = ref.sample(t - h), ref.sample(t), ref.sample(t + h)
        np.testing.assert_allclose((c.P_d - a.P_d) / (2 * h), b.v_d, atol=1e-8)
        np.testing.assert_allclose((c.v_d - a.v_d) / (2 * h), b.a_d, atol=1e-7)
        # R_d' = [w]x R_d: w in {C}
        W = (c.R_d - a.R_d) / (2 * h) @ b.R_d.T
        np.testing.assert_allclose(0.5 * (W - W.T), W, atol=1e-8)
        np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], b.w_d, atol=1e-8)
        np.testing.assert_allclose((c.w_d - a.w_d) / (2 * h), b.dw_d, atol=1e-7)
        np.testing.assert_allclose(b.R_d.T @ b.R_d, np.eye(3), atol=1e-12)


def test_the_excite_reference_is_configured_and_checked():
    from relsvc import config as C
    cfg = C.load(None)
    ref = cfg.reference.build("excite", {"P_m": [0, -4, -1]})
    assert isinstance(ref, Excite) and ref.P_m == (0.0, -4.0, -1.0)
    with pytest.raises(C.ConfigError, match="reference.excite.periods_s"):
        cfg.reference.build("excite", {"periods_s": [3, 3, 3, 2, 2, 0]})
    with pytest.raises(C.ConfigError, match="reference.excite.amplitude_rad"):
        cfg.reference.build("excite", {"amplitude_rad": -0.1})


# -- the decisions -----------------------------------------------------------------------------
FAST = TuneSettings(approach_s=0.0, settle_s=0.0, measure_s=1.0, max_s=1000.0)


def fly(tuner, error_of, score_of=lambda M: (0.0,) * 6, dt=0.01, until=1000.0):
    """Feed the tuner a scripted vehicle: the error and the guard's score as functions of the
    Mbar in force."""
    t = 0.0
    while not tuner.done and t < until:
        M = tuple(tuner.Mbar)
        tuner.observe(t, error_of(M), score_of(M))
        t += dt
    return tuner


def test_rises_while_tracking_improves_and_stops_at_the_ceiling():
    tn = fly(Tuner(PAPER_MBAR, FAST), lambda M: tuple(0.01 / m for m in M))
    assert tn.done and not tn.aborted
    np.testing.assert_allclose(tn.Mbar, [3 * v for v in PAPER_MBAR])
    assert all("ceiling" in w for w in tn.why)
    first = tn.history[0][0]
    np.testing.assert_allclose(first, [0.1 * v for v in PAPER_MBAR])       # started at 10 %


def test_the_first_sign_of_oscillation_backs_off_that_axis_at_once():
    # roll oscillates from Mbar 0.2 on (a vehicle whose limit the configuration overestimates)
    def score(M):
        return (0.0, 0.0, 0.0, 0.9 if M[3] >= 0.2 else 0.1, 0.0, 0.0)
    tn = Tuner(PAPER_MBAR, FAST)
    t, seen = 0.0, None
    while not tn.done:
        M = tuple(tn.Mbar)
        tn.observe(t, tuple(0.01 / m for m in M), score(M))
        if seen is None and M[3] >= 0.2:
            seen = M[3]
            # in the same tick, to the stage before (flown without a sign)
            assert tn.Mbar[3] == pytest.approx(seen / FAST.raise_factor)
        t += 0.01
    assert tn.Mbar[3] == pytest.approx(seen / FAST.raise_factor) and "oscillation" in tn.why[3]
    assert tn.Mbar[0] == pytest.approx(30.0)                        # the others went on


def test_a_worse_stage_is_measured_again_before_an_axis_stops():
    # yaw's error is best at Mbar 0.1 and grows beyond it; x has one noisy bad stage only
    bad_once = {"done": False}

    def err(M):
        e = [0.01 / m for m in M]
        e[5] = 0.001 / M[5] if M[5] <= 0.1 else 0.01 * (1.0 + 40.0 * (M[5] - 0.1))
        if 2.0 <= M[0] < 2.5 and not bad_once["done"]:
            e[0] *= 3.0
            bad_once["done"] = True
        return tuple(e)
    tn = fly(Tuner(PAPER_MBAR, FAST), err)
    assert tn.Mbar[5] == pytest.approx(0.1, rel=0.26) and "worse" in tn.why[5]
    assert tn.Mbar[0] == pytest.approx(30.0)                        # one bad stage did not stop it


def test_an_identified_axis_rises_through_worse_stages_below_its_floor():
    """Heave's error worsens at 30-45 % of its configured Mbar (the other axes being raised, as
    on a vehicle whose vertical thrusters also make roll and pitch) and improves beyond:
    without the identification it stops there; identified, it rises on through its floor, and
    an oscillation still backs it off below the floor."""
    def err(M):
        e = [0.01 / m for m in M]
        if 3.0 <= M[2] < 4.5:
            e[2] *= 40.0
        return tuple(e)
    plain = fly(Tuner(PAPER_MBAR, FAST), err)
    assert plain.Mbar[2] == pytest.approx(2.25) and "worse" in plain.why[2]
    found = fly(Tuner(PAPER_MBAR, FAST, identified=(False, False, True, False, False, False)), err)
    assert found.Mbar[2] == pytest.approx(3 * PAPER_MBAR[2]) and "ceiling" in found.why[2]
    assert found.floor[2] == pytest.approx(PAPER_MBAR[2]) and found.floor[0] == 0.0
    # worse from 30 % of its Mbar on for good: back to the best stage without the
    # identification, to the floor with it
    worse = fly(Tuner(PAPER_MBAR, FAST), lambda M: tuple(0.01 / m * (40.0 if i == 2 and m >= 3.0 else 1.0)
                                                         for i, m in enumerate(M)))
    assert worse.Mbar[2] == pytest.approx(2.25) and "best" in worse.why[2]
    floored = fly(Tuner(PAPER_MBAR, FAST, identified=(True,) * 6),
                  lambda M: tuple(0.01 / m * (40.0 if i == 2 and m >= 3.0 else 1.0) for i, m in enumerate(M)))
    assert floored.Mbar[2] == pytest.approx(PAPER_MBAR[2]) and "identified floor" in floored.why[2]

    def score(M):
        return (0.0, 0.0, 0.9 if M[2] >= 3.0 else 0.0, 0.0, 0.0, 0.0)
    shaky = fly(Tuner(PAPER_MBAR, FAST, identified=(True,) * 6), err, score)
    assert "oscillation" in shaky.why[2] and shaky.Mbar[2] < shaky.floor[2]
    with pytest.raises(ValueError, match="identified"):
        Tuner(PAPER_MBAR, FAST, identified=(True,))


def test_time_up_keeps_the_best_and_abort_gives_no_result():
    s = replace(FAST, max_s=3.5)
    tn = fly(Tuner(PAPER_MBAR, s), lambda M: tuple(0.01 / m for m in M))
    assert tn.done and all("time up" in w or "ceiling" in w for w in tn.why)
    assert tn.result()["aborted"] is None
    tn = Tuner(PAPER_MBAR, FAST)
    tn.abort("failsafe: telemetry 0.3 s old")
    assert tn.done and tn.result()["aborted"].startswith("failsafe")
    assert toml_fragment([1, 2, 3, 0.1, 0.2, 0.3]) == "[controller]\nMbar = [1, 2, 3, 0.1, 0.2, 0.3]\n"
    with pytest.raises(ValueError, match="raise_factor"):
        TuneSettings(raise_factor=1.0)


# -- offline on a vehicle the configuration does not describe -----------------------------------
def test_offline_tune_flies_a_vehicle_with_three_times_the_rotational_authority():
    """The configuration's rotational Mbar (0.3) is over three times what this vehicle's
    M_eff (0.28 / 3) asks for: without the guard the configured gains oscillate (the issue:
    a 12 Hz limit cycle, saturated thrusters). Tuned first, the mission flies within 3x the
    nominal vehicle's error, under 5 % of ticks saturated after 10 s, full chain."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    import table1
    from relsvc import config as C
    from relsvc.core.tdc import TdcGains
    from sim.plant import PlantSpec
    from sim.runner import Scenario, run, tune
    from sim.sensors import SensingConfig
    cfg = C.loads('[controller]\nguard = "off"\n')
    params, dt = table1.controller_params("full", None, cfg)

    def scenario(plant, duration_s):
        return Scenario.of_plant(plant, actuated=True, duration_s=duration_s, control_dt_s=dt,
                                 sensing=SensingConfig())
    vehicle = replace(PlantSpec(), authority=(1.0, 1.0, 1.0, 3.0, 3.0, 3.0))

    def rmse(log):
        return table1.rmse_from(log, table1.STEADY_FROM_S)
    nominal = rmse(run(scenario(PlantSpec(), 25.0), params))
    bad = rmse(run(scenario(vehicle, 15.0), params))
    tuner = tune(scenario(vehicle, 25.0), params)
    assert tuner.done and tuner.aborted is None and all(m < 0.3 for m in tuner.Mbar[3:]), tuner.result()
    g = params.gains
    log = run(scenario(vehicle, 25.0), replace(params, gains=TdcGains(np.array(tuner.Mbar), g.KD, g.KP, g.L)))
    got = rmse(log)
    assert log.diverged_s is None
    for axis, v in got.items():
        assert v <= 3 * nominal[axis], (axis, got, nominal)
    assert max(bad[a] / nominal[a] for a in ("roll_deg", "pitch_deg", "yaw_deg")) > 3, bad
    assert log.saturated[log.t >= table1.STEADY_FROM_S].mean() < 0.05


# -- through the daemon ------------------------------------------------------------------------
def test_the_tune_procedure_flies_through_the_daemon_and_replays(tmp_path):
    """The daemon's loop on loopback with the hook as `relsvc tune` runs it (short stages):
    it keeps station with the excitation, identifies the vehicle from its own log (a child
    `relsvc identify`), raises Mbar, ends done, disengaged with a neutral command, and its log
    replays bit for bit (every tick's Mbar and twist-filter inertia are inputs)."""
    from relsvc.replay import replay
    from relsvc.service import NEUTRAL_MANUAL
    from relsvc.tunehook import TuneHook
    from tests.rig import Rig, wait_for
    # identify needs about 17 s engaged (five 3 s blocks after the first second); then short
    # stages. A loaded machine breaks the flight up with telemetry gaps and slows identify's
    # child: its tries may take minutes (on a quiet machine the procedure is done in ~45 s)
    short = TuneSettings(approach_s=1.0, settle_s=0.3, measure_s=0.6, identify_s=20.0, max_s=400.0,
                         identify_wait_s=300.0)
    def lenient(cfg):       # the subject is the procedure: a stall of a loaded machine must not end it
        return replace(cfg, failsafe=replace(cfg.failsafe, telemetry_timeout_s=3.0, object_timeout_s=5.0))
    r = Rig(tmp_path, hook=lambda cfg: TuneHook(cfg, short), cfg_changes=lenient)
    try:
        hook = r.hook
        r.arm_and_engage()
        wait_for(lambda: hook.tuner.done, 600.0, "the tune procedure done")
        assert not hook.tuner.aborted, hook.tuner.aborted
        # the identification flight found the simulated Heavy's inertia (rigid body + added mass),
        # and every tick after it gave the twist filter that inertia
        assert "error" not in hook.identification, hook.identification
        truth = (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)
        for m, t in zip(hook.identification["M_eff"], truth):
            assert m is None or 0.6 * t < m < 1.6 * t, (hook.identification["M_eff"], truth)
        assert r.svc.model_inertia_override == hook.model_inertia
        assert hook.tuner.stage >= 2
        assert hook.tuner.Mbar != [0.1 * v for v in r.cfg.controller.Mbar]
        wait_for(lambda: r.svc.mode == "ready", 30.0, "disengaged")
        assert r.link.last_command.values == NEUTRAL_MANUAL
    finally:
        r.close()
    from relsvc.logs import LogReader, TOPIC_EVENT
    assert any("identified M_eff" in e["message"] for e in LogReader(r.log_path).read(TOPIC_EVENT))
    res = replay(r.log_path)
    assert res["ticks"] > 100 and res["max_abs_diff"] == 0.0 and res["first_mismatch_tick"] is None, res


def test_offline_tune_identifies_a_weak_vehicle_then_flies_it():
    """A vehicle whose thrusters move it at 0.35 of the model's authority on every axis (M_eff
    = M / 0.35): the configured Mbar and the estimator's model inertia are both the model's.
    The tune's identification flight finds M_eff (within 25 % of the truth on every axis it
    identifies), the estimator predicts with it, Remark 5 raises the scaled Mbar, and the
    mission flies within 3x the nominal vehicle's error; untuned it does not."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    import table1
    from sim.plant import PlantSpec
    weak = replace(PlantSpec(), authority=(0.35,) * 6, js_gain_default=1.0)

    def rmse(res):
        return res["controllers"]["proposed"]["rmse_after_10s"]
    nominal = rmse(table1.run_table("full", 25.0, plant=replace(PlantSpec(), js_gain_default=1.0),
                                    controllers=("proposed",)))
    untuned = rmse(table1.run_table("full", 25.0, plant=weak, controllers=("proposed",)))
    res = table1.run_table("full", 25.0, plant=weak, controllers=("proposed",), tune=True)
    ident = res["tune"]["identify"]
    truth = [v / 0.35 for v in (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)]
    found = [(m, t) for m, t in zip(ident["M_eff"], truth) if m is not None]
    assert len(found) >= 4, ident
    assert all(abs(m / t - 1) < 0.25 for m, t in found), (ident["M_eff"], truth)
    configured = (17.0, 24.2, 26.07, 0.28, 0.28, 0.28)             # [model] M, the estimator's until then
    assert ident["model_inertia"] == [c if m is None else m for m, c in zip(ident["M_eff"], configured)]
    got = rmse(res)
    assert res["controllers"]["proposed"].get("diverged_s") is None
    for axis, v in got.items():
        assert v <= 3 * nominal[axis], (axis, got, nominal)
    assert max(untuned[a] / nominal[a] for a in untuned) > 3, untuned
    assert res["controllers"]["proposed"]["saturated_after_10s"] < 0.05


def test_the_identify_child_runs_at_normal_scheduling_whatever_the_loop_runs_at():
    """The hook spawns identify from the loop's thread, which runs SCHED_FIFO as root: the child
    must not inherit that (its numpy would hold a CPU above the vehicle's I/O). Its output is
    read once it exits; a child still running when the tune ends is killed."""
    import os
    import sys
    import threading
    import time
    from relsvc.tunehook import _Child
    if os.geteuid() != 0:
        pytest.skip("SCHED_FIFO needs root")
    got = {}

    def loop_thread():
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        c = _Child([sys.executable, "-c", "import os, sys; print(os.sched_getscheduler(0)); sys.stderr.write('x')"])
        deadline = time.monotonic() + 60
        while c.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        got["rc"], got["out"] = c.returncode, c.output()
        slow = _Child([sys.executable, "-c", "import time; time.sleep(60)"])
        slow.kill()
        got["killed"] = slow.returncode
    t = threading.Thread(target=loop_thread)
    t.start()
    t.join(120)
    assert got["rc"] == 0 and got["out"] == (f"{os.SCHED_OTHER}\n", "x"), got
    assert got["killed"] == -9


@pytest.mark.parametrize("found", [{"M_eff": [1.0, 2.0]}, {"M_eff": [float("nan")] * 6}, {"M_eff": [-1.0] * 6},
                                   [1, 2, 3], "not a dict", {"error": "too little engaged data"}])
def test_an_identification_that_gives_no_usable_M_eff_keeps_the_configured_values(found):
    """Whatever the identify child printed, the hook goes on with the configured Mbar and
    [model] M and says why in an event; a partial one keeps the configured value where an axis
    is None."""
    from relsvc import config as C
    from relsvc.tunehook import TuneHook

    class Svc:
        model_inertia_override = Mbar_override = None
        events: list = []

        def event(self, now, kind, message, **detail):
            self.events.append((kind, message))
    cfg = C.load(None)
    hook, svc = TuneHook(cfg), Svc()
    hook.identified(svc, 1.0, found)
    assert hook.model_inertia == tuple(cfg.model.M) == svc.model_inertia_override
    assert hook.tuner.Mbar == [0.1 * m for m in cfg.controller.Mbar]
    assert svc.events[-1][0] == "tune" and "not identified" in svc.events[-1][1]
    hook, svc = TuneHook(cfg), Svc()
    hook.identified(svc, 1.0, {"M_eff": [34.0, None, 26.07, 0.14, 0.28, 0.28]})
    assert hook.model_inertia == (34.0, 24.2, 26.07, 0.14, 0.28, 0.28)
    assert hook.tuner.Mbar == pytest.approx([2.0, 1.0, 1.0, 0.015, 0.03, 0.03])
