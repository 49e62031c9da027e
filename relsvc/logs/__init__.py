"""The MCAP log of a run, in one package: what a log holds and how it is written and read.

- topics.py: the topics, their JSON schemas, the metadata record and the schema version
- encode.py: records of the controller's dataclasses (exact, for the replay) and their JSON bytes
- tickrecord.py: the tick record and the event record, built in one place for every writer
- foxglove.py: the Foxglove messages derived from the tick records (the writer and the live view)
- writer.py: the Recorder (a writer thread behind a bounded queue)
- reader.py: LogReader (checked, torn logs included), TopicReader (fast, for the analysis and
  the replay), recover()

The names most callers need are importable from relsvc.logs itself.
"""
from relsvc.logs.reader import LogError, LogReader, recover
from relsvc.logs.tickrecord import event_record, tick_record, timing_record
from relsvc.logs.topics import (EVENT_SCHEMA, RECORDER_SCHEMA, SCHEMA_VERSION, SIM_STALL_SCHEMA, SIM_STALL_TOPIC,
                                STALL_REPORT_KEY, TICK_SCHEMA, TICK_TOPIC, TOPIC_EVENT, TOPIC_RECORDER,
                                TRUTH_SCHEMA, TRUTH_TOPIC, truth_log_path)
from relsvc.logs.writer import Recorder

__all__ = ["EVENT_SCHEMA", "RECORDER_SCHEMA", "SCHEMA_VERSION", "SIM_STALL_SCHEMA", "SIM_STALL_TOPIC",
           "STALL_REPORT_KEY", "TICK_SCHEMA", "TICK_TOPIC", "TOPIC_EVENT", "TOPIC_RECORDER", "TRUTH_SCHEMA",
           "TRUTH_TOPIC", "LogError", "LogReader", "Recorder", "event_record", "recover", "tick_record",
           "timing_record", "truth_log_path"]
