"""ArduSub's pilot-input handling, pure and wire-agnostic: MANUAL_CONTROL and
RC_CHANNELS_OVERRIDE become RC overrides, the RC channels are read at 50 Hz, MANUAL mode turns
them into the motor library's inputs, and the pilot-input failsafe goes neutral and disarms.

Facts: docs/ardusub.md sections 1, 2 and 8 (8 was observed on ArduSub
4.7.0-dev SITL and wins where they differ):
- ArduSub/joystick.cpp transform_manual_control_to_rc_override, computed in 32-bit floats and
  cast to int16 (truncation toward zero: at gain 0.5, x=333 gives 1566; at gain 1, x=-333 gives
  1366), every channel clamped to 1100..1900 (s, t and z < 0 included; x = 32767 gives 1900);
- RC_CHANNELS_OVERRIDE special values (GCS_Common.cpp handle_rc_channels_override);
- RC_Channels::read_input at 50 Hz; with no RC receiver (a tethered ROV) a channel keeps its
  last value when its override is released or expires, because read_input only runs on new
  overrides;
- Sub::failsafe_pilot_input_check: FS_PILOT_TIMEOUT after the last accepted pilot input:
  "Lost manual control", neutral controls, and with FS_PILOT_INPUT = 2 disarm.
Not modelled: input hold, the roll/pitch toggle and its trims, camera/lights buttons, modes other
than MANUAL. Time is passed in explicitly (seconds); nothing here reads a clock.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

_f32 = np.float32
_S32 = struct.Struct("<f")


def r32(x: float) -> float:
    """x rounded to the nearest float32. Each C float operation done in float64 and rounded
    this way gives the float32 result exactly (for + - * / double rounding is innocuous since
    53 >= 2*24 + 2); plain floats are several times faster than numpy scalars."""
    return _S32.unpack(_S32.pack(x))[0]

# RC channel map (ArduSub/radio.cpp init_rc_in; docs/ardusub.md section 2), 1-based
CH_PITCH, CH_ROLL, CH_THROTTLE, CH_YAW, CH_FORWARD, CH_LATERAL = 1, 2, 3, 4, 5, 6
CH_CAM_PAN, CH_CAM_TILT = 7, 8
NUM_RC_CHANNELS = 16
RC_TRIM, RC_MIN, RC_MAX = 1500, 1100, 1900
ACRO_YAW_P_DEFAULT = 4.5

# default BTNn_FUNCTION (default_js_buttons) for the buttons modelled here
BUTTON_DISARM, BUTTON_ARM, BUTTON_GAIN_INC, BUTTON_GAIN_DEC = 4, 6, 11, 12

SEVERITY_CRITICAL, SEVERITY_INFO = 2, 6


@dataclass(frozen=True)
class PilotParams:
    """The ArduSub parameters that shape pilot input (defaults as ArduSub's)."""
    sysid_thismav: int = 1          # SYSID_THISMAV / MAV_SYSID
    gcs_sysid: int = 255            # SYSID_MYGCS / MAV_GCS_SYSID
    gcs_sysid_hi: int = 0           # MAV_GCS_SYSID_HI (0: off, a single GCS id)
    js_gain_default: float = 0.5    # JS_GAIN_DEFAULT (read at boot only, section 8)
    js_gain_max: float = 1.0        # JS_GAIN_MAX
    js_gain_min: float = 0.25       # JS_GAIN_MIN
    js_gain_steps: int = 4          # JS_GAIN_STEPS
    js_thr_gain: float = 1.0        # JS_THR_GAIN
    acro_yaw_p: float = 4.5         # ACRO_YAW_P (MANUAL scales yaw by ACRO_YAW_P / 4.5)
    fs_pilot_input: int = 2         # FS_PILOT_INPUT: 0 off, 1 warn, 2 disarm
    fs_pilot_timeout_s: float = 3.0  # FS_PILOT_TIMEOUT
    rc_override_time_s: float = 3.0  # RC_OVERRIDE_TIME: 0 disables overrides, -1 never expires
    rc_ignore_overrides: bool = False  # RC_OPTIONS bit 1
    rc_receiver: bool = False       # an RC receiver (SITL's own RC input, all 1500) is present
    rc_read_period_s: float = 0.02  # RC_Channels::read_input at 50 Hz
    rc_read_phase_s: float = 0.0    # time of one read (the vehicle's schedule is not ours)
    quantize: bool = True           # False: no int16 truncation (an ablation switch)
    limits: bool = True             # False: no channel clamps (an ablation switch)

    def __post_init__(self):
        for name in ("sysid_thismav", "gcs_sysid"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 1 <= v <= 255):
                raise ValueError(f"{name} must be an integer 1..255, got {v!r}")
        if not (0 <= self.gcs_sysid_hi <= 255):
            raise ValueError(f"gcs_sysid_hi must be 0..255, got {self.gcs_sysid_hi!r}")
        if self.fs_pilot_input not in (0, 1, 2):
            raise ValueError(f"fs_pilot_input must be 0, 1 or 2, got {self.fs_pilot_input!r}")
        if not 0.1 <= self.fs_pilot_timeout_s <= 3.0:
            raise ValueError(f"fs_pilot_timeout_s must be within 0.1..3.0 s, got {self.fs_pilot_timeout_s!r}")
        if not 0.5 <= self.js_thr_gain <= 4.0:
            raise ValueError(f"js_thr_gain must be within 0.5..4, got {self.js_thr_gain!r}")
        if self.rc_read_period_s <= 0:
            raise ValueError("rc_read_period_s must be positive")


# ------------------------------------------------------------------------------------------
# Sender acceptance (the wire layer calls these before handing a message over)
# ------------------------------------------------------------------------------------------
def is_gcs(params: PilotParams, sysid: int) -> bool:
    """GCS::sysid_is_gcs: one id MAV_GCS_SYSID, or the inclusive range up to MAV_GCS_SYSID_HI."""
    if params.gcs_sysid_hi > params.gcs_sysid:
        return params.gcs_sysid <= sysid <= params.gcs_sysid_hi
    return sysid == params.gcs_sysid


def accept_manual_control(params: PilotParams, sysid: int, target: int) -> bool:
    """MANUAL_CONTROL is used only if msg.sysid is the GCS and packet.target is this vehicle;
    otherwise it is dropped silently (section 1; section 8: sysid 1/200 or target 0/2 ignored,
    the component id is not checked)."""
    return is_gcs(params, sysid) and target == params.sysid_thismav


def accept_rc_override(params: PilotParams, sysid: int, target_system: int) -> bool:
    """RC_CHANNELS_OVERRIDE: the handler checks only msg.sysid == GCS (section 2); MAVLink
    routing already keeps messages addressed to another system (target 0 is broadcast)."""
    return is_gcs(params, sysid) and target_system in (0, params.sysid_thismav)


# ------------------------------------------------------------------------------------------
# MANUAL_CONTROL -> RC overrides (float32 and int16 like the C++)
# ------------------------------------------------------------------------------------------
def _to_int16(v) -> int:
    """C conversion to int16_t: truncate toward zero, then wrap (two's complement)."""
    i = int(v)
    return ((i + 32768) & 0xFFFF) - 32768


def _constrain_int16(v, lo=RC_MIN, hi=RC_MAX, *, quantize=True, limits=True):
    x = _to_int16(v) if quantize else float(v)
    return min(max(x, lo), hi) if limits else x


def initial_gain(params: PilotParams) -> float:
    """init_joystick: constrain(JS_GAIN_DEFAULT, min, max), then to 0.1..1.0 (float32)."""
    g = _f32(min(max(_f32(params.js_gain_default), _f32(params.js_gain_min)), _f32(params.js_gain_max)))
    return float(min(max(g, _f32(0.1)), _f32(1.0)))


def manual_control_channels(gain: float, thr_gain: float, x: int | float, y: int | float, z: int | float,
                            r: int | float, s: int | float = 0, t: int | float = 0, *, quantize: bool = True,
                            limits: bool = True) -> dict:
    """{channel: value} that one MANUAL_CONTROL sets (channels 1..6), exactly as ArduSub's
    transform_manual_control_to_rc_override: rpyScale = 0.4 gain, throttleScale =
    0.8 gain JS_THR_GAIN, throttleBase = 1500 - 500 throttleScale (int16), s and t unscaled,
    all in float32 then cast to int16 and clamped to 1100..1900."""
    if not quantize:   # ablation: the same formulas in float64 without the casts
        rs = 0.4 * gain
        ts = 0.8 * gain * thr_gain
        vals = {CH_PITCH: s + 1500.0, CH_ROLL: t + 1500.0,
                CH_THROTTLE: z * ts + (1500.0 - 500.0 * ts),
                CH_YAW: r * rs + 1500.0, CH_FORWARD: x * rs + 1500.0, CH_LATERAL: y * rs + 1500.0}
        return {k: (min(max(v, RC_MIN), RC_MAX) if limits else v) for k, v in vals.items()}
    g = r32(gain)
    rpy_scale = r32(0.4 * g)                                   # double product stored to float
    thr_scale = r32(0.8 * g * r32(thr_gain))
    thr_base = _to_int16(r32(1500.0 - r32(500.0 * thr_scale)))  # int16_t throttleBase
    c = lambda v: _constrain_int16(v, limits=limits)            # noqa: E731
    return {
        CH_PITCH: c(s + 0 + 1500),            # int arithmetic, then int16 (wraps for huge s)
        CH_ROLL: c(t + 0 + 1500),
        CH_THROTTLE: c(r32(r32(z * thr_scale) + thr_base)),
        CH_YAW: c(r32(r32(r * rpy_scale) + 1500.0)),
        CH_FORWARD: c(r32(r32(x * rpy_scale) + 1500.0)),
        CH_LATERAL: c(r32(r32(y * rpy_scale) + 1500.0)),
    }


def norm_input(pwm, trim=RC_TRIM, lo=RC_MIN, hi=RC_MAX, *, limits: bool = True):
    """RC_Channel::norm_input (float32, no dead zone): (pwm - trim)/(max - trim) above trim,
    (pwm - trim)/(trim - min) below, constrained to -1..1."""
    if pwm < trim:
        v = r32(r32(pwm - trim) / (trim - lo))
    else:
        v = r32(r32(pwm - trim) / (hi - trim))
    return min(max(v, -1.0), 1.0) if limits else v


def manual_mode_inputs(radio_in, acro_yaw_p: float = ACRO_YAW_P_DEFAULT, *, limits: bool = True) -> tuple:
    """ModeManual::run: (roll, pitch, yaw, throttle_bidirectional, forward, lateral) for the
    motor library, float32. Throttle is set as (norm + 1)/2 and read back bidirectionally as
    2 (throttle - 0.5) (no throttle filter: plain arming in MANUAL has none, section 8)."""
    n = lambda ch: norm_input(radio_in[ch - 1], limits=limits)  # noqa: E731
    yaw = r32(r32(n(CH_YAW) * r32(acro_yaw_p)) / ACRO_YAW_P_DEFAULT)
    thr_in = r32(r32(n(CH_THROTTLE) + 1.0) / 2.0)
    thr = r32(2.0 * r32(thr_in - 0.5))
    return (n(CH_ROLL), n(CH_PITCH), yaw, thr, n(CH_FORWARD), n(CH_LATERAL))


def _check_int(name, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {type(v).__name__}")
    if not lo <= int(v) <= hi:
        raise ValueError(f"{name}={v} outside the wire range {lo}..{hi}")
    return int(v)


# ------------------------------------------------------------------------------------------
# The vehicle's pilot-input state
# ------------------------------------------------------------------------------------------
@dataclass
class Pilot:
    """Overrides, the 50 Hz channel read, arming and the pilot-input failsafe of one vehicle.
    Mutable (the simulator owns it); every method takes the time explicitly [s]."""
    params: PilotParams = field(default_factory=PilotParams)

    def __post_init__(self):
        p = self.params
        self.gain = initial_gain(p)
        self.armed = False
        self.failsafe_pilot_input = True        # Sub.cpp constructor: true until input arrives
        self.last_pilot_input_s = None
        self.radio_in = [RC_TRIM] * 8 + [0] * (NUM_RC_CHANNELS - 8)  # init_rc_in: 1500 on controls
        self._ovr_value = [0] * NUM_RC_CHANNELS
        self._ovr_time = [None] * NUM_RC_CHANNELS
        self._new_overrides = False
        self._n_read = 0
        self._early_change = False              # a read run by _before_message changed radio_in
        self._buttons = 0
        self.events = []                        # [(time_s, severity, text)]: STATUSTEXT
        self.rejected = {"sender": 0}
        self.reads = 0

    # -- time --------------------------------------------------------------------------------
    def _next_read_s(self) -> float:
        p = self.params
        return p.rc_read_phase_s + self._n_read * p.rc_read_period_s

    def update(self, now_s: float) -> bool:
        """Run the 50 Hz tasks (channel read, failsafe check) due up to and including now_s.
        Returns True if a read changed radio_in, counting the reads a message ran early."""
        changed, self._early_change = self._early_change, False
        while self._next_read_s() <= now_s + 1e-9:
            t_r = self._next_read_s()
            self._n_read += 1
            changed |= self._read(t_r)
            self._failsafe_check(t_r)
        return changed

    def _before_message(self, now_s: float):
        # a read scheduled exactly at now_s sees this message: run only the earlier ones. What
        # they changed is reported by the next update(): dropped, the motors kept their old
        # outputs until a later read changed something (a read falling between the sub-step
        # boundaries before a message: in the networked simulator, at a phase that varied from
        # run to run)
        while self._next_read_s() < now_s - 1e-9:
            self._early_change = self.update(self._next_read_s())

    # -- messages ----------------------------------------------------------------------------
    def manual_control(self, now_s: float, sysid: int, target: int, x: int | float, y: int | float,
                       z: int | float, r: int | float, s: int | float = 0, t: int | float = 0,
                       buttons: int = 0) -> bool:
        """A MANUAL_CONTROL from `sysid` addressed to `target`. Returns False (and counts it) if
        the sender is not accepted. enabled_extensions is ignored, as ArduSub does (s, t apply
        always; MAVLink zero-fills them when absent). Floats only from the quantize=False
        ablation, which sends the allocation's values unrounded."""
        q = self.params.quantize
        if q:
            x, y, z, r, s, t = (_check_int(n, v, -32768, 32767) for n, v in
                                zip("xyzrst", (x, y, z, r, s, t)))
        buttons = _check_int("buttons", buttons, 0, 0xFFFFFFFF)
        if not accept_manual_control(self.params, sysid, target):
            self.rejected["sender"] += 1
            return False
        self._before_message(now_s)
        ch = manual_control_channels(self.gain, self.params.js_thr_gain, x, y, z, r, s, t,
                                     quantize=q, limits=self.params.limits)
        for c, v in ch.items():
            self._set_override(c, v, now_s)
        self._handle_buttons(now_s, buttons)
        self._pilot_input(now_s)
        return True

    def rc_channels_override(self, now_s: float, sysid: int, target_system: int, channels) -> bool:
        """RC_CHANNELS_OVERRIDE with up to 18 channel values. ch1-8: 65535 ignore (the override
        stays and is not refreshed), 0 release; ch9-18: 0 or 65535 ignore, 65534 release."""
        vals = list(channels)
        if not 1 <= len(vals) <= 18:
            raise ValueError(f"RC_CHANNELS_OVERRIDE carries 1..18 channels, got {len(vals)}")
        if self.params.quantize:
            vals = [_check_int(f"chan{i + 1}_raw", v, 0, 65535) for i, v in enumerate(vals)]
        if not accept_rc_override(self.params, sysid, target_system):
            self.rejected["sender"] += 1
            return False
        self._before_message(now_s)
        for i, v in enumerate(vals):
            ch = i + 1
            if ch > NUM_RC_CHANNELS:
                continue                       # 17, 18: no such RC channel here
            if ch <= 8:
                if v == 65535:
                    continue
                self._set_override(ch, v, now_s)
            else:
                if v in (0, 65535):
                    continue
                self._set_override(ch, 0 if v == 65534 else v, now_s)
        self._pilot_input(now_s)
        return True

    def arm(self, now_s: float) -> bool:
        self._before_message(now_s)
        self.armed = True
        self.events.append((now_s, SEVERITY_INFO, "Arming motors"))
        return True

    def disarm(self, now_s: float) -> bool:
        self._before_message(now_s)
        if self.armed:
            self.events.append((now_s, SEVERITY_INFO, "Disarming motors"))
        self.armed = False
        return True

    # -- internals ---------------------------------------------------------------------------
    def _set_override(self, ch: int, value, now_s: float):
        if self.params.rc_override_time_s == 0:
            return                              # RC_OVERRIDE_TIME 0: overrides disabled
        self._ovr_value[ch - 1] = value
        self._ovr_time[ch - 1] = now_s
        self._new_overrides = True

    def _has_override(self, i: int, now_s: float) -> bool:
        if self.params.rc_ignore_overrides or self._ovr_value[i] == 0 or self._ovr_time[i] is None:
            return False
        timeout = self.params.rc_override_time_s
        if timeout < 0:
            return True
        return now_s - self._ovr_time[i] < timeout - 1e-9

    def _read(self, t_r: float) -> bool:
        """RC_Channels::read_input: runs only on new receiver input or new overrides; each
        channel takes its live override, else the receiver, else keeps its value."""
        if not (self.params.rc_receiver or self._new_overrides):
            return False
        self._new_overrides = False
        self.reads += 1
        before = list(self.radio_in)
        for i in range(NUM_RC_CHANNELS):
            if self._has_override(i, t_r):
                self.radio_in[i] = self._ovr_value[i]
            elif self.params.rc_receiver:
                self.radio_in[i] = RC_TRIM       # SITL's RC input: all 1500
        if self.params.rc_receiver:
            self._pilot_input(t_r)              # receiver frames count as pilot input
        return self.radio_in != before

    def _pilot_input(self, now_s: float):
        self.last_pilot_input_s = now_s

    def _failsafe_check(self, now_s: float):
        p = self.params
        if p.fs_pilot_input == 0:
            self.failsafe_pilot_input = False
            return
        last = self.last_pilot_input_s
        if last is not None and now_s < last + p.fs_pilot_timeout_s - 1e-9:
            self.failsafe_pilot_input = False
            return
        if self.failsafe_pilot_input:
            return                               # only act once
        self.failsafe_pilot_input = True
        self.events.append((now_s, SEVERITY_CRITICAL, "Lost manual control"))
        for ch in range(1, 7):                   # set_neutral_controls: radio_in to trim
            self.radio_in[ch - 1] = RC_TRIM
        if p.fs_pilot_input == 2:
            self.disarm(now_s)

    def _handle_buttons(self, now_s: float, buttons: int):
        pressed = buttons & ~self._buttons
        self._buttons = buttons
        if not pressed:
            return
        if pressed & (1 << BUTTON_ARM):
            self.armed = True
            self.events.append((now_s, SEVERITY_INFO, "Arming motors"))
        if pressed & (1 << BUTTON_DISARM):
            self.disarm(now_s)
        for bit, sign in ((BUTTON_GAIN_INC, 1), (BUTTON_GAIN_DEC, -1)):
            if pressed & (1 << bit):
                self._gain_step(sign)
                self.events.append((now_s, SEVERITY_INFO, f"#Gain: {self.gain * 100:2.0f}%"))

    def _gain_step(self, sign: int):
        """joystick.cpp k_gain_inc / k_gain_dec (float32)."""
        p = self.params
        gmin = min(max(_f32(p.js_gain_min), _f32(0.1)), _f32(0.8))
        gmax = min(max(_f32(p.js_gain_max), gmin), _f32(1.0))
        steps = min(max(int(p.js_gain_steps), 1), 10)
        if steps == 1:
            g = min(max(_f32(p.js_gain_default), gmin), gmax)
        else:
            g = min(max(_f32(self.gain) + sign * (gmax - gmin) / _f32(steps - 1), gmin), gmax)
        self.gain = float(g)

    # -- outputs -----------------------------------------------------------------------------
    def motor_inputs(self) -> tuple:
        """MANUAL mode's inputs to AP_Motors6DOF from the channels in force."""
        return manual_mode_inputs(self.radio_in, self.params.acro_yaw_p, limits=self.params.limits)
