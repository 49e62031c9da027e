"""Replay: the committed golden log (a real closed-loop run) bit for bit, tampered logs caught
at the right tick, torn logs replayed up to their last chunk, what-if with other gains, and
the tick record builder shared with the daemon."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from relsvc import analysis as A
from relsvc import replay as R
from relsvc.logs import TICK_SCHEMA, TICK_TOPIC, TRUTH_SCHEMA, TRUTH_TOPIC, Recorder

GOLDEN = Path(__file__).parents[1] / "data" / "golden.mcap"


def _make_golden():
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN.parent / "make_golden.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A log like the golden one, written by the code under test: the replay machinery is
    tested on it, so that an intended change of the controller's numerics fails only the
    golden test (which says how to regenerate)."""
    from relsvc.config import Config
    from tools.logrun import recorded_run
    g = _make_golden()
    p = tmp_path_factory.mktemp("fresh") / "fresh.mcap"
    recorded_run(Config(), p, duration_s=g.DURATION_S, engage_at_s=g.ENGAGE_AT_S,
                 reference_change=g.REFERENCE_CHANGE, chunk_size=1 << 15)
    return p


def rewrite(src, dst, edit_tick=None, drop_event=None, chunk_size=1 << 20):
    """Copy a log record by record through the Recorder (a real MCAP written and read back),
    optionally changing one tick or dropping events."""
    d = A.load(src)
    with Recorder(dst, topics={TICK_TOPIC: TICK_SCHEMA, TRUTH_TOPIC: TRUTH_SCHEMA}, config=d.config,
                  queue_size=1 << 20, chunk_size=chunk_size) as rec:
        for e in d.events:
            if drop_event is not None and drop_event(e):
                continue
            rec.event(e["kind"], e.get("message", ""), e.get("detail"), t_ns=e["t_ns"])
        for k, r in enumerate(d.ticks):
            if edit_tick is not None:
                r = edit_tick(k, r)
            rec.record(TICK_TOPIC, r, r["t_ns"])
        for r in d.truth:
            rec.record(TRUTH_TOPIC, r, r["t_ns"])
    return dst


def test_golden_log_is_small_and_covers_every_case():
    assert GOLDEN.stat().st_size < 300_000
    d = A.load(GOLDEN)
    assert d.complete is True
    states = [r["state"] for r in d.ticks]
    assert states.count("ready") > 10 and states.count("engaged") > 100
    assert all(r["reset"] for r in d.ticks if r["state"] == "ready")
    assert any(e["kind"] == "command" and e["detail"]["kind"] == "petal" for e in d.events)
    assert any(e["kind"] == "state" and e["detail"]["new"] == "engaged" for e in d.events)
    # the engage tick: state reset by the daemon's engage handler, its own reset flag false
    i = states.index("engaged")
    assert d.ticks[i]["reset"] is False and d.ticks[i]["inputs"]["t_ref"] == 0.0


def test_golden_log_replays_bit_for_bit(capsys):
    rc = R.main([str(GOLDEN), "--json"])
    res = json.loads(capsys.readouterr().out)
    assert res["ticks"] == len(A.load(GOLDEN).ticks) == 200
    assert rc == 0 and res["max_abs_diff"] == 0.0 and res["first_mismatch_tick"] is None, (
        f"the committed golden log no longer replays bit for bit ({res}): the controller's numerics "
        "(core/, params.py, estimator, allocation) changed. If that was intended, regenerate it with "
        "`.venv/bin/python tests/data/make_golden.py` and commit it; test_fresh_log_replays_bit_for_bit "
        "tells whether the replay itself still works")
    assert all(v == 0.0 for v in res["fields"].values())


