"""Zenoh adapter: the object's pose in, the daemon's status, liveliness and commands out.

Decode only, no control math, and nothing slow on zenoh's threads: the pose subscriber's
callback decodes and stores the newest sample; the command queryable's callback checks and
enqueues the command and replies; the control loop takes both when it wants (`take_poses()`,
`take_commands()`). A payload that cannot be used is counted under the reason it failed and
dropped; nothing a peer sends can raise into zenoh's threads or the loop.

Pose formats (detected from the sample's encoding, else from the first bytes):
- JSON `{"t_ns": int, "frame": "body"|"world", "p": [x, y, z], "q": [w, x, y, z]}`: `t_ns` is
  when the pose was measured, wall clock (ns since the Unix epoch); "body": C in B, "world": C in
  W; extra keys are ignored.
- ROS 2 geometry_msgs/msg/PoseStamped in CDR (XCDR1, with its 4-byte encapsulation header), as
  zenoh-bridge-ros2dds forwards it (key `diver/pose` for topic /diver/pose) and rmw_zenoh
  publishes it (key `<domain>/diver/pose/geometry_msgs::msg::dds_::PoseStamped_/<type hash>`).
  header.frame_id says body or world through `zenoh.frame_ids`; orientation is (x, y, z, w) on
  the wire and becomes (w, x, y, z). ROS frames follow REP 103/105 (base_link forward-left-up,
  map/odom east-north-up): a frame_id mapped to "body_flu" or "world_enu" is turned into our
  B (forward-right-down) or W (north-east-down) axes on arrival: p' = T p, R' = T R with T the
  fixed rotation between the two conventions; C's own axes are the sender's.

Time rule. The message's stamp is wall-clock time; the controller's clock is the daemon's
monotonic clock. On arrival both clocks are read together (t_rx, wall_rx) and the sample's age
on the wall clock is carried over: t = t_rx - (wall_rx - stamp). This needs the sender's clock
synchronised with ours (same computer, or NTP/chrony on the tether); a stamp more than
`max_future_s` ahead is rejected as "future", one older than `max_age_s` as "stale", and one
slightly ahead (skew within the tolerance) is taken as measured on arrival (t = t_rx). With
`stamp = "receive"` the arrival time is the measurement time (senders without a synced clock).
A sample whose stamp is not newer than the newest accepted one's of its stream, or whose t would
not grow, is rejected as "out_of_order".

Streams. A stream is a key expression and a frame id (a JSON pose's frame): two publishers that
differ in either never reject each other's samples as out of order, and the loop takes every
sample accepted since its last tick (`take_poses()`), whichever stream it is on, so one stream
cannot hide another by publishing just after it. Which stream the object estimate follows is
the estimator's decision (its pose gate, relsvc/core/estimator.py).
"""
from __future__ import annotations

import collections
import json
import logging
import math
import queue
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from relsvc.config import ConfigError, ZenohConfig
from relsvc.core.samples import PoseSample
from relsvc.osthread import NamedThread

import zenoh

log = logging.getLogger("relsvc.zenoh")
MAX_PAYLOAD = 4096              # a pose is < 200 bytes; bigger is not a pose, don't parse it
# zenoh's own limit on a message it reassembles for the daemon's session: anything bigger is
# dropped inside zenoh, fragment by fragment, and never reaches a callback (nor the GIL). One
# zenoh batch (64 KiB): poses and commands are < MAX_PAYLOAD. Only over a network link: shared
# memory (zenoh's default between processes on one host) hands a whole buffer over unchecked,
# so the daemon's session does not take part in it.
RX_MAX_MESSAGE = 65536
MAX_FRAME_ID = 255
MAX_STREAMS = 64                # per-stream order kept for this many (key, frame id) pairs
PENDING = 16                    # accepted poses kept for the loop between two ticks
POSE_STAMPED_TYPE = "geometry_msgs::msg::dds_::PoseStamped_"
# RIHS01 type hash of geometry_msgs/msg/PoseStamped (rosidl type description, SHA-256)
POSE_STAMPED_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
CDR_LE, CDR_BE = b"\x00\x01", b"\x00\x00"

