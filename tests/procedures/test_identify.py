"""relsvc identify against independent references: a linear plant with a known gain, lag,
slow disturbance and measurement noise per axis (its log written in the daemon's record format
through the real recorder); offline runs of the simulated vehicle (tools/logrun.py) whose
inertia is known, nominal and scaled by 3 and 1/3; the allocation's own forward model; and the
command line (JSON keys, the TOML fragment through relsvc.config, the bad logs)."""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from relsvc import config as config_mod
from relsvc.core.samples import AttitudeSample, PositionSample
from relsvc.core.step import StepInputs
from relsvc.identify import IdentifyError, _allocation, _segments, _Wrench, identify
from relsvc.logs import TICK_SCHEMA, TICK_TOPIC, Recorder, timing_record

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))

M_MODEL = np.array([17.0, 24.2, 26.07, 0.28, 0.28, 0.28])    # rigid body + added mass, diagonal


# -- a linear plant with known gains ---------------------------------------------------------------

LIN_M = np.array([30.0, 12.0, 50.0, 0.5, 0.1, 0.9])
LIN_LAG = 0.06


def _linear_log(path: Path, *, duration_s=40.0, M=LIN_M, lag_s=LIN_LAG, excite=True, seed=3,
                state="engaged") -> Path:
    """Per axis M nu_dot = lag(tau_applied) - d nu + slow disturbance, tau_applied a random
    staircase (the wrench a controller would report), telemetry at 50 Hz with white noise and
    a bias, in the daemon's tick record format."""
    rng = np.random.default_rng(seed)
    L, sub = 0.01, 20
    h = L / sub
    n = int(round(duration_s / L))
    d = np.array([4.0, 6.0, 5.0, 0.07, 0.07, 0.07])
    amp = np.array([8.0, 8.0, 8.0, 0.2, 0.05, 0.3]) * (1.0 if excite else 0.0)
    level = np.zeros(6)
    nu, F = np.zeros(6), np.zeros(6)
    bias = rng.normal(0, [0.02, 0.02, 0.02, 0.009, 0.009, 0.009])
    noise = np.array([0.02] * 3 + [0.5 * math.pi / 180] * 3)
    rec = Recorder(path, {TICK_TOPIC: TICK_SCHEMA}, config=config_mod.Config().to_dict(),
                   metadata={"kind": "synthetic"})
    try:
        for k in range(n):
            t = k * L
            if rng.random() < 0.05:                       # a new level every 0.2 s on average
                level = amp * rng.uniform(-1, 1, 6)
            tau = level.copy()
            att, pos = (), ()
            if k % 2 == 0:                                # telemetry at 50 Hz, ms stamps
                ts = math.floor(t * 1000 + 1e-6) * 1e-3
                z = nu + bias + rng.normal(0, noise)
                att = (AttitudeSample(ts, ts + 0.01, np.array([1.0, 0, 0, 0]), z[3:]),)
                pos = (PositionSample(ts, ts + 0.01, np.zeros(3), z[:3]),)
            inputs = StepInputs(t, t=t, attitude=att, position=pos)
            rec.record(TICK_TOPIC, {
                "seq": k, "t_ns": int(round(t * 1e9)), "deadline_ns": int(round(t * 1e9)), "state": state,
                "reason": "synthetic", "reset": False, "inputs": inputs, "tau_req": tau, "tau_applied": tau,
                "timing": timing_record(t, t, t, t, None),
                "error_C": {"Cx_e": [0.0] * 6, "Cxdot_e": [0.0] * 6, "P": [0.0] * 3,
                            "R_CB": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]}}, int(round(t * 1e9)))
            for j in range(sub):
                tt = t + j * h
                dist = np.array([3.0, -2.0, 5.0, 0.05, -0.02, 0.1]) * (1 + np.sin(2 * math.pi * 0.05 * tt))
                F = tau + (F - tau) * math.exp(-h / lag_s) if lag_s > 0 else tau
                nu = nu + h * (F - d * nu + dist) / M
    finally:
        rec.close()
    return path


