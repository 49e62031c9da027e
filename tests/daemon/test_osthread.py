"""Thread names reach the operating system (what top -H, ps -L and a kernel trace show)."""
import sys
import threading
import time
from pathlib import Path

import pytest

from relsvc.osthread import NamedThread, ThreadSchedStat, os_thread_name, set_os_thread_name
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
    from relsvc.logs import Recorder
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


def test_thread_schedstat_counts_its_own_threads_wakeups_and_cpu():
    got = {}

    def body():
        s = ThreadSchedStat()
        a = s.sample()
        if a is None:
            got["none"] = True
            return
        for _ in range(20):
            time.sleep(0.002)           # 20 wake-ups
        t = time.thread_time()
        while time.thread_time() - t < 0.02:
            pass                        # 20 ms on a CPU
        got["delta"] = [b - x for b, x in zip(s.sample(), a)]
        s.close()
        assert s.sample() is None

    th = threading.Thread(target=body)
    th.start()
    th.join()
    if got.get("none"):
        pytest.skip("no schedstat here")
    run_ns, wait_ns, slices = got["delta"]
    assert slices >= 20 and run_ns >= 20e6 and wait_ns >= 0, got
