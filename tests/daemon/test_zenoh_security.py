"""Who may drive (issue 19): the shipped tether configuration (config/zenoh/: mutual TLS, access
control by certificate) against real zenoh peers on 127.0.0.1, with certificates made in a
temporary directory by the shipped script."""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from relsvc.config import Config, ZenohConfig, loads
from relsvc.dryrun import free_port
from relsvc.io.zenoh import (PosePublisher, ZenohError, ZenohLink, exposure_warning, open_session,
                             session_config)
from tests.waits import poll

ZDIR = Path(__file__).resolve().parents[2] / "config" / "zenoh"
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="make_certs.sh needs openssl")


def _make(tmp: Path, name: str) -> Path:
    """The shipped files with their certificate directory pointed at `tmp/certs`."""
    out = tmp / f"{name}.json5"
    out.write_text((ZDIR / f"{name}.json5").read_text().replace("/etc/relsvc/certs", str(tmp / "certs")))
    return out


@pytest.fixture(scope="module")
def tether(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tether")
    for d in ("certs", "other_ca"):
        subprocess.run(["sh", str(ZDIR / "make_certs.sh"), str(tmp / d)], check=True, capture_output=True)
    files = {n: _make(tmp, n) for n in ("vehicle", "operator", "recognition")}
    # an intruder who calls itself the operator, with a certificate from another CA
    files["intruder"] = tmp / "intruder.json5"
    files["intruder"].write_text(files["operator"].read_text().replace(str(tmp / "certs"), str(tmp / "other_ca")))
    port = free_port()
    link = ZenohLink(ZenohConfig(config_file=str(files["vehicle"]), listen=(f"tls/127.0.0.1:{port}",)),
                     reference=Config().reference).open()
    peers = {}

    def peer(name):
        if name not in peers:
            peers[name] = open_session(ZenohConfig(mode="client", config_file=str(files[name]),
                                                   connect=(f"tls/127.0.0.1:{port}",)))
        return peers[name]
    yield link, peer, port, files
    for s in peers.values():
        s.close()
    link.close()


def _engage(session, attempts: int = 20) -> dict | None:
    """The daemon's reply to an engage, or None when no reply comes (denied or unreachable)."""
    for _ in range(attempts):
        for r in session.get("relsvc/cmd", payload=json.dumps({"cmd": "engage"}), timeout=1.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_string())
        time.sleep(0.05)
    return None


def test_only_the_operator_can_engage(tether):
    link, peer, _, _ = tether
    link.take_commands()
    assert _engage(peer("recognition"), attempts=5) is None      # a valid certificate, another identity
    assert link.take_commands() == []
    reply = _engage(peer("operator"))
    assert reply is not None and reply["accepted"], reply
    assert [c.cmd for c in poll(link.take_commands, 10.0)] == ["engage"]


def test_a_peer_without_the_tethers_certificate_cannot_connect(tether):
    _, _, port, files = tether
    with pytest.raises(ZenohError):         # the same name, another CA: the TLS handshake fails
        open_session(ZenohConfig(mode="client", config_file=str(files["intruder"]),
                                 connect=(f"tls/127.0.0.1:{port}",)))
    with pytest.raises(ZenohError):         # no TLS at all: nothing listens for it
        open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))


def test_only_the_recognition_modules_poses_are_received(tether):
    link, peer, _, _ = tether
    n0 = link.poses.counters()["accepted"]
    rogue = PosePublisher(peer("operator"))
    good = PosePublisher(peer("recognition"))
    try:
        for k in range(3):
            rogue.put(time.time_ns(), "body", [9.0, 9.0, 9.0], [1, 0, 0, 0])
            good.put(time.time_ns(), "body", [1.0, 2.0, float(k)], [1, 0, 0, 0])
            assert poll(lambda: link.poses.counters()["accepted"] >= n0 + k + 1, 10.0)
        time.sleep(0.3)                     # a late rogue sample would arrive by now
        got = link.take_poses()
    finally:
        rogue.close()
        good.close()
    assert link.poses.counters()["accepted"] == n0 + 3
    assert [tuple(s.p) for s in got][-3:] == [(1.0, 2.0, 0.0), (1.0, 2.0, 1.0), (1.0, 2.0, 2.0)]


def test_relsvc_keys_apply_over_the_file(tether):
    _, _, _, files = tether
    c = session_config(ZenohConfig(config_file=str(files["vehicle"]), listen=("tls/127.0.0.1:1",)))
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/127.0.0.1:1"]
    assert json.loads(c.get_json("access_control/enabled")) is True
    c = session_config(ZenohConfig(config_file=str(files["vehicle"])))       # none set: the file's
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(c.get_json("mode")) == "peer"


def test_the_warning_names_open_endpoints_only(tether, tmp_path):
    _, _, _, files = tether
    warn = lambda z: exposure_warning(session_config(z), z.mode)        # noqa: E731
    assert warn(ZenohConfig()) is None                                   # no listener
    assert warn(ZenohConfig(listen=("tcp/127.0.0.1:7447",))) is None
    w = warn(ZenohConfig(listen=("tcp/0.0.0.0:7447",)))
    assert w is not None and "tcp/0.0.0.0:7447" in w and "\n" not in w and "config_file" in w
    assert warn(ZenohConfig(config_file=str(files["vehicle"]))) is None  # mutual TLS
    # mutual TLS covers TLS endpoints only
    assert "tcp/0.0.0.0:7448" in warn(ZenohConfig(config_file=str(files["vehicle"]),
                                                  listen=("tls/0.0.0.0:7447", "tcp/0.0.0.0:7448")))


def test_a_bad_file_is_one_line_naming_the_key(tmp_path):
    for text in (None, "{ not json5", '{ "no_such_key": 1 }'):
        p = tmp_path / "z.json5"
        if text is None:
            p = tmp_path / "missing.json5"
        else:
            p.write_text(text)
        with pytest.raises(ZenohError) as e:
            open_session(ZenohConfig(config_file=str(p)))
        assert str(e.value).startswith("zenoh.config_file: ") and "\n" not in str(e.value)
    assert loads('[zenoh]\nconfig_file = "config/zenoh/vehicle.json5"\n').zenoh.config_file.endswith("vehicle.json5")
