"""MCAP log of a run: a writer thread behind a bounded queue, and the readers tools/ use.

Writing. `Recorder.record(topic, data)` appends the record to a bounded queue and returns at once
(a few microseconds; it wakes no thread): the control loop never waits on disk, JSON encoding or
compression. The writer wakes when `kick()` is called (the daemon's loop does it every few ticks,
right after a tick, so the writer works while the loop sleeps instead of competing with a tick
for the GIL) or at the latest every `poll_s` (0.1 s; producers that never kick). When the queue
is full the record is dropped and counted (per topic); drops are reported in `stats()`, logged,
and written into the log itself on the `/relsvc/recorder` topic. The writer thread encodes
each record as JSON (schema encoding `jsonschema`, message encoding `json`), compresses chunks
with zstd and closes the open chunk every `flush_interval_s` (mcap's Writer.flush), so a
process killed with SIGKILL leaves a file readable up to its last flush. `close()` drains the
queue and writes the summary, which makes the file indexed and complete.

Floats round-trip exactly: json encodes a float with repr(), the shortest string that reads
back as the same double, so a replay fed from the log sees the controller's inputs bit for bit.
Non-finite numbers (not JSON) are written as null and counted; the decoders upstream never let
one into the controller's inputs.

Times (relsvc/logclock.py): every message's log_time and publish_time is wall-clock Unix ns,
`clock.wall_ns(t_ns)` of the record's monotonic stamp; the records keep that stamp (t_ns). The
writer writes in queue order and never lets a log time go below the previous one (a record
queued late by another thread is written at the latest log time; its t_ns keeps the truth), so
the file is in log_time order and its summary's start and end are the run's. At each flush the
writer checks the wall clock against the mapping and writes a "clock" event when it was stepped.

What Foxglove shows (relsvc/foxglove.py): with a `view` (for_config makes one), the writer
derives the transforms, poses and scene of each tick record on its own thread. The first
message of every log is the fixed "enu" -> "world" transform (the view repeats it).

The log carries a metadata record "relsvc" written before any message: the log schema version,
the software version and the configuration of the run (JSON). Readers refuse a log without it
or with a schema version they do not know.

Reading. `LogReader(path)` reads sequentially (mcap's StreamReader, chunk CRCs checked), so a
complete log and a torn one go through the same code: a torn log is read up to its last
complete chunk, `reader.complete` is then False and `reader.error` says where it stopped.
`recover(src, dst)` rewrites a torn log as a complete, indexed file.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from relsvc.foxglove import (FRAME_B, FRAME_C, FRAME_ENU, FRAME_TRANSFORM_SCHEMA, FRAME_W,  # noqa: F401
                             Q_ENU_NED, TOPIC_TF, FoxgloveView,
                             TOPICS as FOXGLOVE_TOPICS, enu_transform, frame_transform)
from relsvc.logclock import LogClock
from relsvc.osthread import NamedThread

log = logging.getLogger(__name__)

# of the records and metadata below; bump on incompatible change. 2: log_time is wall-clock
# Unix ns for every message (1: the monotonic clock for most, the wall clock for some), every
# record's t_ns is monotonic, and the Foxglove topics of relsvc/foxglove.py
SCHEMA_VERSION = 2
MIN_SCHEMA_VERSION = 1          # oldest version this reader still reads (records unchanged since)
METADATA_NAME = "relsvc"
PROFILE = ""                    # not a ROS profile: JSON channels


YIELD_EVERY_S = 1e-4             # the writer releases the GIL at least this often while writing

TOPIC_EVENT = "/relsvc/event"
TOPIC_RECORDER = "/relsvc/recorder"


def _software_version() -> str:
    try:
        from importlib.metadata import version
        return version("relsvc")
    except Exception:           # running from a tree that is not installed
        return "unknown"


# -- schemas ------------------------------------------------------------------------------------

def _vec(n: int | None = None, desc: str = "") -> dict:
    d: dict = {"type": "array", "items": {"type": ["number", "null"]}}
    if n is not None:
        d["minItems"] = d["maxItems"] = n
    if desc:
        d["description"] = desc
    return d


# The tick record: the service decides its content; the schema names the parts every tick
# has and leaves the rest open, so adding a field does not need a schema version change.
TICK_SCHEMA = {
    "title": "relsvc.Tick",
    "description": "One control tick: inputs as received, estimates, reference, errors in C, "
                   "wrench requested and applied, commands, timing, state. Times: integer ns.",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 0},
        "t_ns": {"type": "integer", "description": "tick start, daemon monotonic clock [ns]"},
        "state": {"type": "string"},
        "inputs": {"type": "object"},
        "estimate": {"type": "object"},
        "reference": {"type": "object"},
        "error_C": {"type": "object"},
        "tau_req": _vec(6, "requested wrench in B [N, N m]"),
        "tau_applied": _vec(6, "wrench the actuation delivers [N, N m]"),
        "commands": {"type": ["object", "null"]},
        "timing": {"type": "object"},
    },
    "required": ["seq", "t_ns", "state"],
}

EVENT_SCHEMA = {
    "title": "relsvc.Event",
    "description": "Something that happened once: a state change, a failsafe and its cause, a "
                   "command received and its outcome, a warning.",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "description": "monotonic clock [ns]"},
        "kind": {"type": "string"},
        "message": {"type": "string"},
        "detail": {"type": "object"},
    },
    "required": ["t_ns", "kind"],
}

RECORDER_SCHEMA = {
    "title": "relsvc.RecorderStats",
    "description": "The recorder's own counters, written when records were dropped and at close",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "description": "monotonic clock [ns]"},
        "written": {"type": "integer"},
        "dropped": {"type": "integer"},
        "dropped_by_topic": {"type": "object"},
        "nonfinite": {"type": "integer"},
        "unencodable": {"type": "integer"},
        "queue_high_water": {"type": "integer"},
        "final": {"type": "boolean"},
    },
    "required": ["t_ns", "written", "dropped"],
}

BUILTIN_TOPICS = {
    TOPIC_TF: FRAME_TRANSFORM_SCHEMA,
    TOPIC_EVENT: EVENT_SCHEMA,
    TOPIC_RECORDER: RECORDER_SCHEMA,
}

_Q_ENU_NED = Q_ENU_NED


# -- encoding -----------------------------------------------------------------------------------

_DC_FIELDS: dict = {}            # dataclass -> its field names, looked up once

_PLAIN = (float, int, str, bool, type(None), np.ndarray, tuple, list)
_PLAIN_TYPES = frozenset(_PLAIN)    # the exact types: one set lookup per field on the usual path


def _dataclass_shallow(o) -> dict:
    """relsvc.records.encode(o) one level deep: {"_type": class name, field: value, ...} with the
    values left for the encoder, which comes back here for the arrays and dataclasses inside
    (the same JSON as the full walk, without building the tree in Python first). A field of
    another kind (a dict, a numpy scalar, ...) takes the full walk."""
    cls = type(o)
    names = _DC_FIELDS.get(cls)
    if names is None:
        names = _DC_FIELDS[cls] = tuple(f.name for f in dataclasses.fields(o))
    d = {"_type": cls.__name__}
    for n in names:
        v = getattr(o, n)
        if type(v) not in _PLAIN_TYPES and (not isinstance(v, _PLAIN) or isinstance(v, dict)):
            from relsvc.records import encode as encode_record
            return encode_record(o)
        d[n] = v
    return d


def _default(o):
    if type(o) in _DC_FIELDS:          # the usual case: a dataclass of the tick's inputs seen before
        return _dataclass_shallow(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (tuple, set, frozenset)):
        return list(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        # the controller's inputs, encoded here on the writer thread rather than in the loop,
        # in the exact form relsvc.records.decode reads back for the replay
        return _dataclass_shallow(o)
    raise TypeError(f"cannot record a {type(o).__name__}")


def _finite_or_none(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_none(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite_or_none(o.tolist())
    if isinstance(o, np.generic):
        return _finite_or_none(o.item())
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return _finite_or_none(_default(o))
    return o


try:                            # optional: 4x faster encoding (and a shorter hold of the GIL)
    import orjson
    _ORJSON_OPT = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY
except ImportError:             # pragma: no cover - the json module does the same, slower
    orjson = None


def _count_nones(d: dict) -> int:
    """None values of a dict and of the dicts in it: the nulls a record may legitimately hold."""
    n = 0
    for v in d.values():
        if v is None:
            n += 1
        elif type(v) is dict:
            for w in v.values():
                if w is None:
                    n += 1
    return n


def _encode_fast(data: Any) -> bytes | None:
    """orjson's encoding of a record when it is certainly the json module's (the same values:
    both write the shortest repr that reads back as the same double), else None. orjson writes
    NaN and infinity as null without a word, so its output is only taken when every null in it
    is a None counted in the record (a non-finite number is then impossible); anything else
    (a NaN, a None deeper down, "null" inside a string, an int beyond 64 bits) goes the json
    module's way, which is exact. Measured on a dry run's records: 11 us instead of 48."""
    counted = 0

    def default(o):
        nonlocal counted
        r = _default(o)
        if type(r) is dict:
            counted += _count_nones(r)
        return r
    try:
        payload = orjson.dumps(data, default=default, option=_ORJSON_OPT)
    except TypeError:           # orjson.JSONEncodeError: unsupported type, big int, ...
        return None
    nulls = payload.count(b"null")
    if nulls and nulls != counted + (_count_nones(data) if type(data) is dict else 0):
        return None
    return payload


def encode(data: Any) -> tuple[bytes, bool]:
    """JSON bytes of a record, and whether non-finite numbers had to be replaced by null."""
    if orjson is not None:
        payload = _encode_fast(data)
        if payload is not None:
            return payload, False
    try:
        return json.dumps(data, separators=(",", ":"), allow_nan=False, default=_default).encode(), False
    except ValueError:          # NaN or infinity somewhere: not JSON, Foxglove would reject it
        return json.dumps(_finite_or_none(data), separators=(",", ":"), allow_nan=False,
                          default=_default).encode(), True


def event_record(kind: str, message: str, detail: dict | None, t_ns: int) -> dict:
    """The /relsvc/event record: t_ns on the monotonic clock, as the ticks'."""
    d = {"t_ns": int(t_ns), "kind": kind, "message": message}
    if detail:
        d["detail"] = detail
    return d


