"""Exact, JSON-able records of the controller's inputs, outputs and state.

The replay tool must reproduce every tick bit for bit from a log, so what `step` consumed is
logged as a plain tree of dicts, lists, floats, ints, strings and None, and read back into the
same dataclasses and numpy arrays (fields annotated np.ndarray or views.FloatArray). JSON
writes floats with repr(), which round-trips every finite float64 exactly.

A dataclass becomes a dict with its fields plus "_type" (its class name); numpy arrays become
(nested) lists; tuples become lists. Decoding looks "_type" up among the dataclasses of
relsvc.core (registered on import) and turns a field annotated as np.ndarray back into a float
array; a list of dataclass dicts comes back as a tuple.
"""
from __future__ import annotations

import dataclasses
import importlib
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


def encode(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        d = {"_type": type(x).__name__}
        for f in dataclasses.fields(x):
            d[f.name] = encode(getattr(x, f.name))
        return d
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, (list, tuple)):
        return [encode(v) for v in x]
    if isinstance(x, dict):
        return {str(k): encode(v) for k, v in x.items()}
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise TypeError(f"cannot record a {type(x).__name__}")


def decode(x: Any) -> Any:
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
                kwargs[f.name] = decode(v)
        return cls(**kwargs)
    if isinstance(x, list):
        if x and all(isinstance(v, dict) and "_type" in v for v in x):
            return tuple(decode(v) for v in x)
        return [decode(v) for v in x]
    if isinstance(x, dict):
        return {k: decode(v) for k, v in x.items()}
    return x
