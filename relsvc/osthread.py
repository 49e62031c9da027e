"""Threads that carry their names to the operating system.

CPython names its threads for Python only: top -H, ps -L, /proc/PID/task/*/comm, a kernel
trace and so `relsvc latetrace` see every one of them as "python". A NamedThread also sets
the kernel's name of its thread (Linux prctl PR_SET_NAME, 15 bytes) when it starts, so that
"who held the GIL" or "what ran on the loop's CPU" names the daemon's part."""
from __future__ import annotations

import ctypes
import sys
import threading

PR_SET_NAME = 15
OS_NAME_MAX = 15        # bytes, without the terminating NUL

_prctl = None
if sys.platform.startswith("linux"):
    try:
        _prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        _prctl = None


def set_os_thread_name(name: str) -> bool:
    """Name the calling thread for the OS (truncated to 15 bytes); False where that is not
    possible."""
    if _prctl is None:
        return False
    raw = name.encode("utf-8", "replace")[:OS_NAME_MAX]
    return _prctl(PR_SET_NAME, ctypes.c_char_p(raw), 0, 0, 0) == 0


class NamedThread(threading.Thread):
    """threading.Thread whose OS-level name is its name."""

    def run(self) -> None:
        set_os_thread_name(self.name)
        super().run()
