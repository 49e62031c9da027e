"""`relsvc run` as a process: SIGTERM sends neutral and closes the log; SIGKILL leaves a log
readable up to its last second; a bad configuration names the bad key."""
import json
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from relsvc.logs import LogError, LogReader, truth_log_path
from relsvc.io.zenoh import open_session
from tests.rig import SimSide, rig_config, send_command, wait_for


def write_config(path, cfg, log_dir, controller: str = "") -> None:
    z = cfg.zenoh
    path.write_text(f"""
[mavlink]
connection = "{cfg.mavlink.connection}"
[zenoh]
listen = {json.dumps(list(z.listen))}
connect = {json.dumps(list(z.connect))}
[vehicle]
frame = "{cfg.vehicle.frame}"
[log]
directory = "{log_dir}"
flush_interval_s = 0.5
[controller]
{controller}
""")


class Daemon:
    def __init__(self, tmp_path, controller: str = ""):
        self.cfg, (mav, simz, self.dz) = rig_config()
        self.side = SimSide(self.cfg, mav, simz)
        self.log_dir = tmp_path / "logs"
        cfg_path = tmp_path / "relsvc.toml"
        write_config(cfg_path, self.cfg, self.log_dir, controller)
        self.proc = subprocess.Popen([sys.executable, "-m", "relsvc.cli", "run", "--config", str(cfg_path)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.status = {}
        self.session = open_session(replace(self.cfg.zenoh, listen=(), connect=(f"tcp/127.0.0.1:{self.dz}",)))
        self.sub = self.session.declare_subscriber(self.cfg.zenoh.status_key, self._on_status)

    def _on_status(self, sample):
        self.status = json.loads(sample.payload.to_bytes())

    def engage(self):
        wait_for(lambda: self.status.get("state") == "ready" and self.status["ages_s"]["object"] is not None,
                 15.0, "the daemon ready with an object estimate")
        self.side.sim.pilot.arm(time.monotonic() - self.side.sim.t_boot)   # the pilot arms
        # the daemon learns it from the next HEARTBEAT (1 Hz)
        wait_for(lambda: self.status["mavlink"]["armed"], 30.0, "the daemon to see the vehicle armed")
        reply = send_command(self.cfg, self.dz, {"cmd": "engage"})
        assert reply["accepted"], reply
        wait_for(lambda: self.status.get("state") == "engaged", 30.0, f"engaged ({self.status.get('events')})")

    def log(self):
        logs = sorted(self.log_dir.glob("*.mcap"))
        assert len(logs) == 1, logs
        return logs[0]

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.sub.undeclare()
        self.session.close()
        self.side.close()


def stop_for(pids, s: float) -> None:
    """SIGSTOP the processes for s seconds (what a host's pause does to them), resumed in the
    reverse order."""
    import os
    for p in pids:
        os.kill(p, signal.SIGSTOP)
    time.sleep(s)
    for p in reversed(pids):
        os.kill(p, signal.SIGCONT)


def truth_states(sim_log) -> list:
    """The true states the simulator's truth log holds so far (it closes a chunk every second;
    a log still being written reads up to its last complete chunk)."""
    try:
        return LogReader(sim_log).read("/sim/truth")
    except LogError:            # not created yet
        return []


def sim_beside_a_daemon_log(tmp_path):
    """`relsvc sim` writing its truth log beside a one-tick daemon log (where a dry run puts
    it, so that relsvc.analysis.load finds it): (the process, the daemon log's path)."""
    from relsvc.dryrun import free_port, start_sim
    from relsvc.logs import TICK_TOPIC, Recorder
    daemon_log = tmp_path / "dry-run-x.mcap"
    with Recorder(daemon_log, {TICK_TOPIC: {"title": "tick", "type": "object"}}) as rec:
        rec.record(TICK_TOPIC, {"seq": 0, "t_ns": 1, "deadline_ns": 1, "state": "ready"}, 1)
    sim = start_sim(free_port(), free_port(), frame="vectored", noise=False, seed=1,
                    truth_log=str(truth_log_path(daemon_log)))
    return sim, daemon_log


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)
    yield d
    d.close()


def test_sigterm_sends_neutral_and_closes_the_log(daemon):
    daemon.engage()
    pilot = daemon.side.sim.pilot
    wait_for(lambda: pilot.radio_in[4] != 1500 or pilot.radio_in[5] != 1500 or pilot.radio_in[2] != 1500,
             30.0, "the daemon's commands on the vehicle's RC inputs")
    daemon.proc.send_signal(signal.SIGTERM)
    assert daemon.proc.wait(30.0) == 0, daemon.proc.stderr.read()
    # the 50 Hz RC read after the last command: neutral on every axis
    wait_for(lambda: list(pilot.radio_in[:6]) == [1500] * 6, 30.0, f"neutral RC inputs ({list(pilot.radio_in[:6])})")
    rd = LogReader(daemon.log())
    topics = rd.by_topic()
    assert rd.complete, rd.error
    assert "shutdown" in [e["kind"] for e in topics["/relsvc/event"]]
    assert any(t["state"] == "engaged" for t in topics["/relsvc/tick"])


@pytest.mark.realtime
def test_a_stop_of_the_daemon_alone_is_no_telemetry_loss(tmp_path):
    """SIGSTOP of `relsvc run` for 300 ms (its computer stalled; the vehicle went on sending):
    the first tick after it runs before the MAVLink reader has read what arrived meanwhile, so
    its newest sample is older than the telemetry timeout; the tick after that has the
    backlog read and it is not. No failsafe: the telemetry never stopped. Then the vehicle
    does go away: failsafe."""
    import os
    d = Daemon(tmp_path, controller="realtime_priority = 10" if os.geteuid() == 0 else "")
    try:
        d.engage()
        time.sleep(1.0)
        for _ in range(3):
            stop_for([d.proc.pid], 0.3)
            time.sleep(0.5)
            assert d.status.get("state") == "engaged", d.status
        # whether the first tick after a stop held depends on which thread the kernel ran
        # first after it (the rule itself: test_service's late-tick test); engaged is the point
        print(f"\nticks held after the stops: {d.status['held_late_ticks']}")
        d.side.sim.close()                          # the vehicle goes away
        wait_for(lambda: d.status.get("state") == "failsafe", 30.0, "failsafe once the vehicle stops")
        assert "telemetry" in d.status["reason"], d.status
    finally:
        d.close()


def _ticks_on_disk(log) -> list:
    try:
        return LogReader(log).read("/relsvc/tick")
    except LogError:
        return []


def test_sigkill_leaves_the_flushed_log_readable(daemon):
    """What the recorder has flushed (every 0.5 s here) survives a SIGKILL: the log on disk,
    read while the daemon runs, holds engaged ticks; after the kill it still does, torn after
    its last complete chunk."""
    daemon.engage()
    # 100 ticks flushed since the engage (a starved daemon on a busy machine may have failed
    # safe on late telemetry since: its ticks are on disk all the same)
    on_disk = wait_for(lambda: (lambda t: t if sum(r["state"] != "ready" for r in t) > 100 else None)(
        _ticks_on_disk(daemon.log())), 60.0, "100 ticks since the engage flushed to the log")
    assert any(r["state"] == "engaged" for r in on_disk)
    daemon.proc.send_signal(signal.SIGKILL)
    daemon.proc.wait(30.0)
    rd = LogReader(daemon.log())
    ticks = rd.read("/relsvc/tick")
    assert rd.complete is False
    assert ticks[-1]["seq"] >= on_disk[-1]["seq"]
    assert [t["seq"] for t in ticks] == list(range(len(ticks)))


@pytest.mark.realtime
def test_sigkill_leaves_a_log_readable_up_to_its_last_second(daemon):
    daemon.engage()
    time.sleep(2.0)
    t_kill = time.monotonic()
    daemon.proc.send_signal(signal.SIGKILL)
    daemon.proc.wait(5.0)
    rd = LogReader(daemon.log())
    ticks = rd.read("/relsvc/tick")
    assert rd.complete is False
    assert len(ticks) > 100
    last = ticks[-1]["t_ns"] * 1e-9
    assert t_kill - last < 1.0 + 0.3, t_kill - last   # flush every 0.5 s, chunk written by then


def test_a_bad_config_names_the_bad_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[controller]\nKD = [1, 2]\n")
    r = subprocess.run([sys.executable, "-m", "relsvc.cli", "run", "--config", str(p)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "controller.KD" in r.stderr
    p.write_text("[controler]\nKD = [1, 1, 1, 1, 1, 1]\n")
    r = subprocess.run([sys.executable, "-m", "relsvc.cli", "config", "check", str(p)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "controler" in (r.stdout + r.stderr)


def test_the_simulators_truth_log_is_found_beside_the_daemons(tmp_path):
    """`relsvc sim --truth-log` (what a dry run starts) records the true state at 100 Hz in its
    own closed log; relsvc.analysis.load reads it for the daemon's log it sits beside."""
    from relsvc.analysis import load
    sim, daemon_log = sim_beside_a_daemon_log(tmp_path)
    try:
        wait_for(lambda: len(truth_states(truth_log_path(daemon_log))) > 150, 60.0, "150 true states on disk")
    finally:
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(30) == 0, sim.stderr.read()
    reader = LogReader(truth_log_path(daemon_log))
    assert reader.read("/sim/truth") and reader.complete        # closed on SIGTERM: indexed, whole
    d = load(daemon_log)
    assert len(d.ticks) == 1
    t = sorted(r["t_ns"] for r in d.truth)
    rate = (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)
    assert len(t) > 100 and 90 < rate < 110, (len(t), rate)
    assert set(d.truth[0]) >= {"t_ns", "p_WB", "q_WB", "p_WC", "q_WC"}


@pytest.mark.realtime
def test_a_pause_of_the_whole_machine_is_told_from_the_daemons_own_misses(tmp_path):
    """The daemon (`relsvc run`) and the simulated vehicle (`relsvc sim --truth-log`), two
    processes: SIGSTOP both for 150 ms (what a host's pause of the VM does to every process),
    later the daemon alone. Both make ~15 missed deadlines; the analysis puts the first ones in
    a pause of the whole machine (the simulator's loop reported the same stall) and leaves the
    second the daemon's (the simulator went on)."""
    import os
    from relsvc import analysis as A
    from relsvc.dryrun import start_sim
    cfg, (mav, simz, dz) = rig_config()
    truth = tmp_path / "sim.truth.mcap"
    sim = start_sim(mav, simz, frame="vectored_6dof", noise=False, seed=1, truth_log=str(truth))
    log_dir = tmp_path / "logs"
    # as root the loop runs SCHED_FIFO, as in a dry run: after the pause it wakes before the
    # simulator's catching up can delay it (which would be a lateness of this machine's own)
    write_config(tmp_path / "relsvc.toml", cfg, log_dir,
                 controller="realtime_priority = 10" if os.geteuid() == 0 else "")
    proc = subprocess.Popen([sys.executable, "-m", "relsvc.cli", "run", "--config", str(tmp_path / "relsvc.toml")],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    status = {}
    session = open_session(replace(cfg.zenoh, listen=(), connect=(f"tcp/127.0.0.1:{dz}",)))
    sub = session.declare_subscriber(cfg.zenoh.status_key,
                                     lambda s: status.update(json.loads(s.payload.to_bytes())))

    def pause(pids):
        stop_for(pids, 0.15)
        time.sleep(0.6)

    try:
        wait_for(lambda: status.get("state") == "ready", 20.0, "the daemon ready")
        time.sleep(0.5)
        pause([proc.pid, sim.pid])
        pause([proc.pid])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10.0) == 0, proc.stderr.read()
    finally:
        sub.undeclare()
        session.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(10.0) == 0, sim.stderr.read()
    log, = sorted(log_dir.glob("*.mcap"))
    os.replace(truth, truth_log_path(log))
    d = A.load(log)
    assert d.sim_stalls is not None and max(r["late_us"] for r in d.sim_stalls) > 120e3, d.sim_stalls
    lp = A.loop_figures(d.ticks, 0.01, d.sim_stalls)
    paused = lp["deadline_misses_paused"]
    late = [(r["deadline_ns"], r["timing"]) for r in d.ticks if (r.get("timing") or {}).get("lateness_us", 0) > 20e3]
    assert paused >= 12, (lp, late, [r for r in d.sim_stalls if r["late_us"] > 20e3])    # the pause of both
    assert lp["deadline_misses"] - paused >= 12, lp             # the daemon's own
    # and the daemon's CPU, from the per-tick figure, is a plausible share of a core
    assert 0.5 < lp["cpu_percent"] < 60, lp


@pytest.mark.realtime
def test_the_simulators_stall_reports_say_when_another_task_kept_it_waiting(tmp_path):
    """The witness behind deadline_misses_paused: a stall of `relsvc sim` because a task of
    this machine held its CPU (a SCHED_FIFO spinner on the same CPU, 150 ms) is reported with
    that time as waited_us; a SIGSTOP (nothing of this machine ran it, as in a host's pause)
    with almost none."""
    import os
    from relsvc import analysis as A
    if os.geteuid() != 0:
        pytest.skip("SCHED_FIFO needs root")
    sim, daemon_log = sim_beside_a_daemon_log(tmp_path)
    cpu = max(os.sched_getaffinity(0))
    spin = ("import os, time; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10)); "
            "t = time.monotonic()\nwhile time.monotonic() - t < 0.15: pass")
    try:
        os.sched_setaffinity(sim.pid, {cpu})
        time.sleep(2.0)
        hog = subprocess.run(["taskset", "-c", str(cpu), sys.executable, "-c", spin], capture_output=True,
                             text=True, timeout=30)
        assert hog.returncode == 0, hog.stderr
        time.sleep(0.5)
        stop_for([sim.pid], 0.15)
        time.sleep(0.5)
    finally:
        sim.send_signal(signal.SIGCONT)
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(10) == 0, sim.stderr.read()
    stalls = sorted(A.load(daemon_log).sim_stalls, key=lambda r: r["t_ns"])
    big = [r for r in stalls if r["late_us"] > 100e3]
    assert len(big) == 2, stalls
    held, stopped = big
    assert held["waited_us"] > 0.7 * held["late_us"], held
    assert stopped["waited_us"] < 0.1 * stopped["late_us"] and stopped["ran_us"] < 0.1 * stopped["late_us"], stopped


def test_the_simulated_vehicle_moves_on_through_a_stall_of_its_process(tmp_path):
    """A stop of `relsvc sim` (SIGSTOP, 300 ms: what a host's pause does to it) is integrated
    through, as the real vehicle would have moved on: its truth has a state every 10 ms across
    the stop, computed late (lag_us) right after it, and no overrun; not a frozen plant with
    a 300 ms hole in its time."""
    from relsvc import analysis as A
    sim, daemon_log = sim_beside_a_daemon_log(tmp_path)
    on_disk = lambda: truth_states(truth_log_path(daemon_log))  # noqa: E731
    try:
        wait_for(lambda: len(on_disk()) > 100, 60.0, "the simulator running (100 true states on disk)")
        stop_for([sim.pid], 0.3)
        n_after_stop = len(on_disk())
        wait_for(lambda: len(on_disk()) > n_after_stop + 150, 60.0, "1.5 s more of true states")
    finally:
        sim.send_signal(signal.SIGCONT)
        sim.send_signal(signal.SIGTERM)
        out, err = sim.communicate(timeout=30)
        assert sim.returncode == 0, err
    assert " 0 overruns" in err, err
    truth = sorted(A.load(daemon_log).truth, key=lambda r: r["t_ns"])
    t = np.array([r["t_ns"] for r in truth]) * 1e-9
    assert np.diff(t).max() < 0.0101, np.diff(t).max()          # no hole in the vehicle's time
    lag = np.array([r.get("lag_us", 0.0) for r in truth])
    assert lag.max() > 250e3, lag.max()                          # the stop's states, computed after it
