"""The log's topics, their JSON schemas, the metadata record and the schema version.

The log carries a metadata record "relsvc" written before any message: the log schema version,
the software version and the configuration of the run (JSON). Readers refuse a log without it
or with a schema version they do not know.

Topics: /relsvc/tick (relsvc/logs/tickrecord.py), /relsvc/event, /relsvc/recorder (the
recorder's own counters), the Foxglove topics (relsvc/logs/foxglove.py), and in a dry run's
sibling truth log (truth_log_path) /sim/truth and /sim/stall.
"""
from __future__ import annotations

from pathlib import Path

# of the records and metadata below; bump on incompatible change. 2: log_time is wall-clock
# Unix ns for every message (1: the monotonic clock for most, the wall clock for some), every
# record's t_ns is monotonic, and the Foxglove topics of relsvc/logs/foxglove.py
SCHEMA_VERSION = 2
MIN_SCHEMA_VERSION = 1          # oldest version this reader still reads (records unchanged since)
METADATA_NAME = "relsvc"
PROFILE = ""                    # not a ROS profile: JSON channels

TICK_TOPIC = "/relsvc/tick"
TOPIC_EVENT = "/relsvc/event"
TOPIC_RECORDER = "/relsvc/recorder"
TRUTH_TOPIC = "/sim/truth"
SIM_STALL_TOPIC = "/sim/stall"


def software_version() -> str:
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


TRUTH_SCHEMA = {
    "title": "relsvc.SimTruth",
    "description": "The simulator's true vehicle and object state (dry runs only); daemon monotonic clock",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "p_WB": {"type": "array"}, "q_WB": {"type": "array"}, "nu": {"type": "array"},
        "p_WC": {"type": "array"}, "q_WC": {"type": "array"},
        "lag_us": {"type": "number", "description": "how late the simulator computed this step (wall - sim time)"},
    },
    "required": ["t_ns", "p_WB", "q_WB", "p_WC", "q_WC"],
}

SIM_STALL_TOPIC = "/sim/stall"
SIM_STALL_SCHEMA = {
    "title": "relsvc.SimStall",
    "description": "A wake-up of the simulator's loop later than its truth log's stall_report_s (dry "
                   "runs only); daemon monotonic clock",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer", "description": "when the simulator's loop was due"},
        "late_us": {"type": "number", "description": "how late it woke"},
        "ran_us": {"type": ["number", "null"], "description": "its loop thread's time on a CPU meanwhile"},
        "waited_us": {"type": ["number", "null"],
                      "description": "its loop thread's time runnable but not run meanwhile (preempted)"},
    },
    "required": ["t_ns", "late_us"],
}
# the truth log's metadata key saying that its simulator reported its stalls, and above what
STALL_REPORT_KEY = "stall_report_s"


def truth_log_path(path: str | Path) -> Path:
    """Where a dry run's simulator recorded the true state for the log at `path`: beside it,
    <stem>.truth.mcap (the daemon's own log never holds the truth: it cannot know it)."""
    p = Path(path)
    return p.with_name(p.stem + ".truth.mcap")

