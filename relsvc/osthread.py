"""Threads that carry their names to the operating system, and what the kernel says of them.

CPython names its threads for Python only: top -H, ps -L, /proc/PID/task/*/comm, a kernel
trace and so tools/latetrace.py see every one of them as "python". A NamedThread also sets
the kernel's name of its thread (Linux prctl PR_SET_NAME, 15 bytes) when it starts, so that
"who held the GIL" or "what ran on the loop's CPU" names the daemon's part."""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from typing import Iterator

PR_SET_NAME = 15
PR_GET_NAME = 16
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


def os_thread_name_of_this_thread() -> str | None:
    if _prctl is None:
        return None
    buf = ctypes.create_string_buffer(OS_NAME_MAX + 1)
    if _prctl(PR_GET_NAME, buf, 0, 0, 0) != 0:
        return None
    return buf.value.decode("utf-8", "replace")


@contextlib.contextmanager
def os_thread_name(name: str) -> Iterator[None]:
    """The calling thread carries `name` for the OS inside the block, its old name after."""
    old = os_thread_name_of_this_thread()
    set_os_thread_name(name)
    try:
        yield
    finally:
        if old is not None:
            set_os_thread_name(old)


class NamedThread(threading.Thread):
    """threading.Thread whose OS-level name is its name."""

    def run(self) -> None:
        set_os_thread_name(self.name)
        super().run()


class ThreadSchedStat:
    """The calling thread's scheduling figures from the kernel (/proc/self/task/TID/schedstat):
    ns on a CPU, ns runnable but waiting for one, and how many times it was put on a CPU (its
    wake-ups, near enough). A pread of a file kept open: ~0.5 us. sample() is None where
    there is no such file (not Linux, no schedstats)."""

    def __init__(self):
        try:
            self._fd: int | None = os.open(f"/proc/self/task/{threading.get_native_id()}/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = None

    def sample(self) -> tuple[int, int, int] | None:
        if self._fd is None:
            return None
        try:
            run_ns, wait_ns, slices = os.pread(self._fd, 128, 0).split()[:3]
            return int(run_ns), int(wait_ns), int(slices)
        except (OSError, ValueError):
            return None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

