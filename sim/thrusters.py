"""The vehicle's side of actuation: ArduSub's AP_Motors6DOF MANUAL-mode mixing, the Blue Robotics
T200 thruster (published thrust table, dead band, weaker reverse, first-order lag; or, for plant
variants, a quadratic curve and another dead band, sim/plant.py) and the
thruster layout of the BlueROV2 (FRAME_CONFIG 1, SUB_FRAME_VECTORED, 6 thrusters) and the
BlueROV2 Heavy (FRAME_CONFIG 2, SUB_FRAME_VECTORED_6DOF, 8 thrusters).

Facts: docs/ardusub.md sections 3 and 8 (8 was observed on a real SITL and wins),
docs/bluerov2.md section 2, relsvc/data/t200_thrust_kgf.csv (the published table).

The mixer computes in 32-bit floats and truncates PWMs toward zero, as ArduSub does (section 8:
"a saturated 6DOF output gives 1366, not 1367"). This module is written independently of
relsvc.core.allocation (the controller's model of the same chain), so that comparing the two in
tests means something. Wire-agnostic: no sockets, no clock; time steps are passed in.
"""
from __future__ import annotations

import math
from operator import mul as _mul
from dataclasses import dataclass, field

import numpy as np

from .pilot import Pilot, r32

# the vehicle's facts (thruster layout, T200 table) are shared with the daemon's allocation
from relsvc.thrusters import (FRAME_VECTORED, FRAME_VECTORED_6DOF, KGF_TO_N, T200_CSV,  # noqa: E402,F401
                              allocation_matrix, close_dead_band, load_t200_table,
                              t200_curve_at, thruster_layout)

# AP_Motors6DOF::setup_motors factor tables (roll, pitch, yaw, throttle, forward, lateral),
# docs/ardusub.md section 3; motor n is row n-1.
_H = ((0.0, 0.0, 1.0, 0.0, -1.0, 1.0),
      (0.0, 0.0, -1.0, 0.0, -1.0, -1.0),
      (0.0, 0.0, -1.0, 0.0, 1.0, 1.0),
      (0.0, 0.0, 1.0, 0.0, 1.0, -1.0))
FACTORS = {
    FRAME_VECTORED: _H + ((1.0, 0.0, 0.0, -1.0, 0.0, 0.0),
                          (-1.0, 0.0, 0.0, -1.0, 0.0, 0.0)),
    FRAME_VECTORED_6DOF: _H + ((1.0, -1.0, 0.0, -1.0, 0.0, 0.0),
                               (-1.0, -1.0, 0.0, -1.0, 0.0, 0.0),
                               (1.0, 1.0, 0.0, -1.0, 0.0, 0.0),
                               (-1.0, 1.0, 0.0, -1.0, 0.0, 0.0)),
}
# output_armed_stabilizing_vectored: the "rear" thruster for the direction of travel
_FWD_COUPLING_DIRECTION = (-1, -1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0)

@dataclass(frozen=True)
class T200:
    """Static thrust of one T200 [N] against ESC PWM [us], by linear interpolation in the
    published table (dead band and weaker reverse included). With `limits` False the curve is
    extrapolated linearly beyond 1100/1900 us (an ablation switch)."""
    pwm_us: tuple
    thrust_N: tuple
    limits: bool = True
    _int: tuple = field(init=False, repr=False, compare=False, default=())   # __post_init__

    @staticmethod
    def at_voltage(voltage: float = 16.0, *, dead_band: bool = True, limits: bool = True,
                   dead_zone_us: float | None = None) -> "T200":
        """The published curve at `voltage`; `dead_zone_us` (None: the table's own band)
        replaces its zero-thrust band by 1500 +- dead_zone_us (with_dead_zone)."""
        pwm, F = t200_curve_at(voltage)
        if not dead_band:
            pwm, F = close_dead_band(pwm, F)
        elif dead_zone_us is not None:
            pwm, F = with_dead_zone(pwm, F, dead_zone_us)
        return T200(tuple(float(p) for p in pwm), tuple(float(f) for f in F), limits)

    def __post_init__(self):
        # thrust at every integer PWM 1100..1900 (the outputs are integers): one list lookup
        object.__setattr__(self, "_int", tuple(self._interp(float(q)) for q in range(1100, 1901)))

    def thrust(self, pwm: int | float) -> float:
        # int | float, not float: compiled, a float parameter would turn the ints into floats
        if pwm.__class__ is int and 1100 <= pwm <= 1900:
            return self._int[pwm - 1100]
        return self._interp(pwm)

    def _interp(self, pwm: float) -> float:
        p, F = self.pwm_us, self.thrust_N
        if pwm <= p[0] or pwm >= p[-1]:
            if self.limits:
                return F[0] if pwm <= p[0] else F[-1]
            i = 0 if pwm <= p[0] else len(p) - 2
        else:
            # bisection on the (sorted) PWM column
            lo, hi = 0, len(p) - 1
            while hi - lo > 1:
                mid = (lo + hi) >> 1
                if p[mid] <= pwm:
                    lo = mid
                else:
                    hi = mid
            i = lo
        return F[i] + (F[i + 1] - F[i]) * (pwm - p[i]) / (p[i + 1] - p[i])