REASONS = ("empty", "too_large", "unknown_format", "malformed", "bad_encapsulation",
           "missing_field", "wrong_type", "wrong_size", "non_finite", "out_of_range",
           "non_unit_quaternion", "bad_frame", "unknown_frame_id", "future", "stale",
           "out_of_order", "internal")


class Reject(Exception):
    """A payload that is not a usable pose; `reason` is one of REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class PoseMessage:
    """A pose as it came off the wire, before the time rule."""
    stamp_ns: int               # wall clock, ns since the epoch
    frame: str                  # "body" | "world"
    p: tuple                    # 3 floats
    q: tuple                    # (w, x, y, z), as sent (not normalised)
    fmt: str                    # "json" | "cdr"
    frame_id: str | None = None


# -- key expressions ----------------------------------------------------------------------------

def ros2_bridge_key(topic: str, namespace: str = "") -> str:
    """zenoh-bridge-ros2dds: the ROS 2 name without its leading '/', under the bridge namespace."""
    name = topic.strip("/")
    ns = namespace.strip("/")
    return f"{ns}/{name}" if ns else name


def rmw_zenoh_key(topic: str, domain: int | str = 0, type_hash: str = POSE_STAMPED_HASH) -> str:
    """rmw_zenoh: <domain>/<name>/<dds type>/<type hash>; '*' as domain or hash subscribes to any."""
    return f"{domain}/{topic.strip('/')}/{POSE_STAMPED_TYPE}/{type_hash}"


# -- encoders (the example publisher, the simulator, tests) ------------------------------------

def encode_pose_json(t_ns: int, frame: str, p, q_wxyz) -> bytes:
    return json.dumps({"t_ns": int(t_ns), "frame": frame, "p": [float(v) for v in p],
                       "q": [float(v) for v in q_wxyz]}, allow_nan=False).encode()


def encode_pose_stamped(t_ns: int, frame_id: str, p, q_wxyz) -> bytes:
    """geometry_msgs/msg/PoseStamped, XCDR1 little endian with its encapsulation header."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    fid = frame_id.encode() + b"\0"
    body = struct.pack("<iII", sec, nanosec, len(fid)) + fid
    body += b"\0" * (-len(body) % 8)            # float64 alignment, counted after the header
    w, x, y, z = (float(v) for v in q_wxyz)
    return CDR_LE + b"\x00\x00" + body + struct.pack("<7d", *(float(v) for v in p), x, y, z, w)


# -- decoders: bytes -> PoseMessage or Reject ---------------------------------------------------

def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def decode_pose_json(buf: bytes) -> PoseMessage:
    try:
        d = json.loads(buf)
    except (ValueError, RecursionError) as e:       # includes invalid UTF-8
        raise Reject("malformed", f"not JSON: {e}") from None
    if not isinstance(d, dict):
        raise Reject("malformed", f"expected a JSON object, got {type(d).__name__}")
    for k in ("t_ns", "frame", "p", "q"):
        if k not in d:
            raise Reject("missing_field", k)
    t, frame, p, q = d["t_ns"], d["frame"], d["p"], d["q"]
    if not isinstance(t, int) or isinstance(t, bool):
        raise Reject("wrong_type", f"t_ns must be an integer (ns), got {type(t).__name__}")
    if not -2**63 <= t < 2**63:         # JSON integers are unbounded: the time rule's float maths is not
        raise Reject("out_of_range", "t_ns beyond a 64-bit integer")
    if not isinstance(frame, str):
        raise Reject("wrong_type", "frame must be a string")
    if frame not in ("body", "world"):
        raise Reject("bad_frame", f"frame must be 'body' or 'world', got {frame[:20]!r}")
    for name, v, n in (("p", p, 3), ("q", q, 4)):
        if not isinstance(v, list) or not all(_is_num(x) for x in v):
            raise Reject("wrong_type", f"{name} must be a list of numbers")
        if len(v) != n:
            raise Reject("wrong_size", f"{name} must have {n} numbers, got {len(v)}")
    try:
        pf = tuple(float(x) for x in p)
        qf = tuple(float(x) for x in q)
    except OverflowError:                           # a huge JSON integer
        raise Reject("non_finite", "number out of float range") from None
    return PoseMessage(t, frame, pf, qf, "json")


