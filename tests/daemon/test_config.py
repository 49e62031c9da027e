"""relsvc.config: TOML into frozen dataclasses; bad keys and values are named."""
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from relsvc import config as C
from relsvc.core import trajectory
from relsvc.core.tdc import theorem1_margin
from sim.vehicle import VehicleParams

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def err(text):
    with pytest.raises(C.ConfigError) as e:
        C.loads(text)
    return str(e.value)


def test_default_file_equals_builtin_defaults(tmp_path):
    assert C.load(CONFIG_DIR / "default.toml") == C.Config() == C.load(None)
    # a file with empty sections means the defaults too
    p = tmp_path / "empty.toml"
    p.write_text("[controller]\n[log]\n")
    assert C.load(p) == C.Config()


@pytest.mark.parametrize("name", ["default", "sim", "bluerov2_blueos"])
def test_shipped_files_are_valid(name):
    r = C.check(CONFIG_DIR / f"{name}.toml")
    assert r.ok, r.text()
    assert r.theorem1_holds


def test_sections_are_frozen():
    cfg = C.Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.controller.rate_hz = 50.0
    hash(cfg)   # every value is hashable (tuples, not lists)


def test_values_parse():
    cfg = C.loads("""
[mavlink]
connection = "udpin:0.0.0.0:14551"
command = "rc_override"
attitude_hz = 50
[controller]
KD = [1, 2, 3, 4, 5, 6.5]
variant = "compared"
[zenoh]
connect = ["tcp/127.0.0.1:7447"]
mode = "client"
[zenoh.frame_ids]
camera_link = "body"
[failsafe]
allowed_modes = ["MANUAL", "STABILIZE"]
""")
    assert cfg.mavlink.connection == "udpin:0.0.0.0:14551"
    assert cfg.mavlink.command == "rc_override"
    assert cfg.mavlink.attitude_hz == 50.0 and isinstance(cfg.mavlink.attitude_hz, float)
    assert cfg.mavlink.source_system == 255 and cfg.mavlink.source_component == 191
    assert cfg.controller.KD == (1.0, 2.0, 3.0, 4.0, 5.0, 6.5)
    assert cfg.controller.variant == "compared"
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == ("tcp/127.0.0.1:7447",)
    assert dict(cfg.zenoh.frame_ids) == {"camera_link": "body"}   # the table replaces the default map
    assert cfg.failsafe.allowed_modes == ("MANUAL", "STABILIZE")
    assert cfg.failsafe.object_timeout_s == 1.0     # untouched keys keep their defaults


