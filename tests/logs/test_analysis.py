"""Log analysis: metrics on synthetic logs with known answers (real MCAP files written with
the Recorder and read back), the vectorised code against a per-tick reference, the command
line on good, truncated and damaged logs, and the plots."""
import json
import math
import os

import numpy as np
import pytest

from relsvc import analysis as A
from relsvc.core.so3 import R_to_quat, euler_to_R
from relsvc.analyze_cli import main as analyze_main
from relsvc.logs import TICK_SCHEMA, TICK_TOPIC, TOPIC_EVENT, TRUTH_SCHEMA, TRUTH_TOPIC, LogReader, Recorder

DT_NS = 10_000_000
I3 = np.eye(3).tolist()


def tick(k, *, state="engaged", P=(0.0, -5.0, -1.0), P_d=(0.0, -5.0, -1.0), R_CB=I3, R_d=I3,
         tau=(0.0,) * 6, sat=(False,) * 6, reason="", lateness_us=0.0, compute_us=100.0, t_ns=None,
         deadline_ns=None, estimate=None, inputs=None, with_error=True, sent=True):
    t_ns = k * DT_NS if t_ns is None else t_ns
    r = {"seq": k, "t_ns": t_ns, "deadline_ns": t_ns if deadline_ns is None else deadline_ns,
         "state": state, "reason": reason, "reset": state != "engaged",
         "inputs": inputs or {"_type": "StepInputs", "t_ref": k * 0.01, "attitude": [], "position": [], "poses": []},
         "reference": {"t_ref": k * 0.01, "P_d": list(P_d), "R_d": R_d, "v_d": [0.0, 0.0, 0.0]},
         "tau_req": list(tau), "tau_applied": list(tau),
         "timing": {"lateness_us": lateness_us, "compute_us": compute_us, "to_send_us": 200.0,
                    "sample_age_us": 5000.0},
         "commands": {"manual": [0, 0, 500, 0, 0, 0], "rc_pwm": [1500] * 6 + [65535] * 2,
                      "motor_pwm": [1500] * 6, "saturated": list(sat),
                      "sent": [0, 0, 500, 0, 0, 0] if sent else None, "sent_ok": sent}}
    if with_error:
        r["error_C"] = {"Cx_e": [0.0] * 6, "Cxdot_e": [0.0] * 6, "P": list(P), "R_CB": R_CB}
    if estimate is not None:
        r["estimate"] = estimate
    return r


def write_log(path, ticks, truth=(), events=(), config=None, chunk_size=1 << 20):
    with Recorder(path, topics={TICK_TOPIC: TICK_SCHEMA, TRUTH_TOPIC: TRUTH_SCHEMA},
                  config=config or {}, chunk_size=chunk_size, queue_size=1 << 20) as rec:
        for e in events:
            rec.event(e["kind"], e.get("message", ""), e.get("detail"), t_ns=e["t_ns"])
        for r in ticks:
            rec.record(TICK_TOPIC, r, r["t_ns"])
        for r in truth:
            rec.record(TRUTH_TOPIC, r, r["t_ns"])
    return path


