"""The stability guard (relsvc/core/guard.py) against independent references: a pure-inertia
plant whose stability for a given Mbar is known in closed form (the discrete TDE's pole is
1 - Mbar / M), the offline runner on the nominal vehicle (no action) and on one with three
times its rotational authority (acts, then tracks), the replay bit for bit with the guard
acting, and old logs replayed without it."""
from dataclasses import replace

import numpy as np
import pytest

from relsvc import analysis as A
from relsvc import config as C
from relsvc import replay as R
from relsvc.core import guard as G
from relsvc.core.so3 import exp_so3
from relsvc.core.step import StepInputs, StepParams, VehicleState, initial_state, step
from relsvc.core.tdc import TdcGains
from relsvc.core.trajectory import Hold
from relsvc.core.views import ObjectMotion
from tools.guard_check import guarded_log, vehicle_with_authority
from tools.table1 import rmse_from

M = np.array([17.0, 24.2, 26.07, 0.28, 0.28, 0.28])     # the plant's true inertia, diagonal
L = 0.01
ROT = ("roll_deg", "pitch_deg", "yaw_deg")


def inertia_run(Mbar_over_M: float, mode: str, duration_s: float = 6.0):
    """The real step, ideal actuation, on nu_dot = tau / M (body frame, no other dynamics: H = 0),
    holding a pose in {C} of a still object from an offset. Per tick: (t, |error|, verdict)."""
    gains = replace(TdcGains.paper(), Mbar=Mbar_over_M * M)
    params = StepParams(gains=gains, reference=Hold(P_m=(0.0, -2.0, -1.0)),
                        guard=G.GuardParams(mode=mode))
    state = initial_state(params)
    obj = ObjectMotion.still(np.zeros(3), np.eye(3))
    p, Rm, nu = np.array([0.3, -1.7, -1.2]), exp_so3([0.05, -0.04, 0.08]), np.zeros(6)
    rows = []
    for k in range(int(duration_s / L)):
        state, out = step(params, state, StepInputs(k * L, VehicleState(p, Rm, nu), obj))
        err = float(np.linalg.norm(out.terms.Cx_e)) if out.terms is not None else np.nan
        rows.append((k * L, err, out.guard))
        if not np.isfinite(err) or err > 1e6:
            break
        tau = np.asarray(out.tau_applied)
        nu_new = nu + L * tau / M                       # exact zero-order hold on a pure inertia
        p = p + Rm @ (0.5 * (nu[:3] + nu_new[:3])) * L
        Rm = Rm @ exp_so3(0.5 * (nu[3:] + nu_new[3:]) * L)
        nu = nu_new
    return rows


def test_stable_Mbar_never_acts():
    rows = inertia_run(0.5, "scale")                    # pole 0.5: stable
    assert all(v.action is None for _, _, v in rows if v is not None)
    assert max(max(v.score) for _, _, v in rows if v is not None) < 0.2
    assert rows[-1][1] < 0.05 * rows[1][1]              # converged (slow pole 0.8 rad/s)


def test_unstable_Mbar_diverges_without_the_guard():
    rows = inertia_run(3.0, "off", duration_s=2.0)      # pole -2: diverges
    assert all(v is None for _, _, v in rows)
    assert rows[-1][1] > 1e3 * rows[1][1]


def test_scale_lowers_Mbar_within_2_s_and_the_loop_ends_stable():
    rows = inertia_run(3.0, "scale", duration_s=8.0)
    acts = [(t, v) for t, _, v in rows if v is not None and v.action is not None]
    assert acts and acts[0][0] < 2.0
    assert all(v.action == "scale" for _, v in acts)
    final = rows[-1][2]
    assert not final.neutral
    Mbar_eff = 3.0 * np.array(final.scale)              # in units of M
    assert np.all(Mbar_eff < 2.0), Mbar_eff              # inside Theorem 1's bound
    errs = np.array([e for t, e, _ in rows if t > 6.0])
    assert np.all(np.isfinite(errs)) and errs[-1] < 0.05 and errs[-1] <= errs[0]
    assert max(rows[-1][2].score) < 1.0


