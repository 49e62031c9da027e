"""The simulated world's vehicle: one description (PlantSpec, a `[plant]` TOML table) of the
rigid body and its hydrodynamics (sim/vehicle.py), the thrusters' curve and lag
(sim/thrusters.py), the control authority and the current, that every simulated path takes
(sim/runner.py, tools/table1.py, relsvc sim, relsvc dry-run). The defaults are the vehicle the
simulator has always flown: the Wu (2018) BlueROV2 Heavy, T200s at 16 V with their published
dead band and a 0.08 s lag, a 0.2 m/s current toward 45 deg.

The controller never reads this: its side is the relsvc configuration (`--config`), so a plant
differing from the configuration is a vehicle the controller was not told about, as in the water.

A family (PlantFamily, a file with `[family]` ranges) draws plants reproducibly from
(seed, index), to judge a controller on many vehicles instead of one. docs/plants.md is the
users' description of both files.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relsvc.config import ConfigError, _fmt, _is_num, choice, num, vector
from relsvc.thrusters import FRAMES, t200_curve_at

from .ocean import current_toward
from .thrusters import ChainSpec, zero_band_us
from .vehicle import GRAVITY, VehicleParams

_NOMINAL = VehicleParams()


def _dead_zone(default: float) -> Any:
    def check(key, v):
        if not (_is_num(v) and math.isfinite(v) and 0.0 <= v < 400.0):
            raise ConfigError(key, f"expected a number >= 0 and < 400 (us), got {_fmt(v)}")
        return float(v)
    return dataclasses.field(default=float(default), metadata={"check": check})


@dataclass(frozen=True)
class PlantSpec:
    """The simulated vehicle. Every field is checked on construction (ConfigError naming
    `plant.<key>`), so a PlantSpec is always a plant the simulator can fly."""
    frame: str = choice("vectored_6dof", tuple(FRAMES))
    m: float = num(_NOMINAL.m, positive=True)                       # kg
    W: float = num(_NOMINAL.W, positive=True)                       # weight, N
    B: float = num(_NOMINAL.B, positive=True)                       # buoyancy, N
    r_g: tuple = vector(_NOMINAL.r_g, 3)                            # CG from the CO, m (FRD)
    r_b: tuple = vector(_NOMINAL.r_b, 3)                            # CB from the CO, m
    inertia: tuple = vector(_NOMINAL.inertia, 3, positive=True)     # about the CO, kg m^2
    added_mass: tuple = vector(_NOMINAL.added_mass, 6, nonneg=True)
    lin_damping: tuple = vector(_NOMINAL.lin_damping, 6, nonneg=True)
    quad_damping: tuple = vector(_NOMINAL.quad_damping, 6, nonneg=True)
    # scales the body wrench the thrusters produce, per axis X Y Z K M N
    authority: tuple = vector((1.0,) * 6, 6, positive=True)
    thrust_curve: str = choice("t200", ("t200", "quadratic"))
    battery_voltage_v: float = num(16.0, min=10.0, max=20.0)      # the published table's range
    max_thrust_N: float = num(40.0, positive=True)                  # "quadratic" only
    # half width around 1500 us with no thrust; 28 us is the published 16 V table's own band
    dead_zone_us: float = _dead_zone(28.0)
    thrust_lag_s: float = num(0.08, min=0.0, max=1.0)               # first order; 0: none
    current_W_mps: tuple = vector(current_toward(0.2, 45.0), 3)     # water velocity in W (NED)
    # the simulated autopilot's JS_GAIN_DEFAULT (its PilotGain at boot): MANUAL_CONTROL's full
    # stick is this share of the thrusters' range (ArduSub's default 0.5; docs/ardusub.md sec. 1)
    js_gain_default: float = num(0.5, min=0.1, max=1.0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, f.metadata["check"](f"plant.{f.name}", getattr(self, f.name)))

    def vehicle_params(self) -> VehicleParams:
        return VehicleParams(m=self.m, W=self.W, B=self.B, r_g=self.r_g, r_b=self.r_b, inertia=self.inertia,
                             added_mass=self.added_mass, lin_damping=self.lin_damping,
                             quad_damping=self.quad_damping)

    def chain_spec(self, command_mode: str = "manual_control", **switches) -> ChainSpec:
        """The vehicle's actuator chain (sim/thrusters.py). `command_mode` is the controller's
        (its config's mavlink.command); `switches` are ChainSpec's ablation switches. A dead
        zone equal to the T200 table's own band is the table itself (dead_zone_us None)."""
        dz = self.dead_zone_us
        if self.thrust_curve == "t200":
            below, above = zero_band_us(*t200_curve_at(self.battery_voltage_v))
            if below == above == dz:
                dz = None
        return ChainSpec(frame=FRAMES[self.frame], voltage=self.battery_voltage_v, lag_s=self.thrust_lag_s,
                         thrust_curve=self.thrust_curve, max_thrust_N=self.max_thrust_N, dead_zone_us=dz,
                         pilot_gain=self.js_gain_default, command_mode=command_mode, **switches)

    def to_dict(self) -> dict:
        """The `[plant]` table: plain TOML/JSON values (lists for vectors)."""
        return {f.name: list(v) if isinstance(v, tuple) else v
                for f in dataclasses.fields(self) for v in (getattr(self, f.name),)}

    def toml(self) -> str:
        """This plant as a `[plant]` file that load_plant reads back equal."""
        def val(v):
            if isinstance(v, list):
                return "[" + ", ".join(map(val, v)) + "]"
            return f'"{v}"' if isinstance(v, str) else repr(float(v))
        return "[plant]\n" + "".join(f"{k} = {val(v)}\n" for k, v in self.to_dict().items())

    def summary(self) -> str:
        """One line for reports: what differs from a nominal Heavy at a glance."""
        cur = self.current_W_mps
        curve = (f"t200 {self.battery_voltage_v:.1f} V" if self.thrust_curve == "t200"
                 else f"quadratic {self.max_thrust_N:.1f} N")
        return (f"{self.frame}, m {self.m:.2f} kg, net buoyancy {self.B - self.W:+.2f} N, r_g z {self.r_g[2]:.3f} m, "
                f"authority [{', '.join(f'{a:.2f}' for a in self.authority)}], {curve}, dead zone "
                f"{self.dead_zone_us:.1f} us, lag {self.thrust_lag_s:.3f} s, current {math.hypot(cur[0], cur[1]):.2f} m/s "
                f"toward {math.degrees(math.atan2(cur[1], cur[0])) % 360:.0f} deg, JS gain {self.js_gain_default:g}")


PLANT_KEYS = tuple(f.name for f in dataclasses.fields(PlantSpec))


def plant_from_dict(d: dict) -> PlantSpec:
    """A PlantSpec from a `[plant]` table's contents; every key optional, every value checked."""
    if not isinstance(d, dict):
        raise ConfigError("plant", f"expected a table, got {_fmt(d)}")
    for k in d:
        if k not in PLANT_KEYS:
            raise ConfigError(f"plant.{k}", f"unknown key (known keys: {', '.join(PLANT_KEYS)})")
    return PlantSpec(**d)


def _read_toml(path) -> dict:
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError("", f"{p}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError("", f"{p}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("", f"{p}: not valid TOML: {e}") from None


def load_plant(path) -> PlantSpec:
    """The `[plant]` table of a TOML file (a missing table: every default)."""
    d = _read_toml(path)
    if "family" in d:
        raise ConfigError("family", f"{path} is a plant family: draw one of its plants "
                                    "(--plant-draw SEED:INDEX, or load_family(path).draw(seed, index))")
    for k in d:
        if k != "plant":
            raise ConfigError(k, "unknown table in a plant file (expected [plant])")
    return plant_from_dict(d.get("plant", {}))


# -- families ----------------------------------------------------------------------------------

def _range_check(lo=None, hi=None, *, lo_open=False, hi_open=False):
    """A [low, high] pair of finite numbers, low <= high, both within the key's bounds."""
    bounds = ([f"{'>' if lo_open else '>='} {lo}"] if lo is not None else []) + \
             ([f"{'<' if hi_open else '<='} {hi}"] if hi is not None else [])

    def within(x):
        return ((lo is None or (x > lo if lo_open else x >= lo))
                and (hi is None or (x < hi if hi_open else x <= hi)))

    def check(key, v):
        ok = (isinstance(v, (list, tuple)) and len(v) == 2 and all(_is_num(x) and math.isfinite(x) for x in v)
              and v[0] <= v[1] and within(v[0]) and within(v[1]))
        if not ok:
            raise ConfigError(key, "expected [low, high] with low <= high"
                                   f"{', both ' + ' and '.join(bounds) if bounds else ''}, got {_fmt(v)}")
        return (float(v[0]), float(v[1]))
    return check


def _curves_check(key, v):
    if (not isinstance(v, (list, tuple)) or not v
            or not all(isinstance(c, str) and c in ("t200", "quadratic") for c in v)):
        raise ConfigError(key, f"expected a non-empty list of \"t200\" / \"quadratic\", got {_fmt(v)}")
    return tuple(v)


# Every key of [family] and its check. Each key draws from its own random stream, numbered by
# its place here: append new keys at the end, never reorder (that would change every draw).
FAMILY_KEYS = {
    "authority": _range_check(0.0, lo_open=True),     # each axis, log-uniform
    "thrust_lag_s": _range_check(0.0, 1.0),
    "thrust_curve": _curves_check,                    # one of the listed curves, equally likely
    "battery_voltage_v": _range_check(10.0, 20.0),    # t200 draws
    "max_thrust_N": _range_check(0.0, lo_open=True),  # quadratic draws
    "dead_zone_us": _range_check(0.0, 400.0, hi_open=True),
    "mass_scale": _range_check(0.0, lo_open=True),    # m (then W = m g)
    "inertia_scale": _range_check(0.0, lo_open=True),       # each of the three
    "added_mass_scale": _range_check(0.0, lo_open=True),    # each of the six
    "damping_scale": _range_check(0.0, lo_open=True),       # each linear and quadratic term
    "net_buoyancy_N": _range_check(),                 # B = W + this
    "r_g_z": _range_check(),                          # CG below the CO, m
    "current_speed_mps": _range_check(0.0),           # horizontal, toward current_heading_deg
    "current_heading_deg": _range_check(),
}


@dataclass(frozen=True)
class PlantFamily:
    """Plants around `nominal`: each key of `ranges` (FAMILY_KEYS) drawn independently, the
    rest nominal. draw(seed, index) depends on (seed, index) only."""
    nominal: PlantSpec = dataclasses.field(default_factory=PlantSpec)
    ranges: tuple = ()          # ((key, range), ...) in FAMILY_KEYS order

    def range(self, key: str):
        return dict(self.ranges).get(key)

    def draw(self, seed: int, index: int) -> PlantSpec:
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (seed, index)):
            raise ValueError(f"seed and index must be non-negative integers, got {seed!r}, {index!r}")
        nom = self.nominal
        got = {}
        for k, r in self.ranges:
            rng = np.random.default_rng(np.random.SeedSequence([seed, index, list(FAMILY_KEYS).index(k)]))
            if k == "thrust_curve":
                got[k] = r[int(rng.integers(len(r)))]
            elif k == "authority":
                got[k] = tuple(float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1])))) for _ in range(6))
            else:
                n = {"inertia_scale": 3, "added_mass_scale": 6, "damping_scale": 12}.get(k, 1)
                x = tuple(float(rng.uniform(r[0], r[1])) for _ in range(n))
                got[k] = x if n > 1 else x[0]
        ch: dict = {k: got[k] for k in ("authority", "thrust_lag_s", "thrust_curve", "battery_voltage_v",
                                        "max_thrust_N", "dead_zone_us") if k in got}
        if "mass_scale" in got:
            ch["m"] = nom.m * got["mass_scale"]
            ch["W"] = ch["m"] * GRAVITY
        W = ch.get("W", nom.W)
        ch["B"] = W + got.get("net_buoyancy_N", nom.B - nom.W)
        if "inertia_scale" in got:
            ch["inertia"] = tuple(a * s for a, s in zip(nom.inertia, got["inertia_scale"]))
        if "added_mass_scale" in got:
            ch["added_mass"] = tuple(a * s for a, s in zip(nom.added_mass, got["added_mass_scale"]))
        if "damping_scale" in got:
            s = got["damping_scale"]
            ch["lin_damping"] = tuple(a * x for a, x in zip(nom.lin_damping, s[:6]))
            ch["quad_damping"] = tuple(a * x for a, x in zip(nom.quad_damping, s[6:]))
        if "r_g_z" in got:
            ch["r_g"] = (nom.r_g[0], nom.r_g[1], got["r_g_z"])
        if "current_speed_mps" in got or "current_heading_deg" in got:
            c = nom.current_W_mps
            speed = got.get("current_speed_mps", math.hypot(c[0], c[1]))
            heading = got.get("current_heading_deg", math.degrees(math.atan2(c[1], c[0])))
            ch["current_W_mps"] = current_toward(speed, heading, c[2])
        return dataclasses.replace(nom, **ch)


