"""The daemon's configuration: TOML (tomllib) into frozen dataclasses.

Every field carries its own check in its metadata, so one generic loader validates every
section the same way: an unknown key or a bad value is a ConfigError whose message starts with
the dotted key (`controller.KD: expected 6 positive numbers, got [1, 2]`). A section missing
from the file takes its defaults; so does a key missing from a section.

Adding a field to a section is one line, e.g. in EstimatorConfig:

    pose_noise_m: float = num(0.02, min=0.0)

`to_dict()` gives a plain, JSON-able dict of the whole configuration (what the recorder stores in
the log) and `from_dict()` reads it back through the same checks (what the replay uses).
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from relsvc.core import trajectory
from relsvc.core.so3 import is_rotation


class ConfigError(ValueError):
    """A configuration problem; str() starts with the dotted key it is about."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


# -- value checks: each takes (key, raw value) and returns the converted value ------------------

def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite_num(v) -> bool:
    """A number a float can hold: not NaN or infinite, nor an integer beyond float range
    (TOML integers are unbounded; math.isfinite raises OverflowError on those)."""
    if not _is_num(v):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _fmt(v) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _num_check(lo, hi, lo_open, integer):
    def check(key, v):
        if integer:
            ok = isinstance(v, int) and not isinstance(v, bool)
            what = "an integer"
        else:
            ok = _finite_num(v)
            what = "a number"
        bounds = []
        if lo is not None:
            bounds.append(f"{'>' if lo_open else '>='} {lo}")
        if hi is not None:
            bounds.append(f"<= {hi}")
        if ok and lo is not None:
            ok = v > lo if lo_open else v >= lo
        if ok and hi is not None:
            ok = v <= hi
        if not ok:
            raise ConfigError(key, f"expected {what}{' ' + ' and '.join(bounds) if bounds else ''}, got {_fmt(v)}")
        return v if integer else float(v)
    return check


def num(default: float, *, min=None, max=None, positive=False) -> Any:
    """A finite number; `positive` means > 0, `min` means >= min."""
    lo, lo_open = (0.0, True) if positive else (min, False)
    return field(default=float(default), metadata={"check": _num_check(lo, max, lo_open, False)})


def integer(default: int, *, min=None, max=None) -> Any:
    return field(default=int(default), metadata={"check": _num_check(min, max, False, True)})


def boolean(default: bool) -> Any:
    def check(key, v):
        if not isinstance(v, bool):
            raise ConfigError(key, f"expected true or false, got {_fmt(v)}")
        return v
    return field(default=default, metadata={"check": check})


def choice(default: str, options: tuple) -> Any:
    def check(key, v):
        if v not in options or not isinstance(v, str):
            raise ConfigError(key, f"expected one of {', '.join(map(repr, options))}, got {_fmt(v)}")
        return v
    return field(default=default, metadata={"check": check})


def string(default: str, *, nonempty=True) -> Any:
    def check(key, v):
        if not isinstance(v, str) or (nonempty and not v):
            raise ConfigError(key, f"expected a {'non-empty ' if nonempty else ''}string, got {_fmt(v)}")
        return v
    return field(default=default, metadata={"check": check})


def vector(default, n: int, *, positive=False, nonneg=False) -> Any:
    """n finite numbers, stored as a tuple of floats."""
    what = "positive " if positive else "non-negative " if nonneg else ""

    def check(key, v):
        ok = isinstance(v, (list, tuple)) and len(v) == n and all(_finite_num(x) for x in v)
        if ok and positive:
            ok = all(x > 0 for x in v)
        if ok and nonneg:
            ok = all(x >= 0 for x in v)
        if not ok:
            raise ConfigError(key, f"expected {n} {what}numbers, got {_fmt(v)}")
        return tuple(float(x) for x in v)
    return field(default=tuple(float(x) for x in default), metadata={"check": check})


def str_list(default, *, options: tuple | None = None, nonempty=False) -> Any:
    def check(key, v):
        if not isinstance(v, (list, tuple)) or not all(isinstance(s, str) and s for s in v):
            raise ConfigError(key, f"expected a list of non-empty strings, got {_fmt(v)}")
        if nonempty and not v:
            raise ConfigError(key, "expected at least one entry, got []")
        if options is not None:
            bad = [s for s in v if s not in options]
            if bad:
                raise ConfigError(key, f"unknown {_fmt(bad[0])}; expected entries from {', '.join(options)}")
        return tuple(v)
    return field(default=tuple(default), metadata={"check": check})