def test_known_answers_against_the_estimate(tmp_path):
    # constant error (3, -4, 0) mm and 2 deg of yaw; X force ramping at 3 N/s, Y constant 4 N
    n = 500
    R = euler_to_R(0.0, 0.0, math.radians(2.0)).tolist()
    ticks = [tick(k, P=(0.003, -5.004, -1.0), R_CB=R, tau=(3.0 * k * 0.01, 4.0, 0, 0, 0, 0.5 * k * 0.01))
             for k in range(n)]
    m = A.analyze(write_log(tmp_path / "a.mcap", ticks))
    assert m["error_source"] == "estimate" and m["complete"] is True
    assert m["rmse"]["x_mm"] == pytest.approx(3.0, rel=1e-9)
    assert m["rmse"]["y_mm"] == pytest.approx(4.0, rel=1e-6)
    assert m["rmse"]["z_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["rmse"]["yaw_deg"] == pytest.approx(2.0, rel=1e-9)
    assert m["rmse"]["roll_deg"] == pytest.approx(0.0, abs=1e-12)
    assert m["mae_pos_m"] == pytest.approx(0.005, rel=1e-6)
    assert m["mae_ori_deg"] == pytest.approx(2.0, rel=1e-6)
    assert m["mti_pos_N_per_s"] == pytest.approx(3.0, rel=1e-9)
    assert m["mti_ori_Nm_per_s"] == pytest.approx(0.5, rel=1e-9)
    t = np.arange(n) * 0.01
    assert m["mai_pos_N"] == pytest.approx(np.mean(np.hypot(3.0 * t, 4.0)), rel=1e-12)
    assert m["engaged_s"] == pytest.approx(5.0)


def test_truth_is_used_when_present(tmp_path):
    # the controller believes it is on the reference; the truth says 10 mm off in x_C and 1 deg
    # of roll. The object translates (linear: interpolation exact) and is turned 30 deg, and
    # the truth is sampled 3 ms off the ticks.
    n = 300
    P_d = np.array([1.0, -2.0, -1.0])
    e = np.array([0.010, 0.0, 0.0])
    R_WC = euler_to_R(0.1, -0.2, math.radians(30))
    R_CB = euler_to_R(math.radians(1.0), 0.0, 0.0)
    ticks = [tick(k, P=P_d, P_d=P_d, t_ns=(k + 1) * DT_NS) for k in range(n)]
    truth = []
    for k in range(0, n + 2):
        t = k * 0.01 + 0.003
        p_WC = np.array([0.2 * t, 0.1 * t, 2.0 + 0.05 * t])
        p_WB = p_WC + R_WC @ (P_d + e)
        truth.append({"t_ns": int(round(t * 1e9)), "p_WB": p_WB.tolist(), "q_WB": R_to_quat(R_WC @ R_CB).tolist(),
                      "p_WC": p_WC.tolist(), "q_WC": R_to_quat(R_WC).tolist()})
    for k, r in enumerate(truth):       # the simulator's step lag: 0..99 us, 50 ms once
        r["lag_us"] = 50000.0 if k == 150 else float(k % 100)
    m = A.analyze(write_log(tmp_path / "t.mcap", ticks, truth))
    assert m["error_source"] == "truth"
    lag = [r["lag_us"] for r in truth if ticks[0]["t_ns"] <= r["t_ns"] <= ticks[-1]["t_ns"]]
    assert m["sim_lag_ms"] == pytest.approx({"p50": np.percentile(lag, 50) / 1e3,
                                             "p99": np.percentile(lag, 99) / 1e3, "max": 50.0})
    assert "steps ran late by" in A.format_report(m)
    assert m["rmse"]["x_mm"] == pytest.approx(10.0, rel=1e-6)
    assert m["rmse"]["y_mm"] == pytest.approx(0.0, abs=1e-6)
    assert m["rmse"]["roll_deg"] == pytest.approx(1.0, rel=1e-6)
    assert m["rmse"]["yaw_deg"] == pytest.approx(0.0, abs=1e-9)


def test_failsafe_episodes_saturation_and_loop_figures(tmp_path):
    ticks = []
    k = 0
    for _ in range(100):                         # engaged, X saturated on every 4th tick
        ticks.append(tick(k, sat=(k % 4 == 0, False, k % 2 == 0, False, False, False), lateness_us=50.0 * (k % 2),
                          sent=k != 40))         # one tick held (sent nothing)
        k += 1
    for _ in range(30):                          # 0.3 s of failsafe
        ticks.append(tick(k, state="failsafe", reason="telemetry 0.250 s old (timeout 0.2 s)", with_error=False))
        k += 1
    k += 3                                       # three missed deadlines (and three missing seqs)
    for _ in range(20):
        ticks.append(tick(k, state="ready", reason="disengage command #3", with_error=False,
                          compute_us=12000.0))    # overruns: compute longer than the period
        k += 1
    m = A.analyze(write_log(tmp_path / "f.mcap", ticks))
    ep = m["failsafe_episodes"]
    assert len(ep) == 1
    assert ep[0]["cause"] == "telemetry 0.250 s old (timeout 0.2 s)"
    assert ep[0]["ticks"] == 30 and ep[0]["duration_s"] == pytest.approx(0.3)
    assert ep[0]["since_start_s"] == pytest.approx(1.0)
    assert ep[0]["ended_by"] == "ready: disengage command #3"
    assert m["saturated_by_axis"]["X"] == pytest.approx(0.25)
    assert m["saturated_by_axis"]["Z"] == pytest.approx(0.5)
    assert m["saturated_by_axis"]["Y"] == 0.0
    assert m["saturated_fraction"] == pytest.approx(0.5)
    # over 20 % of the engaged ticks on an axis: flagged (Z 50 %; X 25 % too)
    assert m["saturation_warning"] == ["X", "Z"]
    assert "WARNING: axis Z saturated in 50.0 % of the engaged ticks" in A.format_report(m)
    assert m["guard"] == {"actions": 0, "axes": [], "events": []}
    lp = m["loop"]
    assert lp["deadline_misses"] == 3 and lp["seq_gaps"] == 3
    assert lp["overruns"] == 20
    assert lp["period_jitter_max_ms"] == pytest.approx(0.05)
    assert lp["period_jitter_p50_ms"] == pytest.approx(0.0)
    assert m["states_s"] == pytest.approx({"engaged": 1.0, "failsafe": 0.3, "ready": 0.2})
    assert m["held_ticks"] == 1
    assert "1 engaged ticks held after a stall of the daemon" in A.format_report(m)
    # the dry run's text says when, from the log's start (not the monotonic clock's)
    from relsvc.cli import format_metrics
    text = format_metrics(m)
    assert "failsafe at +1.00 s (from the log's start) for 0.30 s: telemetry 0.250 s old" in text, text


def test_guard_actions_are_reported(tmp_path):
    ticks = [tick(k) for k in range(50)]
    for k, ax, action in ((10, 3, "scale"), (30, 3, "neutral")):
        ticks[k]["guard"] = {"score": [0.0] * 6, "scale": [1.0] * 6, "neutral": action == "neutral",
                             "action": action, "axis": ax, "message": f"oscillation on roll (K): {action}"}
    m = A.analyze(write_log(tmp_path / "g.mcap", ticks))
    g = m["guard"]
    assert g["actions"] == 2 and g["axes"] == ["K"]
    assert [e["since_start_s"] for e in g["events"]] == pytest.approx([0.1, 0.3])
    assert g["events"][1]["action"] == "neutral" and m["saturation_warning"] == []
    assert "stability guard: 2 actions on K" in A.format_report(m)


def _est(p_WB, R_WB, p_WC, v_WC=(0.0, 0.0, 0.0)):
    return {"ready": True, "pose_age_s": 0.05, "pose_stale": False, "sigma_p_m": 0.01,
            "p_WB": list(p_WB), "q_WB": R_to_quat(R_WB).tolist(), "nu": [0.0] * 6, "p_WC": list(p_WC),
            "q_WC": [1.0, 0.0, 0.0, 0.0], "v_WC": list(v_WC), "w_WC": [0.0] * 3}


def test_estimator_innovation_known_answer(tmp_path):
    # object estimated at rest at (1, 2, 3) moving at 0.1 m/s along x; every 5th tick a pose
    # arrives that says 10 mm further in +y: in W on even arrivals, in B (the vehicle turned
    # 90 deg in yaw) on odd ones. Measured 20 ms before its tick: the prediction must use v.
    R_WB = euler_to_R(0.0, 0.0, math.pi / 2)
    p_WB = np.array([5.0, 0.0, 1.0])
    ticks = []
    for k in range(200):
        t = k * 0.01
        p_WC = np.array([1.0 + 0.1 * t, 2.0, 3.0])
        poses = []
        if k % 5 == 0 and k > 0:
            tm = t - 0.02
            true_meas = np.array([1.0 + 0.1 * tm, 2.01, 3.0])
            if (k // 5) % 2 == 0:
                poses = [{"_type": "PoseSample", "t": tm, "t_rx": t, "frame": "world", "p": true_meas.tolist(),
                          "q": [1.0, 0.0, 0.0, 0.0]}]
            else:
                poses = [{"_type": "PoseSample", "t": tm, "t_rx": t, "frame": "body",
                          "p": (R_WB.T @ (true_meas - p_WB)).tolist(), "q": [1.0, 0.0, 0.0, 0.0]}]
        inputs = {"_type": "StepInputs", "t_ref": t, "attitude": [], "position": [], "poses": poses}
        ticks.append(tick(k, inputs=inputs, estimate=_est(p_WB, R_WB, p_WC, (0.1, 0.0, 0.0))))
    m = A.analyze(write_log(tmp_path / "e.mcap", ticks))
    inn = m["estimator"]["object_innovation_mm"]
    assert inn["samples"] == 39
    assert inn["rms_y"] == pytest.approx(10.0, rel=1e-6)
    assert inn["rms_x"] == pytest.approx(0.0, abs=1e-6)
    assert inn["norm_p99"] == pytest.approx(10.0, rel=1e-6)
    assert m["estimator"]["not_ready_ticks"] == 0


def _per_tick_reference(ticks, truth):
    """The original per-tick computation (quat_to_R, R_to_euler one matrix at a time)."""
    from relsvc.core.metrics import orientation_errors, table1_metrics
    from relsvc.core.so3 import quat_to_R
    tr = sorted(truth, key=lambda r: r["t_ns"])
    ts = np.array([r["t_ns"] for r in tr], float) * 1e-9
    eng = [r for r in ticks if r["state"] == "engaged" and "error_C" in r]
    pe, Rs, Rd, tau = [], [], [], []
    for r in eng:
        t = r["t_ns"] * 1e-9
        i = int(np.clip(np.searchsorted(ts, t), 1, len(ts) - 1))
        a = float(np.clip((t - ts[i - 1]) / (ts[i] - ts[i - 1]), 0.0, 1.0))
        j = i if a >= 0.5 else i - 1
        p_WB = np.array(tr[i - 1]["p_WB"]) + a * (np.array(tr[i]["p_WB"]) - np.array(tr[i - 1]["p_WB"]))
        p_WC = np.array(tr[i - 1]["p_WC"]) + a * (np.array(tr[i]["p_WC"]) - np.array(tr[i - 1]["p_WC"]))
        R_WB, R_WC = quat_to_R(tr[j]["q_WB"]), quat_to_R(tr[j]["q_WC"])
        pe.append(R_WC.T @ (p_WB - p_WC) - np.array(r["reference"]["P_d"]))
        Rs.append(R_WC.T @ R_WB)
        Rd.append(np.array(r["reference"]["R_d"]))
        tau.append(r["tau_req"])
    eul, ang = orientation_errors(np.array(Rs), np.array(Rd))
    return table1_metrics(np.array(pe), eul, ang, np.array(tau), 0.01)


@pytest.fixture(scope="module")
def offline_log(tmp_path_factory):
    """A real closed-loop log: the offline runner through the full chain, written by
    tools/logrun.py with the daemon's record builder (2 s, engage at 0.5 s)."""
    from relsvc.config import Config
    from tools.logrun import recorded_run
    p = tmp_path_factory.mktemp("off") / "run.mcap"
    log, _ = recorded_run(Config(), p, duration_s=2.0, engage_at_s=0.5, chunk_size=1 << 15)
    return p, log


def test_vectorised_metrics_equal_the_per_tick_reference_and_the_runner(offline_log):
    path, runlog = offline_log
    d = A.load(path)
    m = A.mission_metrics(d.ticks, d.truth, d.events)
    ref = _per_tick_reference(d.ticks, d.truth)
    for k in ("mae_pos_m", "mae_ori_deg", "mai_pos_N", "mai_ori_Nm", "mti_pos_N_per_s", "mti_ori_Nm_per_s"):
        assert m[k] == pytest.approx(ref[k], rel=1e-12)
    for k, v in ref["rmse"].items():
        assert m["rmse"][k] == pytest.approx(v, rel=1e-12)
    # and the runner's own position error (computed in the loop from the plant's true state)
    eng = np.array([r["state"] == "engaged" and "error_C" in r for r in d.ticks])
    e = runlog.pos_err_m[eng]
    assert m["rmse"]["x_mm"] == pytest.approx(np.sqrt(np.mean(e[:, 0] ** 2)) * 1e3, rel=1e-9)
    assert m["mae_pos_m"] == pytest.approx(np.mean(np.linalg.norm(e, axis=1)), rel=1e-9)
    assert m["states_s"]["ready"] == pytest.approx(0.5)
    assert m["estimator"]["object_innovation_mm"]["samples"] > 10
    assert m["estimator"]["error_vs_truth"]["relative_pos_rms_mm"] > 0


def test_cli_json_equals_mission_metrics(offline_log, capsys):
    path, _ = offline_log
    assert analyze_main([str(path), "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip())
    d = A.load(path)
    want = json.loads(json.dumps(A.mission_metrics(d.ticks, d.truth, d.events, d.recorder)))
    for k, v in want.items():
        assert got[k] == v
    assert got["controller"] == "proposed" and got["complete"] is True


def _run_cli(args, capsys):
    rc = analyze_main([str(a) for a in args])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err + cap.out
    return rc, cap.out, cap.err


def test_truncated_logs_read_up_to_the_last_chunk(offline_log, tmp_path, capsys):
    path, _ = offline_log
    data = path.read_bytes()
    full = A.load(path)
    seen_partial = False
    for frac in (0.05, 0.3, 0.55, 0.8, 0.9):       # 0.9: the summary holds the schemas again
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        rc, out, err = _run_cli([cut], capsys)
        d = A.load(cut)
        assert d.complete is False and len(d.ticks) < len(full.ticks)
        assert [r["seq"] for r in d.ticks] == [r["seq"] for r in full.ticks[: len(d.ticks)]]
        if rc == 0:
            seen_partial = True
            assert "partial read" in err and "PARTIAL READ" in out
        else:
            assert rc == 2 and ("no engaged tick" in err or "not" in err)
    assert seen_partial


def test_damaged_and_foreign_files_give_clear_errors(offline_log, tmp_path, capsys):
    path, _ = offline_log
    data = bytearray(path.read_bytes())
    # a flipped byte in the middle: the chunk's CRC stops the read there
    bad = tmp_path / "flip.mcap"
    mid = len(data) // 2
    data2 = bytearray(data)
    data2[mid] ^= 0xFF
    bad.write_bytes(bytes(data2))
    rc, out, err = _run_cli([bad], capsys)
    d = A.load(bad)
    assert d.complete is False and 0 < len(d.ticks) < len(A.load(path).ticks)
    # not an MCAP at all
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(5000))
    rc, out, err = _run_cli([junk], capsys)
    assert rc == 2 and "not readable as an MCAP" in err
    # an empty file, a missing file, a directory
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for p in (empty, tmp_path / "missing.mcap", tmp_path):
        rc, out, err = _run_cli([p], capsys)
        assert rc == 2 and str(p) in err
    # an MCAP that is not a relsvc log
    from mcap.writer import Writer
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    rc, out, err = _run_cli([other], capsys)
    assert rc == 2 and "not a relsvc log" in err
    # a log from a newer relsvc
    from relsvc.logs import writer as rmod      # the version the writer writes
    newer = tmp_path / "newer.mcap"
    old = rmod.SCHEMA_VERSION
    rmod.SCHEMA_VERSION = old + 1
    try:
        write_log(newer, [tick(0)])
    finally:
        rmod.SCHEMA_VERSION = old
    rc, out, err = _run_cli([newer], capsys)
    assert rc == 2 and "schema version" in err and "newer relsvc" in err
    # one bad log among good ones: the good one is still reported
    rc, out, err = _run_cli([junk, path], capsys)
    assert rc == 2 and "RMSE in {C}" in out


def test_a_log_without_engaged_ticks_is_refused_clearly(tmp_path, capsys):
    p = write_log(tmp_path / "r.mcap", [tick(k, state="ready", with_error=False) for k in range(10)])
    rc, out, err = _run_cli([p], capsys)
    assert rc == 2 and "no engaged tick" in err


def test_plots_are_written(offline_log, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    path, _ = offline_log
    out = tmp_path / "plots"
    rc, _, err = _run_cli([path, path, "--plots", out], capsys)
    assert rc == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["fig4_paths_W.png", "fig5_paths_C.png", "fig6_time_W.png", "fig7_time_C.png",
                     "fig8_wrench.png", "fig9_radar.png", "table1.png"]
    for p in out.iterdir():
        b = p.read_bytes()
        assert b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) > 10_000


def test_plots_without_truth_use_the_estimate(offline_log, tmp_path, capsys):
    """A daemon's log on a real vehicle has no /sim/truth: errors and paths from the estimate."""
    pytest.importorskip("matplotlib")
    path, _ = offline_log
    d = A.load(path)
    bare = write_log(tmp_path / "bare.mcap", d.ticks, events=d.events, config=d.config)
    m = A.analyze(bare)
    assert m["error_source"] == "estimate" and "error_vs_truth" not in m["estimator"]
    from relsvc.plots import plot_logs, series
    s = series(A.load(bare))
    assert s["source"] == "estimate" and np.isfinite(s["p_WB"]).all() and np.isfinite(s["ref_W"]).all()
    files = plot_logs([A.load(bare)], [m], tmp_path / "p")
    assert [f.name for f in files] == ["fig4_paths_W.png", "fig5_paths_C.png", "fig6_time_W.png",
                                       "fig7_time_C.png", "fig8_wrench.png"]


def test_missing_matplotlib_is_said_clearly(offline_log, tmp_path, capsys, monkeypatch):
    import sys
    path, _ = offline_log
    monkeypatch.setitem(sys.modules, "matplotlib", None)     # import matplotlib -> ImportError
    rc, out, err = _run_cli([path, "--plots", tmp_path / "p"], capsys)
    assert rc == 2 and "matplotlib" in err and "relsvc[plots]" in err


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_fast_reader_reads_what_the_log_reader_reads(tmp_path, compression):
    """analysis.load walks chunks itself (speed); it must yield exactly LogReader's records,
    for every compression the configuration allows, whole and torn."""
    p = tmp_path / f"{compression}.mcap"
    with Recorder(p, topics={TICK_TOPIC: TICK_SCHEMA}, compression=compression, chunk_size=8192) as rec:
        for k in range(300):
            rec.record(TICK_TOPIC, tick(k, tau=(k * 0.1, 1e-300, -0.0, math.pi, 1 / 3, 2.0 ** 60)), k * DT_NS)
            rec.event("note", f"tick {k}", {"k": k}, t_ns=k * DT_NS)
    d = A.load(p)
    r = LogReader(p)
    assert d.ticks == r.read(TICK_TOPIC) and len(d.ticks) == 300
    assert d.events == r.read(TOPIC_EVENT) and d.complete is True
    cut = tmp_path / f"{compression}-cut.mcap"
    cut.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    d, r = A.load(cut), LogReader(cut)
    assert d.ticks == r.read(TICK_TOPIC) and 0 < len(d.ticks) < 300
    assert d.complete is False and r.complete is False


def _ticks_with_a_miss(late_ms: float, compute_ms: float, cpu_us_at_miss: float = 1000.0,
                       wakeups_at_miss: int = 1, waited_ms_at_miss: float = 0.0, wakeups_after: int = 1):
    """100 Hz ticks from t = 1 s, each costing 1 ms of CPU and one wake-up of the loop's
    thread, with one tick (due at 1.5 s) starting late_ms late and computing compute_ms: the
    deadlines it ran past are skipped. The late tick's record (since the tick before it
    started) holds wakeups_at_miss wake-ups, the next one's (over the late tick's compute)
    wakeups_after."""
    ticks, k, seq = [], 0, 0
    while k < 100:
        d = 1.0 + 0.01 * k
        late, comp, cpu, wake, waited = 1e-5, 3e-4, 1000.0, 1, 0.0
        if k == 50:
            late, comp, cpu, wake, waited = (late_ms * 1e-3, compute_ms * 1e-3, cpu_us_at_miss, wakeups_at_miss,
                                             waited_ms_at_miss)
        elif k > 50 and ticks[-1]["deadline_ns"] == int(1.5 * 1e9):
            wake = wakeups_after
        ticks.append({"seq": seq, "t_ns": int((d + late) * 1e9), "deadline_ns": int(d * 1e9), "state": "ready",
                      "timing": {"lateness_us": late * 1e6, "compute_us": comp * 1e6, "cpu_us": cpu,
                                 "loop_wakeups": wake, "loop_waited_us": waited * 1e3}})
        seq += 1
        k += 1 if k != 50 else int((late + comp) / 0.01) + 1
    return ticks


def _stall(t_s: float, late_ms: float, waited_ms: float = 0.0) -> dict:
    return {"t_ns": int(t_s * 1e9), "late_us": late_ms * 1e3, "ran_us": 0.0, "waited_us": waited_ms * 1e3}


def test_missed_deadlines_in_a_pause_of_the_whole_machine_are_counted_apart():
    # the loop woke 42 ms late: 4 deadlines skipped; the simulator stopped over the same time
    ticks = _ticks_with_a_miss(42.0, 0.3)
    lp = A.loop_figures(ticks, 0.01, [_stall(1.5011, 40.9)])
    assert lp["deadline_misses"] == 4 and lp["deadline_misses_paused"] == 4
    # ... even with the pause charged as CPU time to the daemon, or as waiting to the
    # simulator (queued behind one of our threads when it began): no steal time is counted
    charged = _ticks_with_a_miss(42.0, 0.3, cpu_us_at_miss=40e3)
    assert A.loop_figures(charged, 0.01, [_stall(1.5011, 40.9, 38.0)])["deadline_misses_paused"] == 4
    # ... and with the late tick's compute after the pause slow (the telemetry's backlog)
    backlog = _ticks_with_a_miss(42.0, 5.0)
    assert A.loop_figures(backlog, 0.01, [_stall(1.5011, 40.9)])["deadline_misses_paused"] == 4
    # no simulator's report, or one of another time: the daemon's own
    assert A.loop_figures(ticks, 0.01, [])["deadline_misses_paused"] == 0
    assert A.loop_figures(ticks, 0.01, [_stall(1.3, 40.0)])["deadline_misses_paused"] == 0
    # a stall of the first 20 ms explains the deadlines in it (1.51, 1.52 s), not the later two
    assert A.loop_figures(ticks, 0.01, [_stall(1.5011, 20.0)])["deadline_misses_paused"] == 2
    # the loop's thread was woken over and over (blocked on the GIL a helper held: every
    # 0.5 ms): this machine's own doing
    gil = _ticks_with_a_miss(42.0, 0.3, wakeups_at_miss=80)
    assert A.loop_figures(gil, 0.01, [_stall(1.5011, 40.9)])["deadline_misses_paused"] == 0
    # ... while time runnable is charged to it by the pause itself
    queued = _ticks_with_a_miss(42.0, 0.3, waited_ms_at_miss=25.0)
    assert A.loop_figures(queued, 0.01, [_stall(1.5011, 40.9)])["deadline_misses_paused"] == 4
    # two reports that together cover the time count as one stall
    assert A.loop_figures(ticks, 0.01, [_stall(1.5011, 20.0), _stall(1.5211, 20.9)])["deadline_misses_paused"] == 4
    # a simulator that never reported stalls (old truth log, a real vehicle): not known
    assert A.loop_figures(ticks, 0.01, None)["deadline_misses_paused"] is None
    # a log without the loop's scheduling figures cannot tell
    for r in ticks:
        del r["timing"]["loop_wakeups"]
    assert A.loop_figures(ticks, 0.01, [_stall(1.5011, 40.9)])["deadline_misses_paused"] == 0
    # on time, then 42 ms of compute: the stall of the simulator explains the deadlines it
    # covers; a hold of the GIL over that compute (the next record's wake-ups) none of them
    slow = _ticks_with_a_miss(0.01, 42.0)
    lp = A.loop_figures(slow, 0.01, [_stall(1.5011, 20.0)])
    assert lp["deadline_misses"] == 4 and lp["deadline_misses_paused"] == 2
    held = _ticks_with_a_miss(0.01, 42.0, wakeups_after=80)
    assert A.loop_figures(held, 0.01, [_stall(1.5011, 40.9)])["deadline_misses_paused"] == 0
    assert A.loop_figures(slow, 0.01, [_stall(1.5011, 40.9)])["deadline_misses_paused"] == 4


def test_daemon_cpu_from_the_per_tick_figure():
    ticks = _ticks_with_a_miss(42.0, 0.3)
    # 1 ms of CPU per 10 ms, and 1 ms over the 50 ms of the late tick's interval
    span = (ticks[-1]["t_ns"] - ticks[0]["t_ns"]) * 1e-9
    want = 100 * 1e-3 * (len(ticks) - 1) / span
    assert A.loop_figures(ticks, 0.01)["cpu_percent"] == pytest.approx(want, rel=1e-9)
    # a record the recorder dropped takes its interval with it, not the others'
    holed = ticks[:30] + ticks[31:]
    assert A.loop_figures(holed, 0.01)["cpu_percent"] == pytest.approx(want, rel=1e-2)
    for r in ticks:
        del r["timing"]["cpu_us"]          # the offline runner measures none
    assert A.loop_figures(ticks, 0.01)["cpu_percent"] is None
