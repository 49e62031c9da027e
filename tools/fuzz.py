#!/usr/bin/env python3
"""Hostile inputs at every decoder of what the daemon reads from others (docs/fuzz.md).

    tools/fuzz.py --count N [--seed S] [--json] [--only NAME ...]

Decoders (TARGETS), each judged by the same rule: an input is either accepted as a valid value
(finite numbers, a unit quaternion: no NaN gets through) or rejected the way the decoder
documents it (a counted rejection reason, a refused command, a ConfigError). Anything else is a
crash: another exception type, a catch-all counter of the decoder's own safety net ("internal",
"handler_error", "decode_error"), or a non-finite value let through.

- pose_json, pose_cdr: relsvc.io.zenoh.PoseDecoder.on_payload, what the pose subscriber calls
- mavlink: MavlinkLink._feed, the bytes the reader thread gets, from the configured autopilot
  (after its heartbeat) and from others
- command: ZenohLink._command, the queryable's request (JSON payload or selector parameters)
- config: relsvc.config.loads, a TOML file's text

Inputs (INPUTS): random bytes, truncations and bit flips of valid encodings, valid encodings
carrying extreme numbers (NaN, +-inf, 1e308, huge integers, -0), MAVLink frames with a correct
CRC around random field bytes, deep JSON and TOML, wrong types. Prints per decoder
{"inputs", "rejected", "crashes"} (accepted = inputs - rejected - crashes) and the first few
crashes. Exit status 1 when any decoder crashed. tests/daemon/test_fuzz_decoders.py runs the same
targets under hypothesis.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from relsvc import config as config_mod  # noqa: E402
from relsvc.config import ConfigError, ZenohConfig  # noqa: E402
from relsvc.io.mavlink import LinkSettings, MavlinkLink  # noqa: E402
from relsvc.io.zenoh import (PoseDecoder, ZenohLink, encode_pose_json,  # noqa: E402
                             encode_pose_stamped)

T_NS = 1_700_000_000_000_000_000         # the decoders' wall clock: the seeds are fresh
MONO = 1000.0


class Crash(Exception):
    """The decoder failed other than by its documented rejection."""


def _finite(*vals) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals)


# -- targets: input -> True (accepted) | False (rejected); raise Crash otherwise -------------------

def _pose(buf: bytes, encoding: str) -> bool:
    dec = PoseDecoder(ZenohConfig(), mono=lambda: MONO, wall_ns=lambda: T_NS)
    s = dec.on_payload(buf, encoding)
    c = dec.counters()
    if c["rejected"].get("internal"):
        raise Crash(c["last_reject"])
    if s is None:
        if not c["rejected_total"]:
            raise Crash("neither accepted nor counted")
        return False
    if not (_finite(s.t, s.t_rx, *s.p, *s.q) and abs(math.fsum(v * v for v in s.q) - 1.0) < 1e-9):
        raise Crash(f"accepted a non-finite or non-unit pose: {s}")
    return True


def pose_json(buf: bytes) -> bool:
    return _pose(buf, "application/json")


def pose_cdr(buf: bytes) -> bool:
    return _pose(buf, "application/cdr")


class _Mav:
    """One link, fed by hand (never started: no socket); renewed every `renew` inputs so that
    state left by one input (an autopilot seen, a boot time) is exercised but does not pile up."""
    renew = 500

    def __init__(self):
        self.link = None
        self.n = 0
        self.hb = _frame(mavlink2.MAVLink_heartbeat_message(12, 3, 0, 19, 4, 3), 1, 1)

    def __call__(self, data: bytes) -> bool:
        if self.link is None or self.n % self.renew == 0:
            self.close()
            self.link = MavlinkLink(LinkSettings())
            self.link._feed(self.hb, MONO)
        self.n += 1
        lk = self.link
        before = sum(lk.received.values())
        t = MONO + self.n * 0.01
        lk._feed(data, t)                   # catches everything itself: its counters say
        lk._end_datagram()
        bad = {k: lk.rejected.get(k, 0) for k in ("handler_error", "decode_error") if lk.rejected.get(k)}
        if bad:
            diag = [d for _, d in lk.diagnostics][-1:]
            self.close()
            raise Crash(f"{bad}: {diag}")
        a, p, g = lk.attitude, lk.position, lk.pilot_gain
        if a is not None and not _finite(a.t, *a.q_WB, *a.w_B):
            raise Crash(f"non-finite attitude through: {a}")
        if p is not None and not _finite(p.t, *p.p_W, *p.v_W):
            raise Crash(f"non-finite position through: {p}")
        if g is not None and not _finite(g.t, g.value):
            raise Crash(f"non-finite pilot gain through: {g}")
        return sum(lk.received.values()) > before

    def close(self):
        if self.link is not None:
            self.link.close()
            self.link = None


class _Payload:
    def __init__(self, raw: bytes):
        self.raw = raw

    def __len__(self):
        return len(self.raw)

    def to_bytes(self):
        return self.raw


class _Query:
    """What ZenohLink._command reads of a zenoh query."""

    def __init__(self, payload: bytes | None, parameters: dict | None = None):
        self.payload = None if payload is None else _Payload(payload)
        self.parameters = parameters or {}


class _Cmd:
    def __init__(self):
        self.link = ZenohLink(ZenohConfig(), reference=config_mod.Config().reference)

    def __call__(self, inp) -> bool:
        q = _Query(inp) if isinstance(inp, (bytes, bytearray)) else _Query(None, inp)
        try:
            reply = self.link._command(q)
        except Exception as e:
            raise Crash(f"{type(e).__name__}: {e}") from None
        taken = self.link.take_commands()
        if not isinstance(reply, dict) or not isinstance(reply.get("accepted"), bool):
            raise Crash(f"reply {reply!r}")
        if not reply["accepted"]:
            if not isinstance(reply.get("error"), str) or taken:
                raise Crash(f"refused without a reason, or queued anyway: {reply}")
            return False
        for c in taken:
            if c.reference is not None:
                for t in (0.0, 1.0, 100.0):
                    r = c.reference.sample(t)
                    vals = [v for part in (r.P_d, r.v_d, r.a_d, r.R_d, r.w_d, r.dw_d) for v in _flat(part)]
                    if not _finite(*vals):
                        raise Crash(f"a reference with non-finite samples accepted: {c.params}")
        return True


def _flat(x):
    try:
        import numpy as np
        return np.asarray(x, float).ravel().tolist()
    except (TypeError, ValueError):
        return [math.nan]


def config_text(text: str) -> bool:
    try:
        cfg = config_mod.loads(text)
    except ConfigError:
        return False
    except Exception as e:
        raise Crash(f"{type(e).__name__}: {str(e)[:200]}") from None
    bad = [k for k, v in _numbers(cfg.to_dict(), "") if not math.isfinite(v)]
    if bad:
        raise Crash(f"non-finite values accepted: {bad[:3]}")
    return True


def _numbers(d, path):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _numbers(v, f"{path}.{k}" if path else str(k))
    elif isinstance(d, (list, tuple)):
        for i, v in enumerate(d):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(d, float):
        yield path, d


# -- inputs -----------------------------------------------------------------------------------

EXTREME = (math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 0.0, 1.0, 1e38, 3.5e38)
EXTREME_INT = (0, -1, 1, 2**31 - 1, 2**31, 2**63, -2**63, 10**30, 10**400)


def _frame(msg, src: int, comp: int) -> bytes:
    enc = mavlink2.MAVLink(None, srcSystem=src, srcComponent=comp)
    return bytes(msg.pack(enc))


def _mav_frame(msg_cls, payload: bytes, src: int = 1, comp: int = 1, seq: int = 0) -> bytes:
    """A MAVLink 2 frame around any payload bytes, with a correct CRC: the fields are whatever
    the bytes say (NaN, huge values, any enum)."""
    from pymavlink.generator.mavcrc import x25crc
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq & 0xFF, src, comp,
                      msg_cls.id & 0xFFFF, msg_cls.id >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes((msg_cls.crc_extra,)))
    return hdr + payload + struct.pack("<H", crc.crc)


MAV_TYPES = (mavlink2.MAVLink_heartbeat_message, mavlink2.MAVLink_attitude_message,
             mavlink2.MAVLink_attitude_quaternion_message, mavlink2.MAVLink_local_position_ned_message,
             mavlink2.MAVLink_servo_output_raw_message, mavlink2.MAVLink_named_value_float_message,
             mavlink2.MAVLink_statustext_message, mavlink2.MAVLink_command_ack_message,
             mavlink2.MAVLink_param_value_message, mavlink2.MAVLink_sys_status_message,
             mavlink2.MAVLink_manual_control_message, mavlink2.MAVLink_rc_channels_override_message)


def _mav_payload(rnd: random.Random, cls) -> bytes:
    n = cls.unpacker.size
    kind = rnd.random()
    if kind < 0.4:
        return rnd.randbytes(n)
    # typed fields: floats from EXTREME, integers at their limits
    out = b""
    i = 0
    fmt = cls.unpacker.format.lstrip("<")
    while i < len(fmt):
        cnt = ""
        while fmt[i].isdigit():
            cnt += fmt[i]
            i += 1
        ch = fmt[i]
        i += 1
        k = int(cnt or 1)
        if ch in "fd":
            for _ in range(k):
                v = rnd.choice(EXTREME) if rnd.random() < 0.5 else rnd.uniform(-4, 4)
                try:
                    out += struct.pack("<" + ch, v)
                except (OverflowError, struct.error):
                    out += struct.pack("<" + ch, math.inf)
        elif ch == "s" or ch == "c":
            out += rnd.randbytes(k) if rnd.random() < 0.5 else b"PilotGain".ljust(k, b"\0")[:k]
        else:
            size = struct.calcsize("<" + ch)
            for _ in range(k):
                out += rnd.choice((b"\0" * size, b"\xff" * size, rnd.randbytes(size)))
    out = out[:n]
    if rnd.random() < 0.3:
        out = out.rstrip(b"\0")          # MAVLink 2 payload truncation
    return out


def mavlink_input(rnd: random.Random) -> bytes:
    k = rnd.random()
    cls = rnd.choice(MAV_TYPES)
    src = 1 if rnd.random() < 0.85 else rnd.randrange(256)
    frame = _mav_frame(cls, _mav_payload(rnd, cls), src, 1 if src == 1 else rnd.randrange(256), rnd.randrange(256))
    if k < 0.5:
        return frame
    if k < 0.65:
        return _flip(rnd, frame)
    if k < 0.75:
        return frame[:rnd.randrange(len(frame))]
    if k < 0.85:
        return b"".join(_mav_frame(c, _mav_payload(rnd, c)) for c in rnd.choices(MAV_TYPES, k=rnd.randint(2, 6)))
    if k < 0.95:
        return rnd.randbytes(rnd.randint(0, 600))
    return bytes((0xFD,)) * rnd.randint(1, 300) + frame         # start bytes everywhere


def _flip(rnd: random.Random, b: bytes) -> bytes:
    b = bytearray(b)
    for _ in range(rnd.randint(1, 4)):
        if b:
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
    return bytes(b)


def _mutate(rnd: random.Random, b: bytes) -> bytes:
    k = rnd.random()
    if k < 0.35:
        return _flip(rnd, b)
    if k < 0.6:
        return b[:rnd.randrange(len(b) + 1)]
    if k < 0.75:
        i = rnd.randrange(len(b) + 1)
        return b[:i] + rnd.randbytes(rnd.randint(1, 16)) + b[i:]
    if k < 0.9:
        return b + rnd.randbytes(rnd.randint(1, 64))
    return rnd.randbytes(rnd.randint(0, 300))


def _num(rnd: random.Random):
    k = rnd.random()
    if k < 0.45:
        return rnd.choice(EXTREME)
    if k < 0.7:
        return rnd.choice(EXTREME_INT)
    return rnd.uniform(-10, 10)


def _json_value(rnd: random.Random, depth: int = 0):
    k = rnd.random()
    if depth > 3 or k < 0.3:
        return _num(rnd)
    if k < 0.4:
        return rnd.choice(("", "body", "world", "x" * 300, "\u00e9", None, True, False))
    if k < 0.33:
        return _BIG
    if k < 0.7:
        return [_json_value(rnd, depth + 1) for _ in range(rnd.randint(0, 5))]
    return {rnd.choice(("t_ns", "frame", "p", "q", "cmd", "kind", "params", "x")): _json_value(rnd, depth + 1)
            for _ in range(rnd.randint(0, 4))}


_BIG = "__BIGINT__"          # stands for an integer literal longer than int() reads (4300 digits)


def _dumps(v) -> bytes:
    try:
        # NaN/Infinity as Python's json writes them
        return json.dumps(v).encode().replace(b'"%s"' % _BIG.encode(), b"9" * 5000)
    except (ValueError, OverflowError):
        return b"null"


def _deep(rnd: random.Random, opener: bytes, closer: bytes) -> bytes:
    n = rnd.choice((100, 1000, 10_000, 100_000))
    return opener * n + (closer * n if rnd.random() < 0.5 else b"")


def _valid_pose(rnd: random.Random) -> tuple:
    p = [rnd.uniform(-20, 20) for _ in range(3)]
    q = [rnd.gauss(0, 1) for _ in range(4)]
    n = math.sqrt(sum(v * v for v in q)) or 1.0
    return T_NS - rnd.randrange(500_000_000), p, [v / n for v in q]


def pose_json_input(rnd: random.Random) -> bytes:
    t, p, q = _valid_pose(rnd)
    valid = encode_pose_json(t, rnd.choice(("body", "world")), p, q)
    k = rnd.random()
    if k < 0.15:
        return valid
    if k < 0.45:
        return _mutate(rnd, valid)
    if k < 0.75:        # the right shape, hostile values
        d = {"t_ns": rnd.choice((t, _num(rnd), str(t))), "frame": rnd.choice(("body", "world", 3, "BODY")),
             "p": [rnd.choice((v, _num(rnd))) for v in p][:rnd.choice((3, 3, 2, 4))],
             "q": [rnd.choice((v, _num(rnd))) for v in q][:rnd.choice((4, 4, 3))]}
        if rnd.random() < 0.2:
            d.pop(rnd.choice(list(d)))
        return _dumps(d)
    if k < 0.9:
        return _dumps(_json_value(rnd))
    return _deep(rnd, b"[", b"]") if rnd.random() < 0.5 else _deep(rnd, b'{"p":', b"}")


def pose_cdr_input(rnd: random.Random) -> bytes:
    t, p, q = _valid_pose(rnd)
    fid = rnd.choice(("base_link_frd", "map_ned", "base_link", "map", "odom", "unknown", "", "x" * 300))
    k = rnd.random()
    if k < 0.3:     # valid layout, any doubles (NaN, inf, huge)
        vals = [rnd.choice((v, _num(rnd))) for v in p + q]
        vals = [float(v) if isinstance(v, float) or abs(v) < 1e300 else math.inf for v in vals]
        return encode_pose_stamped(rnd.choice((t, 0, (2**31 - 1) * 10**9)), fid, vals[:3], vals[3:])
    valid = encode_pose_stamped(t, fid, p, q)
    if k < 0.4:
        return valid
    if k < 0.85:
        return _mutate(rnd, valid)
    if k < 0.95:    # header claiming a huge or odd frame_id length
        n = rnd.choice((0, 1, 255, 256, 257, 2**31, 2**32 - 1))
        return b"\x00\x01\x00\x00" + struct.pack("<iII", 1, 2, n) + rnd.randbytes(rnd.randint(0, 80))
    return rnd.choice((b"\x00\x00", b"\x00\x06", b"\x00\x01")) + b"\x00\x00" + rnd.randbytes(rnd.randint(0, 120))


def command_input(rnd: random.Random):
    k = rnd.random()
    if k < 0.1:     # selector parameters, no payload
        return {rnd.choice(("cmd", "kind", "x")): rnd.choice(("engage", "reference", "hold", "", "\0"))
                for _ in range(rnd.randint(0, 3))}
    kind = rnd.choice(("hold", "circle", "petal", "bogus", None, 3))
    params = {}
    for _ in range(rnd.randint(0, 4)):
        key = rnd.choice(("P_m", "R_d", "radius_m", "period_s", "omega", "center", "A", "x", "T_s"))
        params[key] = rnd.choice((_num(rnd), [_num(rnd) for _ in range(rnd.choice((3, 3, 2)))],
                                  [[_num(rnd)] * 3] * 3, "1", None, True))
    req = {"cmd": rnd.choice(("engage", "disengage", "reference", "reference", "bogus", 1, None)),
           "kind": kind, "params": params if rnd.random() < 0.9 else _json_value(rnd)}
    if k < 0.6:
        return _dumps(req)
    if k < 0.8:
        return _mutate(rnd, _dumps(req))
    if k < 0.9:
        return _dumps(_json_value(rnd))
    return _deep(rnd, b"[", b"]") if rnd.random() < 0.5 else rnd.randbytes(rnd.randint(0, 5000))


_DEFAULT_TOML = (Path(__file__).resolve().parents[1] / "config" / "default.toml").read_text()
_TOML_LINES = [ln for ln in _DEFAULT_TOML.splitlines()]
_TOML_VALUE_LINES = [i for i, ln in enumerate(_TOML_LINES) if "=" in ln and not ln.lstrip().startswith("#")]


def _toml_value(rnd: random.Random) -> str:
    k = rnd.random()
    if k < 0.4:
        return rnd.choice(("nan", "inf", "-inf", "+nan", "1e308", "-1e308", "1e400", "5e-324", "-0.0", "0",
                           "-1", "9223372036854775807", "99999999999999999999999", "true", '""', '"x"', "[]",
                           "{}", "[nan, nan, nan]", "[1e308, 0, 0]", "[[1, 2], [3]]", '["a", 1]', "1979-05-27", "9" * 5000))
    if k < 0.6:
        return "[" * rnd.choice((10, 100, 1000, 5000)) + "1" + "]" * rnd.choice((0, 10, 5000))
    if k < 0.7:
        return "{ a = " * rnd.choice((10, 100, 1000, 5000)) + "1"
    return repr(_num(rnd)).replace("'", '"')


def config_input(rnd: random.Random) -> str:
    lines = list(_TOML_LINES)
    k = rnd.random()
    if k < 0.6:
        for _ in range(rnd.randint(1, 3)):
            i = rnd.choice(_TOML_VALUE_LINES)
            key = lines[i].split("=", 1)[0]
            lines[i] = f"{key}= {_toml_value(rnd)}"
        return "\n".join(lines)
    text = "\n".join(lines).encode()
    if k < 0.9:
        return _mutate(rnd, text).decode("utf-8", errors="replace")
    return rnd.randbytes(rnd.randint(0, 400)).decode("latin-1")


# name -> (make the target, make an input)
INPUTS = {
    "pose_json": (lambda: pose_json, pose_json_input),
    "pose_cdr": (lambda: pose_cdr, pose_cdr_input),
    "mavlink": (_Mav, mavlink_input),
    "command": (_Cmd, command_input),
    "config": (lambda: config_text, config_input),
}


def fuzz(name: str, count: int, seed: int = 0, keep: int = 5) -> dict:
    make_target, make_input = INPUTS[name]
    target = make_target()
    rnd = random.Random(f"{name}:{seed}")
    res = {"inputs": 0, "rejected": 0, "crashes": 0}
    examples = []
    t0 = time.perf_counter()
    try:
        for _ in range(count):
            inp = make_input(rnd)
            res["inputs"] += 1
            try:
                ok = target(inp)
            except Crash as e:
                res["crashes"] += 1
                if len(examples) < keep:
                    examples.append({"input": repr(inp)[:300], "crash": str(e)[:300]})
                continue
            except Exception as e:      # escaped the decoder's own handling altogether
                res["crashes"] += 1
                if len(examples) < keep:
                    examples.append({"input": repr(inp)[:300], "crash": f"{type(e).__name__}: {str(e)[:300]}"})
                continue
            if not ok:
                res["rejected"] += 1
    finally:
        close = getattr(target, "close", None)
        if close is not None:
            close()
    res["seconds"] = round(time.perf_counter() - t0, 2)
    if examples:
        res["examples"] = examples
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=10_000, help="inputs per decoder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="one JSON object")
    ap.add_argument("--only", nargs="+", choices=sorted(INPUTS), help="these decoders only")
    a = ap.parse_args(argv)
    import logging
    logging.disable(logging.CRITICAL)       # the decoders log what they reject: not here
    out = {"count": a.count, "seed": a.seed,
           "decoders": {n: fuzz(n, a.count, a.seed) for n in (a.only or INPUTS)}}
    if a.json:
        print(json.dumps(out))
    else:
        for n, r in out["decoders"].items():
            print(f"{n:10s} {r['inputs']:8d} inputs {r['rejected']:8d} rejected {r['crashes']:6d} crashes "
                  f"({r['seconds']} s)")
            for e in r.get("examples", ()):
                print(f"    {e['crash']}\n      input {e['input']}")
    return 1 if any(r["crashes"] for r in out["decoders"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