def decode_pose_stamped(buf: bytes) -> tuple[int, int, str, tuple, tuple]:
    """(sec, nanosec, frame_id, position xyz, orientation xyzw) of a CDR PoseStamped."""
    if len(buf) < 4:
        raise Reject("wrong_size", f"{len(buf)} bytes")
    head = bytes(buf[:2])
    if head == CDR_LE:
        e = "<"
    elif head == CDR_BE:
        e = ">"
    else:   # XCDR2 (0x0006..0x000b) and anything else: not what ROS 2 PoseStamped travels as
        raise Reject("bad_encapsulation", f"encapsulation {head.hex()}")
    b = memoryview(buf)[4:]
    if len(b) < 12:
        raise Reject("wrong_size", f"{len(buf)} bytes: header truncated")
    sec, nanosec, n = struct.unpack_from(e + "iII", b, 0)
    if n < 1 or n > MAX_FRAME_ID + 1:
        raise Reject("malformed", f"frame_id length {n}")
    if len(b) < 12 + n:
        raise Reject("wrong_size", f"{len(buf)} bytes: frame_id truncated")
    raw = bytes(b[12:12 + n])
    if raw[-1:] != b"\0":
        raise Reject("malformed", "frame_id not NUL-terminated")
    try:
        frame_id = raw[:-1].decode("utf-8")
    except UnicodeDecodeError:
        raise Reject("malformed", "frame_id not UTF-8") from None
    off = 12 + n
    off += -off % 8
    need = off + 56
    # DDS may pad a sample to a multiple of 4; anything more is not this type
    if len(b) < need or len(b) - need > 7:
        raise Reject("wrong_size", f"{len(buf)} bytes, expected {need + 4}")
    vals = struct.unpack_from(e + "7d", b, off)
    if nanosec >= 1_000_000_000:
        raise Reject("out_of_range", f"nanosec {nanosec}")
    return sec, nanosec, frame_id, vals[:3], vals[3:]


# (w, x, y, z) of the fixed rotations T taking ROS axes into ours:
# FLU -> FRD: 180 deg about x, diag(1, -1, -1); ENU -> NED: 180 deg about (1, 1, 0)/sqrt(2),
# [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
_S = math.sqrt(0.5)
_AXES = {"body": ("body", None), "world": ("world", None),
         "body_flu": ("body", (0.0, 1.0, 0.0, 0.0)), "world_enu": ("world", (0.0, _S, _S, 0.0))}


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _qrot(q, v):
    return _qmul(_qmul(q, (0.0, *v)), (q[0], -q[1], -q[2], -q[3]))[1:]


def decode_pose(buf: bytes, encoding: str | None, frame_ids: dict) -> PoseMessage:
    """Either format, chosen by the zenoh encoding when it says, else by the first bytes."""
    if not buf:
        raise Reject("empty")
    if len(buf) > MAX_PAYLOAD:
        raise Reject("too_large", f"{len(buf)} bytes")
    enc = (encoding or "").lower()
    if "json" in enc:
        fmt = "json"
    elif "cdr" in enc:
        fmt = "cdr"
    elif buf.lstrip()[:1] == b"{":
        fmt = "json"
    elif buf[:1] == b"\x00":
        fmt = "cdr"
    else:
        raise Reject("unknown_format", f"encoding {encoding!r}, first byte {buf[:1].hex()}")
    if fmt == "json":
        return decode_pose_json(buf)
    sec, nanosec, frame_id, pos, quat = decode_pose_stamped(buf)
    kind = frame_ids.get(frame_id)
    if kind not in _AXES:
        raise Reject("unknown_frame_id", f"{frame_id[:40]!r} (map it in zenoh.frame_ids)")
    frame, T = _AXES[kind]
    x, y, z, w = quat
    q = (w, x, y, z)
    if T is not None and all(math.isfinite(v) for v in pos + quat):
        pos, q = _qrot(T, pos), _qmul(T, q)     # p' = T p, R' = T R
    return PoseMessage(sec * 1_000_000_000 + nanosec, frame, tuple(pos), q, "cdr", frame_id)