def zero_band_us(pwm_us, thrust_N) -> tuple[float, float]:
    """(below, above): how far the curve's zero-thrust band reaches below and above 1500 us
    (the published table: 28 and 28 at 16 V, 1472-1528 us; 36 / 36 at 12 V, 24 / 28 at 20 V)."""
    pwm = np.asarray(pwm_us, float)
    F = np.asarray(thrust_N, float)
    i = int(np.argmin(np.abs(pwm - 1500.0)))
    if pwm[i] != 1500.0 or F[i] != 0.0:
        raise ValueError("the curve has no zero-thrust point at 1500 us")
    lo = hi = i
    while lo > 0 and F[lo - 1] == 0.0:
        lo -= 1
    while hi < len(F) - 1 and F[hi + 1] == 0.0:
        hi += 1
    return float(1500.0 - pwm[lo]), float(pwm[hi] - 1500.0)


def with_dead_zone(pwm_us, thrust_N, half_width_us: float) -> tuple[np.ndarray, np.ndarray]:
    """The curve with its zero-thrust band replaced by 1500 +- half_width_us: each side's
    active part is stretched (or shrunk) linearly between the new band edge and its end
    (1100 / 1900 us), so that full thrust stays at the ends. A half width equal to the band's
    own on both sides returns the same curve."""
    if not 0.0 <= half_width_us < 400.0:
        raise ValueError(f"dead zone half width {half_width_us} us outside 0..400")
    pwm = np.asarray(pwm_us, float)
    F = np.asarray(thrust_N, float)
    below, above = zero_band_us(pwm, F)
    lo, hi = 1500.0 - below, 1500.0 + above
    a, b = 1500.0 - half_width_us, 1500.0 + half_width_us
    neg, pos = pwm < lo, pwm > hi
    p0, p1 = pwm[0], pwm[-1]
    new_neg = a - (lo - pwm[neg]) * ((a - p0) / (lo - p0))
    new_pos = b + (pwm[pos] - hi) * ((p1 - b) / (p1 - hi))
    edges = [a] if a == b else [a, b]
    return (np.concatenate((new_neg, edges, new_pos)),
            np.concatenate((F[neg], [0.0] * len(edges), F[pos])))


@dataclass(frozen=True)
class QuadraticThruster:
    """A thruster without a table: T = max_thrust_N * u |u|, u = (pwm - 1500) / 400, no
    thrust within +-dead_zone_us of 1500, saturated at 1100 / 1900 us (`limits` False:
    extrapolated, the ablation switch T200 has too)."""
    max_thrust_N: float
    dead_zone_us: float = 0.0
    limits: bool = True

    def thrust(self, pwm: float) -> float:
        d = float(pwm) - 1500.0
        if abs(d) <= self.dead_zone_us:
            return 0.0
        u = d / 400.0
        if self.limits:
            u = -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)
        return self.max_thrust_N * u * abs(u)


