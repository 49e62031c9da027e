"""The stability guard in the daemon: against the simulated ArduSub on loopback with an Mbar
far beyond Theorem 1's bound for its vehicle, the guard's neutral is a failsafe whose reason
names the axis and the oscillation, and every action is an event in the status and the log."""
import time
from dataclasses import replace

from relsvc.logs import LogReader
from relsvc.service import NEUTRAL_MANUAL
from tests.rig import Rig, wait_for

# ten times the paper's rotational Mbar: Mbar / M_eff ~ 10 on roll, pitch and yaw
UNSTABLE = (10.0, 10.0, 10.0, 3.0, 3.0, 3.0)


def _rig(tmp_path, mode):
    return Rig(tmp_path, cfg_changes=lambda c: replace(c, controller=replace(c.controller, Mbar=UNSTABLE,
                                                                             guard=mode)))


def test_guard_neutral_is_a_failsafe_naming_the_oscillation(tmp_path):
    r = _rig(tmp_path, "neutral")
    try:
        r.arm_and_engage()
        t_engaged = time.monotonic()
        wait_for(lambda: r.svc.mode == "failsafe", 10.0, "the guard's failsafe")
        assert r.svc.reason.startswith("oscillation on ") and "guard neutral" in r.svc.reason, r.svc.reason
        time.sleep(0.2)
        assert r.link.last_command.values == NEUTRAL_MANUAL
        st = r.svc.status(time.monotonic())
        assert st["state"] == "failsafe" and st["guard"]["actions"] == 1 and st["guard"]["mode"] == "neutral"
        assert any(e.startswith("guard: oscillation on ") for e in st["events"]), st["events"]
        assert time.monotonic() - t_engaged < 10.0
    finally:
        r.close()
    ticks = LogReader(r.log_path).read("/relsvc/tick")
    eng = [t for t in ticks if t["state"] == "engaged"]
    first_fs = next(t for t in ticks if t["state"] == "failsafe")
    assert first_fs["guard"]["action"] == "neutral" and first_fs["reason"] == first_fs["guard"]["message"]
    # within 2 s of the engage (the daemon's own clock)
    assert (first_fs["t_ns"] - eng[0]["t_ns"]) * 1e-9 < 2.0
    events = LogReader(r.log_path).read("/relsvc/event")
    assert [e["kind"] for e in events if e["kind"] == "guard"] == ["guard"]


def test_guard_scale_events_lower_Mbar_in_the_status_and_the_log(tmp_path):
    r = _rig(tmp_path, "scale")
    try:
        r.arm_and_engage()
        wait_for(lambda: r.svc.status(time.monotonic())["guard"]["actions"] >= 2, 10.0, "two guard actions")
        st = r.svc.status(time.monotonic())
        assert min(st["guard"]["Mbar"][3:]) < 3.0
        assert any(e.startswith("guard: oscillation on ") and "->" in e for e in st["events"]), st["events"]
    finally:
        r.close()
    events = [e for e in LogReader(r.log_path).read("/relsvc/event") if e["kind"] == "guard"]
    assert len(events) >= 2 and all("Mbar" in e["message"] for e in events)
    assert events[0]["detail"]["action"] in ("scale", "neutral")
