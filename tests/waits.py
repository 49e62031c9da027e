"""Waiting in tests without sleeping longer than needed."""
from __future__ import annotations

import time


def poll(pred, timeout=3.0, step=0.005):
    """pred()'s first truthy value, or its last (falsy) one after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()