def family_from_dict(d: dict) -> PlantFamily:
    """A family from a file's tables: `[plant]` (the nominal, optional) and `[family]`."""
    for k in d:
        if k not in ("plant", "family"):
            raise ConfigError(k, "unknown table in a family file (expected [plant] and [family])")
    fam = d.get("family")
    if not isinstance(fam, dict):
        raise ConfigError("family", "expected a [family] table of ranges")
    for k in fam:
        if k not in FAMILY_KEYS:
            raise ConfigError(f"family.{k}", f"unknown key (known keys: {', '.join(FAMILY_KEYS)})")
    ranges = tuple((k, check(f"family.{k}", fam[k])) for k, check in FAMILY_KEYS.items() if k in fam)
    return PlantFamily(plant_from_dict(d.get("plant", {})), ranges)


def load_family(path) -> PlantFamily:
    return family_from_dict(_read_toml(path))


def parse_draw(text: str) -> tuple[int, int]:
    """"SEED:INDEX" (the command lines' --plant-draw) -> (seed, index)."""
    seed, sep, index = str(text).partition(":")
    if not sep or not seed.isdigit() or not index.isdigit():
        raise ConfigError("--plant-draw", f"expected SEED:INDEX (non-negative integers), got {_fmt(text)}")
    return int(seed), int(index)


def resolve_plant(path, draw: str | None = None) -> PlantSpec:
    """What a command line's `--plant FILE [--plant-draw SEED:INDEX]` names: the file's plant,
    or plant INDEX of the family file drawn with SEED. None: the default plant."""
    if path is None:
        if draw is not None:
            raise ConfigError("--plant-draw", "needs --plant FILE (a family file)")
        return PlantSpec()
    if draw is None:
        return load_plant(path)
    return load_family(path).draw(*parse_draw(draw))


def require_frame(plant: PlantSpec, config_frame: str) -> None:
    """The plant must have the frame the controller is configured for (vehicle.frame)."""
    if plant.frame != config_frame:
        raise ConfigError("plant.frame", f"the plant is a {plant.frame!r} vehicle but the configuration's "
                                         f"vehicle.frame is {config_frame!r}: the controller would mix for "
                                         "the wrong thrusters")
