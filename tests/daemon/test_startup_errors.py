"""Errors that explain: `relsvc config check` validates what `run` needs (connection strings,
zenoh endpoints, a writable log directory), and `relsvc run` turns every start-up failure into
one line naming the key and exits non-zero, with no traceback (the issue: an unwritable log
directory gave two chained tracebacks and a process that never exited; "bogus://x", port
99999 and a zenoh listen "not-an-endpoint" gave tracebacks, and config check said "fine")."""
import socket
import subprocess
import sys
import time

import pytest

from relsvc import config as C
from relsvc.cli import main
from relsvc.dryrun import free_port


@pytest.mark.parametrize("text", ["tcp:127.0.0.1:5760", "tcpout:192.168.2.2:5760", "udpin:0.0.0.0:14550",
                                  "udp:0.0.0.0:14550", "udpout:192.168.2.1:14550", "/dev/ttyACM0",
                                  "/dev/ttyACM0,57600", "serial:/dev/ttyUSB0:921600", "tcp:[::1]:5760"])
def test_connection_strings_that_pymavlink_takes_are_valid(text):
    C.loads(f"[mavlink]\nconnection = '{text}'")


@pytest.mark.parametrize("text, why", [
    ("bogus://x", "expected udpin:HOST:PORT"),
    ("tcp:127.0.0.1:99999", "port 1..65535"),
    ("tcp:127.0.0.1:0", "port 1..65535"),
    ("udpin:14550", "expected udpin:HOST:PORT"),
    ("tcp:127.0.0.1", "expected tcp:HOST:PORT"),
    ("/dev/ttyACM0,fast", "baud rate 'fast'"),
    ("serial:ttyACM0", "device path"),
    ("COM3", "expected udpin:HOST:PORT"),
])
def test_a_bad_connection_string_names_the_key(text, why):
    with pytest.raises(C.ConfigError, match=r"^mavlink.connection: ") as e:
        C.loads(f"[mavlink]\nconnection = '{text}'")
    assert why in str(e.value), str(e.value)


def test_the_link_opens_what_the_config_accepts_and_nothing_else():
    """One parser: relsvc.io.mavlink.open_transport refuses exactly what the config refuses."""
    from relsvc.io.mavlink import open_transport
    with pytest.raises(ValueError, match="port 1..65535"):
        open_transport("tcp:127.0.0.1:99999")
    port = free_port()
    t = open_transport(f"udpin:127.0.0.1:{port}")
    try:
        assert t.connected
    finally:
        t.close()


@pytest.mark.parametrize("key, value", [
    ("listen", "tcp/127.0.0.1:7447"), ("listen", "tcp/0.0.0.0:0"), ("connect", "tcp/[::1]:7447"),
    ("connect", "tls/rov.local:7447"), ("connect", "udp/192.168.2.1:7447"), ("listen", "quic/0.0.0.0:7447"),
    ("connect", "tcp/192.168.2.1:7447#iface=eth0"), ("listen", "unixsock-stream//tmp/relsvc.sock"),
])
def test_zenoh_endpoints_of_each_link_kind_are_valid(key, value):
    C.loads(f"[zenoh]\n{key} = ['{value}']")


@pytest.mark.parametrize("key, value, why", [
    ("listen", "not-an-endpoint", "expected PROTO/ADDRESS"),
    ("listen", "tcp/127.0.0.1", "expected tcp/HOST:PORT"),
    ("listen", "tcp/127.0.0.1:70000", "port 0..65535"),
    ("connect", "tcp/127.0.0.1:0", "port 1..65535"),
    ("connect", "http/127.0.0.1:80", "PROTO one of"),
    ("connect", "tcp/:7447", "expected tcp/HOST:PORT"),
])
def test_a_bad_zenoh_endpoint_names_the_key_and_entry(key, value, why):
    with pytest.raises(C.ConfigError, match=rf"^zenoh.{key}\[1\]: ") as e:
        C.loads(f"[zenoh]\n{key} = ['tcp/127.0.0.1:7447', '{value}']")
    assert why in str(e.value), str(e.value)


def test_config_check_refuses_a_log_directory_that_cannot_be_written(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    f = tmp_path / "c.toml"
    f.write_text(f"[log]\ndirectory = '{blocker / 'logs'}'\n")
    assert main(["config", "check", str(f)]) == 1
    out = capsys.readouterr().out
    assert "INVALID" in out and f"log.directory: {blocker} is not a directory" in out, out
    # logging off: the directory is not needed
    f.write_text(f"[log]\nenabled = false\ndirectory = '{blocker / 'logs'}'\n")
    assert main(["config", "check", str(f)]) == 0
    # a directory that does not exist yet but can be made is fine
    f.write_text(f"[log]\ndirectory = '{tmp_path / 'new' / 'logs'}'\n")
    assert main(["config", "check", str(f)]) == 0


def test_an_unwritable_directory_is_named():
    """(as root every directory is writable: only the verdict on a read-only one is checked)"""
    import os
    if os.geteuid() == 0:
        assert C.writable_directory("/proc/1/logs") is not None      # a directory of procfs
    else:
        assert "not writable" in C.writable_directory("/proc/1/logs")


def run_daemon(tmp_path, body: str) -> tuple[int, str, float]:
    f = tmp_path / "relsvc.toml"
    f.write_text(body)
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "relsvc.cli", "run", "--config", str(f), "--duration", "30"],
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120)
    return p.returncode, p.stderr, time.monotonic() - t0


def test_run_turns_each_start_up_failure_into_one_line_naming_the_key(tmp_path):
    """Each of the issue's cases, and a port another process holds (the MAVLink link has then
    started, the zenoh session cannot: what started is closed and the process ends). The
    daemon would run 30 s if it started; it must end on its own, at once, with exit 2."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    held_port = held.getsockname()[1]
    free = free_port()
    cases = [
        (f"[log]\ndirectory = '{blocker / 'logs'}'", "log.directory: "),
        ("[mavlink]\nconnection = 'bogus://x'", "mavlink.connection: "),
        ("[mavlink]\nconnection = 'tcp:127.0.0.1:99999'", "mavlink.connection: "),
        ("[zenoh]\nlisten = ['not-an-endpoint']", "zenoh.listen[0]: "),
        ("[reference]\nkind = 'hold'\n[reference.hold]\nP_m = [20.0, 0.0, -1.0]", "reference.hold: "),
        (f"[mavlink]\nconnection = 'tcp:127.0.0.1:{free}'\n[zenoh]\nlisten = ['tcp/127.0.0.1:{held_port}']\n"
         "[log]\nenabled = false", "zenoh.listen: "),
    ]
    try:
        for body, key in cases:
            rc, err, took = run_daemon(tmp_path, body)
            print(f"{key} exit {rc} after {took:.2f} s: {err.strip()}")
            assert rc == 2, (body, rc, err)
            assert "Traceback" not in err, err
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"relsvc run: {key}"), err
            assert took < 25.0, took        # it ended by itself: the duration was 30 s
    finally:
        held.close()