# ------------------------------------------------------------------------------------------
# AP_Motors6DOF (MANUAL mode)
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Motors6DOF:
    """AP_Motors6DOF::output_armed_stabilizing_vectored[_6dof] and output_to_motors, in float32.

    Inputs are the motor library's: roll, pitch, yaw, forward, lateral in -1..1 and the
    bidirectional throttle (2 * (throttle_in - 0.5)). `directions` are MOT_n_DIRECTION (+-1).
    The thrust linearisation (MOT_THST_EXPO) and the output slew are taken as identity/off, as
    observed on ArduSub 4.7-dev SITL (section 8: PWM = trunc(1500 + 400 out)); check on your
    firmware. `truncate` and `limits` False are ablation switches, not ArduSub behaviour.
    """
    frame: int = FRAME_VECTORED_6DOF
    directions: tuple = ()
    fv_cplng_k: float = 1.0          # MOT_FV_CPLNG_K
    pwm_min: int = 1100              # MOT_PWM_MIN
    pwm_max: int = 1900              # MOT_PWM_MAX
    truncate: bool = True
    limits: bool = True
    _fac: tuple = field(default=(), repr=False, compare=False)

    def __post_init__(self):
        if self.frame not in FACTORS:
            raise ValueError(f"unsupported FRAME_CONFIG {self.frame!r}")
        n = len(FACTORS[self.frame])
        dirs = self.directions or (1,) * n
        if len(dirs) != n or any(d not in (1, -1) for d in dirs):
            raise ValueError(f"MOT_n_DIRECTION must be {n} values of +1/-1, got {dirs!r}")
        object.__setattr__(self, "directions", tuple(int(d) for d in dirs))
        object.__setattr__(self, "_fac", FACTORS[self.frame])

    @property
    def _rows(self) -> tuple:
        return self._fac

    @property
    def n_motors(self) -> int:
        return len(self.directions)

    def mix(self, roll, pitch, yaw, throttle, forward, lateral) -> list:
        """_thrust_rpyt_out (one per motor): every float operation rounded to float32 as the
        C++ does (plain floats and r32, several times faster than numpy scalars)."""
        fac = self._rows
        r, p, y = float(roll), float(pitch), float(yaw)
        thr, fwd, lat = float(throttle), float(forward), float(lateral)
        lim_on = self.limits
        if lim_on:   # "sanity check throttle": |thr| <= _throttle_thrust_max (= 1)
            thr = -1.0 if thr < -1.0 else (1.0 if thr > 1.0 else thr)
        rev = self.directions
        out = []
        if self.frame == FRAME_VECTORED_6DOF:
            # factors are 0/+-1, so the products are exact; the sums are rounded left to right
            rpt = [r32(r32(r * f[0] + p * f[1]) + thr * f[3]) for f in fac]
            yfl = [r32(r32(y * f[2] + fwd * f[4]) + lat * f[5]) for f in fac]
            if not lim_on:
                return [r32(d * r32(a + b)) for d, a, b in zip(rev, rpt, yfl)]
            rm = max(1.0, max(abs(v) for v in rpt))
            ym = max(1.0, max(abs(v) for v in yfl))
            for d, a, b in zip(rev, rpt, yfl):
                o = r32(d * r32(r32(a / rm) + r32(b / ym)))
                out.append(-1.0 if o < -1.0 else (1.0 if o > 1.0 else o))
            return out
        # SUB_FRAME_VECTORED: forward/vertical coupling limit, then clip (no normalisation)
        lim = r32(1.0 - r32(r32(self.fv_cplng_k) * abs(thr)))
        if lim < 0.0:
            lim = 0.0
        for i, f in enumerate(fac):
            rpy = r32(r32(r * f[0] + p * f[1]) + y * f[2])
            fw = fwd
            cd = _FWD_COUPLING_DIRECTION[i]
            if lim_on and fwd != 0.0 and cd != 0 and (fwd < 0) == (cd < 0):
                fw = -lim if fwd < -lim else (lim if fwd > lim else fwd)
            lin = r32(r32(thr * f[3] + fw * f[4]) + lat * f[5])
            o = r32(rev[i] * r32(rpy + lin))
            if lim_on:
                o = -1.0 if o < -1.0 else (1.0 if o > 1.0 else o)
            out.append(o)
        return out

    def pwm(self, out) -> list:
        """calc_thrust_to_pwm: 1500 + out * (MAX - 1500 or 1500 - MIN), truncated toward zero."""
        up, dn = float(self.pwm_max - 1500), float(1500 - self.pwm_min)
        if self.truncate:
            return [int(r32(1500.0 + r32(o * (up if o > 0 else dn)))) for o in out]
        return [r32(1500.0 + r32(o * (up if o > 0 else dn))) for o in out]

    def neutral_pwm(self) -> list:
        """Disarmed (SHUT_DOWN / GROUND_IDLE with no spin-up idle): 1500 on every motor."""
        return [1500] * self.n_motors