class PoseDecoder:
    """Validation and the time rule; keeps the newest accepted sample and the counters.
    Thread-safe; `on_payload` is what the zenoh callback calls."""

    def __init__(self, cfg: ZenohConfig, mono: Callable[[], float] = time.monotonic,
                 wall_ns: Callable[[], int] = time.time_ns):
        self.cfg = cfg
        self._frame_ids = dict(cfg.frame_ids)
        self._mono = mono
        self._wall_ns = wall_ns
        self._lock = threading.Lock()
        self._latest: PoseSample | None = None
        self._last: dict[str, tuple[float, int]] = {}   # stream -> (t, stamp) of its newest
        self._pending: collections.deque = collections.deque(maxlen=PENDING)
        self._pending_dropped = 0
        self._accepted = 0
        self._by_format = {"json": 0, "cdr": 0}
        self._rejected = {r: 0 for r in REASONS}
        self._last_reject: str | None = None

    def on_payload(self, buf: bytes, encoding: str | None = None, key: str = "") -> PoseSample | None:
        """`key`: the key expression the sample came on (with the frame id, its stream)."""
        t_rx = self._mono()
        wall_rx = self._wall_ns()
        try:
            msg = decode_pose(buf, encoding, self._frame_ids)
            sample = self._check(msg, t_rx, wall_rx)
        except Reject as r:
            self._count(r.reason, str(r))
            return None
        except Exception as e:          # a decoder bug must not reach zenoh's thread
            self._count("internal", f"{type(e).__name__}: {e}")
            return None
        stream = f"{key}#{msg.frame if msg.frame_id is None else msg.frame_id}"
        with self._lock:
            # newest of its stream by the sender's stamp; and t must grow too (an estimator
            # divides by it)
            last = self._last.get(stream)
            if last is not None and (sample.t <= last[0] or (
                    self.cfg.stamp == "sender" and msg.stamp_ns <= last[1])):
                self._rejected["out_of_order"] += 1
                self._last_reject = "out_of_order: not newer than the newest accepted sample of its stream"
                return None
            if last is None and len(self._last) >= MAX_STREAMS:
                del self._last[next(iter(self._last))]      # the longest-known stream
            self._last[stream] = (sample.t, msg.stamp_ns)
            if self._latest is None or sample.t > self._latest.t:
                self._latest = sample
            if len(self._pending) == PENDING:
                self._pending_dropped += 1
            self._pending.append(sample)
            self._accepted += 1
            self._by_format[msg.fmt] += 1
        return sample

    def _count(self, reason: str, text: str) -> None:
        with self._lock:
            self._rejected[reason] += 1
            self._last_reject = text[:200]

    def _check(self, m: PoseMessage, t_rx: float, wall_rx: int) -> PoseSample:
        cfg = self.cfg
        if not all(math.isfinite(v) for v in m.p + m.q):
            raise Reject("non_finite", "p or q")
        if math.sqrt(sum(v * v for v in m.p)) > cfg.max_position_m:
            raise Reject("out_of_range", f"|p| beyond {cfg.max_position_m} m")
        nq = math.sqrt(sum(v * v for v in m.q))
        if abs(nq - 1.0) > cfg.quat_norm_tol:
            raise Reject("non_unit_quaternion", f"|q| = {nq:.6g}")
        if cfg.stamp == "receive":
            t = t_rx
        else:
            age_ns = wall_rx - m.stamp_ns
            if age_ns < -cfg.max_future_s * 1e9:
                raise Reject("future", f"stamp {-age_ns / 1e9:.3f} s ahead of our clock")
            if age_ns > cfg.max_age_s * 1e9:
                raise Reject("stale", f"stamp {age_ns / 1e9:.3f} s old on arrival")
            t = t_rx - max(age_ns, 0) * 1e-9
        q = np.array(m.q) / nq          # renormalised within the tolerance
        return PoseSample(t=t, t_rx=t_rx, frame=m.frame, p=np.array(m.p), q=q)

    def latest(self) -> PoseSample | None:
        """The newest accepted sample of any stream."""
        return self._latest             # one reference read: atomic

    def take(self) -> tuple[PoseSample, ...]:
        """Every sample accepted since the last call, oldest arrival first (never blocks long:
        the zenoh callback holds the lock only to append)."""
        if not self._pending:           # the usual tick: nothing new, no lock
            return ()
        with self._lock:
            out = tuple(self._pending)
            self._pending.clear()
        return out

    def counters(self) -> dict:
        with self._lock:
            return {"accepted": self._accepted, "by_format": dict(self._by_format),
                    "streams": len(self._last), "pending_dropped": self._pending_dropped,
                    "rejected": {k: v for k, v in self._rejected.items() if v},
                    "rejected_total": sum(self._rejected.values()),
                    "last_reject": self._last_reject}