def test_neutral_mode_asks_for_neutral_within_2_s_and_then_commands_nothing():
    rows = inertia_run(3.0, "neutral", duration_s=3.0)
    i = next(k for k, (_, _, v) in enumerate(rows) if v is not None and v.neutral)
    t, _, v = rows[i]
    assert t < 2.0 and v.action == "neutral" and "oscillation on" in v.message
    assert all(r[2].neutral for r in rows[i:])


def test_guard_params_from_the_configuration():
    from relsvc.params import step_params, wrench_limits
    cfg = C.loads('[controller]\nguard = "neutral"\nguard_threshold = 0.3\nguard_step = 0.5\n')
    g = step_params(cfg).guard
    assert g.mode == "neutral" and g.threshold == 0.3 and g.scale_step == 0.5 and g.period_s == 0.01
    # the built-in default (offline runs without a configuration) is the default vehicle's
    assert np.allclose(wrench_limits(step_params(C.Config()).actuation), G.HEAVY_WRENCH, rtol=1e-3)
    # the standard frame has no pitch thrusters: that axis is not watched
    std = step_params(C.loads('[vehicle]\nframe = "vectored"\n')).guard
    assert std.wrench_scale[4] == 0.0 and all(w > 0 for i, w in enumerate(std.wrench_scale) if i != 4)


def test_the_guards_unit_follows_the_pilot_gain_in_force():
    """ArduSub scales MANUAL_CONTROL by its PilotGain: at 1.0 the allocation reaches 2.9x the
    surge force it reaches at 0.5, so the same oscillation of H_hat is a third of the share of
    the authority (the score's unit is the reach at the gain the vehicle reports)."""
    from relsvc.params import step_params, wrench_limits
    p = step_params(C.Config())
    g = p.guard
    assert [x for x, _ in g.gain_scales] == [0.25, 0.5, 0.75, 1.0]
    full = wrench_limits(replace(p.actuation, pilot_gain=1.0))
    assert G.scale_at(g, None) == g.wrench_scale == G.scale_at(g, 0.5) == wrench_limits(p.actuation)
    assert G.scale_at(g, 1.0) == full and G.scale_at(g, 2.0) == full
    mid = G.scale_at(g, 0.625)                  # halfway between the 0.5 and 0.75 entries
    w5, w75 = dict(g.gain_scales)[0.5], dict(g.gain_scales)[0.75]
    assert mid == pytest.approx([(a + b) / 2 for a, b in zip(w5, w75)])
    assert full[0] > 2.5 * g.wrench_scale[0]

    def score(gain, amplitude_N):
        s, v = G.GuardState(), None
        for k in range(300):                       # a 12 Hz cycle in surge
            H = (amplitude_N * np.sin(2 * np.pi * 12.0 * k * 0.01), 0.0, 0.0, 0.0, 0.0, 0.0)
            s, v = G.update(g, s, H, (10.0,) * 6, gain)
        return v.score[0]
    # the same share of the reach scores the same; the same newtons score less at gain 1
    assert score(1.0, 20.0 * full[0] / g.wrench_scale[0]) == pytest.approx(score(0.5, 20.0), rel=1e-9)
    assert score(1.0, 20.0) < 0.5 * score(0.5, 20.0)
    with pytest.raises(ValueError, match="gain_scales"):
        G.GuardParams(gain_scales=((1.0, full), (0.5, full)))


@pytest.mark.parametrize("text, key", [
    ('guard = "maybe"', "controller.guard: expected one of 'scale', 'neutral', 'off'"),
    ("guard_step = 1.0", "controller.guard_step: expected a number > 0.0 and <= 0.95"),
    ("guard_floor = 0.0", "controller.guard_floor"),
    ("guard_settle_s = 0.2", "controller.guard_settle_s: expected at least guard_window_s"),
])
def test_bad_guard_keys_name_the_key(text, key):
    with pytest.raises(C.ConfigError) as e:
        C.loads(f"[controller]\n{text}\n")
    assert str(e.value).startswith(key), str(e.value)


# -- the offline runner ----------------------------------------------------------------------

def guarded(chain: str, duration_s: float, authority: float = 1.0):
    """An offline run with the daemon's default guard; (RunLog, verdicts per tick)."""
    _, _, log, seen = guarded_log(chain, duration_s, authority)
    return log, seen


