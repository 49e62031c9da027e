"""The daemon's MAVLink link to ArduSub: telemetry in, pilot input out.

Decode and encode only, no control math (that is relsvc/core's; tests/test_layering.py). One I/O
thread per link reads the transport, decodes with pymavlink's MAVLink 2 codec, stores the newest
sample of each kind and does the protocol's housekeeping (1 Hz HEARTBEAT, message-interval
requests with their COMMAND_ACKs, reconnects, the "is ArduSub ignoring us" check). The 100 Hz
loop reads the newest samples as plain attributes (one reference assignment each, atomic under
the GIL) and sends commands through non-blocking writes: a write that would block is dropped and
counted, never waited for.

Facts from docs/ardusub.md:
- sec. 5 / 8: ArduSub's HEARTBEAT is type 12 (SUBMARINE), autopilot 3 (ARDUPILOTMEGA),
  component 1; base_mode bit 128 is "armed"; custom_mode is the mode number.
- sec. 8: SET_MESSAGE_INTERVAL is accepted for ATTITUDE, ATTITUDE_QUATERNION,
  LOCAL_POSITION_NED and SERVO_OUTPUT_RAW down to 4000 us; NAMED_VALUE_FLOAT (PilotGain) is
  DENIED and follows the extended-status stream, so that one is asked for with
  REQUEST_DATA_STREAM(EXTENDED_STATUS). Intervals are lost when the autopilot reboots: the link
  notices a reboot (time_boot_ms going backwards) and asks again.
- sec. 1 / 2 / 8: MANUAL_CONTROL and RC_CHANNELS_OVERRIDE are dropped silently unless their
  sender's system id is ArduSub's GCS id (SYSID_MYGCS up to 4.6, MAV_GCS_SYSID from 4.7,
  default 255) and, for MANUAL_CONTROL, target == SYSID_THISMAV / MAV_SYSID. The link detects
  the symptom (commands sent while armed, SERVO_OUTPUT_RAW stays neutral) and says which
  parameter to set.
- sec. 1 / 8: the pilot gain in force is published as NAMED_VALUE_FLOAT "PilotGain"; a changed
  JS_GAIN_DEFAULT only applies after a reboot, so the allocation must use this value.
- sec. 9: the MAVLink 2 codec is imported explicitly (pymavlink.dialects.v20), so MAVLINK20 in
  the environment does not matter here; it is still set for any later `pymavlink.mavutil`
  import in this process (mavutil picks its dialect once, at first import).

Clock rule (time_boot_ms -> the daemon's monotonic clock): for every accepted stamped message,
offset_k = t_rx_k - time_boot_ms_k / 1000. The offset in use is the running minimum of offset_k
(the least-delayed message is the best estimate of the clocks' difference), allowed to creep
upwards by DRIFT_PPM of elapsed time so that an autopilot crystal running slow against ours is
followed; a reboot (time_boot_ms back by more than 1 s) restarts the estimate. A sample's time
is t = time_boot_ms / 1000 + offset <= t_rx. The error is the minimum transport delay plus the
1 ms truncation of time_boot_ms, i.e. about 1 ms on a local link.
"""
from __future__ import annotations

import errno
import math
import numbers
import os
import select
import socket
import struct
import termios
import threading
import time
from collections import deque
from dataclasses import dataclass


os.environ.setdefault("MAVLINK20", "1")   # reference sec. 9, for any mavutil import after this one
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from relsvc.config import ConfigError, parse_connection  # noqa: E402
from relsvc import mavlink_signing as signing  # noqa: E402

from relsvc.core.samples import AttitudeSample, PositionSample, attitude_from_euler  # noqa: E402
from relsvc.osthread import NamedThread  # noqa: E402

MAV_TYPE_SUBMARINE = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

# ArduSub mode numbers (reference sec. 5, AP ArduSub/mode.h)
SUB_MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7,
             "SURFACE": 9, "POSHOLD": 16, "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21}
SUB_MODE_NAMES = {v: k for k, v in SUB_MODES.items()}

MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                    4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}

MAV_DATA_STREAM_EXTENDED_STATUS = 2

DRIFT_PPM = 200.0           # allowed upward creep of the clock offset (see the module docstring)
REBOOT_BACKSTEP_MS = 1000   # time_boot_ms going back by more than this is a reboot
# ATTITUDE and ATTITUDE_QUATERNION carry the same AHRS estimate, each on its own schedule (its
# own deferred-message bucket: ATTITUDE at 10 Hz, the quaternion at 50). Fed both, the
# estimator (tuned for one stream at telemetry_rate_hz) got an extra sample a few ms after a
# quaternion whenever the buckets' phases put the two in different ticks: 53-60 samples/s in
# six of ten noisy 60 s dry runs, roll RMSE 0.45-0.92 deg there against 0.45-0.62 at 50/s. With
# the quaternion alone, four runs: 50.0/s, roll 0.46-0.49 deg (offline 0.39). So the quaternion
# stream is the control input; ATTITUDE stands in only when no quaternion has come for this
# long (or three of its periods).
ATTITUDE_FALLBACK_S = 0.1
UINT32 = 1 << 32

# channels that ArduSub's MANUAL mode turns into motor output on both frames; ch1 (pitch) is
# left out because the standard BlueROV2 (vectored, 6 motors) has no pitch thruster (sec. 8)
_RC_ACTIVE_CHANNELS = (1, 2, 3, 4, 5)      # 0-based: roll, throttle, yaw, forward, lateral

# read once the autopilot is found, to say before arming whether ArduSub will take our input
# (sec. 1: 4.7 names first; SYSID_MYGCS up to 4.6; a firmware has one or the other)
CHECKED_PARAMS = ("MAV_GCS_SYSID", "MAV_GCS_SYSID_HI", "SYSID_MYGCS", "MAV_SYSID", "SYSID_THISMAV",
                  "JS_GAIN_DEFAULT", "FS_PILOT_INPUT", "FS_PILOT_TIMEOUT")
PARAM_ATTEMPTS = 3


class LinkError(RuntimeError):
    """A helper (arm, set_mode, ...) could not do what was asked; the message says why."""


# -- samples that are not in relsvc.core.samples ------------------------------------------------

@dataclass(frozen=True)
class VehicleStatus:
    """From the autopilot's HEARTBEAT."""
    t_rx: float
    armed: bool
    custom_mode: int
    mode: str                   # name from SUB_MODES, or "MODE<n>" for an unknown number
    base_mode: int
    system_status: int          # MAV_STATE: 3 standby, 4 active, 5 critical (a failsafe)


@dataclass(frozen=True)
class ServoSample:
    """SERVO_OUTPUT_RAW port 0: servo1..16 PWMs [us]."""
    t: float
    t_rx: float
    pwm_us: tuple


@dataclass(frozen=True)
class GainSample:
    """NAMED_VALUE_FLOAT "PilotGain": the joystick gain ArduSub applies to MANUAL_CONTROL."""
    t: float
    t_rx: float
    value: float


@dataclass(frozen=True)
class SentCommand:
    """The last pilot-input command that left, and when: t_sent on the link's (monotonic) clock,
    for the tick-to-send latency; t_sent_wall_ns the wall clock, for the log."""
    t_sent: float
    kind: str                   # "MANUAL_CONTROL" | "RC_CHANNELS_OVERRIDE"
    values: tuple
    t_sent_wall_ns: int = 0


# -- the clock rule -----------------------------------------------------------------------------

