"""Plant variants (sim/plant.py): the defaults are the simulator's vehicle, every user mistake is
one line naming its key, the thrust curves give known values, the control authority scales the
wrench that acts on the body, and family draws are reproducible and stay in their ranges."""
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from relsvc import config as config_mod
from relsvc.config import ConfigError
from relsvc.core.so3 import euler_to_R
from relsvc.core.step import StepParams
from sim import ardusub
from sim.plant import (FAMILY_KEYS, PLANT_KEYS, PlantSpec, family_from_dict, load_family, load_plant,
                       parse_draw, plant_from_dict, require_frame, resolve_plant)
from sim.runner import Scenario, run
from sim.thrusters import T200, ChainSpec, QuadraticThruster, ThrusterBank, build_chain, zero_band_us
from sim.vehicle import GRAVITY, Plant, VehicleParams
from relsvc.thrusters import t200_curve_at, thruster_layout

ROOT = Path(__file__).resolve().parents[2]
PLANTS = ROOT / "config" / "plants"
HEAVY, STANDARD, FAMILY = PLANTS / "bluerov2_heavy.toml", PLANTS / "bluerov2.toml", PLANTS / "bluerov2_like.toml"


# -- defaults and shipped files -------------------------------------------------------------------

def test_defaults_are_the_simulators_vehicle_and_chain():
    p = PlantSpec()
    assert p.vehicle_params() == VehicleParams()
    assert p.chain_spec() == ChainSpec()
    assert p.chain_spec("rc_override") == ChainSpec(command_mode="rc_override")
    assert Scenario.of_plant(p, actuated=True) == Scenario(actuators=ChainSpec())
    assert Scenario.of_plant(p, actuated=False) == Scenario()
    assert ardusub.SimConfig().plant == p


def test_shipped_heavy_file_is_the_defaults_with_every_key_written_out():
    assert load_plant(HEAVY) == PlantSpec()
    for path in (HEAVY, STANDARD):
        assert set(tomllib.loads(path.read_text())["plant"]) == set(PLANT_KEYS), path


def test_standard_frame_file_is_a_lighter_vectored_vehicle():
    p = load_plant(STANDARD)
    assert p.frame == "vectored" and p.chain_spec().frame == 1
    assert 10.0 <= p.m <= 11.0 and p.m < PlantSpec().m
    assert p.W == pytest.approx(p.m * GRAVITY, rel=1e-3) and p.B > p.W


def test_a_plant_written_as_toml_reads_back_equal(tmp_path):
    p = load_family(FAMILY).draw(7, 3)
    f = tmp_path / "p.toml"
    f.write_text(p.toml())
    assert load_plant(f) == p


# -- one line naming the key ----------------------------------------------------------------------

BAD_PLANT = [
    ({"mass": 10}, "plant.mass"), ({"m": 0}, "plant.m"), ({"m": -1.0}, "plant.m"), ({"m": "10"}, "plant.m"),
    ({"m": True}, "plant.m"), ({"m": float("nan")}, "plant.m"), ({"W": float("inf")}, "plant.W"),
    ({"B": 0.0}, "plant.B"), ({"r_g": [0, 0]}, "plant.r_g"), ({"r_b": [0, 0, "a"]}, "plant.r_b"),
    ({"inertia": [0.1, 0.0, 0.1]}, "plant.inertia"), ({"added_mass": [1, 1, 1, 1, 1, -0.1]}, "plant.added_mass"),
    ({"lin_damping": [-1, 0, 0, 0, 0, 0]}, "plant.lin_damping"), ({"quad_damping": [1] * 5}, "plant.quad_damping"),
    ({"authority": [1, 1, 1, 0, 1, 1]}, "plant.authority"), ({"authority": [1, 1, 1]}, "plant.authority"),
    ({"authority": 2.0}, "plant.authority"), ({"thrust_curve": "cubic"}, "plant.thrust_curve"),
    ({"battery_voltage_v": 9.0}, "plant.battery_voltage_v"), ({"battery_voltage_v": 25}, "plant.battery_voltage_v"),
    ({"max_thrust_N": 0}, "plant.max_thrust_N"), ({"dead_zone_us": -1}, "plant.dead_zone_us"),
    ({"dead_zone_us": 400}, "plant.dead_zone_us"), ({"dead_zone_us": "25"}, "plant.dead_zone_us"),
    ({"thrust_lag_s": -0.01}, "plant.thrust_lag_s"), ({"thrust_lag_s": float("nan")}, "plant.thrust_lag_s"),
    ({"current_W_mps": [float("nan"), 0, 0]}, "plant.current_W_mps"), ({"frame": "quad"}, "plant.frame"),
    ({"frame": 2}, "plant.frame"),
]