# -- commands -----------------------------------------------------------------------------------

COMMANDS = ("engage", "disengage", "reference")


@dataclass(frozen=True)
class Command:
    id: int
    cmd: str                    # "engage" | "disengage" | "reference"
    t_rx: float                 # daemon monotonic clock [s]
    kind: str | None = None     # reference kind (cmd "reference")
    params: dict = field(default_factory=dict)
    reference: Any = None       # the trajectory object built from kind + params (checked)


# -- sessions -----------------------------------------------------------------------------------

class ZenohError(RuntimeError):
    pass


def session_config(cfg: ZenohConfig) -> "zenoh.Config":
    """zenoh's configuration: `config_file` (if any) with relsvc's keys applied over it. Without
    a file the endpoints are relsvc's alone (none: zenoh's default peer would listen on every
    interface)."""
    if cfg.config_file:
        try:
            c = zenoh.Config.from_file(cfg.config_file)
        except Exception as e:
            raise ZenohError(f"zenoh.config_file: cannot use {cfg.config_file!r}: "
                             f"{str(e).splitlines()[0][:300]}") from None
    else:
        c = zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    for key, eps in (("connect/endpoints", cfg.connect), ("listen/endpoints", cfg.listen)):
        if eps or not cfg.config_file:
            c.insert_json5(key, json.dumps(list(eps)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    c.insert_json5("transport/link/rx/max_message_size", json.dumps(RX_MAX_MESSAGE))
    c.insert_json5("transport/shared_memory/enabled", "false")
    return c


_LOOPBACK = ("127.", "localhost", "[::1]", "::1")


def _endpoints(c: "zenoh.Config", key: str, mode: str) -> list[str]:
    """A config's endpoints (a list, or zenoh's per-mode table {peer: [...], ...})."""
    try:
        v = json.loads(c.get_json(key))
    except Exception:
        return []
    if isinstance(v, dict):
        v = v.get(mode, [])
    return [e for e in v if isinstance(e, str)] if isinstance(v, list) else []


def _get(c: "zenoh.Config", key: str):
    try:
        return json.loads(c.get_json(key))
    except Exception:
        return None


def exposure_warning(c: "zenoh.Config", mode: str) -> str | None:
    """One line when the session listens beyond loopback and a peer needs no credentials to be
    heard there: not mutual TLS on that endpoint, no user-password authentication."""
    authenticated_by_password = bool(_get(c, "transport/auth/usrpwd/dictionary_file"))
    mtls = _get(c, "transport/link/tls/enable_mtls") is True
    open_eps = []
    for ep in _endpoints(c, "listen/endpoints", mode):
        proto, _, addr = ep.partition("/")
        if addr.startswith(_LOOPBACK):
            continue
        if authenticated_by_password or (mtls and proto in ("tls", "quic")):
            continue
        open_eps.append(ep)
    if not open_eps:
        return None
    return (f"zenoh listens on {', '.join(open_eps)} without authentication: anyone on that network "
            "can command the vehicle and publish poses (set [zenoh] config_file, see config/zenoh/)")


_log_init = False


def open_session(cfg: ZenohConfig) -> "zenoh.Session":
    global _log_init
    if not _log_init:
        zenoh.init_log_from_env_or("error")
        _log_init = True
    c = session_config(cfg)
    warning = exposure_warning(c, cfg.mode)
    if warning:
        log.warning(warning)
    try:
        return zenoh.open(c)
    except Exception as e:
        raise ZenohError(f"zenoh: cannot open a {cfg.mode} session (listen {list(cfg.listen)}, "
                         f"connect {list(cfg.connect)}): {e}") from None


def _status_json(d: dict) -> bytes:
    from relsvc.logs.encode import encode      # the same JSON rules as the log (NaN -> null)
    return encode(d)[0]


class CommandLimiter:
    """Token buckets: `rate_hz` commands a second with bursts of `burst`, one bucket per
    (sender, command) and one for every sender together. The sender is the query's source id
    when its sender declares one (zenoh-python's Query.source_info; a get() sends none by
    default, and nothing authenticates it: that is the [zenoh] access control's job), else
    "unknown". At most MAX_SENDERS buckets are kept (the least recently used go), so senders
    that invent ids cannot grow the daemon's memory; the shared bucket still bounds them."""
    MAX_SENDERS = 64

    def __init__(self, rate_hz: float, burst: int):
        self.rate = float(rate_hz)
        self.burst = float(burst)
        self._buckets: dict = {}        # key -> (tokens, t); insertion order = least recent first

    def _take(self, key, now: float, cost: float) -> bool:
        tokens, t = self._buckets.pop(key, (self.burst, now))
        tokens = min(self.burst, tokens + (now - t) * self.rate)
        ok = tokens >= 1.0
        self._buckets[key] = (tokens - cost if ok else tokens, now)
        return ok

    def allow(self, sender: str, cmd: str, now: float) -> bool:
        """Whether a command may pass now (both its sender's bucket and the shared one have a
        token; a refused command costs neither)."""
        key = (sender, cmd)
        if not self._take(key, now, 0.0) or not self._take(None, now, 0.0):
            return False
        self._take(key, now, 1.0)
        self._take(None, now, 1.0)
        while len(self._buckets) > self.MAX_SENDERS + 1:
            oldest = next(k for k in self._buckets if k is not None)
            del self._buckets[oldest]
        return True


def query_sender(query) -> str:
    """The sender a query declares (its source entity's zenoh id), or "unknown"."""
    try:
        si = query.source_info
        sid = None if si is None else si.source_id
        return "unknown" if sid is None else str(sid.zid)
    except Exception:
        return "unknown"


class ZenohLink:
    """The daemon's zenoh side. open() declares: a subscriber per pose key, a publisher on the
    status key fed by a thread at status_hz, a liveliness token, and the command queryable.
    `reference` (a config.ReferenceConfig) lets the queryable check reference selections, and
    refuse a reference that goes beyond `max_distance_m` (failsafe.max_relative_distance_m) or
    the reference's speed and acceleration limits. Commands other than disengage are
    rate-limited (CommandLimiter, zenoh.command_rate_hz and command_burst)."""

    def __init__(self, cfg: ZenohConfig, reference=None, *, max_distance_m: float = math.inf,
                 mono: Callable[[], float] = time.monotonic, command_queue: int = 32):
        self.cfg = cfg
        self._reference = reference
        self._max_distance_m = max_distance_m
        self._limiter = CommandLimiter(cfg.command_rate_hz, cfg.command_burst)
        self._mono = mono
        self.poses = PoseDecoder(cfg, mono=mono)
        self._cmds: queue.Queue = queue.Queue(maxsize=command_queue)
        self._cmd_lock = threading.Lock()
        self._cmd_id = 0
        self._cmd_counts = {"accepted": 0, "refused": 0, "rate_limited": 0}
        self._status: dict | None = None
        self._status_new = threading.Event()
        self._status_sent = 0
        self._status_errors = 0
        self._stop = threading.Event()
        self._session = None
        self._entities: list = []
        self._thread: threading.Thread | None = None

    # lifecycle
    def open(self) -> "ZenohLink":
        s = open_session(self.cfg)
        self._session = s
        try:
            for key in self.cfg.pose_keys:
                self._entities.append(s.declare_subscriber(key, self._on_pose))
            self._pub = s.declare_publisher(self.cfg.status_key, encoding=zenoh.Encoding.APPLICATION_JSON)
            self._entities.append(self._pub)
            self._entities.append(s.liveliness().declare_token(self.cfg.liveliness_key))
            self._entities.append(s.declare_queryable(self.cfg.cmd_key, self._on_query))
        except Exception as e:
            s.close()
            self._session = None
            raise ZenohError(f"zenoh: cannot declare the daemon's keys: {e}") from None
        self._thread = NamedThread(target=self._status_loop, name="relsvc-status", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._status_new.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._session is not None:
            for e in reversed(self._entities):
                try:
                    e.undeclare()
                except Exception:
                    pass
            self._entities.clear()
            self._session.close()
            self._session = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    @property
    def session(self):
        return self._session

    # pose in (zenoh thread)
    def _on_pose(self, sample) -> None:
        try:
            n = len(sample.payload)
            if n > MAX_PAYLOAD:         # by its length: a big payload is never copied
                self.poses._count("too_large", f"too_large: {n} bytes")
                return
            buf = sample.payload.to_bytes()
            enc = str(sample.encoding)
            key = str(sample.key_expr)
        except Exception as e:
            self.poses._count("internal", f"{type(e).__name__}: {e}")
            return
        self.poses.on_payload(buf, enc, key)

    def latest_pose(self) -> PoseSample | None:
        return self.poses.latest()

    def take_poses(self) -> tuple[PoseSample, ...]:
        return self.poses.take()

    # status out
    def set_status(self, status: dict) -> None:
        """The loop hands the newest status; the status thread publishes it at status_hz.
        Do not change the dict afterwards (hand a new one each time)."""
        self._status = status
        self._status_new.set()

    def _status_loop(self) -> None:
        """Publishes each status as it is handed over (the loop hands one every few ticks, right
        after a tick: the encoding then runs while the loop sleeps, where a timer of its own
        fired at random phase and took the GIL from ticks), and the last one again every
        1 / status_hz when none comes (a stalled loop still shows its last state)."""
        period = 1.0 / self.cfg.status_hz
        while not self._stop.is_set():
            self._status_new.wait(period)
            self._status_new.clear()
            st = self._status
            if st is not None and not self._stop.is_set():
                try:
                    self._pub.put(_status_json(st))
                    self._status_sent += 1
                except Exception:       # a closed session at shutdown, or an unencodable dict
                    self._status_errors += 1

    # commands (zenoh thread): check, enqueue, reply
    def _on_query(self, query) -> None:
        try:
            reply = self._command(query)
        except Exception as e:          # never let a peer's request raise into zenoh
            reply = {"accepted": False, "error": f"internal error: {type(e).__name__}: {e}"}
        with self._cmd_lock:
            self._cmd_counts["accepted" if reply.get("accepted") else "refused"] += 1
            if reply.get("rate_limited"):
                self._cmd_counts["rate_limited"] += 1
        try:
            query.reply(query.key_expr, json.dumps(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:
            pass

    def _command(self, query) -> dict:
        t_rx = self._mono()
        req: dict = {}
        payload = query.payload
        if payload is not None and len(payload) > 0:
            if len(payload) > MAX_PAYLOAD:
                return {"accepted": False, "error": f"request too large ({len(payload)} bytes)"}
            raw = payload.to_bytes()
            try:
                req = json.loads(raw)
            except (ValueError, RecursionError) as e:      # RecursionError: nested too deep
                return {"accepted": False, "error": f"request is not JSON: {type(e).__name__}: {e}"}
            if not isinstance(req, dict):
                return {"accepted": False, "error": "request must be a JSON object like {\"cmd\": \"engage\"}"}
        else:       # selector parameters: relsvc/cmd?cmd=reference;kind=hold
            params = query.parameters
            for k in ("cmd", "kind"):
                v = params.get(k)
                if v is not None:
                    req[k] = v
        cmd = req.get("cmd")
        if cmd not in COMMANDS:
            return {"accepted": False,
                    "error": f"unknown command {cmd!r}; expected one of {', '.join(COMMANDS)}"}
        if cmd != "disengage":          # handing the vehicle back is never refused
            with self._cmd_lock:
                ok = self._limiter.allow(query_sender(query), cmd, t_rx)
            if not ok:
                return {"accepted": False, "rate_limited": True,
                        "error": f"{cmd}: too many commands (limit {self.cfg.command_rate_hz:g}/s, "
                                 f"burst {self.cfg.command_burst}: zenoh.command_rate_hz, command_burst)"}
        kind, params, ref = None, {}, None
        if cmd == "reference":
            kind = req.get("kind")
            params = req.get("params", {})
            if not isinstance(kind, str):
                return {"accepted": False, "error": "reference: 'kind' is required (petal, hold, circle)"}
            if not isinstance(params, dict):
                return {"accepted": False, "error": "reference: 'params' must be an object"}
            if self._reference is not None:
                try:
                    ref = self._reference.checked(kind, params, self._max_distance_m)
                except ConfigError as e:
                    return {"accepted": False, "error": str(e)}
        with self._cmd_lock:
            self._cmd_id += 1
            c = Command(self._cmd_id, cmd, t_rx, kind, params, ref)
            try:
                self._cmds.put_nowait(c)
            except queue.Full:
                return {"accepted": False, "error": f"busy: {self._cmds.qsize()} commands waiting for the loop"}
        out = {"accepted": True, "id": c.id, "cmd": cmd,
               "note": "queued for the control loop; its outcome shows in the status"}
        if kind is not None:
            out["kind"] = kind
        return out

    def take_commands(self) -> list[Command]:
        """Every command queued since the last call, oldest first (never blocks)."""
        if not self._cmds.queue:        # the usual tick: nothing queued, no lock, no exception
            return []
        out = []
        while True:
            try:
                out.append(self._cmds.get_nowait())
            except queue.Empty:
                return out

    def counters(self) -> dict:
        with self._cmd_lock:
            cmds = dict(self._cmd_counts)
        return {"pose": self.poses.counters(), "commands": cmds, "status_sent": self._status_sent,
                "status_errors": self._status_errors}


class PosePublisher:
    """Publishes object poses the way the recognition module does: JSON on relsvc/object/pose,
    or a ROS 2 PoseStamped in CDR (then the key decides: a bridge or rmw_zenoh key)."""

    def __init__(self, session, key: str = "relsvc/object/pose", fmt: str = "json",
                 frame_ids: dict | None = None):
        if fmt not in ("json", "cdr"):
            raise ValueError(f"fmt must be 'json' or 'cdr', got {fmt!r}")
        self.fmt = fmt
        self.key = key
        # REP 105's names for forward-right-down and north-east-down: no conversion needed
        self._frame_ids = frame_ids or {"body": "base_link_frd", "world": "map_ned"}
        enc = zenoh.Encoding.APPLICATION_JSON if fmt == "json" else \
            zenoh.Encoding.APPLICATION_CDR.with_schema("geometry_msgs/msg/PoseStamped")
        self._pub = session.declare_publisher(key, encoding=enc, express=True)

    def put(self, t_ns: int, frame: str, p, q_wxyz) -> None:
        if frame not in ("body", "world"):
            raise ValueError(f"frame must be 'body' or 'world', got {frame!r}")
        if self.fmt == "json":
            data = encode_pose_json(t_ns, frame, p, q_wxyz)
        else:
            data = encode_pose_stamped(t_ns, self._frame_ids[frame], p, q_wxyz)
        self._pub.put(data)

    def close(self) -> None:
        self._pub.undeclare()