@pytest.mark.parametrize("text, starts", [
    ("[controller]\nKD = [1, 2]", "controller.KD: expected 6 positive numbers"),
    ("[controller]\nKD = [1, 2, 3, 4, 5, -6]", "controller.KD: expected 6 positive numbers"),
    ("[controller]\nKD = [1, 2, 3, 4, 5, 'x']", "controller.KD: expected 6 positive numbers"),
    ("[controller]\nKD = [1, 2, 3, 4, 5, nan]", "controller.KD: expected 6 positive numbers"),
    ("[controller]\nKP = 9", "controller.KP: expected 6 positive numbers"),
    ("[controller]\nkd = [1, 2, 3, 4, 5, 6]", "controller.kd: unknown key"),
    ("[controller]\nrate_hz = 0", "controller.rate_hz: expected a number > 0.0"),
    ("[controller]\nrate_hz = inf", "controller.rate_hz: expected a number"),
    ("[controller]\nvariant = 'fast'", "controller.variant: expected one of 'proposed', 'compared'"),
    ("[mavlink]\nsource_system = 256", "mavlink.source_system: expected an integer >= 1 and <= 255"),
    ("[mavlink]\nsource_system = 1.5", "mavlink.source_system: expected an integer"),
    ("[mavlink]\nsource_system = true", "mavlink.source_system: expected an integer"),
    ("[mavlink]\ncommand = 'set_attitude'", "mavlink.command: expected one of 'manual_control', 'rc_override'"),
    ("[mavlink]\nattitude_hz = 1000", "mavlink.attitude_hz: expected a number > 0.0 and <= 250.0"),
    ("[mavlink]\nconnection = ''", "mavlink.connection: expected a non-empty string"),
    ("[zenoh]\nmode = 'router'", "zenoh.mode: expected one of 'peer', 'client'"),
    ("[zenoh]\nconnect = 'tcp/1.2.3.4:7447'", "zenoh.connect: expected a list of non-empty strings"),
    ("[zenoh]\npose_keys = []", "zenoh.pose_keys: expected at least one entry"),
    ("[zenoh]\nmode = 'client'", "zenoh.connect: client mode needs at least one endpoint"),
    ("[zenoh.frame_ids]\nmap = 'globe'", "zenoh.frame_ids.map: expected one of 'body', 'world', 'body_flu', 'world_enu'"),
    ("[zenoh]\nmulticast_scouting = 1", "zenoh.multicast_scouting: expected true or false"),
    ("[reference]\nkind = 'spiral'", "reference.kind: expected one of 'petal', 'hold', 'circle'"),
    ("[reference.petal]\npetals = 3", "reference.petal.petals: unknown key"),
    ("[reference.petal]\npetals_k = 2.5", "reference.petal.petals_k: expected a positive integer"),
    ("[reference.petal]\nperiod_s = -1", "reference.petal.period_s: expected a positive number"),
    ("[reference.hold]\nP_m = [1, 2]", "reference.hold.P_m: expected 3 numbers"),
    ("[reference.hold]\nR_d = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]", "reference.hold.R_d: expected a 3x3 rotation"),
    ("[reference.hold]\nR_d = [[1, 0], [0, 1]]", "reference.hold.R_d: expected a 3x3 matrix"),
    ("[reference.circle]\nface_center = 'yes'", "reference.circle.face_center: expected true or false"),
    ("[vehicle]\nframe = 'heavy'", "vehicle.frame: expected one of 'vectored', 'vectored_6dof'"),
    ("[vehicle]\npilot_gain_policy = 'ignore'", "vehicle.pilot_gain_policy: expected one of"),
    ("[model]\nM = [17, 24, 26, 0.28, 0.28]", "model.M: expected 6 positive numbers"),
    ("[failsafe]\nallowed_modes = ['MANUAL', 'manual']", "failsafe.allowed_modes: unknown 'manual'"),
    ("[failsafe]\nobject_timeout_s = -1", "failsafe.object_timeout_s: expected a number > 0.0"),
    ("[failsafe]\ntelemetry_timeout_s = 0.001", "failsafe.telemetry_timeout_s: expected at least one control period"),
    ("[estimator]\nwindow = 5", "estimator.window: unknown key"),
    ("[log]\ncompression = 'gzip'", "log.compression: expected one of 'zstd', 'lz4', 'none'"),
    ("[log]\nqueue_size = 1", "log.queue_size: expected an integer >= 16"),
    ("[logging]\nlevel = 'debug'", "logging: unknown section"),
    ("controller = 5", "controller: expected a table"),
])
def test_bad_config_names_the_key(text, starts):
    msg = err(text)
    assert msg.startswith(starts), msg


def test_toml_syntax_error_and_missing_file(tmp_path):
    assert "not valid TOML" in err("[controller\nKD = 1")
    with pytest.raises(C.ConfigError, match="cannot read"):
        C.load(tmp_path / "nope.toml")
    r = C.check(tmp_path / "nope.toml")
    assert not r.ok and "cannot read" in r.text()