@pytest.mark.parametrize("d,key", BAD_PLANT, ids=[k + ":" + repr(v)[:30] for v, k in BAD_PLANT])
def test_a_bad_plant_key_is_one_line_naming_it(d, key):
    with pytest.raises(ConfigError) as e:
        plant_from_dict(d)
    assert str(e.value).startswith(key + ":") and "\n" not in str(e.value)


BAD_FILES = [
    ("[plant]\nm = \n", ""), ("[plant]\nm = 10\n[vehicle]\nframe = 'vectored'\n", "vehicle"),
    ("[family]\nauthority = [0.5, 2.0]\n", "family"), ("plant = 3\n", "plant"),
]


@pytest.mark.parametrize("text,key", BAD_FILES)
def test_a_bad_plant_file_is_one_line(tmp_path, text, key):
    f = tmp_path / "p.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_plant(f)
    assert e.value.key == key and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="cannot read"):
        load_plant(tmp_path / "missing.toml")


BAD_FAMILY = [
    ({"family": {"size": [1, 2]}}, "family.size"), ({"family": {"authority": [3.0, 0.33]}}, "family.authority"),
    ({"family": {"authority": [0.0, 3.0]}}, "family.authority"), ({"family": {"authority": [1, 2, 3]}}, "family.authority"),
    ({"family": {"dead_zone_us": [0, 400]}}, "family.dead_zone_us"), ({"family": {"thrust_lag_s": [-0.1, 0.1]}}, "family.thrust_lag_s"),
    ({"family": {"thrust_curve": ["cubic"]}}, "family.thrust_curve"), ({"family": {"thrust_curve": []}}, "family.thrust_curve"),
    ({"family": {"r_g_z": [0, float("nan")]}}, "family.r_g_z"), ({"plant": {"m": -1}, "family": {}}, "plant.m"),
    ({"plant": {}}, "family"), ({"family": {}, "other": {}}, "other"),
]


@pytest.mark.parametrize("d,key", BAD_FAMILY)
def test_a_bad_family_key_is_one_line_naming_it(d, key):
    with pytest.raises(ConfigError) as e:
        family_from_dict(d)
    assert str(e.value).startswith(key + ":") and "\n" not in str(e.value)


def test_the_daemons_configuration_refuses_a_plant_table():
    with pytest.raises(ConfigError) as e:
        config_mod.loads("[plant]\nm = 10.0\n")
    assert e.value.key == "plant" and "--plant" in str(e.value)
    with pytest.raises(ConfigError, match="^plant:"):
        config_mod.load(HEAVY)


def test_draw_argument():
    assert parse_draw("1:0") == (1, 0)
    for bad in ("1", "a:b", "-1:0", "1:2:3"):
        with pytest.raises(ConfigError, match="--plant-draw"):
            parse_draw(bad)
    with pytest.raises(ConfigError, match="--plant-draw"):
        resolve_plant(None, "1:0")
    assert resolve_plant(FAMILY, "1:2") == load_family(FAMILY).draw(1, 2)
    assert resolve_plant(None) == PlantSpec()


# -- thrust curves --------------------------------------------------------------------------------