def str_map(default: dict, values: tuple) -> Any:
    """A table of string -> one of `values`; stored as a tuple of (key, value) pairs (hashable)."""
    def check(key, v):
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a table of name = {' | '.join(map(repr, values))}, got {_fmt(v)}")
        for k, x in v.items():
            if x not in values or not isinstance(x, str):
                raise ConfigError(f"{key}.{k}", f"expected one of {', '.join(map(repr, values))}, got {_fmt(x)}")
        return tuple(sorted(v.items()))
    return field(default=tuple(sorted(default.items())), metadata={"check": check, "table": True})


def parse_listen(text: str) -> tuple[str, int] | None:
    """"[HOST:]PORT" -> (host, port); a bare port listens on 127.0.0.1; "" -> None (off).
    Port 0: any free port. ValueError says what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"expected \"[HOST:]PORT\" or \"\" (off), got {_fmt(text)}")
    text = text.strip()
    if not text:
        return None
    host, _, port = text.rpartition(":")
    host = host.strip("[]") if host else "127.0.0.1"
    if not port.isdigit() or int(port) > 65535 or not host or any(c.isspace() for c in host):
        raise ValueError(f"expected \"[HOST:]PORT\" with a port 0..65535, e.g. \"127.0.0.1:8765\", got {_fmt(text)}")
    return host, int(port)


def parsed_string(default: str, parse: Callable) -> Any:
    """A string that `parse` accepts (its ValueError becomes the key's ConfigError), stored
    stripped of surrounding blanks."""
    def check(key, v):
        try:
            parse(v)
        except ValueError as e:
            raise ConfigError(key, str(e)) from None
        return v.strip()
    return field(default=default, metadata={"check": check})


def listen_address(default: str) -> Any:
    return parsed_string(default, parse_listen)


def _port(text: str, lo: int) -> int | None:
    return int(text) if text.isdigit() and lo <= int(text) <= 65535 else None


def parse_connection(text: str) -> tuple[str, str, int]:
    """A pymavlink-style connection string -> (kind, host or device path, port or baud):
    udpin:HOST:PORT (also udp:), udpout:HOST:PORT, tcp:HOST:PORT (also tcpout:),
    serial:/dev/X[:BAUD] or /dev/X[,BAUD] (baud 115200 by default); kind is "udpin", "udpout",
    "tcp" or "serial". ValueError says what is wrong (relsvc.io.mavlink opens what this parses)."""
    if not isinstance(text, str) or not text:
        raise ValueError(f"expected a non-empty string like 'tcp:127.0.0.1:5760', got {_fmt(text)}")
    kind, sep, rest = text.partition(":")
    kinds = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp"}
    if sep and kind in kinds:
        host, sep2, port = rest.rpartition(":")
        p = _port(port, 1)
        if not sep2 or not host or any(c.isspace() for c in host) or p is None:
            raise ValueError(f"{_fmt(text)}: expected {kind}:HOST:PORT with a port 1..65535")
        return kinds[kind], host, p
    if kind == "serial" and sep:
        path, _, baud = rest.partition(":")
    elif text.startswith("/"):
        path, _, baud = text.partition(",")
    else:
        raise ValueError(f"{_fmt(text)}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                         "serial:/dev/X[:BAUD] or /dev/X[,BAUD]")
    if not path.startswith("/"):
        raise ValueError(f"{_fmt(text)}: expected a device path like /dev/ttyACM0")
    if baud and not (baud.isdigit() and 0 < int(baud) <= 20_000_000):
        raise ValueError(f"{_fmt(text)}: baud rate {_fmt(baud)} is not a positive integer")
    return "serial", path, int(baud) if baud else 115200


# zenoh's link protocols (zenoh-link-*): those addressed by HOST:PORT, and those by a path
_ZENOH_IP_LINKS = ("tcp", "udp", "tls", "quic", "ws")
_ZENOH_PATH_LINKS = ("unixsock-stream", "unixpipe", "serial", "vsock")


def check_endpoint(text: str, listen: bool) -> None:
    """A zenoh endpoint "PROTO/ADDRESS[?metadata][#config]", e.g. "tcp/192.168.2.2:7447":
    ValueError says what is wrong. Port 0 (any free port) only for listening."""
    if not isinstance(text, str):
        raise ValueError(f"expected an endpoint like \"tcp/127.0.0.1:7447\", got {_fmt(text)}")
    proto, sep, addr = text.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    if not sep or proto not in _ZENOH_IP_LINKS + _ZENOH_PATH_LINKS:
        raise ValueError(f"{_fmt(text)}: expected PROTO/ADDRESS with PROTO one of "
                         f"{', '.join(_ZENOH_IP_LINKS + _ZENOH_PATH_LINKS)}, e.g. \"tcp/127.0.0.1:7447\"")
    if proto in _ZENOH_PATH_LINKS:
        if not addr:
            raise ValueError(f"{_fmt(text)}: expected {proto}/PATH")
        return
    host, sep, port = addr.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or any(c.isspace() or c in "[]/" for c in host) or _port(port, 0 if listen else 1) is None:
        raise ValueError(f"{_fmt(text)}: expected {proto}/HOST:PORT with a port "
                         f"{'0' if listen else '1'}..65535")


def endpoints(*, listen: bool) -> Any:
    base = str_list(()).metadata["check"]

    def check(key, v):
        v = base(key, v)
        for i, e in enumerate(v):
            try:
                check_endpoint(e, listen)
            except ValueError as err:
                raise ConfigError(f"{key}[{i}]", str(err)) from None
        return v
    return field(default=(), metadata={"check": check})


# -- sections -----------------------------------------------------------------------------------

# ArduSub's flight modes (custom_mode names, AP ArduSub/mode.h).
ARDUSUB_MODES = ("STABILIZE", "ACRO", "ALT_HOLD", "AUTO", "GUIDED", "CIRCLE", "SURFACE",
                 "POSHOLD", "MANUAL", "MOTOR_DETECT", "SURFTRAK")

# what a PoseStamped's frame_id can map to (relsvc/io/zenoh.py converts ROS's FLU/ENU axes)
FRAME_KINDS = ("body", "world", "body_flu", "world_enu")

# 4000 us (250 Hz) is the fastest interval ArduSub's 400 Hz loop accepts (reference, section 8).
_MAX_MSG_HZ = 250.0


@dataclass(frozen=True)
class MavlinkConfig:
    connection: str = parsed_string("tcp:127.0.0.1:5760", parse_connection)   # where ArduSub's SITL listens
    # ArduSub takes pilot input only from its GCS system id (MAV_GCS_SYSID / SYSID_MYGCS,
    # default 255); the component id is not checked, 191 is MAV_COMP_ID_ONBOARD_COMPUTER.
    source_system: int = integer(255, min=1, max=255)
    source_component: int = integer(191, min=0, max=255)
    target_system: int = integer(1, min=1, max=255)
    target_component: int = integer(1, min=0, max=255)
    command: str = choice("manual_control", ("manual_control", "rc_override"))
    # MAVLink 2 signing (relsvc/mavlink_signing.py): the file with the 32-byte key ArduSub is set up
    # with (32 raw bytes or 64 hex digits); the link then signs what it sends and ignores what
    # arrives without a valid signature. "": unsigned. Read at start, relative to the working
    # directory.
    signing_key_file: str = string("", nonempty=False)
    # ATTITUDE carries the same estimate as ATTITUDE_QUATERNION (the link keeps the newer):
    # at the GCS rate it costs little; the loop's attitude comes from the quaternion at 100 Hz
    attitude_hz: float = num(10.0, positive=True, max=_MAX_MSG_HZ)
    # 50 Hz: the estimator predicts between samples with the applied wrench, and offline the
    # tracking did not change between 50 and 100 Hz telemetry, while every message costs the
    # daemon's reader thread CPU (pymavlink parses in Python)
    attitude_quaternion_hz: float = num(50.0, positive=True, max=_MAX_MSG_HZ)
    local_position_ned_hz: float = num(50.0, positive=True, max=_MAX_MSG_HZ)
    servo_output_raw_hz: float = num(10.0, positive=True, max=_MAX_MSG_HZ)   # for the ignored-input check
    # NAMED_VALUE_FLOAT (PilotGain) follows the extended-status stream; its interval cannot be set
    extended_status_hz: float = num(2.0, positive=True, max=50.0)   # ArduSub's default; 9 NAMED_VALUE_FLOATs each


@dataclass(frozen=True)
class ZenohConfig:
    # a zenoh JSON5 configuration (TLS / mTLS, user-password authentication, access control:
    # config/zenoh/, docs/security.md) the session starts from; the keys below are
    # applied over it: mode and multicast_scouting always, connect and listen when not empty.
    # "": none (zenoh's defaults). Read when the session opens, relative to the working directory.
    config_file: str = string("", nonempty=False)
    mode: str = choice("peer", ("peer", "client"))
    connect: tuple = endpoints(listen=False)      # e.g. ["tcp/192.168.2.1:7447"]
    listen: tuple = endpoints(listen=True)        # e.g. ["tcp/0.0.0.0:7447"]
    # Off by default: a vehicle's peers are known, and discovery by multicast on a shared
    # tether network (or in CI) connects to whatever else is running.
    multicast_scouting: bool = boolean(False)
    pose_keys: tuple = str_list(("relsvc/object/pose",), nonempty=True)
    status_key: str = string("relsvc/status")
    cmd_key: str = string("relsvc/cmd")
    liveliness_key: str = string("relsvc/alive/rov1")
    status_hz: float = num(10.0, positive=True, max=100.0)
    # How a PoseStamped's header.frame_id says whether the pose is of C in B or C in W, and in
    # which axes: "body" (B, forward-right-down), "world" (W, north-east-down), or ROS's own
    # REP 103/105 conventions, converted on arrival: "body_flu" (base_link: forward-left-up),
    # "world_enu" (map, odom: east-north-up). base_link_frd, map_ned, odom_ned: REP 105's names
    # for the aerospace frames.
    frame_ids: tuple = str_map({"base_link": "body_flu", "base_link_frd": "body", "body": "body",
                                "map": "world_enu", "odom": "world_enu", "map_ned": "world",
                                "odom_ned": "world", "world": "world"}, FRAME_KINDS)
    # "sender": the message's stamp (wall clock, needs synced clocks) sets the sample time;
    # "receive": the arrival time does (for senders whose clocks are not synchronised).
    stamp: str = choice("sender", ("sender", "receive"))
    max_future_s: float = num(0.05, min=0.0)      # clock skew tolerated before a stamp is "future"
    max_age_s: float = num(1.0, positive=True)    # older on arrival: rejected as "stale"
    quat_norm_tol: float = num(0.01, positive=True, max=0.5)
    max_position_m: float = num(1000.0, positive=True)   # sanity bound on |p|
    # commands (engage, reference) per second and per sender (the query's source id when the
    # sender declares one: zenoh does not authenticate it, so all senders share one more bucket
    # of the same size); beyond a burst of command_burst they are refused and counted. A
    # disengage is never limited.
    command_rate_hz: float = num(2.0, positive=True, max=100.0)
    command_burst: int = integer(5, min=1, max=100)


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = num(100.0, positive=True, max=1000.0)
    variant: str = choice("proposed", ("proposed", "compared"))   # compared: Remark 3
    # Section 4 of the paper: KD = 12 I, KP = 9 I, Mbar = diag(10, 10, 10, 0.3, 0.3, 0.3)
    KD: tuple = vector((12.0,) * 6, 6, positive=True)
    KP: tuple = vector((9.0,) * 6, 6, positive=True)
    Mbar: tuple = vector((10.0, 10.0, 10.0, 0.3, 0.3, 0.3), 6, positive=True)
    L_s: float = num(0.01, positive=True, max=1.0)
    # SCHED_FIFO priority of the daemon (1..99, needs root or CAP_SYS_NICE; 0: normal
    # scheduling): keeps the 100 Hz wake-ups on time when the other core is busy
    realtime_priority: int = integer(0, min=0, max=99)
    # with realtime_priority > 0 on two or more CPUs: the loop thread alone on the last CPU
    # the process may use, every other thread (and a dry run's simulator) on the rest
    pin_loop: bool = boolean(True)
    # PM QoS while the daemon runs (/dev/cpu_dma_latency, root): 0 keeps idle CPUs polling
    # instead of halting, so the loop wakes on a warm CPU; -1 leaves the system's setting
    cpu_dma_latency_us: int = integer(-1, min=-1, max=1_000_000)
    # phase-lock the ticks to the telemetry (relsvc/align.py): each tick that follows a
    # telemetry burst starts telemetry_lead_ms after it arrived. On by default for its
    # robustness, not the samples' age: left at a random phase, 3 of 24 60 s dry runs had
    # ArduSub's 50 Hz bursts arriving at the tick boundary, so that jitter put consecutive
    # samples 1 or 3 ticks apart instead of 2 in 10-43 % of them (at most 1.7 % in the other 21),
    # and exactly those three tracked roll at 0.70-0.86 deg against 0.42-0.56. 3 ms keeps the
    # arrivals that far from the boundary and the MAVLink reader's decoding out of the tick's
    # start (with 1 ms, tick-to-send p99 rose ~0.1 ms on this VM)
    align_telemetry: bool = boolean(True)
    telemetry_lead_ms: float = num(3.0, min=0.0, max=5.0)
    # the stability guard (relsvc/core/guard.py, docs/guard.md): an axis whose request
    # oscillates (TDE limit cycle: Mbar too large for the vehicle, Theorem 1) gets its Mbar
    # lowered by guard_step every guard_settle_s down to guard_floor of the configured value,
    # then neutral ("scale"); or neutral at once ("neutral"); "off": no guard
    guard: str = choice("scale", ("scale", "neutral", "off"))
    # score 1 when the TDE estimate H_hat's part above 5 Hz has this RMS, as a share of the axis'
    # available wrench, and changes sign at least 2 x guard_min_frequency_hz times a second
    guard_threshold: float = num(0.2, positive=True, max=10.0)
    guard_min_frequency_hz: float = num(5.0, positive=True, max=50.0)
    guard_window_s: float = num(0.5, positive=True, max=5.0)
    guard_step: float = num(0.6, positive=True, max=0.95)
    guard_floor: float = num(0.1, positive=True, max=1.0)
    guard_settle_s: float = num(1.0, positive=True, max=10.0)


def _reference_section(cls) -> Callable:
    """A check for [reference.<kind>] built from the trajectory dataclass's own fields, so the
    accepted keys always match relsvc/core/trajectory.py."""
    fields = {f.name: f for f in dataclasses.fields(cls)}

    def check(key, v):
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a table, got {_fmt(v)}")
        out = {}
        for k, x in v.items():
            if k not in fields:
                raise ConfigError(f"{key}.{k}", f"unknown key; expected one of {', '.join(fields)}")
            out[k] = _ref_value(f"{key}.{k}", fields[k].default, x)
        obj = cls(**out)
        if isinstance(obj, trajectory.Hold) and not is_rotation(np.array(obj.R_d, float)):
            raise ConfigError(f"{key}.R_d", "expected a 3x3 rotation matrix (orthonormal, det +1)")
        # every parameter, defaults included: the log then records what was really flown
        return tuple((f, _ref_value(f"{key}.{f}", fields[f].default, getattr(obj, f))) for f in fields)
    return check


def _ref_value(key, default, x):
    if isinstance(default, bool):
        if not isinstance(x, bool):
            raise ConfigError(key, f"expected true or false, got {_fmt(x)}")
        return x
    if isinstance(default, int):
        if not isinstance(x, int) or isinstance(x, bool) or x < 1:
            raise ConfigError(key, f"expected a positive integer, got {_fmt(x)}")
        return x
    if isinstance(default, float):
        if not (_finite_num(x)):
            raise ConfigError(key, f"expected a number, got {_fmt(x)}")
        if key.rsplit(".", 1)[-1] in ("period_s", "radius_m", "amplitude_m", "amplitude_rad") and x <= 0:
            raise ConfigError(key, f"expected a positive number, got {_fmt(x)}")
        return float(x)
    if isinstance(default, tuple) and default and isinstance(default[0], tuple):   # matrix
        shape = (len(default), len(default[0]))
        ok = (isinstance(x, (list, tuple)) and len(x) == shape[0]
              and all(isinstance(r, (list, tuple)) and len(r) == shape[1]
                      and all(_finite_num(e) for e in r) for r in x))
        if not ok:
            raise ConfigError(key, f"expected a {shape[0]}x{shape[1]} matrix of numbers, got {_fmt(x)}")
        return tuple(tuple(float(e) for e in r) for r in x)
    if isinstance(default, tuple):
        if not (isinstance(x, (list, tuple)) and len(x) == len(default)
                and all(_finite_num(e) for e in x)):
            raise ConfigError(key, f"expected {len(default)} numbers, got {_fmt(x)}")
        if key.endswith("periods_s") and not all(e > 0 for e in x):
            raise ConfigError(key, f"expected {len(default)} positive numbers, got {_fmt(x)}")
        return tuple(float(e) for e in x)
    raise ConfigError(key, "unsupported parameter type")    # a new trajectory field type


def ref_params(kind: str) -> Any:
    check = _reference_section(trajectory.REFERENCES[kind])
    return field(default=check(f"reference.{kind}", {}), metadata={"check": check, "table": True})


REFERENCE_HORIZON_S = 120.0     # a reference without a period or duration: its first 2 minutes
REFERENCE_SAMPLES = 1000        # at least, over the horizon ...
REFERENCE_STEP_S = 0.05         # ... and at most this far apart (20 Hz: faster than a vehicle moves)


def reference_excess(ref, max_distance_m: float, max_speed_m_s: float, max_acceleration_m_s2: float) -> str | None:
    """What a reference asks beyond the limits, from its analytic P_d, v_d, a_d sampled over one
    period (`period_s`), its `duration_s`, or else REFERENCE_HORIZON_S; None when it stays
    inside."""
    horizon = REFERENCE_HORIZON_S
    for name in ("period_s", "duration_s"):
        v = getattr(ref, name, None)
        if _is_num(v) and 0 < v < math.inf:
            horizon = float(v)
            break
    samples = max(REFERENCE_SAMPLES, math.ceil(horizon / REFERENCE_STEP_S))
    worst = [0.0, 0.0, 0.0]          # distance, speed, acceleration
    for k in range(samples + 1):
        s = ref.sample(horizon * k / samples)
        for i, v in enumerate((s.P_d, s.v_d, s.a_d)):
            n = math.sqrt(sum(float(x) * float(x) for x in v))
            worst[i] = n if not math.isfinite(n) else max(worst[i], n)
        if not all(math.isfinite(w) for w in worst):
            return "the path is not finite"
    for (what, unit, key), value, limit in zip(
            (("reaches", "m from the object", "failsafe.max_relative_distance_m"),
             ("needs a speed of", "m/s", "reference.max_speed_m_s"),
             ("needs an acceleration of", "m/s^2", "reference.max_acceleration_m_s2")),
            worst, (max_distance_m, max_speed_m_s, max_acceleration_m_s2)):
        if value > limit * (1.0 + 1e-9):
            return f"the path {what} {value:.3g} {unit}, beyond {key} = {limit:g}"
    return None


@dataclass(frozen=True)
class ReferenceConfig:
    """`kind` is the reference flown after engage; the others can be selected by command.
    Each [reference.<kind>] table overrides that reference's defaults in core/trajectory.py."""
    kind: str = choice("petal", tuple(trajectory.REFERENCES))
    petal: tuple = ref_params("petal")
    hold: tuple = ref_params("hold")
    circle: tuple = ref_params("circle")
    excite: tuple = ref_params("excite")
    # what the vehicle can fly relative to the object (a BlueROV2: ~1.5 m/s flat out, with
    # margin left for the object's own motion and for the controller to correct errors)
    max_speed_m_s: float = num(1.0, positive=True)
    max_acceleration_m_s2: float = num(0.5, positive=True)

    def checked(self, kind: str | None, overrides: dict | None, max_distance_m: float):
        """build(kind, overrides), refused (ConfigError naming `reference.<kind>`) unless every
        point of the path stays within max_distance_m of the object and within the speed and
        acceleration limits (reference_excess)."""
        ref = self.build(kind, overrides)
        why = reference_excess(ref, max_distance_m, self.max_speed_m_s, self.max_acceleration_m_s2)
        if why:
            raise ConfigError(f"reference.{self.kind if kind is None else kind}", why)
        return ref

    def build(self, kind: str | None = None, overrides: dict | None = None):
        """The trajectory object for `kind` (default: the configured one), with optional
        overrides checked like the file's (ConfigError names `reference.<kind>.<key>`)."""
        kind = self.kind if kind is None else kind
        if kind not in trajectory.REFERENCES:
            raise ConfigError("reference.kind", f"expected one of {', '.join(map(repr, trajectory.REFERENCES))}, got {_fmt(kind)}")
        params = dict(getattr(self, kind))
        if overrides:
            if not isinstance(overrides, dict):
                raise ConfigError(f"reference.{kind}", f"expected a table of parameters, got {_fmt(overrides)}")
            check = _reference_section(trajectory.REFERENCES[kind])
            params = dict(check(f"reference.{kind}", {**params, **overrides}))
        return trajectory.REFERENCES[kind](**params)


@dataclass(frozen=True)
class VehicleConfig:
    # the Heavy flies the paper's 6-DOF mission (a standard BlueROV2, "vectored", has no pitch thrusters)
    frame: str = choice("vectored_6dof", ("vectored", "vectored_6dof"))
    battery_voltage_v: float = num(16.0, positive=True, max=30.0)
    thrust_lag_s: float = num(0.08, min=0.0, max=1.0)    # T200 first-order lag (von Benzon: ~0.076 s dominant)
    # lead on the request against that lag (relsvc/core/allocation.py; full-chain pitch RMSE
    # 1.11 -> 0.65 deg). It assumes thrust_lag_s is within ~2x of the real thrusters' lag
    # (simulated: a real lag of 0.04 s holds, 0.03 s diverges); off if the lag is unknown.
    thrust_lag_lead: bool = boolean(True)
    # "read": use the PilotGain ArduSub reports (NAMED_VALUE_FLOAT) and scale commands by it;
    # "assume": trust pilot_gain below (JS_GAIN_DEFAULT applies only after a reboot, so a
    # changed parameter is not proof of the gain in force).
    pilot_gain_policy: str = choice("read", ("read", "assume"))
    pilot_gain: float = num(0.5, min=0.1, max=1.0)


@dataclass(frozen=True)
class ModelConfig:
    """The vehicle's inertia M (rigid body plus added mass) for the Theorem 1 check; Wu (2018)
    BlueROV2 Heavy diagonal by default (sim/vehicle.py: 11.5 kg + added mass; 0.16 + 0.12)."""
    M: tuple = vector((17.0, 24.2, 26.07, 0.28, 0.28, 0.28), 6, positive=True)


@dataclass(frozen=True)
class FailsafeConfig:
    telemetry_timeout_s: float = num(0.2, positive=True)
    object_timeout_s: float = num(1.0, positive=True)
    max_relative_distance_m: float = num(15.0, positive=True)
    allowed_modes: tuple = str_list(("MANUAL",), options=ARDUSUB_MODES, nonempty=True)
    # after a jump of the vehicle's own estimate (an EKF reset or glitch: the estimator restarts
    # on the new value), an engage waits until the estimate has been consistent this long
    estimate_settle_s: float = num(1.0, positive=True, max=60.0)


@dataclass(frozen=True)
class EstimatorConfig:
    """Left to the estimator's author: add one line per parameter with its check, e.g.
    `pose_noise_m: float = num(0.02, min=0.0)`; until then the table accepts no keys."""


@dataclass(frozen=True)
class LogConfig:
    enabled: bool = boolean(True)
    directory: str = string("logs")
    queue_size: int = integer(4096, min=16, max=1_000_000)
    flush_interval_s: float = num(1.0, positive=True, max=60.0)
    chunk_size: int = integer(1 << 20, min=1024, max=64 << 20)
    compression: str = choice("zstd", ("zstd", "lz4", "none"))
    fsync: bool = boolean(False)   # fsync on each flush: survives a power cut, costs disk writes


@dataclass(frozen=True)
class FoxgloveConfig:
    """The live view (relsvc/io/live.py): a Foxglove WebSocket server with the log's channels."""
    listen: str = listen_address("")             # "" off; "[HOST:]PORT", e.g. "127.0.0.1:8765"
    rate_hz: float = num(20.0, positive=True, max=1000.0)   # tick records sent (decimated)
    queue_size: int = integer(256, min=8, max=100_000)      # the loop's hand-off; full: dropped, counted


@dataclass(frozen=True)
class Config:
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    log: LogConfig = field(default_factory=LogConfig)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)

    def to_dict(self) -> dict:
        """Plain TOML/JSON-shaped dict: lists for vectors, tables for maps."""
        out = {}
        for sec in dataclasses.fields(self):
            obj = getattr(self, sec.name)
            d = {}
            for f in dataclasses.fields(obj):
                d[f.name] = _plain(f, getattr(obj, f.name))
            out[sec.name] = d
        return out