# ------------------------------------------------------------------------------------------
# Thrusters: static curve + first-order lag, body wrench
# ------------------------------------------------------------------------------------------
@dataclass
class ThrusterBank:
    """Each thruster's thrust follows its static curve through a first-order lag
    (dF/dt = (F_static(pwm) - F) / lag_s; docs/bluerov2.md 2c: von Benzon's dominant time constant
    is about 0.076 s, so 0.08 s by default; 0 means no lag). Mutable: the simulator owns it."""
    curve: "T200 | QuadraticThruster"     # each thruster's static thrust(pwm)
    positions: tuple
    directions: tuple
    lag_s: float = 0.08
    F: list = field(default_factory=list)

    def __post_init__(self):
        if self.lag_s < 0:
            raise ValueError(f"thrust lag must be >= 0 s, got {self.lag_s}")
        n = len(self.positions)
        if len(self.directions) != n:
            raise ValueError("positions and directions differ in length")
        self.F = [0.0] * n
        self._setpoint = [0.0] * n
        self._h_cached = None
        T = allocation_matrix(self.positions, self.directions)
        self.T = T
        self._Trows = tuple(tuple(float(v) for v in row) for row in T)

    def set_pwm(self, pwms) -> None:
        if len(pwms) != len(self.F):
            raise ValueError(f"{len(self.F)} PWMs expected, got {len(pwms)}")
        self._setpoint = [self.curve.thrust(p) for p in pwms]

    def advance(self, h: float) -> list:
        """Advance the lag by h seconds; returns each thruster's mean thrust over the step
        (exact for the first-order lag with a constant setpoint)."""
        sp = self._setpoint
        if self.lag_s <= 0.0:
            self.F = list(sp)
            return self.F
        if h != self._h_cached:
            self._h_cached = h
            self._e = math.exp(-h / self.lag_s)
            self._g = self.lag_s / h * (1.0 - self._e)   # mean of exp(-s/lag) over the step
        e, g = self._e, self._g
        mean = [s + (f - s) * g for f, s in zip(self.F, sp)]
        self.F = [s + (f - s) * e for f, s in zip(self.F, sp)]
        return mean

    def wrench(self, thrusts) -> list:
        """tau = T F in {B}."""
        return [sum(map(_mul, row, thrusts)) for row in self._Trows]


# ------------------------------------------------------------------------------------------
# The whole chain, stepped at the plant's sub-step
# ------------------------------------------------------------------------------------------
@dataclass
class ActuatorChain:
    """MANUAL_CONTROL / RC override -> sim.pilot (overrides, 50 Hz read, failsafe, arming) ->
    AP_Motors6DOF -> T200 with lag -> body wrench. Messages sent at t arrive at t + latency_s
    and are handed to the pilot at the first sub-step boundary at or after that time."""
    pilot: Pilot
    motors: Motors6DOF
    bank: ThrusterBank
    latency_s: float = 0.0
    sysid: int = 255

    def __post_init__(self):
        self._queue = []          # (arrival_s, kind, payload)
        self._armed_seen = None
        self.pwm = self.motors.neutral_pwm()

    def send_manual_control(self, now_s: float, x, y, z, r, s=0, t=0, buttons=0):
        self._queue.append((now_s + self.latency_s, "mc", (x, y, z, r, s, t, buttons)))

    def send_rc_override(self, now_s: float, channels):
        self._queue.append((now_s + self.latency_s, "rc", tuple(channels)))

    def _deliver(self, now_s: float):
        p = self.pilot
        target = p.params.sysid_thismav
        while self._queue and self._queue[0][0] <= now_s + 1e-9:
            t_a, kind, pl = self._queue.pop(0)
            if kind == "mc":
                x, y, z, r, s, t, b = pl
                p.manual_control(t_a, self.sysid, target, x, y, z, r, s, t, b)
            else:
                p.rc_channels_override(t_a, self.sysid, target, pl)

    def advance(self, now_s: float, h: float) -> list:
        """Run [now_s, now_s + h]: deliver due messages, run the 50 Hz tasks due at now_s,
        remix if the channels or the arming changed, advance the thrusters; returns the mean
        body wrench over the step."""
        self._deliver(now_s)
        changed = self.pilot.update(now_s)
        if changed or self.pilot.armed != self._armed_seen:
            self._armed_seen = self.pilot.armed
            if self.pilot.armed:
                self.pwm = self.motors.pwm(self.motors.mix(*self.pilot.motor_inputs()))
            else:
                self.pwm = self.motors.neutral_pwm()     # no thrust when disarmed
            self.bank.set_pwm(self.pwm)
        return self.bank.wrench(self.bank.advance(h))