@pytest.fixture(scope="module")
def nominal_full():
    return guarded("full", 120.0)


@pytest.mark.parametrize("chain", ["ideal", "full"])
def test_nominal_vehicle_no_action_in_120_s(chain, nominal_full):
    log, seen = nominal_full if chain == "full" else guarded(chain, 120.0)
    assert log.diverged_s is None
    assert not any(v is not None and v.action for v in seen)
    # measured 0.09 (ideal) and 0.32 (full, the estimator's start-up): at least 2x below
    assert max(max(v.score) for v in seen if v is not None) < 0.5


def test_three_times_the_rotational_authority_acts_within_2_s_then_tracks(nominal_full):
    log, seen = guarded("full", 60.0, authority=3.0)
    t = np.arange(len(seen)) * 0.01
    acts = [k for k, v in enumerate(seen) if v is not None and v.action]
    assert acts and t[acts[0]] < 2.0
    assert not seen[-1].neutral
    settled = t[acts[-1]] + 5.0
    assert settled < 20.0
    got = rmse_from(log, settled)
    nlog = nominal_full[0]
    k = nlog.t < 60.0
    nom = rmse_from(replace(nlog, t=nlog.t[k], pos_err_m=nlog.pos_err_m[k], R_CB=nlog.R_CB[k],
                            R_d=nlog.R_d[k]), settled)
    for a in ROT:
        assert got[a] <= 3.0 * nom[a], (a, got, nom)
    assert log.saturated[t >= settled].mean() < 0.05


# -- replay ----------------------------------------------------------------------------------

def x3_log(path, cfg, duration_s=4.0):
    from tools.logrun import recorded_run, scenario_for
    sc = replace(scenario_for(cfg, duration_s), vehicle=vehicle_with_authority(3.0))
    return recorded_run(cfg, path, duration_s=duration_s, scenario=sc)[1]


def test_replay_bit_for_bit_with_the_guard_acting(tmp_path):
    p = x3_log(tmp_path / "x3.mcap", C.Config())
    d = A.load(p)
    assert any(r.get("guard", {}).get("action") == "scale" for r in d.ticks)
    assert any(e["kind"] == "guard" for e in d.events)
    res = R.replay(p)
    assert res["max_abs_diff"] == 0.0 and res["fields"]["guard"] == 0.0, res
    m = A.analyze(p)
    assert m["guard"]["actions"] >= 1 and m["guard"]["events"][0]["since_start_s"] < 2.0
    assert "stability guard:" in A.format_report(m)


def test_a_log_without_guard_config_replays_with_the_guard_off(tmp_path):
    """A log written before the guard existed: its config has no controller.guard and its
    ticks no guard field. It replays bit for bit even where the default guard would act."""
    p = x3_log(tmp_path / "off.mcap", C.loads('[controller]\nguard = "off"\n'))
    old_cfg = A.load(p).config
    del old_cfg["controller"]["guard"]
    old = tmp_path / "old.mcap"
    _rewrite_config(p, old, old_cfg)
    assert "guard" not in A.load(old).config["controller"]
    assert R.replay(old)["max_abs_diff"] == 0.0
    # the choice matters: with the default guard the same ticks would have differed
    forced = tmp_path / "forced.mcap"
    _rewrite_config(p, forced, {**old_cfg, "controller": {**old_cfg["controller"], "guard": "scale"}})
    assert R.replay(forced)["max_abs_diff"] > 0.0


def _rewrite_config(src, dst, cfg):
    """A copy of a log (a real MCAP written and read back) with another stored configuration."""
    from relsvc.logs import TICK_SCHEMA, TICK_TOPIC, Recorder
    d = A.load(src)
    with Recorder(dst, topics={TICK_TOPIC: TICK_SCHEMA}, config=cfg, queue_size=1 << 20) as rec:
        for e in d.events:
            rec.event(e["kind"], e.get("message", ""), e.get("detail"), t_ns=e["t_ns"])
        for r in d.ticks:
            rec.record(TICK_TOPIC, r, r["t_ns"])
