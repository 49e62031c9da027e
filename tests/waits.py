"""Waiting in tests without sleeping longer than needed."""
from __future__ import annotations

import time


def poll(pred, timeout=30.0, step=0.005):
    """pred()'s first truthy value, or its last (falsy) one after `timeout` seconds. Timeouts
    are generous (a loaded CI machine may take many times a quiet one's time): a condition met
    returns at once, so a long timeout costs only the runs that fail."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()
