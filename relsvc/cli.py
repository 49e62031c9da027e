"""`relsvc run | sim | dry-run | config check | analyze | campaign | identify | replay`."""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys

os.environ.setdefault("MAVLINK20", "1")     # before pymavlink's first import (docs/ardusub.md section 9)
# before numpy is first imported: the controller's matrices are 6x6 at most, an OpenBLAS worker
# thread only competes with the loop (and would not inherit its scheduling: it starts at import)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from relsvc.osthread import set_os_thread_name  # noqa: E402


def _open_daemon(a, kind: str, prog: str):
    """The daemon of `a.config` as `relsvc run` (kind "run") and `relsvc tune` build it, or
    None after one line naming the key of what failed (whatever had started is closed)."""
    from relsvc import config as config_mod
    from relsvc.daemon import StartupError, build_daemon

    try:
        cfg = config_mod.load(a.config)
        config_mod.preflight(cfg)
    except (config_mod.ConfigError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    say = lambda line: print(f"{prog}: {line}", file=sys.stderr)    # noqa: E731
    try:
        daemon = build_daemon(cfg, priority=cfg.controller.realtime_priority, foxglove=a.foxglove,
                              log_prefix="relsvc" if kind == "run" else f"relsvc-{kind}",
                              log_metadata={"kind": kind}, signals=True, say=say)
    except StartupError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None
    if daemon.recorder is not None:
        print(f"{prog}: logging to {daemon.recorder.path}", file=sys.stderr)
    return daemon


def _cmd_run(a) -> int:
    """The daemon against a real vehicle (or SITL, or `relsvc sim`). A start-up failure is one
    line naming the key (exit 2): whatever had started is closed first, so the process ends."""
    # threads that libraries start unnamed inherit this name; the loop's own is set at its start
    set_os_thread_name("relsvc")
    daemon = _open_daemon(a, "run", "relsvc run")
    if daemon is None:
        return 2
    cfg = daemon.cfg
    rt = f"{daemon.scheduling}, loop thread {daemon.schedule_loop_thread()}"
    print(f"relsvc run: {cfg.mavlink.connection}, {rt}; engage with a query on "
          f"'{cfg.zenoh.cmd_key}' (payload {{\"cmd\": \"engage\"}})", file=sys.stderr, flush=True)
    with daemon:
        figures = daemon.run(duration_s=a.duration)
    print(json.dumps({"loop": figures}), file=sys.stderr)
    return 0


def _cmd_tune(a) -> int:
    """Remark 5 on the vehicle, through the daemon's own path (relsvc/tune.py, tunehook.py)."""
    set_os_thread_name("relsvc")
    from relsvc.tunehook import TuneHook
    daemon = _open_daemon(a, "tune", "relsvc tune")
    if daemon is None:
        return 2
    cfg = daemon.cfg
    hook = TuneHook(cfg)
    rt = f"{daemon.scheduling}, loop thread {daemon.schedule_loop_thread()}"
    print(f"relsvc tune: {cfg.mavlink.connection}, {rt}. The vehicle will keep station where it is "
          f"relative to the object, with a small excitation: {hook.settings.identify_s:.0f} s to "
          f"identify its effective inertia, then Mbar rises from {hook.settings.start_fraction:.0%} of "
          f"the configured values scaled to it (at most {hook.settings.max_s:.0f} s in all). Arm, select an allowed mode and engage with a query on "
          f"'{cfg.zenoh.cmd_key}' (payload {{\"cmd\": \"engage\"}}); any failsafe or disengage "
          f"ends it with neutral commands.", file=sys.stderr, flush=True)

    def on_tick(svc, now):
        hook(svc, now)
        if hook.engaged_at is not None and svc.seq % 500 == 0:
            print(hook.progress(now), file=sys.stderr, flush=True)
    with daemon:
        daemon.run(duration_s=a.duration, on_tick=on_tick)
    return _report_tune(hook, None if daemon.recorder is None else daemon.recorder.path, a.json,
                        "relsvc tune")


def _report_tune(hook, log_path, as_json: bool, prog: str) -> int:
    """The tune's outcome: the chosen Mbar and the model inertia the tune flew with as TOML,
    why per axis, and what `identify` finds in its whole log (the vehicle's effective inertia
    and thrust lag)."""
    from relsvc.tune import toml_fragment
    tuner = hook.tuner
    res = tuner.result()
    res["identification"] = hook.identification
    res["model_inertia"] = None if hook.model_inertia is None else list(hook.model_inertia)
    res["log"] = None if log_path is None else str(log_path)
    ident = None
    if log_path is not None and not tuner.aborted and tuner.done:
        from relsvc.identify import IdentifyError, identify
        try:
            ident = identify(log_path)
            res["identify"] = ident.to_json()
        except IdentifyError as e:
            res["identify"] = {"error": str(e)}
    if as_json:
        print(json.dumps(res))
    else:
        if tuner.aborted or not tuner.done:
            print(f"{prog}: no result: {tuner.aborted or 'not done (stopped before the end)'}", file=sys.stderr)
        else:
            for axis, why in res["axes"].items():
                print(f"# {axis:5s} {why}")
            print(toml_fragment(tuner.Mbar), end="")
            if hook.model_inertia is not None:
                print("[model]\nM = [" + ", ".join(f"{v:.4g}" for v in hook.model_inertia) + "]   "
                      "# the identification flight's M_eff: the twist filter's inertia")
            if ident is not None:
                print("# identified from the tune's log (relsvc identify):")
                print("\n".join("# " + line for line in ident.text().splitlines()))
        if log_path is not None:
            print(f"# log: {log_path}")
    return 0 if tuner.done and not tuner.aborted else 1


def _cpu_list(text: str) -> set:
    parts = [c.strip() for c in text.split(",") if c.strip()]
    if not parts or not all(c.isdigit() for c in parts):
        raise argparse.ArgumentTypeError(f"expected CPU numbers separated by commas, got {text!r}")
    return {int(c) for c in parts}


def _cmd_sim(a, rest) -> int:
    """The simulated vehicle, with the object's pose on zenoh and (dry runs) its true state in an
    MCAP log of its own (the daemon never sees the truth: relsvc.analysis reads both logs)."""
    set_os_thread_name("relsvc-sim")
    from relsvc.io.zenoh import PosePublisher, open_session
    from relsvc.config import ZenohConfig
    import sim.ardusub as sim_ardusub

    zcfg = ZenohConfig(mode="peer", listen=tuple(a.zenoh_listen or ()), connect=tuple(a.zenoh_connect or ()),
                       multicast_scouting=False)
    session = open_session(zcfg)
    pub = PosePublisher(session, key=a.pose_key, fmt=a.pose_format)
    truth_log = None
    if a.truth_log:
        from relsvc.logs import (SIM_STALL_SCHEMA, SIM_STALL_TOPIC, STALL_REPORT_KEY, TRUTH_SCHEMA, TRUTH_TOPIC,
                                 Recorder)
        truth_log = Recorder(a.truth_log, {TRUTH_TOPIC: TRUTH_SCHEMA, SIM_STALL_TOPIC: SIM_STALL_SCHEMA},
                             metadata={"kind": "sim-truth", STALL_REPORT_KEY: repr(sim_ardusub.STALL_REPORT_S)})
        if a.truth_log_cpus:
            os.sched_setaffinity(truth_log._thread.native_id, a.truth_log_cpus)
    try:
        sinks = {} if truth_log is None else {
            "truth_sink": lambda r: truth_log.record(TRUTH_TOPIC, r, truth_log.clock.wall_ns(int(r["t_ns"]))),
            "stall_sink": lambda r: truth_log.record(SIM_STALL_TOPIC, r, truth_log.clock.wall_ns(int(r["t_ns"])))}
        return sim_ardusub.main(rest, pose_sink=pub.put, **sinks)
    finally:
        pub.close()
        if truth_log is not None:
            truth_log.close()
        session.close()


def _cmd_dry_run(a) -> int:
    from relsvc.config import ConfigError
    from relsvc.dryrun import dry_run
    set_os_thread_name("relsvc")            # the loop thread takes relsvc-loop when it starts

    def progress(t, svc):
        if not a.json:
            print(f"  {t:6.1f} s  {svc.mode}", file=sys.stderr, flush=True)
    try:
        m = dry_run(a.duration, config_path=a.config, log_dir=a.log_dir, noise=not a.no_noise,
                    seed=a.seed, realtime=not a.no_realtime, progress=progress,
                    plant_path=a.plant, plant_draw=a.plant_draw, foxglove=a.foxglove,
                    say=lambda line: print(f"relsvc dry-run: {line}", file=sys.stderr, flush=True),
                    tune=a.tune)
    except ConfigError as e:
        print(f"relsvc dry-run: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, TimeoutError, OSError) as e:
        print(f"relsvc dry-run: {e}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(m))
    else:
        print(format_metrics(m))
    return 0


def format_metrics(m: dict) -> str:
    from relsvc.analysis import misses_text
    r = m["rmse"]
    lines = []
    if m.get("tune"):
        t = m["tune"]
        lines.append("tune: Mbar = [" + ", ".join(f"{v:.4g}" for v in t["Mbar"]) + f"] after {t['elapsed_s']:.0f} s "
                     f"({len(t['stages'])} stages); log {t['log']}")
        lines += [f"  {axis:5s} {why}" for axis, why in t["axes"].items()]
    lines += [f"dry run: {m['engaged_s']:.1f} s engaged, errors against the {m['error_source']}; log {m.get('log')}",
             "RMSE in {C}:  x %.1f mm  y %.1f mm  z %.1f mm   roll %.3f  pitch %.3f  yaw %.3f deg" % (
                 r["x_mm"], r["y_mm"], r["z_mm"], r["roll_deg"], r["pitch_deg"], r["yaw_deg"]),
             f"MAE pos {m['mae_pos_m'] * 1e3:.1f} mm, ori {m['mae_ori_deg']:.3f} deg; MAI {m['mai_pos_N']:.2f} N, "
             f"{m['mai_ori_Nm']:.3f} N m; MTI {m['mti_pos_N_per_s']:.1f} N/s, {m['mti_ori_Nm_per_s']:.2f} N m/s"]
    if "saturated_fraction" in m:
        lines.append(f"saturated ticks: {100 * m['saturated_fraction']:.1f} %")
    lp, lt = m["loop"], m["latency_ms"]
    lines.append(f"loop: jitter p99 {lp['period_jitter_p99_ms']:.3f} ms, {misses_text(lp)}, "
                 f"tick p50 {lp['tick_p50_us']:.0f} us p99 {lp['tick_p99_us']:.0f} us")
    lines.append(f"latency: tick-to-send p99 {lt['tick_to_send_p99']:.3f} ms, telemetry age p50 "
                 f"{lt['sample_age_p50']:.1f} ms p99 {lt['sample_age_p99']:.1f} ms")
    if m.get("daemon_cpu_percent") is not None:
        lines.append(f"daemon CPU: {m['daemon_cpu_percent']:.1f} % of a core")
    for ep in m.get("failsafe_episodes", []):
        lines.append(f"failsafe at +{ep['since_start_s']:.2f} s (from the log's start) for {ep['duration_s']:.2f} s: {ep['cause']}")
    return "\n".join(lines)


def _cmd_config(a) -> int:
    from relsvc import config as config_mod
    report = config_mod.check(a.file)
    print(report.text())
    return 0 if report.ok else 1


FOXGLOVE_HELP = ("live view: a Foxglove WebSocket server there (a bare PORT: on 127.0.0.1; overrides "
                 "[foxglove] listen)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="relsvc", description="Relative-space TDC for ArduSub vehicles")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="the daemon against a vehicle")
    p.add_argument("--config", required=True, help="TOML file (see config/default.toml)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--foxglove", metavar="[HOST:]PORT", default=None, help=FOXGLOVE_HELP)
    p = sub.add_parser("tune", help="find Mbar on the vehicle (the paper's Remark 5) through the daemon: "
                       "station keeping with a small excitation, Mbar raised step by step")
    p.add_argument("--config", required=True, help="TOML file (see config/default.toml)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--foxglove", metavar="[HOST:]PORT", default=None, help=FOXGLOVE_HELP)
    p.add_argument("--json", action="store_true", help="print the outcome as one JSON object")
    p = sub.add_parser("sim", help="the simulated ArduSub vehicle (other options: relsvc sim -- --help)",
                       add_help=False)
    p.add_argument("--zenoh-listen", action="append", help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-connect", action="append", help="zenoh endpoint to connect to")
    p.add_argument("--pose-key", default="relsvc/object/pose")
    p.add_argument("--pose-format", choices=("json", "cdr"), default="json")
    p.add_argument("--truth-log", metavar="PATH", help="record the true state (100 Hz) in this MCAP file")
    p.add_argument("--truth-log-cpus", metavar="LIST", type=_cpu_list, default=None,
                   help="CPUs for the truth log's writer thread, e.g. 0,1 (a dry run keeps it off the loop's)")
    p = sub.add_parser("dry-run", help="simulated vehicle + daemon on loopback, the paper's mission")
    p.add_argument("--duration", type=float, default=120.0, help="engaged seconds (default 120)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--config", default=None, help="TOML file (default: the built-in defaults)")
    p.add_argument("--log-dir", default=None)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-noise", action="store_true", help="perfect sensing in the simulator")
    p.add_argument("--plant", metavar="FILE", help="the simulated vehicle: a [plant] file (config/plants/, "
                   "docs/plants.md; default the BlueROV2 Heavy); its frame must be the config's vehicle.frame")
    p.add_argument("--plant-draw", metavar="SEED:INDEX", help="with a family file as --plant: its plant INDEX "
                   "drawn with SEED")
    p.add_argument("--no-realtime", action="store_true",
                   help="normal scheduling (default as root: SCHED_FIFO, controller.realtime_priority or 20)")
    p.add_argument("--foxglove", metavar="[HOST:]PORT", default=None, help=FOXGLOVE_HELP)
    p.add_argument("--tune", action="store_true", help="first find Mbar on the simulated vehicle with "
                   "`relsvc tune`'s procedure, then fly the mission with it")
    p = sub.add_parser("config", help="configuration tools")
    csub = p.add_subparsers(dest="config_cmd", required=True)
    c = csub.add_parser("check", help="validate a file and print the Theorem 1 check")
    c.add_argument("file")
    # analyze and replay parse their own arguments (relsvc analyze --help)
    sub.add_parser("analyze", help="metrics and plots from MCAP logs (relsvc analyze --help)", add_help=False)
    sub.add_parser("campaign", help="Monte Carlo campaign: both controllers over vehicles drawn from a plant "
                   "family, locally or on a Dask cluster (relsvc campaign --help)", add_help=False)
    sub.add_parser("identify", help="the vehicle's M_eff per axis and thrust lag from a log, and the Mbar "
                   "they recommend (relsvc identify --help)", add_help=False)
    sub.add_parser("replay", help="replay a log through core.step, or what other gains would have "
                   "commanded (relsvc replay --help)", add_help=False)
    return ap


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if argv and argv[0] == "analyze":
        from relsvc.analyze_cli import main as analyze_main
        return analyze_main(argv[1:], prog="relsvc analyze")
    if argv and argv[0] == "campaign":
        from relsvc.campaign import main as campaign_main
        return campaign_main(argv[1:], prog="relsvc campaign")
    if argv and argv[0] == "identify":
        from relsvc.identify import main as identify_main
        return identify_main(argv[1:], prog="relsvc identify")
    if argv and argv[0] == "replay":
        from relsvc.replay import main as replay_main
        return replay_main(argv[1:], prog="relsvc replay")
    ap = build_parser()
    a, rest = ap.parse_known_args(argv)
    if a.cmd == "sim":
        return _cmd_sim(a, [r for r in rest if r != "--"])
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    return {"run": _cmd_run, "tune": _cmd_tune, "dry-run": _cmd_dry_run, "config": _cmd_config}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