# -- writer -------------------------------------------------------------------------------------

class Recorder:
    """MCAP writer on its own thread. `topics` maps a topic name to its JSON schema (a dict
    with a "title", used as the schema name); /tf, /relsvc/event and /relsvc/recorder are
    always there. `config` (a JSON-able dict, e.g. Config.to_dict()) is stored in the log.
    `clock` maps the records' monotonic t_ns to log times (default: taken now); `view` (a
    relsvc.foxglove.FoxgloveView) adds the Foxglove messages derived from each record."""

    def __init__(self, path: str | Path, topics: dict[str, dict] | None = None, *,
                 config: dict | None = None, metadata: dict[str, str] | None = None,
                 queue_size: int = 4096, flush_interval_s: float = 1.0,
                 chunk_size: int = 1 << 20, compression: str = "zstd", fsync: bool = False,
                 clock: LogClock | None = None, view: FoxgloveView | None = None):
        from mcap.writer import CompressionType, Writer
        self.path = Path(path)
        self.clock = LogClock() if clock is None else clock
        self._view = view
        self._last_log_time = 0
        self._topics: dict[str, dict] = dict(BUILTIN_TOPICS)
        if view is not None:
            self._topics.update(FOXGLOVE_TOPICS)
        for name, schema in (topics or {}).items():
            self._check_topic(name, schema)
            self._topics[name] = schema
        self._flush_interval = float(flush_interval_s)
        self._next_trim = time.monotonic() + TRIM_EVERY_S
        self._fsync = fsync
        # A deque, not a queue.Queue: append is atomic and wakes nobody. A Queue's notify costs
        # the producer ~30 us (the woken writer contends for the GIL) on every record; the
        # writer is woken by kick() at a moment the producer chooses, or polls.
        self._q: collections.deque = collections.deque()
        self._maxsize = int(queue_size)
        self._poll_s = min(0.1, self._flush_interval)
        self._stop = threading.Event()
        self._kick = threading.Event()
        self._dropped: dict[str, int] = {}
        self._drop_lock = threading.Lock()
        self._dropped_total = 0
        self._written = 0
        self._nonfinite = 0
        self._unencodable = 0
        self._high_water = 0
        self._error: str | None = None
        self._closed = False
        self._lock = threading.Lock()           # close() from any thread, once
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        # "xb": never overwrite a previous run's log
        self._file = open(self.path, "xb")
        try:
            self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=comp)
            self._writer.start(profile=PROFILE, library=f"relsvc {_software_version()}")
            meta = {"schema_version": str(SCHEMA_VERSION),
                    "software_version": _software_version(),
                    "config": json.dumps(config if config is not None else {}, allow_nan=False),
                    "started_utc_ns": str(time.time_ns())}
            for k, v in (metadata or {}).items():
                if k in meta:
                    raise ValueError(f"metadata key {k!r} is reserved")
                meta[str(k)] = str(v)
            # before any message, so that a reader of a torn log finds it
            self._writer.add_metadata(METADATA_NAME, meta)
            self._writer.flush()
        except BaseException:
            self._file.close()
            raise
        self._channels: dict[str, int] = {}
        self._thread = NamedThread(target=self._run, name="relsvc-recorder", daemon=True)
        self._thread.start()

    @classmethod
    def in_directory(cls, directory: str | Path, prefix: str = "relsvc", **kw) -> "Recorder":
        """A new log named <prefix>-<UTC time>.mcap in `directory` (created if needed)."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        for i in range(1000):
            p = d / (f"{prefix}-{stamp}.mcap" if i == 0 else f"{prefix}-{stamp}-{i}.mcap")
            if not p.exists():
                try:
                    return cls(p, **kw)
                except FileExistsError:
                    continue
        raise FileExistsError(f"no free log name in {d}")

    @classmethod
    def for_config(cls, cfg, topics: dict, *, prefix: str = "relsvc", directory=None,
                   metadata: dict | None = None) -> "Recorder":
        """A new log for a run of configuration `cfg` (a relsvc.config.Config): its [log]
        settings, and the configuration itself stored in the log."""
        lg = cfg.log
        return cls.in_directory(lg.directory if directory is None else directory, prefix=prefix,
                                topics=topics, config=cfg.to_dict(), metadata=metadata,
                                queue_size=lg.queue_size, flush_interval_s=lg.flush_interval_s,
                                chunk_size=lg.chunk_size, compression=lg.compression, fsync=lg.fsync,
                                view=FoxgloveView(cfg.reference, cfg.controller.rate_hz))

    @staticmethod
    def _check_topic(name: str, schema: dict) -> None:
        if not isinstance(name, str) or not name:
            raise ValueError(f"topic must be a non-empty string, got {name!r}")
        if not isinstance(schema, dict) or not isinstance(schema.get("title"), str):
            raise ValueError(f"topic {name!r}: schema must be a JSON schema dict with a 'title'")

    def add_topic(self, name: str, schema: dict) -> None:
        """Declare another topic (any thread, any time before close)."""
        self._check_topic(name, schema)
        self._topics[name] = schema

    # -- producer side: never blocks --------------------------------------------------------
    def record(self, topic: str, data: Any, log_time_ns: int | None = None) -> bool:
        """Queue `data` for `topic`; False when dropped (queue full, closed or failed). The
        recorder owns `data` from here on: do not change it afterwards. log_time_ns: wall-clock
        Unix ns, `clock.wall_ns(t_ns)` of the record's monotonic stamp (default: now)."""
        if topic not in self._topics:
            raise KeyError(f"topic {topic!r} was not declared (known: {', '.join(self._topics)})")
        t = self.clock.now_ns() if log_time_ns is None else int(log_time_ns)
        if not self._closed and self._error is None and len(self._q) < self._maxsize:
            self._q.append((topic, t, data))
            return True
        with self._drop_lock:       # only on the (rare) drop path: exact counts from any thread
            self._dropped[topic] = self._dropped.get(topic, 0) + 1
            self._dropped_total += 1
        return False

    def kick(self) -> None:
        """Wake the writer now to write what is queued. The daemon calls it after a tick, when
        the next deadline is far: the writer's batch then runs in the loop's idle time. Measured
        in dry runs against a writer polling every 10 ms at random phase: its wake-ups fell
        inside ticks and took the GIL from them."""
        self._kick.set()

    def record_tf(self, t_ns: int, parent: str, child: str, p, q_wxyz, log_time_ns: int | None = None) -> bool:
        """A transform stamped t_ns (wall-clock Unix ns, as Foxglove reads it)."""
        return self.record(TOPIC_TF, frame_transform(t_ns, parent, child, p, q_wxyz),
                           t_ns if log_time_ns is None else log_time_ns)

    def event(self, kind: str, message: str = "", detail: dict | None = None, t_ns: int | None = None) -> bool:
        """An event at monotonic t_ns (default: now)."""
        d = event_record(kind, message, detail, time.monotonic_ns() if t_ns is None else t_ns)
        return self.record(TOPIC_EVENT, d, self.clock.wall_ns(d["t_ns"]))

    def stats(self) -> dict:
        return {"written": self._written, "dropped": self._dropped_total,
                "dropped_by_topic": dict(self._dropped), "queued": len(self._q),
                "queue_high_water": self._high_water, "nonfinite": self._nonfinite,
                "unencodable": self._unencodable, "error": self._error, "path": str(self.path)}

    # -- writer thread ----------------------------------------------------------------------
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = self._topics[topic]
            sid = self._writer.register_schema(schema["title"], "jsonschema",
                                               json.dumps(schema).encode())
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, t: int, data: Any) -> None:
        self._add(topic, t, data)
        if self._view is not None:
            for topic2, data2 in self._view.messages(topic, t, data):
                self._add(topic2, t, data2)

    def _add(self, topic: str, t: int, data: Any) -> None:
        if t < self._last_log_time:
            t = self._last_log_time         # queued late by another thread: keep the file in order
        try:
            payload, replaced = encode(data)
        except (TypeError, ValueError) as e:        # a bug in the caller: report, keep running
            self._unencodable += 1
            if self._unencodable <= 5:
                log.error("recorder: cannot encode a %s record: %s", topic, e)
            return
        if replaced:
            self._nonfinite += 1
        self._writer.add_message(self._channel(topic), log_time=t, publish_time=t, data=payload,
                                 sequence=self._written & 0xFFFFFFFF)
        self._last_log_time = t
        self._written += 1

    def _flush(self) -> None:
        self._writer.flush()                # closes the open chunk: readable after a SIGKILL
        if self._fsync:
            os.fsync(self._file.fileno())
        now = time.monotonic()
        if now >= self._next_trim:
            self._next_trim = now + TRIM_EVERY_S
            release_free_memory()

    def _stats_record(self, final: bool) -> None:
        d = {"t_ns": time.monotonic_ns(), "written": self._written, "dropped": self._dropped_total,
             "dropped_by_topic": dict(self._dropped), "nonfinite": self._nonfinite,
             "unencodable": self._unencodable, "queue_high_water": self._high_water, "final": final}
        # at the latest log time: a stamp of now would be ahead of the ticks still queued
        self._write(TOPIC_RECORDER, self._last_log_time, d)

    def _check_clock(self) -> None:
        step = self.clock.new_step()
        if step is not None:
            log.warning("recorder: the wall clock was stepped by %+.3f s; the log keeps its own "
                        "time line (log_time = the wall clock at the start + monotonic time)", step * 1e-9)
            d = event_record("clock", f"wall clock stepped by {step * 1e-9:+.3f} s since the log began; "
                             "log times keep the mapping taken at the start", {"step_ns": step},
                             time.monotonic_ns())
            self._write(TOPIC_EVENT, self._last_log_time, d)

    def _run(self) -> None:
        interval = self._flush_interval
        next_flush = time.monotonic() + interval
        reported_drops = 0
        q = self._q
        try:
            t = self.clock.now_ns()
            self._write(TOPIC_TF, t, enu_transform(t))
            while not self._stop.is_set():
                n = len(q)
                if n > self._high_water:
                    self._high_water = n
                yielded = time.monotonic()
                while q and not self._stop.is_set():
                    self._write(*q.popleft())
                    now = time.monotonic()
                    if now - yielded > YIELD_EVERY_S:
                        # hand the GIL back: a control loop waking up now waits for a few
                        # records' encoding, not for a batch (nor the 5 ms switch interval)
                        time.sleep(0)
                        yielded = now
                    if now >= next_flush:
                        break
                now = time.monotonic()
                if now >= next_flush:
                    if self._dropped_total != reported_drops:
                        log.warning("recorder: %d records dropped so far (queue full): %s",
                                    self._dropped_total, dict(self._dropped))
                        reported_drops = self._dropped_total
                        self._stats_record(final=False)
                    self._check_clock()
                    self._flush()
                    next_flush = max(next_flush + interval, now + 0.5 * interval)
                elif not q:
                    self._kick.wait(min(self._poll_s, max(0.0, next_flush - now)))
                    self._kick.clear()
            while q:                        # drain what was queued before close()
                self._write(*q.popleft())
            self._stats_record(final=True)
        except Exception as e:              # disk full, I/O error: stop recording, not the loop
            self._error = f"{type(e).__name__}: {e}"
            log.error("recorder: writing %s failed, recording stopped: %s", self.path, self._error)

    def close(self, timeout: float = 10.0) -> dict:
        """Drain the queue, write the summary (the file becomes complete and indexed), close.
        Returns the final stats. Safe to call twice."""
        with self._lock:
            if not self._closed:
                self._closed = True         # record() refuses from here on
                self._stop.set()
                self._kick.set()
                self._thread.join(timeout)
                if self._thread.is_alive():
                    self._error = self._error or "writer thread did not finish in time"
                elif self._error is None:
                    try:
                        self._writer.finish()
                        if self._fsync:
                            os.fsync(self._file.fileno())
                    except Exception as e:
                        self._error = f"{type(e).__name__}: {e}"
                self._file.close()
        return self.stats()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_LIBC_TRIM = None