class BootClock:
    """time_boot_ms -> local monotonic seconds; the rule is in the module docstring."""

    def __init__(self, drift_ppm: float = DRIFT_PPM):
        self.drift = drift_ppm * 1e-6
        self.offset: float | None = None
        self._t_last: float = 0.0
        self._boot_ms_last: int = -1
        self.reboots = 0

    def to_local(self, boot_ms: int, t_rx: float) -> float:
        if self._boot_ms_last >= 0 and boot_ms < self._boot_ms_last - REBOOT_BACKSTEP_MS:
            self.offset = None
            self._boot_ms_last = -1
            self.reboots += 1
        cand = t_rx - boot_ms * 1e-3
        if self.offset is None:
            self.offset = cand
        else:
            crept = self.offset + self.drift * max(0.0, t_rx - self._t_last)
            self.offset = min(crept, cand)
        self._t_last = t_rx
        self._boot_ms_last = max(self._boot_ms_last, boot_ms)
        return boot_ms * 1e-3 + self.offset

    def boot_ms_now(self, t_local: float) -> float | None:
        return None if self.offset is None else (t_local - self.offset) * 1e3


# -- transports ---------------------------------------------------------------------------------

class _Transport:
    """Non-blocking byte transport. write() never blocks: False means dropped (reason in
    last_drop). Stream transports keep a partly written message's tail so the stream stays
    framed, and drop whole new messages while that tail is pending."""
    stream = False

    def __init__(self):
        self.fd: int | None = None
        self.tail = b""
        self.last_drop = ""

    def fileno(self):
        return self.fd

    @property
    def connected(self) -> bool:
        return self.fd is not None

    def maintain(self, now: float) -> None:
        """Reconnect if needed (called from the I/O thread only)."""

    def _raw_write(self, buf: bytes) -> int:
        raise NotImplementedError

    def write(self, buf: bytes) -> bool:
        if self.fd is None:
            self.last_drop = "not_connected"
            return False
        if self.tail and not self.flush():
            self.last_drop = "would_block"
            return False
        try:
            n = self._raw_write(buf)
        except (BlockingIOError, InterruptedError):
            self.last_drop = "would_block"
            return False
        except OSError as e:
            self.last_drop = "os_error"
            self._on_error(e)
            return False
        if n is None:
            return False
        if n < len(buf):
            if not self.stream:
                self.last_drop = "truncated"
                return False
            self.tail = bytes(buf[n:])
        return True

    def flush(self) -> bool:
        """Push a pending tail; True when nothing is left."""
        if not self.tail or self.fd is None:
            self.tail = b"" if self.fd is None else self.tail
            return not self.tail
        try:
            n = self._raw_write(self.tail)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as e:
            self._on_error(e)
            return False
        self.tail = self.tail[n:]
        return not self.tail

    def _on_error(self, e: OSError) -> None:
        pass

    def read(self) -> bytes | None:
        """Bytes available now (b"" if none); None when a stream closed."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _Udp(_Transport):
    """udpin: bind and answer the last sender; udpout: send to a fixed address, take replies."""

    def __init__(self, host: str, port: int, bind: bool):
        super().__init__()
        info = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)[0]
        self.sock = socket.socket(info[0], socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if bind:
            self.sock.bind(info[4])
            self.peer = None
        else:
            self.peer = info[4]
        self.bind = bind
        self.sock.setblocking(False)
        self.fd = self.sock.fileno()

    def _raw_write(self, buf):
        if self.peer is None:
            self.last_drop = "no_peer"      # udpin: nobody has talked to us yet
            return None
        return self.sock.sendto(buf, self.peer)

    def read(self):
        """A list of datagrams: MAVLink over UDP puts whole frames in each one, so the
        decoder restarts at every datagram boundary (a cut frame cannot eat the next one)."""
        chunks = []
        for _ in range(64):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break       # e.g. ECONNREFUSED from an ICMP error: not a closed stream for UDP
            if self.bind:
                self.peer = addr
            chunks.append(data)
        return chunks

    def close(self):
        self.fd = None
        self.sock.close()


class _Tcp(_Transport):
    """tcp: client; reconnects every `retry_s` after the peer goes away (SITL's SERIAL0 style)."""
    stream = True

    def __init__(self, host: str, port: int, retry_s: float):
        super().__init__()
        self.addr = (host, port)
        self.retry_s = retry_s
        self.sock: socket.socket | None = None
        self._next_try = 0.0
        self._connecting = False
        self.connects = 0

    def maintain(self, now):
        if self.sock is None and now >= self._next_try:
            self._next_try = now + self.retry_s
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # a small send buffer bounds how stale a queued command can get behind a stalled
            # peer (Linux doubles it; ~64 KB is seconds of 100 Hz pilot input): beyond it, drop
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 32768)
            s.setblocking(False)
            rc = s.connect_ex(self.addr)
            if rc not in (0, errno.EINPROGRESS):
                s.close()
                return
            self.sock, self._connecting = s, rc != 0
            if not self._connecting:
                self._up()
        elif self.sock is not None and self._connecting:
            r, w, _ = select.select([], [self.sock], [], 0)
            if w:
                err = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if err:
                    self._drop_sock()
                else:
                    self._connecting = False
                    self._up()

    def _up(self):
        self.fd = self.sock.fileno()
        self.connects += 1

    def _drop_sock(self):
        if self.sock is not None:
            self.sock.close()
        self.sock, self.fd, self.tail, self._connecting = None, None, b"", False

    def _raw_write(self, buf):
        return self.sock.send(buf)

    def _on_error(self, e):
        self._drop_sock()

    def read(self):
        if self.sock is None or self._connecting:
            return b""
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            self._drop_sock()
            return None
        if not data:
            self._drop_sock()
            return None
        return data

    def close(self):
        self._drop_sock()


_BAUDS = {b: getattr(termios, f"B{b}") for b in (9600, 19200, 38400, 57600, 115200, 230400, 460800,
                                                   500000, 921600, 1000000, 1500000, 2000000)
          if hasattr(termios, f"B{b}")}


