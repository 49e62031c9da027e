"""Thread names reach the operating system (what top -H, ps -L and a kernel trace show)."""
import sys
import threading
from pathlib import Path

import pytest

from relsvc.osthread import NamedThread, os_thread_name, set_os_thread_name
from tests.waits import poll

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl PR_SET_NAME is Linux's")


def os_name(tid: int) -> str:
    return Path(f"/proc/self/task/{tid}/comm").read_text().strip()


@linux
def test_named_thread_carries_its_name_truncated_to_15_bytes():
    seen = {}

    def body():
        seen["tid"] = threading.get_native_id()
        seen["name"] = os_name(seen["tid"])
    t = NamedThread(target=body, name="relsvc-a-long-thread-name")
    t.start()
    t.join(5)
    assert seen["name"] == "relsvc-a-long-t"
    assert threading.current_thread().name == "MainThread"      # the caller keeps its own


@linux
def test_the_daemon_threads_are_named(tmp_path):
    from relsvc.io.recorder import Recorder
    with Recorder(tmp_path / "r.mcap") as rec:
        # the thread names itself when it starts running
        assert poll(lambda: os_name(rec._thread.native_id) == "relsvc-recorder")


@linux
def test_set_os_thread_name_in_a_plain_thread():
    out = {}

    def body():
        out["ok"] = set_os_thread_name("x" * 40)
        out["name"] = os_name(threading.get_native_id())
    t = threading.Thread(target=body)
    t.start()
    t.join(5)
    assert out == {"ok": True, "name": "x" * 15}


@linux
def test_os_thread_name_holds_for_the_block_and_restores():
    out = {}

    def body():
        set_os_thread_name("before")
        with os_thread_name("relsvc-loop"):
            out["inside"] = os_name(threading.get_native_id())
        out["after"] = os_name(threading.get_native_id())
    t = threading.Thread(target=body)
    t.start()
    t.join(5)
    assert out == {"inside": "relsvc-loop", "after": "before"}