# how often the writer hands free heap pages back (release_free_memory): a trim takes ~0.6 ms
# and holds each malloc arena's lock meanwhile, so seldom, and right after a flush (the writer
# runs in the loop's idle time after a kick)
TRIM_EVERY_S = 30.0


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc malloc_trim; elsewhere nothing).
    Why: the daemon's native heap (zenoh's threads, zstd, the decoders) frees as much as it
    allocates, but spread over glibc's per-thread arenas its free pages stay mapped, and the
    process grew steadily: a 10-minute dry run 74.6 -> 79.2 MB after its first minute while
    Python's own objects grew ~0.2 MB per 4 minutes (tracemalloc, docs/memory.md); with a trim
    at every flush, 72.0 -> 74.1 MB. ctypes releases the GIL for the call."""
    global _LIBC_TRIM
    if _LIBC_TRIM is None:
        try:
            import ctypes
            _LIBC_TRIM = ctypes.CDLL("libc.so.6").malloc_trim
            _LIBC_TRIM.argtypes = (ctypes.c_size_t,)
        except (OSError, AttributeError):
            _LIBC_TRIM = False
    if _LIBC_TRIM:
        _LIBC_TRIM(0)


# -- reading ------------------------------------------------------------------------------------

class LogError(Exception):
    """A log that cannot be read; the message says why and what to do."""


@dataclass(frozen=True)
class Record:
    topic: str
    log_time_ns: int
    data: Any                   # the decoded JSON


@dataclass
class LogReader:
    """A relsvc MCAP log. Construction checks that it is one, and of a schema version this
    reader knows (else LogError). Messages come in file order, which is the order they were
    recorded in."""
    path: Path
    schema_version: int = 0
    software_version: str = ""
    config: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    complete: bool | None = None        # known after a full pass: False for a torn log
    error: str | None = None            # where and why a torn log stopped

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.complete = None
        self.error = None
        meta = None
        with self._open() as f:
            try:
                for rec in self._records(f):
                    name = type(rec).__name__
                    if name == "Metadata" and rec.name == METADATA_NAME:
                        meta = dict(rec.metadata)
                        break
                    if name in ("Message", "Chunk", "Footer"):
                        break
            except _TornLog as e:
                if meta is None:
                    raise LogError(f"{self.path}: not readable as an MCAP log: {e}") from None
        if meta is None:
            raise LogError(f"{self.path}: not a relsvc log (no '{METADATA_NAME}' metadata record "
                           f"before the first message)")
        self.metadata = meta
        v = meta.get("schema_version", "")
        try:
            ver = int(v)
        except ValueError:
            raise LogError(f"{self.path}: bad schema_version {v!r} in the log's metadata") from None
        sw = meta.get("software_version", "unknown")
        if ver > SCHEMA_VERSION:
            raise LogError(f"{self.path}: written with log schema version {ver} (relsvc {sw}); this "
                           f"relsvc ({_software_version()}) reads versions {MIN_SCHEMA_VERSION} to "
                           f"{SCHEMA_VERSION}: read it with a newer relsvc")
        if ver < MIN_SCHEMA_VERSION:
            raise LogError(f"{self.path}: log schema version {ver} (relsvc {sw}) is no longer "
                           f"supported (oldest readable: {MIN_SCHEMA_VERSION}): read it with relsvc {sw}")
        self.schema_version = ver
        self.software_version = sw
        try:
            self.config = json.loads(meta.get("config", "{}"))
        except ValueError as e:
            raise LogError(f"{self.path}: the configuration in the log's metadata is not JSON: {e}") from None

    def _open(self):
        try:
            return open(self.path, "rb")
        except OSError as e:
            raise LogError(f"{self.path}: cannot open: {e.strerror or e}") from None

    @staticmethod
    def _records(f) -> Iterator:
        """Every record in file order, chunks unpacked; a tear or corruption ends the stream
        with _TornLog (all records before it were yielded)."""
        from mcap.stream_reader import StreamReader
        # chunk CRCs checked: a corrupted chunk ends the read instead of yielding garbage;
        # the record size limit keeps a corrupted length from allocating gigabytes
        it = StreamReader(f, validate_crcs=True, record_size_limit=1 << 28).records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except Exception as e:      # EndOfFile, InvalidMagic, CRC, zstd, struct errors...
                raise _TornLog(f"{type(e).__name__} at byte {f.tell()}: {e}") from None
            yield rec

    def messages(self, topics: list[str] | tuple[str, ...] | str | None = None) -> Iterator[Record]:
        """Decoded records (all topics, or those named), in file order. A torn log ends early:
        then `complete` is False and `error` says where."""
        if isinstance(topics, str):
            topics = (topics,)
        want = None if topics is None else set(topics)
        channels: dict[int, tuple[str, str]] = {}
        with self._open() as f:
            try:
                for rec in self._records(f):
                    name = type(rec).__name__
                    if name == "Channel":
                        channels[rec.id] = (rec.topic, rec.message_encoding)
                    elif name == "Message":
                        topic, enc = channels.get(rec.channel_id, (None, None))
                        if topic is None or (want is not None and topic not in want) or enc != "json":
                            continue
                        try:
                            data = json.loads(rec.data)
                        except ValueError:
                            data = None     # cannot happen with our writer; keep the count honest
                        yield Record(topic, rec.log_time, data)
                    elif name == "Footer":
                        self.complete = True
                        self.error = None
            except _TornLog as e:
                self.complete = False
                self.error = f"log ends early (killed writer or damaged file): {e}"

    def read(self, topic: str) -> list:
        """All records of one topic, as the decoded dicts."""
        return [r.data for r in self.messages((topic,))]

    def by_topic(self) -> dict[str, list]:
        out: dict[str, list] = {}
        for r in self.messages():
            out.setdefault(r.topic, []).append(r.data)
        return out

    def summary(self) -> dict:
        """One pass: per-topic message counts, first and last log time [ns], and whether the
        log is complete (closed cleanly) or where it was torn."""
        counts: dict[str, int] = {}
        first = last = None
        for r in self.messages():
            counts[r.topic] = counts.get(r.topic, 0) + 1
            if first is None:
                first = r.log_time_ns
            last = r.log_time_ns
        return {"path": str(self.path), "schema_version": self.schema_version,
                "software_version": self.software_version, "complete": self.complete,
                "error": self.error, "counts": counts, "first_ns": first, "last_ns": last}

    def topics(self) -> dict[str, str]:
        """Topic -> schema name, for the channels present (one pass over the file's start)."""
        out, schemas = {}, {}
        with self._open() as f:
            try:
                for rec in self._records(f):
                    name = type(rec).__name__
                    if name == "Schema":
                        schemas[rec.id] = rec.name
                    elif name == "Channel":
                        out[rec.topic] = schemas.get(rec.schema_id, "")
            except _TornLog:
                pass
        return out


class _TornLog(Exception):
    pass


def open_log(path: str | Path) -> LogReader:
    return LogReader(path)


def recover(src: str | Path, dst: str | Path) -> dict:
    """Rewrite a (possibly torn) relsvc log as a complete, indexed MCAP file: everything up to
    the last complete chunk. Refuses what LogReader refuses. Returns counts and the tear."""
    from mcap.writer import CompressionType, Writer
    reader = LogReader(src)             # refuses non-relsvc logs and unknown versions
    n = 0
    with open(src, "rb") as f, open(dst, "xb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=f"relsvc {_software_version()} (recovered)")
        schemas, channels = {}, {}
        error = None
        try:
            for rec in LogReader._records(f):
                name = type(rec).__name__
                if name == "Schema" and rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif name == "Channel" and rec.id not in channels:
                    channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schemas.get(rec.schema_id, 0), rec.metadata)
                elif name == "Metadata":
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif name == "Message" and rec.channel_id in channels:
                    w.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                  rec.sequence)
                    n += 1
        except _TornLog as e:
            error = str(e)
        w.finish()
    return {"messages": n, "was_complete": error is None, "error": error,
            "schema_version": reader.schema_version}
