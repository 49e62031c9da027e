"""The log's encoding: exact, JSON-able records of the controller's inputs, outputs and state,
and the JSON bytes the writer (and the live view, and the zenoh status) sends.

The replay tool must reproduce every tick bit for bit from a log, so what `step` consumed is
logged as a plain tree of dicts, lists, floats, ints, strings and None, and read back into the
same dataclasses and numpy arrays (fields annotated np.ndarray or views.FloatArray). JSON
writes floats with repr(), which round-trips every finite float64 exactly.

A dataclass becomes a dict with its fields plus "_type" (its class name); numpy arrays become
(nested) lists; tuples become lists. Decoding looks "_type" up among the dataclasses of
relsvc.core (registered on import) and turns a field annotated as np.ndarray back into a float
array; a list of dataclass dicts comes back as a tuple.

`encode(data)` makes the JSON bytes of a record directly (orjson when installed), in the form
encode_record would give, without building the tree first; non-finite numbers become null.
"""
from __future__ import annotations

import dataclasses
import importlib
import json
import math
import pkgutil
from typing import Any

import numpy as np

import relsvc.core

_REGISTRY: dict[str, type] = {}


def _registry() -> dict[str, type]:
    if not _REGISTRY:
        for mod in pkgutil.iter_modules(relsvc.core.__path__):
            m = importlib.import_module(f"relsvc.core.{mod.name}")
            for obj in vars(m).values():
                if dataclasses.is_dataclass(obj) and isinstance(obj, type) and obj.__module__ == m.__name__:
                    _REGISTRY[obj.__name__] = obj
    return _REGISTRY


def encode_record(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        d = {"_type": type(x).__name__}
        for f in dataclasses.fields(x):
            d[f.name] = encode_record(getattr(x, f.name))
        return d
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (list, tuple)):
        return [encode_record(v) for v in x]
    if isinstance(x, dict):
        return {str(k): encode_record(v) for k, v in x.items()}
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise TypeError(f"cannot record a {type(x).__name__}")


def decode_record(x: Any) -> Any:
    if isinstance(x, dict) and "_type" in x:
        cls = _registry().get(x["_type"])
        if cls is None:
            raise ValueError(f"unknown record type {x['_type']!r}")
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name not in x:
                continue                      # a field added later keeps its default
            v = x[f.name]
            ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
            if ("ndarray" in ann or "FloatArray" in ann) and isinstance(v, list):
                kwargs[f.name] = np.array(v, dtype=float)
            else:
                kwargs[f.name] = decode_record(v)
        return cls(**kwargs)
    if isinstance(x, list):
        if x and all(isinstance(v, dict) and "_type" in v for v in x):
            return tuple(decode_record(v) for v in x)
        return [decode_record(v) for v in x]
    if isinstance(x, dict):
        return {k: decode_record(v) for k, v in x.items()}
    return x


# -- JSON bytes -----------------------------------------------------------------------------------

_DC_FIELDS: dict = {}            # dataclass -> its field names, looked up once

_PLAIN = (float, int, str, bool, type(None), np.ndarray, tuple, list)
_PLAIN_TYPES = frozenset(_PLAIN)    # the exact types: one set lookup per field on the usual path


def _dataclass_shallow(o) -> dict:
    """encode_record(o) one level deep: {"_type": class name, field: value, ...} with the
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
        # in the exact form decode_record reads back for the replay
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


def encode_fast(data: Any) -> bytes | None:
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
        payload = encode_fast(data)
        if payload is not None:
            return payload, False
    try:
        return json.dumps(data, separators=(",", ":"), allow_nan=False, default=_default).encode(), False
    except ValueError:          # NaN or infinity somewhere: not JSON, Foxglove would reject it
        return json.dumps(_finite_or_none(data), separators=(",", ":"), allow_nan=False,
                          default=_default).encode(), True