def test_quadratic_curve_known_values():
    q = PlantSpec(thrust_curve="quadratic", max_thrust_N=40.0, dead_zone_us=25.0).chain_spec().thruster()
    assert isinstance(q, QuadraticThruster)
    assert q.thrust(1700) == pytest.approx(10.0, abs=1e-12)        # u = 0.5: a quarter of full thrust
    assert q.thrust(1300) == pytest.approx(-10.0, abs=1e-12)
    assert q.thrust(1500) == q.thrust(1525) == q.thrust(1475) == q.thrust(1510.5) == 0.0
    assert q.thrust(1526) == pytest.approx(40.0 * (26 / 400) ** 2)
    assert q.thrust(1900) == q.thrust(2000) == 40.0 and q.thrust(1100) == q.thrust(1000) == -40.0


def test_t200_dead_zone_replaces_the_tables_band():
    plain = T200.at_voltage(16.0)
    assert T200.at_voltage(16.0, dead_zone_us=28.0)._int == plain._int     # the table's own band: same curve
    assert zero_band_us(*t200_curve_at(16.0)) == (28.0, 28.0)
    wide = PlantSpec(dead_zone_us=40.0).chain_spec().thruster()
    assert wide.thrust(1540) == wide.thrust(1460) == 0.0
    assert wide.thrust(1541) > 0.0 > wide.thrust(1459)
    assert wide.thrust(1900) == plain.thrust(1900) and wide.thrust(1100) == plain.thrust(1100)
    none = PlantSpec(dead_zone_us=0.0).chain_spec().thruster()
    assert none.thrust(1501) > 0.0 > none.thrust(1499) and none.thrust(1500) == 0.0
    for curve in (wide, none):
        F = [curve.thrust(p) for p in range(1100, 1901)]
        assert all(b >= a for a, b in zip(F, F[1:]))                  # still monotonic
    # at 12 V the table's band (36 us) is replaced by the plant's
    assert PlantSpec(battery_voltage_v=12.0, dead_zone_us=36.0).chain_spec().dead_zone_us is None
    assert PlantSpec(battery_voltage_v=12.0).chain_spec().dead_zone_us == 28.0


def test_no_lag_means_the_static_curve_at_once():
    spec = PlantSpec(thrust_lag_s=0.0, thrust_curve="quadratic").chain_spec()
    pos, dirs = thruster_layout(spec.frame)
    bank = ThrusterBank(spec.thruster(), pos, dirs, spec.lag_s)
    bank.set_pwm([1700] * len(pos))
    assert bank.advance(0.0025) == [pytest.approx(10.0)] * len(pos)
    build_chain(spec).advance(0.0, 0.0025)


# -- control authority ----------------------------------------------------------------------------

AUTH = (2.0, 0.5, 1.5, 3.0, 0.33, 0.7)


def test_authority_scales_the_wrench_on_the_ideal_chain_exactly():
    plant = PlantSpec(authority=AUTH)
    sc = Scenario.of_plant(plant, actuated=False, duration_s=0.3)
    log = run(sc, StepParams())
    A = np.array(AUTH)
    np.testing.assert_array_equal(log.tau_body, A * log.tau_req)
    # an independent integration of the plant under authority * the controller's wrench
    ref = Plant(plant.vehicle_params(), current_W=plant.current_W_mps, dt_max=sc.plant_dt_s)
    ref.set_state(sc.vehicle_p0_m, euler_to_R(*sc.vehicle_euler0_rad), np.zeros(6))
    acc_free = ref.accel(np.zeros(6))
    x0 = list(ref.x)
    for k in range(len(log.t) - 1):
        ref.advance(A * log.tau_req[k], sc.control_dt_s)
        np.testing.assert_allclose(ref.p_WB, log.p_WB[k + 1], rtol=0, atol=1e-12)
    # from rest the thrusters' share of the acceleration (finite difference) is M^-1 (authority * tau)
    ref.x = x0
    ref.advance(A * log.tau_req[0], 1e-6)
    fd = ref.nu / 1e-6
    M = plant.vehicle_params().M()
    np.testing.assert_allclose(fd - acc_free, np.linalg.solve(M, A * log.tau_req[0]), rtol=1e-4, atol=1e-6)