def test_linear_plant_gain_and_lag(tmp_path):
    r = identify(_linear_log(tmp_path / "lin.mcap"))
    assert r.input_source == "tau_applied" and r.motion_source == "telemetry"
    assert r.not_identified == ()
    np.testing.assert_allclose(r.M_eff, LIN_M, rtol=0.10)
    assert abs(r.thrust_lag_s - LIN_LAG) < 0.02
    # the interval is a real one: not vacuous, and the error lies within it (twice it, so that
    # one axis in twenty outside a 95 % interval does not fail the test)
    for m, ci, true in zip(r.M_eff, r.M_eff_rel_ci, LIN_M):
        assert 0 < ci < 0.3 and abs(m / true - 1) < 2 * ci
    np.testing.assert_allclose(r.Mbar, 0.5 * np.array(r.M_eff))
    assert r.theorem1_margin == pytest.approx(0.5)


def test_linear_plant_without_lag(tmp_path):
    r = identify(_linear_log(tmp_path / "lin0.mcap", lag_s=0.0, duration_s=30.0, seed=5))
    assert r.thrust_lag_s < 0.02
    np.testing.assert_allclose(r.M_eff, LIN_M, rtol=0.10)


# -- offline runs of the simulated vehicle -------------------------------------------------------

def _run(tmp_path_factory, name, scale=1.0, Mbar_scale=1.0, duration_s=30.0, frame="vectored_6dof"):
    from logrun import recorded_run, scenario_for
    from sim.vehicle import VehicleParams
    d = config_mod.Config().to_dict()
    d["vehicle"]["frame"] = frame
    d["controller"]["Mbar"] = [v * Mbar_scale for v in d["controller"]["Mbar"]]
    cfg = config_mod.from_dict(d)
    v = VehicleParams()
    vp = dataclasses.replace(v, m=v.m * scale, inertia=tuple(x * scale for x in v.inertia),
                             added_mass=tuple(x * scale for x in v.added_mass))
    sc = dataclasses.replace(scenario_for(cfg, duration_s, 1), vehicle=vp)
    path = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    log, _ = recorded_run(cfg, path, scenario=sc)
    assert log.diverged_s is None
    return path


@pytest.fixture(scope="module")
def nominal_log(tmp_path_factory):
    return _run(tmp_path_factory, "nominal")


def test_nominal_vehicle(nominal_log):
    r = identify(nominal_log)
    # the motion is the telemetry, the wrench the motor PWMs: the truth in the log is not used
    assert r.motion_source == "telemetry" and r.input_source == "motor_pwm"
    assert r.not_identified == ()
    np.testing.assert_allclose(r.M_eff, M_MODEL, rtol=0.25)
    assert abs(r.thrust_lag_s - 0.08) < 0.03


def test_chain_model_reproduces_tau_applied(nominal_log):
    """At the configured lag, the static wrench of the logged PWMs through the read model is
    the allocation's own prediction, tau_applied."""
    from relsvc.analysis import load
    d = load(nominal_log)
    alloc = _allocation(d.config, d.ticks)
    (seg, clock0), = _segments(d.ticks, 0.01, need_pwm=True)
    w = _Wrench(seg, 0.01, alloc, clock0)
    # (after the first second: the model starts the thrusters at the first engaged tick's setpoint)
    np.testing.assert_allclose(w.mean_per_tick(alloc.lag_s)[100:], w.logged[100:], atol=1e-3)
    assert np.abs(w.mean_per_tick(0.0)[100:] - w.logged[100:]).max() > 0.5     # the lag matters


@pytest.mark.parametrize("scale", [1 / 3, 3.0])
def test_scaled_authority(tmp_path_factory, scale):
    """Inertia x1/3 (authority x3) and x3 (authority x0.33), Mbar scaled alike to keep the loop
    flying: M_eff follows."""
    path = _run(tmp_path_factory, f"scaled{scale:.2f}", scale=scale, Mbar_scale=scale)
    r = identify(path)
    assert r.not_identified == ()
    np.testing.assert_allclose(r.M_eff, M_MODEL * scale, rtol=0.25)
    assert abs(r.thrust_lag_s - 0.08) < 0.03


