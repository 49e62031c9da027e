"""MAVLink 2 signing (issue 19, "who may drive"): the daemon's link signs with the key ArduSub is
set up with; the simulated vehicle, set up with it, obeys the daemon's signed MANUAL_CONTROL and
ignores (and counts) an unsigned or wrongly signed sender's, as ArduSub does. Real pymavlink
peers over TCP on 127.0.0.1."""
from __future__ import annotations

import os

import pytest

from relsvc.config import ConfigError, MavlinkConfig
from relsvc.dryrun import free_port
from relsvc import mavlink_signing as signing
from relsvc.io.mavlink import LinkSettings, MavlinkLink
import sim.ardusub as sim_ardusub
from tests.waits import poll

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


@pytest.fixture
def signed_sim():
    port = free_port()
    sim = sim_ardusub.SimArduSub(sim_ardusub.SimConfig(listen=(f"tcp:127.0.0.1:{port}",), signing_key=KEY)).start()
    links = []

    def link(key):
        lk = MavlinkLink(LinkSettings(connection=f"tcp:127.0.0.1:{port}", tcp_retry_s=0.05, signing_key=key)).start()
        links.append(lk)
        return lk
    yield sim, link
    for lk in links:
        lk.close()
    sim.close()


def _drive(sim, lk, n: int = 30) -> int:
    """Send MANUAL_CONTROL until n have gone out; how many the vehicle accepted meanwhile."""
    a0 = sim.stats["pilot_accepted"]
    sent = 0
    assert poll(lambda: lk.connected, 30.0)
    while sent < n:
        if lk.send_manual_control(100, 0, 500, 0) is not None:
            sent += 1
        poll(lambda: False, 0.01)
    return a0


def test_the_signed_daemon_drives_and_sees_signed_telemetry(signed_sim):
    sim, link = signed_sim
    lk = link(KEY)
    assert poll(lambda: lk.attitude is not None, 30.0), lk.counters()     # signed telemetry verified
    a0 = _drive(sim, lk)
    assert poll(lambda: sim.stats["pilot_accepted"] - a0 >= 30, 30.0), sim.stats
    assert sim.stats["bad_signature"] == 0


@pytest.mark.parametrize("key", [None, OTHER], ids=["unsigned", "wrong_key"])
def test_an_unsigned_or_wrongly_signed_sender_is_ignored_and_counted(signed_sim, key):
    sim, link = signed_sim
    good = link(KEY)
    assert poll(lambda: good.attitude is not None, 30.0)
    bad = link(key)                                 # the GCS sysid (255) too: only the key differs
    b0 = sim.stats["bad_signature"]
    a0 = _drive(sim, bad)
    assert poll(lambda: sim.stats["bad_signature"] - b0 >= 30, 30.0), sim.stats
    assert sim.stats["pilot_accepted"] == a0
    if key is not None:                             # it cannot verify the vehicle either
        assert bad.attitude is None and bad.counters()["rejected"]["bad_signature"] > 0


def test_a_signed_link_ignores_an_unsigned_vehicle():
    port = free_port()
    sim = sim_ardusub.SimArduSub(sim_ardusub.SimConfig(listen=(f"tcp:127.0.0.1:{port}",))).start()
    lk = MavlinkLink(LinkSettings(connection=f"tcp:127.0.0.1:{port}", tcp_retry_s=0.05, signing_key=KEY)).start()
    try:
        assert poll(lambda: lk.counters()["rejected"].get("bad_signature", 0) > 20, 30.0)
        assert lk.attitude is None and lk.status is None
        assert any("signature" in text for _, text in lk.diagnostics)
    finally:
        lk.close()
        sim.close()


def test_key_files(tmp_path):
    raw, hexa, short = tmp_path / "raw", tmp_path / "hex", tmp_path / "short"
    raw.write_bytes(KEY)
    hexa.write_text(KEY.hex() + "\n")
    short.write_bytes(KEY[:31])
    assert signing.read_key(raw) == KEY == signing.read_key(hexa)
    for p in (short, tmp_path / "missing"):
        with pytest.raises(ValueError, match=str(p)):
            signing.read_key(p)
    s = LinkSettings.from_config(MavlinkConfig(signing_key_file=str(hexa)))
    assert s.signing_key == KEY
    with pytest.raises(ConfigError) as e:
        LinkSettings.from_config(MavlinkConfig(signing_key_file=str(short)))
    assert str(e.value).startswith("mavlink.signing_key_file: ")
    assert LinkSettings.from_config(MavlinkConfig()).signing_key is None


def test_the_sim_command_line_reads_the_key(tmp_path):
    p = tmp_path / "k"
    p.write_bytes(KEY)
    args = sim_ardusub.build_parser().parse_args(["--signing-key-file", str(p)])
    assert sim_ardusub.config_from_args(args).signing_key == KEY
    assert sim_ardusub.main(["--signing-key-file", os.fspath(tmp_path / "nope"), "--duration", "0.1"]) == 2
