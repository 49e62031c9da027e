"""Waiting in tests without sleeping longer than needed."""
from __future__ import annotations

import time


def poll(pred, timeout=3.0, step=0.005) -> bool:
    """True as soon as pred() is, False if it still is not after `timeout` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())
