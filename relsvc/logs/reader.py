"""Reading relsvc MCAP logs: the checked reader, the fast topic reader, and recovery.

`LogReader(path)` reads sequentially (mcap's StreamReader, chunk CRCs checked), so a
complete log and a torn one go through the same code: a torn log is read up to its last
complete chunk, `reader.complete` is then False and `reader.error` says where it stopped.
`recover(src, dst)` rewrites a torn log as a complete, indexed file. `TopicReader` reads the
same records faster for the analysis and the replay (whole chunks, only the wanted topics).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from relsvc.logs.topics import METADATA_NAME, MIN_SCHEMA_VERSION, PROFILE, SCHEMA_VERSION, software_version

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
                           f"relsvc ({software_version()}) reads versions {MIN_SCHEMA_VERSION} to "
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
                raise _TornLog(_where(e, f)) from None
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
                self.error = TORN + str(e)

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


TORN = "log ends early (killed writer or damaged file): "      # the start of a torn log's error


def _where(e: Exception, f) -> str:
    """Where and why reading stopped: the exception and the file position."""
    return f"{type(e).__name__} at byte {f.tell()}: {e}"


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
        w.start(profile=PROFILE, library=f"relsvc {software_version()} (recovered)")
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


# -- the fast reader (analysis, replay) ----------------------------------------------------------

def _json_loads():
    """orjson when installed (4-5x faster on these float-heavy records, and exact: it parses
    a float's shortest repr back to the same double), else the standard library's."""
    try:
        import orjson
        return orjson.loads
    except ImportError:
        import json
        return json.loads


def _decompress(chunk) -> bytes:
    import zlib
    if chunk.compression == "zstd":
        import zstandard
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch (damaged data)")
    return data


def read_topics(path: Path, want: tuple) -> tuple[dict, bool | None, str | None]:
    """The decoded JSON messages of the wanted topics, in file order, and (complete, error)
    with LogReader's meaning. Same records as LogReader.messages, read faster: mcap's
    StreamReader hands over whole chunks (CRC checked), and their records are walked with
    struct offsets, decoding only the wanted messages; per record that is a few microseconds
    instead of tens (a 10-minute log has 240 000 records).

    The decoded records are millions of small objects without cycles: with the cyclic
    collector on, its passes over the growing heap cost more than the decoding itself (a
    10-minute log: 14 s of 18 s), so it is off while reading and restored after."""
    return without_gc(TopicReader(want).read)(path)


class TopicReader:
    """The messages of the topics in `want` (JSON-encoded channels only), decoded, in file order:
    LogReader.messages' records without their log times, read chunk by chunk (see read_topics).
    After a read, `complete` and `error` say how it ended, as LogReader's do."""

    def __init__(self, want: tuple):
        import struct
        self.loads = _json_loads()
        self.want = want
        self.channels: dict[int, str | None] = {}
        self.topics: set[str] = set()      # every channel's topic seen, wanted or not
        self.u16 = struct.Struct("<H").unpack_from
        self.u32 = struct.Struct("<I").unpack_from
        self.u64 = struct.Struct("<Q").unpack_from
        self.complete: bool | None = None
        self.error: str | None = None

    def channel(self, cid: int, topic: str, enc: str) -> None:
        self.topics.add(topic)
        self.channels[cid] = topic if (topic in self.want and enc == "json") else None

    def message(self, cid: int, payload, out: list) -> None:
        topic = self.channels.get(cid)
        if topic is not None:
            try:
                out.append((topic, self.loads(payload)))
            except ValueError:
                pass                # cannot happen with our writer; not data either way

    def chunk(self, data: bytes, out: list) -> None:
        u16, u32, u64 = self.u16, self.u32, self.u64
        pos, n = 0, len(data)
        while pos < n:
            op = data[pos]
            (ln,) = u64(data, pos + 1)
            body, pos = pos + 9, pos + 9 + ln
            if pos > n:
                raise ValueError("record runs past the end of its chunk")
            if op == 0x05:              # Message: channel u16, sequence u32, 2 x time u64, data
                self.message(u16(data, body)[0], data[body + 22:pos], out)
            elif op == 0x04:            # Channel: id u16, schema u16, topic, encoding, metadata
                (tl,) = u32(data, body + 4)
                (el,) = u32(data, body + 8 + tl)
                self.channel(u16(data, body)[0], data[body + 8:body + 8 + tl].decode(),
                             data[body + 12 + tl:body + 12 + tl + el].decode())

    def records(self, path: Path) -> Iterator[tuple[str, Any]]:
        """(topic, decoded message) in file order, a chunk's worth at a time; then
        self.complete and self.error say how the read ended."""
        from mcap.stream_reader import StreamReader
        with open(path, "rb") as f:
            it = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=1 << 28).records
            while True:
                out: list = []
                end = False
                try:
                    rec = next(it)
                    name = type(rec).__name__
                    if name == "Chunk":
                        self.chunk(_decompress(rec), out)
                    elif name == "Channel":
                        self.channel(rec.id, rec.topic, rec.message_encoding)
                    elif name == "Message":
                        self.message(rec.channel_id, rec.data, out)
                    elif name == "Footer":
                        self.complete, self.error = True, None
                except StopIteration:
                    end = True
                except Exception as e:  # EndOfFile, CRC, zstd, struct errors: torn or damaged
                    self.complete = False
                    self.error = TORN + _where(e, f)
                    end = True
                yield from out      # what a torn chunk held before its tear, too
                if end:
                    return

    def read(self, path: Path):
        got: dict[str, list] = {t: [] for t in self.want}
        for topic, d in self.records(path):
            got[topic].append(d)
        return got, self.complete, self.error


def without_gc(f):
    """Run f with the cyclic garbage collector off: the analysis builds hundreds of thousands
    of short lists without cycles, and the collector's passes over a heap that holds a block
    of decoded ticks cost as much as the work (reference counting still frees everything)."""
    import functools
    import gc

    @functools.wraps(f)
    def wrapper(*a, **kw):
        enabled = gc.isenabled()
        gc.disable()
        try:
            return f(*a, **kw)
        finally:
            if enabled:
                gc.enable()
    return wrapper