def test_authority_scales_the_thrusters_wrench_on_the_actuator_chain():
    base = run(Scenario.of_plant(PlantSpec(), actuated=True, duration_s=0.02), _chain_params())
    scaled = run(Scenario.of_plant(PlantSpec(authority=AUTH), actuated=True, duration_s=0.02), _chain_params())
    # the first tick's commands are the same (same state): the thrusters produce the same wrench
    np.testing.assert_array_equal(base.tau_req[0], scaled.tau_req[0])
    assert np.count_nonzero(base.tau_body[0]) >= 4
    np.testing.assert_allclose(scaled.tau_body[0], np.array(AUTH) * base.tau_body[0], rtol=1e-12, atol=1e-12)


def _chain_params():
    from sim.thrusters import build_allocation
    return StepParams(actuation=build_allocation(ChainSpec()))


class _KnownWrench:
    """An actuator chain whose thrusters produce `w` (the rest delegated to the real chain, a
    compiled class whose methods cannot be replaced on the instance)."""

    def __init__(self, chain, w):
        self.chain, self.w = chain, w

    def advance(self, t, h):
        return list(self.w)

    def __getattr__(self, name):
        return getattr(self.chain, name)


def test_the_wire_simulator_applies_the_authority():
    plant = PlantSpec(authority=AUTH, current_W_mps=(0.0, 0.0, 0.0))
    sim = ardusub.SimArduSub(ardusub.SimConfig(listen=(), plant=plant))
    try:
        w = (3.0, -2.0, 5.0, 0.4, -0.3, 0.2)
        sim.chain = _KnownWrench(sim.chain, w)           # the thrusters' wrench, known
        ref = Plant(plant.vehicle_params(), current_W=(0.0, 0.0, 0.0), dt_max=sim.plant.dt_max)
        ref.x = list(sim.plant.x)
        h = 1.0 / sim.cfg.loop_hz
        for k in range(1, 5):
            sim._step(k * h, h, 0.0)
            ref.advance([a * x for a, x in zip(AUTH, w)], h)
        assert sim.plant.x == ref.x
    finally:
        sim.close()


# -- families -------------------------------------------------------------------------------------

def test_family_draws_are_reproducible_and_independent_of_other_indices():
    fam = load_family(FAMILY)
    a = fam.draw(1, 5)
    for i in range(5):
        fam.draw(1, i)
    assert load_family(FAMILY).draw(1, 5) == a == fam.draw(1, 5)
    assert fam.draw(1, 6) != a and fam.draw(2, 5) != a
    # a key's draw does not depend on which other keys the family has
    only_lag = family_from_dict({"family": {"thrust_lag_s": [0.0, 0.15]}})
    assert only_lag.draw(1, 5).thrust_lag_s == a.thrust_lag_s
    with pytest.raises(ValueError):
        fam.draw(-1, 0)


