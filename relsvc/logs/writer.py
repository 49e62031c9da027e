"""The MCAP log of a run, written: a writer thread behind a bounded queue.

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

What Foxglove shows (relsvc/logs/foxglove.py): with a `view` (for_config makes one), the writer
derives the transforms, poses and scene of each tick record on its own thread. The first
message of every log is the fixed "enu" -> "world" transform (the view repeats it).
"""
from __future__ import annotations

import collections
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

from relsvc.logclock import LogClock
from relsvc.logs.encode import encode
from relsvc.logs.foxglove import FRAME_TRANSFORM_SCHEMA, TOPIC_TF, FoxgloveView, enu_transform, frame_transform
from relsvc.logs.foxglove import TOPICS as FOXGLOVE_TOPICS
from relsvc.logs.tickrecord import event_record
from relsvc.logs.topics import (EVENT_SCHEMA, METADATA_NAME, PROFILE, RECORDER_SCHEMA, SCHEMA_VERSION, TOPIC_EVENT,
                                TOPIC_RECORDER, software_version)
from relsvc.osthread import NamedThread

log = logging.getLogger(__name__)

# the topics every log has
BUILTIN_TOPICS = {
    TOPIC_TF: FRAME_TRANSFORM_SCHEMA,
    TOPIC_EVENT: EVENT_SCHEMA,
    TOPIC_RECORDER: RECORDER_SCHEMA,
}

YIELD_EVERY_S = 1e-4             # the writer releases the GIL at least this often while writing


# -- writer -------------------------------------------------------------------------------------

class Recorder:
    """MCAP writer on its own thread. `topics` maps a topic name to its JSON schema (a dict
    with a "title", used as the schema name); /tf, /relsvc/event and /relsvc/recorder are
    always there. `config` (a JSON-able dict, e.g. Config.to_dict()) is stored in the log.
    `clock` maps the records' monotonic t_ns to log times (default: taken now); `view` (a
    relsvc.logs.foxglove.FoxgloveView) adds the Foxglove messages derived from each record."""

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
            self._writer.start(profile=PROFILE, library=f"relsvc {software_version()}")
            meta = {"schema_version": str(SCHEMA_VERSION),
                    "software_version": software_version(),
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

    def close(self, timeout: float | None = 10.0) -> dict:
        """Drain the queue, write the summary (the file becomes complete and indexed), close.
        Waits `timeout` seconds for the writer thread (None: as long as it takes, for an
        offline log queued at once). Returns the final stats. Safe to call twice."""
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


MALLOC_ARENAS = 2
_M_ARENA_MAX = -8           # glibc's mallopt parameter


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """At most `n` glibc malloc arenas for this process (mallopt M_ARENA_MAX; elsewhere
    nothing), before the daemon's threads start. Why: each thread that allocates gets an arena
    of its own up to 8 per core, and the free pages spread over them stay mapped between trims:
    a 10-minute dry run grew 2.6 MB after its first minute with the default and 0.2-0.6 MB with
    two arenas (docs/memory.md). The loop, the MAVLink reader, zenoh's and the writer's threads
    then share two, a lock taken only for a malloc. True if the limit was set."""
    try:
        import ctypes
        return bool(ctypes.CDLL("libc.so.6").mallopt(_M_ARENA_MAX, int(n)))
    except (OSError, AttributeError):
        return False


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