def test_fresh_log_replays_bit_for_bit(fresh, capsys):
    rc = R.main([str(fresh), "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["ticks"] == 200
    assert res["max_abs_diff"] == 0.0 and res["first_mismatch_tick"] is None


def test_the_replay_notices_what_the_daemon_did(fresh, tmp_path):
    d = A.load(fresh)
    i_engage = [r["state"] for r in d.ticks].index("engaged")
    # a reset the daemon did not do (flag set on a later engaged tick): mismatch from there
    k_bad = i_engage + 50
    p = rewrite(fresh, tmp_path / "reset.mcap", edit_tick=lambda k, r: {**r, "reset": True} if k == k_bad else r)
    res = R.replay(p)
    assert res["first_mismatch_tick"] == k_bad and res["max_abs_diff"] > 0
    # the reference command lost: the reference differs from its time on
    p = rewrite(fresh, tmp_path / "noref.mcap", drop_event=lambda e: e["kind"] == "command")
    res = R.replay(p)
    t_cmd = next(e["t_ns"] for e in d.events if e["kind"] == "command")
    k_cmd = next(k for k, r in enumerate(d.ticks) if r["t_ns"] >= t_cmd)
    assert res["first_mismatch_tick"] == k_cmd and res["fields"]["reference"] > 0
    # one logged wrench component off by one ulp: exactly that tick
    def nudge(k, r):
        if k != i_engage + 10:
            return r
        tau = list(r["tau_req"])
        tau[2] = math.nextafter(tau[2], math.inf)
        return {**r, "tau_req": tau}
    res = R.replay(rewrite(fresh, tmp_path / "ulp.mcap", edit_tick=nudge))
    assert res["first_mismatch_tick"] == i_engage + 10
    assert 0 < res["max_abs_diff"] < 1e-12 and res["fields"]["commands"] == 0.0


def test_torn_log_replays_up_to_its_last_chunk(fresh, tmp_path, capsys):
    data = fresh.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rc = R.main([str(cut), "--json"])
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert rc == 0 and "partial read" in cap.err and "Traceback" not in cap.err
    assert 0 < res["ticks"] < 200 and res["max_abs_diff"] == 0.0 and res["complete"] is False


def test_unreadable_logs_are_refused_clearly(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100)
    for p in (junk, tmp_path / "missing.mcap"):
        rc = R.main([str(p)])
        err = capsys.readouterr().err
        assert rc == 2 and str(p) in err and "Traceback" not in err


def test_what_if_same_configuration_is_zero_and_other_gains_differ(fresh, tmp_path, capsys):
    d = A.load(fresh)
    kd = d.config["controller"]["KD"]
    rc = R.main([str(fresh), "--json", "--set", f"controller.KD={json.dumps(kd)}"])
    same = json.loads(capsys.readouterr().out)
    assert rc == 0 and same["open_loop"] and same["ticks"] == 140
    assert all(v["max"] == 0.0 for key in ("tau_req", "tau_applied", "manual", "motor_pwm")
               for v in same[key].values())
    rc = R.main([str(fresh), "--json", "--set", "controller.KD=[6,6,6,6,6,6]"])
    other = json.loads(capsys.readouterr().out)
    assert rc == 0 and other["tau_req"]["X"]["rms"] > 0.01 and other["manual"]["x"]["max"] > 0
    # a configuration file: the compared controller
    f = tmp_path / "c.toml"
    f.write_text('[controller]\nvariant = "compared"\n')
    rc = R.main([str(fresh), "--config", str(f)])
    out = capsys.readouterr().out
    assert rc == 0 and "open loop over 140 engaged ticks" in out
    # a bad key or value is named
    rc = R.main([str(fresh), "--set", "controller.KD=[1,2]"])
    assert rc == 2 and "controller.KD" in capsys.readouterr().err
    rc = R.main([str(fresh), "--set", "controller.nope=1"])
    assert rc == 2 and "controller.nope" in capsys.readouterr().err


def test_what_if_known_answer_for_the_proportional_gain(fresh, tmp_path):
    """On the tick right after the engage the TDE is unprimed (tau(t-L) = 0 after the reset) and
    the estimate is the logged one, so eq. (26) is linear in KP there: doubling KP changes the
    requested wrench by Mbar KP e_x exactly, which the replay must report."""
    from relsvc import config as config_mod
    from relsvc.logs.encode import decode_record as decode
    d = A.load(fresh)
    i = [r["state"] for r in d.ticks].index("engaged")
    r = d.ticks[i]
    cfg = config_mod.from_dict(d.config)
    kp = np.array(cfg.controller.KP)
    cfg2 = config_mod.from_dict(R.apply_sets(d.config, [f"controller.KP={json.dumps((2 * kp).tolist())}"]))
    got = {}

    def on_tick(k, rec, inputs, out):
        if k == i:
            got["tau"] = out.tau_req
            got["x_e"] = np.array(rec["error_C"]["Cx_e"])
    R.drive(d.ticks, d.events, cfg2, on_tick)
    assert decode(r["inputs"]).t_ref == 0.0
    # the wrench is J^T-mapped from C to B: compare through the logged relative attitude
    from relsvc.core.relative import J_of
    J = J_of(np.array(r["error_C"]["R_CB"]))
    Mbar = np.diag(cfg.controller.Mbar)
    expected = np.array(r["tau_req"]) + Mbar @ (J.T @ (kp * got["x_e"]))
    assert got["tau"] == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_record_builder_matches_the_daemons_record(fresh):
    """relsvc.logs.tickrecord builds the same record as Service._record (until the daemon calls it
    itself), on real step outputs."""
    from relsvc import config as config_mod
    from relsvc.core.step import initial_state, step
    from relsvc.logclock import LogClock
    from relsvc.params import step_params
    from relsvc.logs.encode import decode_record as decode
    from relsvc.logs import tick_record, timing_record
    service = pytest.importorskip("relsvc.service")

    class FakeRecorder:
        def __init__(self):
            self.records = []

        def record(self, topic, data, t_ns):
            self.records.append((topic, data, t_ns))

    class Att:
        t = 0.93

    class Link:
        attitude = Att()

    d = A.load(fresh)
    cfg = config_mod.from_dict(d.config)
    params = step_params(cfg)
    state = initial_state(params)
    svc = object.__new__(service.Service)
    for k, r in enumerate(d.ticks[:100]):
        inputs = decode(r["inputs"])
        state, out = step(params, state, inputs)
        if k not in (5, 99):
            continue
        svc.mode, svc.reason, svc.seq, svc.link, svc.recorder = "engaged", "x", k, Link(), FakeRecorder()
        svc.live, svc.log_clock = None, LogClock(offset_ns=7)
        svc._tick_cpu_s, svc._tick_sched = 4.2e-4, (1e-5, 2)
        now, deadline, t_comp, sent_at = 1.0, 0.9995, 1.0002, 1.0003
        svc._record(now, deadline, False, inputs, out, (1, 2), sent_at, t_comp, Att())
        mine = tick_record(seq=k, t_ns=int(now * 1e9), deadline_ns=int(deadline * 1e9), state="engaged",
                           reason="x", reset=False, inputs=inputs, out=out, sent=(1, 2), sent_ok=True,
                           timing=timing_record(now, deadline, t_comp, sent_at, Att.t, 4.2e-4, (1e-5, 2)))
        (topic, theirs, log_time), = svc.recorder.records
        assert topic == TICK_TOPIC and log_time == int(now * 1e9) + 7    # the log clock's mapping
        assert json.dumps(R.plain(theirs), default=str) == json.dumps(R.plain(mine), default=str)