class _Serial(_Transport):
    """A serial device (USB to a flight controller) in raw mode, non-blocking, via termios."""
    stream = True

    def __init__(self, path: str, baud: int, retry_s: float = 1.0):
        super().__init__()
        if baud not in _BAUDS:
            raise ValueError(f"MAVLink serial {path!r}: unsupported baud rate {baud}; use one of {sorted(_BAUDS)}")
        self.path, self.baud, self.retry_s = path, baud, retry_s
        self._next_try = 0.0
        self.connects = 0
        self._open()            # the first open raises: a wrong path is a clear error at start

    def maintain(self, now):
        """A USB adapter that went away (EIO) is reopened when it comes back."""
        if self.fd is None and now >= self._next_try:
            self._next_try = now + self.retry_s
            try:
                self._open()
            except (OSError, ValueError):
                pass

    def _open(self):
        path = self.path
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self.connects += 1
        try:
            attr = termios.tcgetattr(self.fd)
            attr[0] = 0                                       # iflag: no translation
            attr[1] = 0                                       # oflag: raw
            attr[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
            attr[3] = 0                                       # lflag: no echo, not canonical
            attr[4] = attr[5] = _BAUDS[self.baud]
            attr[6][termios.VMIN] = 0
            attr[6][termios.VTIME] = 0
            termios.tcsetattr(self.fd, termios.TCSANOW, attr)
        except termios.error as e:
            os.close(self.fd)
            self.fd = None
            raise ValueError(f"MAVLink serial {path!r}: not a terminal device ({e})") from None

    def _raw_write(self, buf):
        return os.write(self.fd, buf)

    def _on_error(self, e):
        self.close()

    def read(self):
        try:
            return os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:         # EIO: the device went away; maintain() reopens it
            self.close()
            return None

    def close(self):
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
        self.fd, self.tail = None, b""


def open_transport(connection: str, *, tcp_retry_s: float = 1.0) -> _Transport:
    """udpin:HOST:PORT | udpout:HOST:PORT | tcp:HOST:PORT | /dev/DEVICE[,BAUD] | serial:/dev/DEVICE[:BAUD]
    (relsvc.config.parse_connection: ValueError for anything else)."""
    kind, where, n = parse_connection(connection)
    if kind == "udpin":
        return _Udp(where, n, bind=True)
    if kind == "udpout":
        return _Udp(where, n, bind=False)
    if kind == "tcp":
        return _Tcp(where, n, retry_s=tcp_retry_s)
    return _Serial(where, n, retry_s=tcp_retry_s)


# -- the link -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class LinkSettings:
    """What the link needs. Field names match relsvc.config.MavlinkConfig so that
    `LinkSettings.from_config(cfg.mavlink)` is a plain copy; the rest are tuning defaults."""
    connection: str = "tcp:127.0.0.1:5760"
    source_system: int = 255
    source_component: int = 191
    target_system: int = 1
    target_component: int = 1
    attitude_hz: float = 100.0
    attitude_quaternion_hz: float = 100.0
    local_position_ned_hz: float = 100.0
    servo_output_raw_hz: float = 50.0
    extended_status_hz: float = 10.0
    heartbeat_period_s: float = 1.0
    ack_timeout_s: float = 0.5
    request_attempts: int = 3
    tcp_retry_s: float = 0.5
    # pilot-input drop check: armed, sending deflected commands for this long, servos neutral
    ignored_input_window_s: float = 1.5
    servo_neutral_tol_us: int = 5
    active_command_us: float = 20.0     # expected RC deviation that counts as "deflected"
    # MAVLink 2 signing (relsvc/mavlink_signing.py): sign what is sent, ignore what arrives unsigned
    signing_key: bytes | None = None

    @classmethod
    def from_config(cls, cfg, **overrides) -> "LinkSettings":
        """From a config.MavlinkConfig; its signing_key_file is read here (ConfigError naming
        the key when it cannot be used)."""
        names = {f for f in cls.__dataclass_fields__}
        kw = {n: getattr(cfg, n) for n in names if hasattr(cfg, n)}
        path = getattr(cfg, "signing_key_file", "")
        if path and "signing_key" not in overrides:
            try:
                kw["signing_key"] = signing.read_key(path)
            except ValueError as e:
                raise ConfigError("mavlink.signing_key_file", str(e)) from None
        kw.update(overrides)
        return cls(**kw)

    def __post_init__(self):
        for name in ("source_system", "target_system"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 1 <= v <= 255:
                raise ValueError(f"{name}: expected an integer 1..255, got {v!r}")
        for name in ("source_component", "target_component"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 0 <= v <= 255:
                raise ValueError(f"{name}: expected an integer 0..255, got {v!r}")
        for name in ("attitude_hz", "attitude_quaternion_hz", "local_position_ned_hz",
                     "servo_output_raw_hz", "extended_status_hz", "heartbeat_period_s",
                     "ack_timeout_s", "ignored_input_window_s"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a positive number, got {v!r}")

    def intervals_us(self) -> tuple:
        """(message name, msg id, interval in us) for SET_MESSAGE_INTERVAL."""
        return tuple((n, getattr(mavlink2, f"MAVLINK_MSG_ID_{n}"), int(round(1e6 / hz))) for n, hz in (
            ("ATTITUDE", self.attitude_hz), ("ATTITUDE_QUATERNION", self.attitude_quaternion_hz),
            ("LOCAL_POSITION_NED", self.local_position_ned_hz),
            ("SERVO_OUTPUT_RAW", self.servo_output_raw_hz)))


_MANUAL_CONTROL_PAYLOAD = struct.Struct("<hhhhHBHBhhhhhhhh")     # pymavlink's wire order
_V2_HEADER = struct.Struct("<BBBBBBBHB")
_MANUAL_CONTROL_CRC_EXTRA = bytes((mavlink2.MAVLink_manual_control_message.crc_extra,))
try:
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx      # what pymavlink itself uses when present
except ImportError:                                    # pragma: no cover
    _mcrf4xx = None


def pack_manual_control(seq: int, src_system: int, src_component: int, target: int,
                        x: int, y: int, z: int, r: int, s: int, t: int) -> bytes:
    """The MANUAL_CONTROL frame pymavlink's MAVLink_manual_control_message(...).pack() makes
    (MAVLink 2, unsigned, buttons 0, enabled_extensions 0b11, aux 0), byte for byte, in a
    tenth of its time: no message object, one struct each for payload and header."""
    payload = _MANUAL_CONTROL_PAYLOAD.pack(x, y, z, r, 0, target, 0, 0b11, s, t, 0, 0, 0, 0, 0, 0)
    payload = payload.rstrip(b"\0") or b"\0"         # MAVLink 2 trims trailing zeros, keeps one byte
    head = _V2_HEADER.pack(253, len(payload), 0, 0, seq, src_system, src_component,
                           mavlink2.MAVLINK_MSG_ID_MANUAL_CONTROL, 0)
    crc = _mcrf4xx(head[1:] + payload + _MANUAL_CONTROL_CRC_EXTRA, 0xFFFF)
    return head + payload + crc.to_bytes(2, "little")


class Telemetry:
    """A telemetry message decoded by `parse_frames`: the fields pymavlink's message object has
    (arrays as lists), get_type() and the sender's ids; nothing else is needed by the handlers."""

    def __init__(self, name: str, src: int, comp: int, fields: dict):
        self.__dict__.update(fields)
        self._name, self._src, self._comp = name, src, comp

    def get_type(self) -> str:
        return self._name

    def get_srcSystem(self) -> int:
        return self._src

    def get_srcComponent(self) -> int:
        return self._comp


def _hot_decoder(cls):
    """(unpack, crc extra byte, name, [(field, first index, length)]) of a pymavlink message class."""
    layout, pos = [], 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths):
        layout.append((name, pos, n))
        pos += n
    return cls.unpacker, bytes((cls.crc_extra,)), cls.msgname, layout


# the telemetry that arrives at 10-50 Hz and feeds the loop
_HOT = {c.id: _hot_decoder(c) for c in (mavlink2.MAVLink_attitude_message,
                                        mavlink2.MAVLink_attitude_quaternion_message,
                                        mavlink2.MAVLink_local_position_ned_message,
                                        mavlink2.MAVLink_servo_output_raw_message)}


def parse_frames(dec, data: bytes) -> list:
    """The messages in `data` as `dec.parse_buffer(data)` (robust parsing) gives them, with the
    same effect on `dec`, and the 10-50 Hz telemetry (_HOT) as Telemetry objects with the same
    fields. Why: pymavlink's byte-wise parser and message objects were most of the MAVLink
    reader's CPU (a read of two frames: ~130 us after an idle wait). While `data` holds whole,
    unsigned MAVLink 2 frames and `dec` holds no partial one, each frame is checked (CRC) and
    unpacked here (other ids by `dec.decode`, pymavlink's own per-frame decoder); from the
    first thing that is not such a frame on (a partial frame, garbage, MAVLink 1, incompat
    flags, a bad CRC) parse_buffer reads the rest, exactly as it reads any stream."""
    if dec.buf_len() or _mcrf4xx is None or dec.signing.secret_key is not None:
        return dec.parse_buffer(data) or []     # (signed: pymavlink checks every signature)
    out = []
    i, n = 0, len(data)
    while n - i >= 12 and data[i] == 0xFD and data[i + 2] == 0:
        end = i + 12 + data[i + 1]
        if end > n:
            break
        msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        hot = _HOT.get(msgid)
        if hot is None:
            try:
                m = dec.decode(bytearray(data[i:end]))
            except mavlink2.MAVError:
                break               # parse_buffer makes it the BAD_DATA it would have made
        else:
            unpack, crc_extra, name, layout = hot
            if _mcrf4xx(data[i + 1:end - 2] + crc_extra, 0xFFFF) != data[end - 2] | data[end - 1] << 8:
                break
            payload = data[i + 10:end - 2]
            t = unpack.unpack(payload.ljust(unpack.size, b"\0")[:unpack.size])
            m = Telemetry(name, data[i + 5], data[i + 6],
                          {f: t[k] if ln == 1 else list(t[k:k + ln]) for f, k, ln in layout})
        out.append(m)
        i = end
    if i < n:
        out.extend(dec.parse_buffer(data[i:]) or [])
    return out


class _Pending:
    __slots__ = ("command", "event", "result", "t_sent")

    def __init__(self, command: int, t_sent: float):
        self.command, self.t_sent = command, t_sent
        self.event = threading.Event()
        self.result: int | None = None


_TELEMETRY = ("HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
              "SERVO_OUTPUT_RAW", "NAMED_VALUE_FLOAT", "STATUSTEXT", "COMMAND_ACK", "SYS_STATUS")


class MavlinkLink:
    """One MAVLink connection to one ArduSub autopilot. Use as a context manager or
    start()/close(). Newest samples: .attitude, .position, .servo, .status, .pilot_gain
    (None until the first one). Commands: send_manual_control(), send_rc_override()."""

    def __init__(self, settings: LinkSettings, clock=time.monotonic):
        self.settings = settings
        self.clock = clock
        s = settings
        # the encoder is shared by the loop thread and the I/O thread, under _tx_lock
        self._enc = mavlink2.MAVLink(None, srcSystem=s.source_system, srcComponent=s.source_component)
        if s.signing_key is not None:
            signing.sign(self._enc, s.signing_key, outgoing=True)
        self._dec = self._new_decoder()
        self._tx_lock = threading.Lock()
        self._cnt_lock = threading.Lock()
        self._transport: _Transport | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.boot_clock = BootClock()
        # newest samples
        self.attitude: AttitudeSample | None = None
        self.position: PositionSample | None = None
        self.servo: ServoSample | None = None
        self.status: VehicleStatus | None = None
        self.pilot_gain: GainSample | None = None
        self.sys_status = None
        self.last_command: SentCommand | None = None
        self.statustexts: deque = deque(maxlen=32)      # (t_rx, severity, text)
        # when the I/O thread last had everything it had been given handled (about to wait
        # again): after a stall of this process the loop tells the vehicle's silence from its
        # own backlog with it (service.safety_decision)
        self.caught_up_t: float = -math.inf
        # counters
        self.received: dict = {}
        self.rejected: dict = {}
        self.sent: dict = {}
        self.dropped: dict = {}                          # message type -> dropped sends
        self.drop_reasons: dict = {}                     # would_block, not_connected, no_peer, ...
        self.garbage_bytes = 0
        self.foreign_sources: dict = {}                  # (sysid, compid) -> messages
        # protocol state
        self.autopilot_found_t: float | None = None
        self.interval_results: dict = {}                 # message name -> MAV_RESULT name
        self.stream_requested_t: float | None = None
        self._requests: deque = deque()                  # (name, msg_id, interval_us) to do
        self._req_pending: tuple | None = None           # (name, msg_id, interval_us, attempt, pending)
        self._pending: dict = {}                         # command id -> _Pending
        self._next_hb = 0.0
        self._next_ignored_check = 0.0
        self._confirmation = 0
        self._att_boot_ms = {"ATTITUDE": -1, "ATTITUDE_QUATERNION": -1}
        # ATTITUDE stands in for the quaternion stream only after this long without it
        self._quat_rx: float | None = None
        hz = settings.attitude_quaternion_hz
        self._att_fallback_s = max(ATTITUDE_FALLBACK_S, 3.0 / hz) if hz > 0 else ATTITUDE_FALLBACK_S
        self._pos_boot_ms = -1
        self._servo_boot_us = -1
        # pilot-input drop check state (sec. 8): when deflected commands started, last neutral servo
        self._active_since: float | None = None
        self._last_active_send = 0.0
        self._armed_since: float | None = None
        self._servo_recent: deque = deque(maxlen=512)   # (t, any motor off neutral), by sample time
        self.input_ignored: str | None = None           # the report, while it holds
        self.input_ignored_events = 0
        self.diagnostics: deque = deque(maxlen=32)      # (t, text): things a user should read
        self._said: set = set()
        self._other_senders: dict = {}                  # sysid -> last MANUAL_CONTROL/RC override seen
        self.params: dict = {}                           # name -> value read from the autopilot
        self._param_tries: dict = dict.fromkeys(CHECKED_PARAMS, 0)
        self._param_next = 0.0
        self.sender_problem: str | None = None          # known before arming, from the parameters

    def _new_decoder(self):
        dec = mavlink2.MAVLink(None)
        dec.robust_parsing = True
        if self.settings.signing_key is not None:
            signing.sign(dec, self.settings.signing_key, outgoing=False, allow=self._unsigned)
        return dec

    def _unsigned(self, msg_id: int) -> bool:
        """A message without a valid signature on a signed link: ignored, counted, said once."""
        self._count(self.rejected, "bad_signature")
        self._say("bad_signature", "MAVLink messages without a valid signature are ignored "
                  "(is ArduSub set up with the key in mavlink.signing_key_file?)")
        return False

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> "MavlinkLink":
        if self._thread is not None:
            raise LinkError("link already started")
        self._transport = open_transport(self.settings.connection, tcp_retry_s=self.settings.tcp_retry_s)
        self._thread = NamedThread(target=self._run, name="mavlink-io", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        with self._tx_lock:
            if self._transport is not None:
                self._transport.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    @property
    def connected(self) -> bool:
        """The transport is up (TCP connected, serial open, UDP bound)."""
        t = self._transport
        return t is not None and t.connected

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def _wake(self):
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    # -- counters -------------------------------------------------------------------------------
    def _count(self, table: dict, key: str, n: int = 1) -> None:
        with self._cnt_lock:
            table[key] = table.get(key, 0) + n

    def counters(self) -> dict:
        """A JSON-able snapshot for the status and the log."""
        with self._cnt_lock:
            return {"received": dict(self.received), "rejected": dict(self.rejected),
                    "sent": dict(self.sent), "dropped": dict(self.dropped), "drop_reasons": dict(self.drop_reasons),
                    "garbage_bytes": self.garbage_bytes,
                    "foreign_sources": {f"{a}/{b}": n for (a, b), n in self.foreign_sources.items()},
                    "reboots": self.boot_clock.reboots,
                    "connects": getattr(self._transport, "connects", None),     # TCP or serial (re)connections
                    "input_ignored_events": self.input_ignored_events}

    def report(self) -> dict:
        """Counters plus the link's state in words, for `relsvc/status` and the log."""
        st = self.status
        return {"connection": self.settings.connection,
                "autopilot": None if self.autopilot_found_t is None else
                f"{self.settings.target_system}/{self.settings.target_component}",
                "armed": None if st is None else st.armed, "mode": None if st is None else st.mode,
                "system_status": None if st is None else st.system_status,
                "pilot_gain": None if self.pilot_gain is None else self.pilot_gain.value,
                "intervals": dict(self.interval_results),
                "input_ignored": self.input_ignored,
                "sender_problem": self.sender_problem,
                "params": dict(self.params),
                "diagnostics": [t for _, t in self.diagnostics],
                "counters": self.counters()}

    def _say(self, key, text: str) -> None:
        """Record a diagnostic once per key (the loop and the status read them)."""
        if key in self._said:
            return
        self._said.add(key)
        self.diagnostics.append((self.clock(), text))

    # -- sending --------------------------------------------------------------------------------
    def _send(self, msg, kind: str, pack=None) -> float | None:
        """Encode and write without blocking; returns the send time, or None if dropped.
        `pack(seq)`, when given, makes the frame instead of `msg.pack`."""
        with self._tx_lock:
            t = self._transport
            if t is None:
                self._count(self.dropped, "not_started")
                return None
            buf = msg.pack(self._enc) if pack is None else pack(self._enc.seq)
            self._enc.seq = (self._enc.seq + 1) % 256
            had_tail = bool(t.tail)
            ok = t.write(buf)
            t_sent = self.clock()
            reason = t.last_drop
            new_tail = bool(t.tail) and not had_tail
        if new_tail:
            self._wake()        # a partly sent frame: the I/O thread flushes it when writable
        if ok:
            self._count(self.sent, kind)
            return t_sent
        self._count(self.dropped, kind)
        self._count(self.drop_reasons, reason or "unknown")
        return None

    @staticmethod
    def _int_in(name: str, v, lo: int, hi: int) -> int:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{name}: non-finite value {v!r} never goes on the wire")
            raise ValueError(f"{name}: expected an integer, got {v!r}")
        v = int(v)
        if not lo <= v <= hi:
            raise ValueError(f"{name}: {v} outside {lo}..{hi}")
        return v

    def send_manual_control(self, x: int, y: int, z: int, r: int, s: int = 0, t: int = 0) -> float | None:
        """MANUAL_CONTROL to the autopilot, buttons 0 (reference sec. 1: x, y, r, s, t in
        -1000..1000 and z in 0..1000 with 500 neutral; s = pitch, t = roll extensions). Returns
        the time the bytes left (link clock) or None when dropped (counted). Bad values raise
        ValueError before anything is encoded."""
        if (type(x) is int and type(y) is int and type(z) is int and type(r) is int and type(s) is int
                and type(t) is int and -1000 <= x <= 1000 and -1000 <= y <= 1000 and 0 <= z <= 1000
                and -1000 <= r <= 1000 and -1000 <= s <= 1000 and -1000 <= t <= 1000):
            vals = (x, y, z, r, s, t)       # the loop's case: plain ints in range
        else:
            vals = (self._int_in("x", x, -1000, 1000), self._int_in("y", y, -1000, 1000),
                    self._int_in("z", z, 0, 1000), self._int_in("r", r, -1000, 1000),
                    self._int_in("s", s, -1000, 1000), self._int_in("t", t, -1000, 1000))
            x, y, z, r, s, t = vals
        st = self.settings
        # enabled_extensions bits 0 (pitch, s) and 1 (roll, t); ArduSub ignores it (sec. 8)
        if _mcrf4xx is not None and not self._enc.signing.sign_outgoing:
            t_sent = self._send(None, "MANUAL_CONTROL", lambda seq: pack_manual_control(
                seq, st.source_system, st.source_component, st.target_system, x, y, z, r, s, t))
        else:
            msg = mavlink2.MAVLink_manual_control_message(st.target_system, x, y, z, r, 0,
                                                          0, 0b11, s, t, 0, 0, 0, 0, 0, 0)
            t_sent = self._send(msg, "MANUAL_CONTROL")
        if t_sent is not None:
            self.last_command = SentCommand(t_sent, "MANUAL_CONTROL", vals, time.time_ns())
            gain = self.pilot_gain.value if self.pilot_gain is not None else 0.5
            # expected RC deviation [us] per sec. 1: x, y, r scaled by 0.4 gain, z by 0.8 gain,
            # t unscaled; s (pitch) left out: no pitch thruster on the standard frame (sec. 8)
            dev = max(abs(x) * 0.4 * gain, abs(y) * 0.4 * gain, abs(r) * 0.4 * gain,
                      abs(z - 500) * 0.8 * gain, min(abs(t), 400))
            self._note_command(t_sent, dev >= self.settings.active_command_us)
        return t_sent

    def send_rc_override(self, channels) -> float | None:
        """RC_CHANNELS_OVERRIDE ch1..ch8 (or up to 18): PWM 1100..1900, or 0 (release) or 65535
        (ignore) on ch1-8; 0 / 65535 (ignore) and 65534 (release) on ch9-18 (sec. 2). Channel
        map: 1 pitch, 2 roll, 3 throttle, 4 yaw, 5 forward, 6 lateral."""
        ch = list(channels)
        if not 1 <= len(ch) <= 18:
            raise ValueError(f"RC override: expected 1..18 channels, got {len(ch)}")
        vals = []
        for i, v in enumerate(ch):
            v = self._int_in(f"chan{i + 1}", v, 0, 65535)
            special = (0, 65535) if i < 8 else (0, 65534, 65535)
            if v not in special and not 1100 <= v <= 1900:
                raise ValueError(f"chan{i + 1}: {v} is neither a PWM in 1100..1900 nor one of {special}")
            vals.append(v)
        full = vals + [65535 if i < 8 else 0 for i in range(len(vals), 18)]
        msg = mavlink2.MAVLink_rc_channels_override_message(
            self.settings.target_system, self.settings.target_component, *full)
        t_sent = self._send(msg, "RC_CHANNELS_OVERRIDE")
        if t_sent is not None:
            self.last_command = SentCommand(t_sent, "RC_CHANNELS_OVERRIDE", tuple(vals), time.time_ns())
            dev = max((abs(full[i] - 1500) for i in _RC_ACTIVE_CHANNELS if 1100 <= full[i] <= 1900),
                      default=0)
            self._note_command(t_sent, dev >= self.settings.active_command_us)
        return t_sent

    def _note_command(self, t_sent: float, active: bool) -> None:
        if active:
            if self._active_since is None or t_sent - self._last_active_send > 0.5:
                self._active_since = t_sent
            self._last_active_send = t_sent
        else:
            self._active_since = None

    def send_heartbeat(self) -> float | None:
        # an onboard controller, not an autopilot (MAV_TYPE_ONBOARD_CONTROLLER 18, AUTOPILOT_INVALID 8)
        return self._send(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), "HEARTBEAT")

    def _command_long(self, command: int, *params) -> tuple[_Pending, float | None]:
        p = list(params) + [0.0] * (7 - len(params))
        pend = _Pending(command, self.clock())
        self._pending[command] = pend
        msg = mavlink2.MAVLink_command_long_message(self.settings.target_system,
                                                    self.settings.target_component, command,
                                                    self._confirmation & 0xFF, *p)
        self._confirmation += 1
        return pend, self._send(msg, "COMMAND_LONG")

    def command(self, command: int, *params, timeout: float | None = None) -> int:
        """COMMAND_LONG and wait for its COMMAND_ACK (retrying); returns the MAV_RESULT.
        Blocks: for setup (dry run, tests), never for the 100 Hz loop."""
        s = self.settings
        per = s.ack_timeout_s if timeout is None else timeout / s.request_attempts
        for _ in range(s.request_attempts):
            pend, _ = self._command_long(command, *params)
            if pend.event.wait(per):
                return pend.result
        raise LinkError(f"no COMMAND_ACK for command {command} from {s.target_system}/{s.target_component} "
                        f"after {s.request_attempts} attempts")

    # -- helpers for the dry run --------------------------------------------------------------
    def wait_autopilot(self, timeout: float = 5.0) -> bool:
        end = self.clock() + timeout
        while self.clock() < end:
            if self.autopilot_found_t is not None and self.status is not None:
                return True
            time.sleep(0.01)
        return False

    def wait_until(self, pred, timeout: float) -> bool:
        end = self.clock() + timeout
        while self.clock() < end:
            if pred():
                return True
            time.sleep(0.01)
        return bool(pred())

    def _expect(self, what: str, result: int, pred, timeout: float) -> None:
        if result != 0:
            raise LinkError(f"{what}: autopilot answered {MAV_RESULT_NAMES.get(result, result)}")
        if not self.wait_until(pred, timeout):
            raise LinkError(f"{what}: acknowledged, but the HEARTBEAT did not show it within {timeout} s")

    def arm(self, timeout: float = 3.0) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM(1), then wait for the armed HEARTBEAT."""
        res = self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        self._expect("arm", res, lambda: self.status is not None and self.status.armed, timeout)

    def disarm(self, timeout: float = 3.0) -> None:
        res = self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        self._expect("disarm", res, lambda: self.status is not None and not self.status.armed, timeout)

    def set_mode(self, mode, timeout: float = 3.0) -> None:
        """MAV_CMD_DO_SET_MODE with the custom-mode flag and ArduSub's mode number (or name)."""
        if isinstance(mode, str):
            if mode.upper() not in SUB_MODES:
                raise ValueError(f"unknown ArduSub mode {mode!r}; expected one of {', '.join(SUB_MODES)}")
            num = SUB_MODES[mode.upper()]
        else:
            num = int(mode)
        res = self.command(mavlink2.MAV_CMD_DO_SET_MODE, float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(num))
        self._expect(f"set mode {mode}", res,
                     lambda: self.status is not None and self.status.custom_mode == num, timeout)

    def wait_intervals(self, timeout: float = 5.0) -> dict:
        """Wait until every interval request has an answer (or gave up); returns them."""
        self.wait_until(lambda: self.autopilot_found_t is not None and not self._requests
                        and self._req_pending is None
                        and len(self.interval_results) >= len(self.settings.intervals_us()), timeout)
        return dict(self.interval_results)

    # -- the I/O thread -------------------------------------------------------------------------
    def _run(self) -> None:
        tr = self._transport
        while not self._stop.is_set():
            now = self.clock()
            self.caught_up_t = now
            with self._tx_lock:
                tr.maintain(now)
            self._housekeeping(now)
            fd = tr.fileno()
            rl = [self._wake_r] + ([fd] if fd is not None else [])
            wl = [fd] if fd is not None and tr.tail else []
            try:
                r, w, _ = select.select(rl, wl, [], 0.05)
            except (OSError, ValueError):
                r, w = [], []
                time.sleep(0.01)
            if self._wake_r in r:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
            if w:
                with self._tx_lock:
                    tr.flush()
            if fd is not None and fd in r:
                with self._tx_lock:         # read() may drop a dead TCP socket the sender uses
                    data = tr.read()
                if data:
                    t_rx = self.clock()
                    if isinstance(data, list):
                        for d in data:
                            self._feed(d, t_rx)
                            self._end_datagram()
                    else:
                        self._feed(data, t_rx)

    def _feed(self, data: bytes, t_rx: float) -> None:
        try:
            msgs = parse_frames(self._dec, data)
        except Exception as e:          # robust_parsing returns bad_data; anything else is counted too
            self._count(self.rejected, "decode_error")
            self._say("decode_error", f"MAVLink decoder error: {e}")
            self._dec = self._new_decoder()
            return
        for m in msgs:
            try:
                self._handle(m, t_rx)
            except Exception as e:       # a decoder must never kill the link: count and go on
                self._count(self.rejected, "handler_error")
                self._say(("handler", type(e).__name__), f"error handling {m.get_type()}: {e!r}")

    def _end_datagram(self) -> None:
        left = self._dec.buf_len()
        if left:
            with self._cnt_lock:
                self.garbage_bytes += left
                self.rejected["truncated_frame"] = self.rejected.get("truncated_frame", 0) + 1
            self._dec = self._new_decoder()

    def _handle(self, m, t_rx: float) -> None:
        typ = m.get_type()
        if typ == "BAD_DATA":
            with self._cnt_lock:
                self.garbage_bytes += len(m.data) if hasattr(m, "data") else 0
                self.rejected["bad_data"] = self.rejected.get("bad_data", 0) + 1
            return
        if typ == "UNKNOWN" or typ.startswith("UNKNOWN"):
            self._count(self.rejected, "unknown_message")
            return
        s = self.settings
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src != (s.target_system, s.target_component):
            with self._cnt_lock:
                self.rejected["foreign_source"] = self.rejected.get("foreign_source", 0) + 1
                if src in self.foreign_sources or len(self.foreign_sources) < 64:
                    self.foreign_sources[src] = self.foreign_sources.get(src, 0) + 1
            if typ == "HEARTBEAT" and m.type == MAV_TYPE_SUBMARINE and m.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
                self._say(("other_sub", src), f"an ArduSub autopilot at system {src[0]} component {src[1]} is "
                          f"ignored: the link is configured for {s.target_system}/{s.target_component}")
            elif typ in ("MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE") and src[0] != s.source_system:
                self._other_senders[src[0]] = t_rx
                self._say(("other_pilot", src[0]), f"system {src[0]} is also sending {typ}: ArduSub uses the "
                          f"last message from its GCS id, so two senders fight over the thrusters")
            return
        if typ == "HEARTBEAT":
            self._on_heartbeat(m, t_rx)
            return
        if self.autopilot_found_t is None:
            self._count(self.rejected, "before_heartbeat")
            return
        handler = _HANDLERS.get(typ)
        if handler is None:
            self._count(self.received, typ)
            return
        handler(self, m, t_rx)

    def _reject(self, reason: str) -> None:
        self._count(self.rejected, reason)

    def _on_heartbeat(self, m, t_rx):
        if m.type != MAV_TYPE_SUBMARINE or m.autopilot != MAV_AUTOPILOT_ARDUPILOTMEGA:
            self._reject("not_ardusub")
            self._say("not_ardusub", f"system {m.get_srcSystem()}/{m.get_srcComponent()} reports type {m.type} "
                      f"autopilot {m.autopilot}, not ArduSub (type 12, autopilot 3): its telemetry is ignored")
            return
        self._count(self.received, "HEARTBEAT")
        armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        prev = self.status
        if armed and (prev is None or not prev.armed):
            self._armed_since = t_rx
        elif not armed:
            self._armed_since = None
        self.status = VehicleStatus(t_rx, armed, int(m.custom_mode),
                                    SUB_MODE_NAMES.get(int(m.custom_mode), f"MODE{m.custom_mode}"),
                                    int(m.base_mode), int(m.system_status))
        if self.autopilot_found_t is None:
            self.autopilot_found_t = t_rx
            self._queue_requests()

    def _queue_requests(self):
        self._requests.clear()
        self._requests.append(("EXTENDED_STATUS", None, None))   # before the intervals (see _next_request)
        self._requests.extend(self.settings.intervals_us())
        self._req_pending = None

    def _stamp(self, boot_ms: int, t_rx: float) -> float:
        before = self.boot_clock.reboots
        t = self.boot_clock.to_local(int(boot_ms), t_rx)
        if self.boot_clock.reboots != before:
            # intervals are lost on reboot (sec. 8): ask again; older samples are from the
            # previous boot, their stamps are no longer comparable
            self._att_boot_ms = {k: -1 for k in self._att_boot_ms}
            self._pos_boot_ms = -1
            self._servo_boot_us = -1
            self._say(("reboot", before), "autopilot rebooted (time_boot_ms went back): message intervals requested again")
            self._said.discard(("reboot", before + 1))
            self._queue_requests()
        return t

    def _on_attitude(self, m, t_rx):
        vals = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
        if not all(math.isfinite(v) for v in vals):
            return self._reject("non_finite")
        if m.time_boot_ms <= self._att_boot_ms["ATTITUDE"] and \
                m.time_boot_ms > self._att_boot_ms["ATTITUDE"] - REBOOT_BACKSTEP_MS:
            return self._reject("out_of_order")
        t = self._stamp(m.time_boot_ms, t_rx)
        self._att_boot_ms["ATTITUDE"] = m.time_boot_ms
        self._count(self.received, "ATTITUDE")
        if self._quat_rx is None or t_rx - self._quat_rx > self._att_fallback_s:
            self._store_attitude(attitude_from_euler(t, t_rx, *vals))

    def _on_attitude_quaternion(self, m, t_rx):
        # plain floats: numpy's per-call cost on 3- and 4-vectors was most of this handler's
        qw, qx, qy, qz = float(m.q1), float(m.q2), float(m.q3), float(m.q4)     # (w, x, y, z)
        w = (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed))
        if not all(map(math.isfinite, (qw, qx, qy, qz, *w))):
            return self._reject("non_finite")
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(n - 1.0) > 0.01:
            return self._reject("bad_quaternion")
        key = "ATTITUDE_QUATERNION"
        if m.time_boot_ms <= self._att_boot_ms[key] and m.time_boot_ms > self._att_boot_ms[key] - REBOOT_BACKSTEP_MS:
            return self._reject("out_of_order")
        t = self._stamp(m.time_boot_ms, t_rx)
        self._att_boot_ms[key] = m.time_boot_ms
        self._count(self.received, key)
        self._quat_rx = t_rx
        self._store_attitude(AttitudeSample(t, t_rx, (qw / n, qx / n, qy / n, qz / n), w))

    def _store_attitude(self, a: AttitudeSample):
        # one stream feeds the estimator (see ATTITUDE_FALLBACK_S); keep the newer stamp
        cur = self.attitude
        if cur is None or a.t >= cur.t:
            self.attitude = a

    def _on_local_position(self, m, t_rx):
        vals = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
        if not all(math.isfinite(v) for v in vals):
            return self._reject("non_finite")
        if m.time_boot_ms <= self._pos_boot_ms and m.time_boot_ms > self._pos_boot_ms - REBOOT_BACKSTEP_MS:
            return self._reject("out_of_order")
        t = self._stamp(m.time_boot_ms, t_rx)
        self._pos_boot_ms = m.time_boot_ms
        self._count(self.received, "LOCAL_POSITION_NED")
        self.position = PositionSample(t, t_rx, (float(vals[0]), float(vals[1]), float(vals[2])),
                                       (float(vals[3]), float(vals[4]), float(vals[5])))

    def _on_servo(self, m, t_rx):
        if m.port != 0:
            self._count(self.received, "SERVO_OUTPUT_RAW")
            return
        pwm = tuple(int(getattr(m, f"servo{i}_raw")) for i in range(1, 17))
        # time_usec is uint32 us since boot (wraps after 71.6 min): unwrap against time_boot_ms
        boot_ms = self.boot_clock.boot_ms_now(t_rx)
        us = int(m.time_usec)
        if boot_ms is not None:
            us += UINT32 * round((boot_ms * 1e3 - us) / UINT32)
            t = us * 1e-6 + self.boot_clock.offset
            t = min(t, t_rx)
        else:
            t = t_rx
        if us <= self._servo_boot_us and us > self._servo_boot_us - REBOOT_BACKSTEP_MS * 1000:
            return self._reject("out_of_order")
        self._servo_boot_us = us
        self._count(self.received, "SERVO_OUTPUT_RAW")
        self.servo = ServoSample(t, t_rx, pwm)
        tol = self.settings.servo_neutral_tol_us
        # motors 1-8: between them every axis but pitch on the 6-motor frame; an output 7/8
        # used for something else (lights) can only hide the symptom, never fake it
        self._servo_recent.append((t, any(p != 0 and abs(p - 1500) > tol for p in pwm[:8])))

    def _on_named_value_float(self, m, t_rx):
        name = m.name.decode(errors="replace") if isinstance(m.name, bytes) else str(m.name)
        name = name.rstrip("\x00")
        self._count(self.received, "NAMED_VALUE_FLOAT")
        if name == "PilotGain":
            if not math.isfinite(m.value) or not 0.0 < m.value <= 1.0:
                return self._reject("bad_pilot_gain")
            t = self._stamp(m.time_boot_ms, t_rx)
            self.pilot_gain = GainSample(t, t_rx, float(m.value))

    def _on_statustext(self, m, t_rx):
        self._count(self.received, "STATUSTEXT")
        text = m.text.decode(errors="replace") if isinstance(m.text, bytes) else str(m.text)
        self.statustexts.append((t_rx, int(m.severity), text.rstrip("\x00")))

    def _on_command_ack(self, m, t_rx):
        self._count(self.received, "COMMAND_ACK")
        pend = self._pending.get(m.command)
        tgt = getattr(m, "target_system", 0)
        if tgt not in (0, self.settings.source_system):
            return self._reject("ack_for_other")
        if pend is None:
            return self._reject("unexpected_ack")
        if m.result == 5:           # IN_PROGRESS: a final ACK follows
            return
        pend.result = int(m.result)
        del self._pending[m.command]
        pend.event.set()

    def _on_param_value(self, m, t_rx):
        self._count(self.received, "PARAM_VALUE")
        name = m.param_id.decode(errors="replace") if isinstance(m.param_id, bytes) else str(m.param_id)
        name = name.rstrip("\x00")
        if not math.isfinite(m.param_value):
            return self._reject("non_finite")
        self.params[name] = float(m.param_value)
        self._check_sender_params()

    def _check_sender_params(self) -> None:
        """Would ArduSub take pilot input from our source system? (GCS::sysid_is_gcs, sec. 1)"""
        p, s = self.params, self.settings
        if "MAV_GCS_SYSID" in p:
            lo, name = int(p["MAV_GCS_SYSID"]), "MAV_GCS_SYSID"
            hi = int(p.get("MAV_GCS_SYSID_HI", 0))
        elif "SYSID_MYGCS" in p:
            lo, hi, name = int(p["SYSID_MYGCS"]), 0, "SYSID_MYGCS"
        else:
            return
        ok = lo <= s.source_system <= hi if hi > lo else s.source_system == lo
        me = int(p.get("MAV_SYSID", p.get("SYSID_THISMAV", s.target_system)))
        problems = []
        if not ok:
            ids = f"{lo}..{hi}" if hi > lo else f"{lo}"
            problems.append(f"the vehicle's {name} is {ids} but we send as system {s.source_system}: ArduSub "
                            f"will ignore our pilot input. Set {name} to {s.source_system}"
                            f"{' (or a range with MAV_GCS_SYSID_HI)' if name == 'MAV_GCS_SYSID' else ''}, or "
                            f"mavlink.source_system to {lo}")
        if me != s.target_system:
            problems.append(f"the vehicle's {'MAV_SYSID' if 'MAV_SYSID' in p else 'SYSID_THISMAV'} is {me} "
                            f"but MANUAL_CONTROL targets {s.target_system}: set mavlink.target_system to {me}")
        text = "; ".join(problems) or None
        if text is not None and text != self.sender_problem:
            self.diagnostics.append((self.clock(), text))
        self.sender_problem = text

    def _request_params(self, now: float) -> None:
        if self.autopilot_found_t is None or now < self._param_next:
            return
        self._param_next = now + 1.0
        s = self.settings
        for name, n in self._param_tries.items():
            if name in self.params or n >= PARAM_ATTEMPTS:
                continue
            # a firmware has only one of each renamed pair: stop asking for the other
            if (name == "SYSID_MYGCS" and "MAV_GCS_SYSID" in self.params) or \
                    (name in ("MAV_GCS_SYSID", "MAV_GCS_SYSID_HI") and "SYSID_MYGCS" in self.params) or \
                    (name == "SYSID_THISMAV" and "MAV_SYSID" in self.params) or \
                    (name == "MAV_SYSID" and "SYSID_THISMAV" in self.params):
                continue
            self._param_tries[name] = n + 1
            self._send(mavlink2.MAVLink_param_request_read_message(s.target_system, s.target_component,
                                                                   name.encode(), -1), "PARAM_REQUEST_READ")

    def _on_sys_status(self, m, t_rx):
        self._count(self.received, "SYS_STATUS")
        self.sys_status = m

    # -- housekeeping (I/O thread) ----------------------------------------------------------------
    def _housekeeping(self, now: float) -> None:
        if now >= self._next_hb:
            self._next_hb = now + self.settings.heartbeat_period_s
            if self.send_heartbeat() is None and not self.connected:
                self._next_hb = now + 0.05      # the first one goes out as soon as TCP is up
        self._next_request(now)
        if self._req_pending is None and not self._requests:
            self._request_params(now)       # after the intervals: their ACKs come first
        if now >= self._next_ignored_check:
            # 10 Hz is the servo telemetry's own rate; at every wake-up (~150/s) this scan
            # of the recent servo samples was a tenth of the I/O thread's CPU
            self._next_ignored_check = now + 0.1
            self._check_input_ignored(now)

    def _next_request(self, now: float) -> None:
        s = self.settings
        if self._req_pending is not None:
            name, mid, iv, attempt, pend = self._req_pending
            if pend.result is None and now - pend.t_sent < s.ack_timeout_s:
                return
            if pend.result is None and attempt + 1 < s.request_attempts:
                pend, _ = self._command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), float(iv))
                self._req_pending = (name, mid, iv, attempt + 1, pend)
                return
            res = "NO_ACK" if pend.result is None else MAV_RESULT_NAMES.get(pend.result, str(pend.result))
            self._pending.pop(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, None)
            self.interval_results[name] = res
            if res != "ACCEPTED":
                self._say(("interval", name, res), f"SET_MESSAGE_INTERVAL {name} {iv} us: {res}; "
                          f"telemetry for it follows the autopilot's stream rates (SRn_/MAVn_ parameters)")
            self._req_pending = None
        if not self._requests or self.autopilot_found_t is None:
            return
        name, mid, iv = self._requests.popleft()
        if name == "EXTENDED_STATUS":
            # NAMED_VALUE_FLOAT (PilotGain) has no settable interval (DENIED, sec. 8); it rides
            # on the extended-status stream. Sent first: a stream request may reset the
            # intervals of its own messages, none of which we set.
            rate = max(1, int(round(s.extended_status_hz)))
            msg = mavlink2.MAVLink_request_data_stream_message(s.target_system, s.target_component,
                                                               MAV_DATA_STREAM_EXTENDED_STATUS, rate, 1)
            if self._send(msg, "REQUEST_DATA_STREAM") is not None:
                self.stream_requested_t = now
            return
        pend, _ = self._command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), float(iv))
        self._req_pending = (name, mid, iv, 0, pend)

    def _check_input_ignored(self, now: float) -> None:
        """Sec. 1 / 8: ArduSub drops pilot input from a sysid that is not its GCS id, silently.
        Symptom: armed, our deflected commands flowing for a window, and every SERVO_OUTPUT_RAW
        since then neutral on motors 1-8."""
        s = self.settings
        st = self.status
        active = (self._active_since is not None and now - self._last_active_send < 0.5
                  and st is not None and st.armed and self._armed_since is not None)
        if not active:
            return
        since = max(self._active_since, self._armed_since)
        # only servo samples *measured* (autopilot stamp, through the clock rule) after our
        # commands had time to act: sec. 8 saw 6-22 ms; 0.1 s leaves room. A slow or starved
        # autopilot then delays the verdict instead of faking one.
        after = [nn for t, nn in self._servo_recent if t > since + 0.1]
        if any(after):
            if self.input_ignored is not None:
                self.diagnostics.append((now, "pilot input is reaching the motors again"))
            self.input_ignored = None
            return
        if now - since < s.ignored_input_window_s or len(after) < 5:
            return
        if self.input_ignored is None:
            self.input_ignored_events += 1
            lost = any("lost manual control" in txt.lower() for t, _, txt in self.statustexts if t > since)
            self.input_ignored = (
                f"ArduSub is ignoring our pilot input: armed, commands sent for {now - since:.1f} s, but "
                f"SERVO_OUTPUT_RAW stayed neutral{' and it reported Lost manual control' if lost else ''}. "
                f"ArduSub only accepts MANUAL_CONTROL / RC_CHANNELS_OVERRIDE from its GCS system id: set "
                f"SYSID_MYGCS (ArduSub up to 4.6) or MAV_GCS_SYSID (4.7 and later; or a range with "
                f"MAV_GCS_SYSID_HI) to {s.source_system}, our source system, or configure "
                f"mavlink.source_system to the vehicle's GCS id (default 255). MANUAL_CONTROL also needs "
                f"target {s.target_system} to equal SYSID_THISMAV / MAV_SYSID; RC overrides are also "
                f"ignored when RC_OPTIONS bit 1 is set or RC_OVERRIDE_TIME is 0.")
            self.diagnostics.append((now, self.input_ignored))


_HANDLERS = {
    "ATTITUDE": MavlinkLink._on_attitude,
    "ATTITUDE_QUATERNION": MavlinkLink._on_attitude_quaternion,
    "LOCAL_POSITION_NED": MavlinkLink._on_local_position,
    "SERVO_OUTPUT_RAW": MavlinkLink._on_servo,
    "NAMED_VALUE_FLOAT": MavlinkLink._on_named_value_float,
    "STATUSTEXT": MavlinkLink._on_statustext,
    "COMMAND_ACK": MavlinkLink._on_command_ack,
    "SYS_STATUS": MavlinkLink._on_sys_status,
    "PARAM_VALUE": MavlinkLink._on_param_value,
}