def test_standard_frame_pitch_not_identified(tmp_path_factory):
    """The standard frame has no pitch thrusters: pitch is reported, not guessed, and the
    surge force (whose pitch moment is a fixed multiple of it) is still identified."""
    r = identify(_run(tmp_path_factory, "vectored", frame="vectored"))
    assert r.not_identified == ("M",) and "no thruster" in r.axes[4].reason
    assert r.Mbar[4] == config_mod.Config().controller.Mbar[4]
    keep = [0, 1, 2, 3, 5]
    np.testing.assert_allclose([r.M_eff[i] for i in keep], M_MODEL[keep], rtol=0.25)


# -- the command line ------------------------------------------------------------------------------

def _cli(*args):
    return subprocess.run([sys.executable, "-m", "relsvc.cli", "identify", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_cli_json_and_toml(tmp_path):
    log = _linear_log(tmp_path / "lin.mcap", duration_s=30.0)
    p = _cli(log, "--json")
    assert p.returncode == 0, p.stderr
    j = json.loads(p.stdout)
    for k in ("M_eff", "M_eff_rel_ci", "Mbar"):
        assert len(j[k]) == 6 and all(isinstance(v, float) for v in j[k])
    assert isinstance(j["thrust_lag_s"], float) and isinstance(j["theorem1_margin"], float)
    p = _cli(log)
    assert p.returncode == 0, p.stderr
    doc = tomllib.loads(p.stdout)           # the whole report is TOML: comments and the fragment
    cfg = config_mod.from_dict(doc)
    np.testing.assert_allclose(cfg.controller.Mbar, j["Mbar"], rtol=5e-3)
    assert cfg.vehicle.thrust_lag_s == pytest.approx(j["thrust_lag_s"], abs=1e-3)
    # relsvc config check reads the same Theorem 1 figure from the fragment's [model] M
    from relsvc.core.tdc import theorem1_margin
    assert theorem1_margin(np.diag(cfg.model.M), np.array(cfg.controller.Mbar)) == pytest.approx(0.5, abs=0.01)


def test_unexcited_axis_is_reported(tmp_path):
    """An axis the wrench never moves is said to be not identified, not guessed; its Mbar
    stays the configured one."""
    from relsvc.analysis import load
    d = load(_linear_log(tmp_path / "lin.mcap", duration_s=30.0))
    for r in d.ticks:
        r["tau_applied"][4] = 0.0
    res = identify(d)
    assert "M" in res.not_identified and res.M_eff[4] is None
    assert res.Mbar[4] == config_mod.Config().controller.Mbar[4]
    assert "not identified" in res.text()
    assert res.to_json()["M_eff"][4] is None


@pytest.mark.parametrize("kind", ["missing", "junk", "not_engaged", "short", "no_excitation"])
def test_cli_bad_logs(tmp_path, kind):
    path = tmp_path / f"{kind}.mcap"
    if kind == "junk":
        path.write_bytes(b"not an mcap file at all")
    elif kind == "not_engaged":
        _linear_log(path, duration_s=20.0, state="ready")
    elif kind == "short":
        _linear_log(path, duration_s=8.0)
    elif kind == "no_excitation":
        _linear_log(path, duration_s=25.0, excite=False)
    p = _cli(path)
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stdout == ""
    expect = {"missing": "cannot open", "junk": "not readable", "not_engaged": "no engaged tick",
              "short": "too little engaged data", "no_excitation": "no axis could be identified"}[kind]
    assert expect in lines[0]


def test_api_errors():
    with pytest.raises(IdentifyError, match="ratio"):
        identify([], ratio=2.5)
    with pytest.raises(IdentifyError, match="cannot identify from a int"):
        identify(3)