def _plain(f, v):
    if f.metadata.get("table"):
        return {k: _plain_value(x) for k, x in v}      # a table stored as (key, value) pairs
    return _plain_value(v)


def _plain_value(v):
    if isinstance(v, tuple):
        return [_plain_value(x) for x in v]
    return v


SECTIONS = {f.name: f.default_factory for f in dataclasses.fields(Config)}


def _section(name: str, cls, raw) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(name, f"expected a table, got {_fmt(raw)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kw = {}
    for k, v in raw.items():
        if k not in fields:
            known = ", ".join(fields) if fields else "none yet"
            raise ConfigError(f"{name}.{k}", f"unknown key (known keys: {known})")
        kw[k] = fields[k].metadata["check"](f"{name}.{k}", v)
    return cls(**kw)


def from_dict(d: dict) -> Config:
    """A Config from a TOML-shaped dict; every key and value is checked."""
    if not isinstance(d, dict):
        raise ConfigError("", "expected a table at the top level")
    kw = {}
    for name, raw in d.items():
        if name == "plant":     # the simulated world (sim/plant.py), never the controller's
            raise ConfigError(name, "the simulated vehicle is no part of the daemon's configuration: "
                                    "give a [plant] file to relsvc sim, dry-run or tools/table1.py as --plant")
        if name not in SECTIONS:
            raise ConfigError(name, f"unknown section (known sections: {', '.join(SECTIONS)})")
        kw[name] = _section(name, SECTIONS[name], raw)
    cfg = Config(**kw)
    _cross_checks(cfg)
    return cfg


def _cross_checks(cfg: Config) -> None:
    if cfg.zenoh.mode == "client" and not cfg.zenoh.connect and not cfg.zenoh.multicast_scouting:
        raise ConfigError("zenoh.connect", "client mode needs at least one endpoint (or multicast_scouting = true)")
    if cfg.foxglove.rate_hz > cfg.controller.rate_hz:
        raise ConfigError("foxglove.rate_hz", f"expected at most the control rate ({cfg.controller.rate_hz} Hz)")
    c = cfg.controller
    if c.guard_window_s < 2.0 / c.rate_hz:
        raise ConfigError("controller.guard_window_s", f"expected at least two control periods ({2.0 / c.rate_hz} s)")
    if c.guard_settle_s < c.guard_window_s:
        raise ConfigError("controller.guard_settle_s",
                          f"expected at least guard_window_s ({c.guard_window_s} s): the detector needs "
                          "that long to judge a new Mbar")
    if cfg.failsafe.telemetry_timeout_s < 1.0 / cfg.controller.rate_hz:
        raise ConfigError("failsafe.telemetry_timeout_s",
                          f"expected at least one control period ({1.0 / cfg.controller.rate_hz} s)")


def loads(text: str, source: str = "<string>") -> Config:
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("", f"{source}: not valid TOML: {e}") from None
    except ValueError as e:         # an integer literal longer than int() reads (4300 digits)
        raise ConfigError("", f"{source}: not valid TOML: {e}") from None
    except RecursionError:          # tomllib recurses per nested array or inline table
        raise ConfigError("", f"{source}: not valid TOML: arrays or tables nested too deeply") from None
    return from_dict(d)


def load(path: str | Path | None = None) -> Config:
    """The configuration in `path` (None: all defaults)."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError("", f"{p}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError("", f"{p}: not UTF-8 text") from None
    return loads(text, str(p))


def writable_directory(path: str) -> str | None:
    """Why a log directory cannot be used (None: it can): it, or the nearest existing parent
    it would be created in, must be a directory this process may write into."""
    p = Path(path).expanduser()
    probe = p
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        return f"{probe} is not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe} is not writable" if probe == p else f"cannot create {p}: {probe} is not writable"
    return None


def preflight(cfg: Config) -> None:
    """What `relsvc run` needs beyond a valid file (`relsvc config check` asks the same): a
    reference the vehicle can fly (ReferenceConfig.checked; not a parse rule, so a log whose
    reference is beyond today's limits still replays) and a writable log directory when
    logging. ConfigError naming the key."""
    cfg.reference.checked(None, None, cfg.failsafe.max_relative_distance_m)
    if cfg.log.enabled:
        why = writable_directory(cfg.log.directory)
        if why:
            raise ConfigError("log.directory", why)


@dataclass(frozen=True)
class CheckReport:
    path: str
    ok: bool
    error: str | None = None
    config: Config | None = None
    margin: float | None = None          # ||I - M^-1 Mbar||_2, eq. (38)
    notes: tuple = ()

    @property
    def theorem1_holds(self) -> bool:
        return self.margin is not None and self.margin < 1.0

    def text(self) -> str:
        if not self.ok:
            return f"{self.path}: INVALID\n  {self.error}"
        c = self.config
        lines = [f"{self.path}: valid",
                 f"  Theorem 1 (eq. 38): ||I - M^-1 Mbar||_2 = {self.margin:.4f} "
                 f"{'< 1: holds' if self.theorem1_holds else '>= 1: DOES NOT HOLD'}",
                 f"    M    = {list(c.model.M)}",
                 f"    Mbar = {list(c.controller.Mbar)}"]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def check(path: str | Path | None) -> CheckReport:
    """Validate a file and evaluate Theorem 1's condition for the configured model
    (`relsvc config check FILE`). Never raises for a bad file: the report says why."""
    from relsvc.core.tdc import theorem1_margin
    name = "<defaults>" if path is None else str(path)
    try:
        cfg = load(path)
        preflight(cfg)
    except ConfigError as e:
        return CheckReport(name, False, str(e))
    margin = theorem1_margin(np.diag(cfg.model.M), np.array(cfg.controller.Mbar))
    notes = []
    period = 1.0 / cfg.controller.rate_hz
    if not math.isclose(cfg.controller.L_s, period, rel_tol=1e-9):
        notes.append(f"controller.L_s = {cfg.controller.L_s} s differs from the control period "
                     f"1/rate_hz = {period} s; the paper sets L to the period")
    if margin >= 1.0:
        big = [i for i in range(6) if cfg.controller.Mbar[i] >= 2.0 * cfg.model.M[i]]
        if big:
            notes.append(f"Mbar exceeds 2 M on axes {big}: lower Mbar there")
    return CheckReport(name, True, None, cfg, margin, tuple(notes))