# ------------------------------------------------------------------------------------------
# One description of the chain for both sides (the vehicle in sim/, the controller's model)
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChainSpec:
    """The actuator chain of a scenario. The switches after `command_mode` turn one part of
    the chain off on both sides at once (to measure what it costs); they are not ArduSub
    options."""
    frame: int = FRAME_VECTORED_6DOF
    voltage: float = 16.0
    lag_s: float = 0.08
    thrust_curve: str = "t200"          # or "quadratic" (QuadraticThruster)
    max_thrust_N: float = 40.0          # "quadratic" only
    dead_zone_us: float | None = None   # half width around 1500 us; None: the T200 table's own
    pilot_gain: float = 0.5             # JS_GAIN_DEFAULT (the gain in force at boot)
    rc_read_period_s: float = 0.02      # ArduSub reads RC at 50 Hz
    rc_read_phase_s: float = 0.005      # the vehicle's read schedule against the control ticks
    latency_s: float = 0.0
    command_mode: str = "manual_control"   # or "rc_override"
    directions: tuple = ()              # MOT_n_DIRECTION
    read_50hz: bool = True              # False: commands are read on arrival (every sub-step)
    quantize: bool = True               # False: no integer channels / PWMs
    dead_band: bool = True              # False: the T200 curve with its dead band closed
    limits: bool = True                 # False: no channel / mixer / PWM limits

    def thruster(self):
        """The static thrust curve of every thruster (an object with thrust(pwm) -> N)."""
        if self.thrust_curve == "quadratic":
            dz = 0.0 if not self.dead_band or self.dead_zone_us is None else self.dead_zone_us
            return QuadraticThruster(self.max_thrust_N, dz, self.limits)
        if self.thrust_curve != "t200":
            raise ValueError(f"thrust curve {self.thrust_curve!r}: expected 't200' or 'quadratic'")
        return T200.at_voltage(self.voltage, dead_band=self.dead_band, limits=self.limits,
                               dead_zone_us=self.dead_zone_us)


def build_chain(spec: ChainSpec, sub_step_s: float = 0.0025) -> ActuatorChain:
    """The vehicle's side: a Pilot (armed), the mixer and the thrusters."""
    from .pilot import Pilot, PilotParams
    period = spec.rc_read_period_s if spec.read_50hz else sub_step_s
    phase = spec.rc_read_phase_s if spec.read_50hz else 0.0
    pp = PilotParams(js_gain_default=spec.pilot_gain, js_gain_min=min(0.25, spec.pilot_gain),
                     rc_read_period_s=period, rc_read_phase_s=phase,
                     quantize=spec.quantize, limits=spec.limits)
    pilot = Pilot(pp)
    pilot.arm(0.0)
    pos, dirs = thruster_layout(spec.frame)
    motors = Motors6DOF(spec.frame, spec.directions, truncate=spec.quantize, limits=spec.limits)
    # a motor with MOT_n_DIRECTION = -1 is one whose propeller/wiring pushes the other way
    sgn = motors.directions
    push = tuple(tuple(s * v for v in d) for s, d in zip(sgn, dirs))
    bank = ThrusterBank(spec.thruster(), pos, push, spec.lag_s)
    return ActuatorChain(pilot, motors, bank, spec.latency_s)


def build_allocation(spec: ChainSpec, period_s: float = 0.01):
    """The controller's side: relsvc.core.allocation.Allocation for the same vehicle."""
    from relsvc.thrusters import allocation
    return allocation(spec.frame, spec.voltage, lag_s=spec.lag_s, pilot_gain=spec.pilot_gain,
                      command_mode=spec.command_mode, period_s=period_s,
                      read_period_s=spec.rc_read_period_s if spec.read_50hz else None,
                      read_phase_s=spec.rc_read_phase_s if spec.read_50hz else 0.0,
                      latency_s=spec.latency_s, directions=spec.directions, quantize=spec.quantize,
                      limits=spec.limits, dead_band=spec.dead_band)