"""The composition root (relsvc/daemon.py) with real links on loopback: what its parameters
change (recording, the log's name and metadata, the process left alone without a priority),
and a start-up failure closing what had started, retried when asked, with one line naming the
key. `relsvc run`, the dry run and the rig all build the daemon here; their own tests
(test_startup_errors, test_daemon_process, the rig's) cover each caller."""
import socket
import threading
from dataclasses import replace

import pytest

from relsvc import config as C
from relsvc.daemon import StartupError, build_daemon
from relsvc.dryrun import free_port
from relsvc.logs import LogReader
from tests.waits import poll


def loopback(zenoh_listen_port: int, **log):
    cfg = C.load(None)
    return replace(cfg, mavlink=replace(cfg.mavlink, connection=f"udpin:127.0.0.1:{free_port()}"),
                   zenoh=replace(cfg.zenoh, config_file="", mode="peer", connect=(), multicast_scouting=False,
                                 listen=(f"tcp/127.0.0.1:{zenoh_listen_port}",)),
                   log=replace(cfg.log, **log))


def test_a_recorded_daemon_is_named_and_described_as_asked_and_closes_its_log(tmp_path):
    d = build_daemon(loopback(free_port()), record=True, log_directory=tmp_path, log_prefix="rig-x",
                     log_metadata={"kind": "test", "seed": 7})
    try:
        assert d.priority is None and d.scheduling == ""       # the test process left as it is
        assert d.recorder.path.parent == tmp_path and d.recorder.path.name.startswith("rig-x-")
        assert d.service.recorder is d.recorder and d.service.log_clock is d.recorder.clock
        assert d.service.zlink is d.zlink and d.service.link is d.link and d.live is None
        d.service.tick(d.service.clock(), d.service.clock())
    finally:
        d.close()
    rd = LogReader(d.recorder.path)
    assert rd.metadata["kind"] == "test" and rd.metadata["seed"] == "7"
    assert [t["seq"] for t in rd.read("/relsvc/tick")] == [0]


def test_without_record_the_configuration_decides(tmp_path):
    for enabled in (False, True):
        d = build_daemon(loopback(free_port(), enabled=enabled, directory=str(tmp_path / str(enabled))))
        try:
            assert (d.recorder is not None) == enabled
        finally:
            d.close()
    d = build_daemon(loopback(free_port(), enabled=True), record=False)
    try:
        assert d.recorder is None
    finally:
        d.close()


@pytest.fixture
def held_port():
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    yield held.getsockname()[1]
    held.close()


def test_a_part_that_fails_names_its_key_after_closing_what_started(held_port):
    threads = threading.active_count()
    tries = []
    with pytest.raises(StartupError, match=r"^zenoh\.listen: ") as e:
        build_daemon(loopback(held_port), zenoh_wait_s=0.3, waiting=lambda: tries.append(1))
    assert "\n" not in str(e.value)
    assert len(tries) >= 1                  # retried for the time asked, waiting() between tries
    # the MAVLink link had started (its reader thread): it is closed
    assert poll(lambda: threading.active_count() <= threads, 10.0), threading.enumerate()


def test_waiting_ends_the_retries_with_its_own_error(held_port):
    def gone():
        raise RuntimeError("dry run: the simulator exited")
    with pytest.raises(RuntimeError, match="^dry run: the simulator exited$"):
        build_daemon(loopback(held_port), zenoh_wait_s=30.0, waiting=gone)