def test_reference_tables_match_trajectory_dataclasses():
    cfg = C.Config()
    for kind, cls in trajectory.REFERENCES.items():
        assert [k for k, _ in getattr(cfg.reference, kind)] == [f.name for f in dataclasses.fields(cls)]
        assert cfg.reference.build(kind) == cls()
    cfg = C.loads("[reference]\nkind = 'circle'\n[reference.circle]\nradius_m = 4.5\nface_center = false")
    ref = cfg.reference.build()
    assert ref == trajectory.Circle(radius_m=4.5, face_center=False)
    # overrides (reference selection by command) go through the same checks, keep the file's values
    assert cfg.reference.build("circle", {"period_s": 30}) == trajectory.Circle(4.5, 30.0, face_center=False)
    with pytest.raises(C.ConfigError, match=r"^reference.circle.radius_m: expected a positive number"):
        cfg.reference.build("circle", {"radius_m": 0})
    with pytest.raises(C.ConfigError, match=r"^reference.kind"):
        cfg.reference.build("spiral")


def test_to_dict_round_trip_is_json_and_exact():
    cfg = C.loads("[controller]\nKD = [0.1, 0.2, 0.30000000000000004, 1e-300, 5, 6]\n"
                  "[reference.hold]\nP_m = [0.1, -2.5, 3]")
    d = json.loads(json.dumps(cfg.to_dict()))
    assert C.from_dict(d) == cfg
    assert d["controller"]["KD"][2] == 0.30000000000000004
    assert d["reference"]["petal"]["theta0_rad"] == math.pi / 2


def test_model_default_is_the_wu_diagonal():
    # independent of the config: the simulator's mass matrix (rigid body + added mass)
    assert np.allclose(C.Config().model.M, np.diag(VehicleParams().M()), rtol=0, atol=1e-12)


def test_check_reports_theorem1(tmp_path):
    r = C.check(None)
    assert r.ok
    assert r.margin == pytest.approx(theorem1_margin(np.diag([17.0, 24.2, 26.07, 0.28, 0.28, 0.28]),
                                                     np.array([10, 10, 10, 0.3, 0.3, 0.3])))
    # by hand: M and Mbar diagonal, so the norm is the largest |1 - Mbar_i / M_i|: heave, 1 - 10/26.07
    assert r.margin == pytest.approx(1 - 10 / 26.07, abs=1e-12)
    assert "holds" in r.text()
    p = tmp_path / "bad_gain.toml"
    p.write_text("[controller]\nMbar = [40, 10, 10, 0.3, 0.3, 0.3]\nL_s = 0.02\n")
    r = C.check(p)
    assert r.ok and not r.theorem1_holds
    assert r.margin == pytest.approx(40 / 17 - 1)
    t = r.text()
    assert "DOES NOT HOLD" in t and "axes [0]" in t and "L_s" in t
    p.write_text("[controller]\nMbar = [40, 10]\n")
    r = C.check(p)
    assert not r.ok and "controller.Mbar: expected 6 positive numbers" in r.text()


def test_thrust_lag_lead_switch_reaches_the_allocation():
    """vehicle.thrust_lag_lead: on, a new request is led (the thrusters are aimed past it
    against their lag); off, they are aimed at the request itself."""
    from relsvc.params import actuation
    tau = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for text, led in (("", True), ("[vehicle]\nthrust_lag_lead = false\n", False)):
        alloc = actuation(C.loads(text))
        _, cmds, _ = alloc.allocate(alloc.initial_state(), tau)
        np.testing.assert_allclose(cmds.tau_target, tau, atol=1e-9)     # not saturated
        assert bool(cmds.tau_setpoint[0] > tau[0] + 1.0) is led, cmds.tau_setpoint


def test_config_check_command_prints_the_report_and_exits_by_validity(tmp_path, capsys):
    from relsvc.cli import main
    assert main(["config", "check", str(CONFIG_DIR / "default.toml")]) == 0
    out = capsys.readouterr().out
    assert "valid" in out and "Theorem 1 (eq. 38)" in out and "holds" in out
    assert "CheckReport(" not in out                  # words for the user, not a repr
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nKD = [1, 2]\n")
    assert main(["config", "check", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "INVALID" in out and "controller.KD" in out