def test_family_draws_cover_the_promised_ranges():
    fam = load_family(FAMILY)
    nom = fam.nominal
    # the nominal Heavy, set up with the full joystick range (JS_GAIN_DEFAULT 1) as the README asks
    assert nom == dataclasses.replace(PlantSpec(), js_gain_default=1.0) and set(dict(fam.ranges)) == set(FAMILY_KEYS)
    assert all(fam.draw(1, i).js_gain_default == 1.0 for i in range(3))
    draws = [fam.draw(1, i) for i in range(200)]
    auth = np.array([p.authority for p in draws])
    assert auth.min() >= 0.33 and auth.max() <= 3.0
    assert auth.min() < 0.4 and auth.max() > 2.5
    assert 0.4 < np.mean(auth < 1.0) < 0.6                   # log-uniform: as many below 1 as above
    curves = [p.thrust_curve for p in draws]
    assert 60 < curves.count("t200") < 140
    heading = []
    for p in draws:
        assert 0.0 <= p.thrust_lag_s <= 0.15 and 0.0 <= p.dead_zone_us <= 40.0
        if p.thrust_curve == "t200":
            assert 12.0 <= p.battery_voltage_v <= 20.0
        else:
            assert 20.0 <= p.max_thrust_N <= 60.0
        assert 0.6 <= p.m / nom.m <= 1.6 and p.W == p.m * GRAVITY
        assert -5.0 <= p.B - p.W <= 10.0 + 1e-9
        for got, n in ((p.inertia, nom.inertia), (p.added_mass, nom.added_mass),
                       (p.lin_damping, nom.lin_damping), (p.quad_damping, nom.quad_damping)):
            assert all(0.6 - 1e-12 <= g / x <= 1.6 + 1e-12 for g, x in zip(got, n))
        assert p.r_g[:2] == nom.r_g[:2] and 0.0 <= p.r_g[2] <= 0.08
        c = p.current_W_mps
        assert math.hypot(c[0], c[1]) <= 0.5 + 1e-12 and c[2] == 0.0
        heading.append(math.atan2(c[1], c[0]))
    assert len({int((h + math.pi) // (math.pi / 2)) for h in heading}) == 4      # every direction


def test_a_family_without_a_key_keeps_it_nominal():
    fam = family_from_dict({"plant": {"thrust_lag_s": 0.05}, "family": {"authority": [0.5, 2.0]}})
    p = fam.draw(3, 1)
    assert p.thrust_lag_s == 0.05 and p.m == PlantSpec().m and p.B == PlantSpec().B
    assert dataclasses.replace(p, authority=(1.0,) * 6) == fam.nominal


# -- the frame must match the configuration's -----------------------------------------------------

def test_a_frame_mismatch_is_refused():
    std = load_plant(STANDARD)
    with pytest.raises(ConfigError) as e:
        require_frame(std, "vectored_6dof")
    assert e.value.key == "plant.frame" and "vehicle.frame" in str(e.value)
    require_frame(std, "vectored")
    from tools import table1
    with pytest.raises(ConfigError, match="^plant.frame"):
        table1.run_table("ideal", 1.0, plant=std)


def test_table1_refuses_a_frame_mismatch_in_one_line(capsys):
    from tools import table1
    assert table1.main(["--plant", str(STANDARD), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("table1: plant.frame:") and "\n" not in err


def test_dry_run_refuses_a_frame_mismatch_before_anything_runs(capsys):
    from relsvc import cli
    assert cli.main(["dry-run", "--plant", str(STANDARD), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("relsvc dry-run: plant.frame:") and "\n" not in err


# -- relsvc sim --plant ---------------------------------------------------------------------------

def _sim_cfg(*argv):
    return ardusub.config_from_args(ardusub.build_parser().parse_args(["--listen", "tcp:127.0.0.1:0", *argv]))


def test_relsvc_sim_takes_the_plant_file(tmp_path):
    assert _sim_cfg().plant == PlantSpec()
    assert _sim_cfg("--frame", "vectored").plant == dataclasses.replace(PlantSpec(), frame="vectored")
    assert _sim_cfg("--plant", str(STANDARD)).plant == load_plant(STANDARD)
    assert _sim_cfg("--plant", str(STANDARD), "--frame", "vectored").frame == "vectored"
    with pytest.raises(ValueError, match="--frame"):
        _sim_cfg("--plant", str(STANDARD), "--frame", "vectored_6dof")
    cfg = _sim_cfg("--plant", str(FAMILY), "--plant-draw", "1:0")
    assert cfg.plant == load_family(FAMILY).draw(1, 0)
    sim = ardusub.SimArduSub(cfg)
    try:
        assert sim.bank.curve == cfg.plant.chain_spec().thruster()
        assert sim.bank.lag_s == cfg.plant.thrust_lag_s and sim.plant.current_W == cfg.plant.current_W_mps
        assert sim.plant.params == cfg.plant.vehicle_params()
    finally:
        sim.close()


def test_relsvc_sim_runs_with_a_plant_and_refuses_a_bad_one(tmp_path, capsys):
    assert ardusub.main(["--listen", "tcp:127.0.0.1:0", "--plant", str(STANDARD), "--frame", "vectored",
                         "--duration", "0.2"]) == 0
    assert "plant" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nthrust_lag_s = -1\n")
    assert ardusub.main(["--listen", "tcp:127.0.0.1:0", "--plant", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("relsvc sim: plant.thrust_lag_s:") and "\n" not in err
