"""The controller's side of actuation on an ArduSub vehicle in MANUAL mode: desired wrench in
{B} -> MANUAL_CONTROL (x, y, z, r, s, t) integers (and the equivalent RC override PWMs), and the
forward model of what those commands really produce, which the TDC uses as tau(t-L)
(docs/equations.md section 6: "tau(t-L) must be the wrench the thrusters really produced").

The chain modelled (docs/actuation.md; docs/ardusub.md sections 1-3 and 8, docs/bluerov2.md 2):
  MANUAL_CONTROL -> RC channel = trunc(x * 0.4 gain + 1500) (float32), clamped 1100..1900
  -> read at 50 Hz -> norm = (pwm - 1500) / 400 -> AP_Motors6DOF mixing (factor tables,
  6DOF normalisation or vectored clipping with the forward/vertical coupling limit,
  MOT_n_DIRECTION) -> motor PWM = trunc(1500 + 400 out) -> T200 static thrust (table, with its
  dead band and weaker reverse) -> first-order thrust lag -> tau = T F.

The inverse works group by group. Each motor belongs to one mixing group that ArduSub drives
with three (or two) pilot axes: the horizontal thrusters with yaw/forward/lateral for X, Y, N,
the vertical thrusters with roll/pitch/throttle for Z, K, M (roll/throttle for Z, K on the
6-thruster frame, whose pitch is unactuated). In a group of k = p + 1 motors driven by p inputs
the motor outputs y must lie in the mixer's range (m . y = 0 for the unit normal m) and the
thrusts must give the wanted wrench (F = F0 + lambda n, n spanning null(T_g)). With the
monotone inverse thrust curve G, m . G(F0 + lambda n) is monotone in lambda: one scalar root
gives the exact thrusts, dead band and nonlinearity included. Saturation keeps a group's
rotational axes whole and scales its translational ones, or, when the rotation alone is out of
reach, scales the group's request along its own ray (never a sign flipped; _attitude_first).

The 0.08 s thrust lag is compensated by a lead on the request (allocate(): the setpoint is
tau + lag_s d/dt tau through a low-pass of 2 lag_s, which cancels the lag's delay at the
trajectory's frequencies and amplifies noise by at most 1.5); the request keeps priority over
the lead at the limits, and tau_applied predicts what the chain delivers with the lead in.

Pure: numpy and the standard library only; no clock, no I/O. Per-tick code is plain floats
(faster than numpy at this size); matrices are precomputed at construction.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any, Final, Optional, Sequence

import numpy as np

AXES = ("X", "Y", "Z", "K", "M", "N")
X: Final = 0
Y: Final = 1
Z: Final = 2
K: Final = 3
M: Final = 4
N: Final = 5
# pilot inputs of the motor library, in this order everywhere here
ROLL: Final = 0
PITCH: Final = 1
YAW: Final = 2
THR: Final = 3
FWD: Final = 4
LAT: Final = 5
PILOT_AXES = ("roll", "pitch", "yaw", "throttle", "forward", "lateral")
# RC channel (1-based) of each pilot input (ArduSub radio.cpp; docs/ardusub.md section 2)
CHANNEL_OF = (2, 1, 4, 3, 5, 6)

FRAME_VECTORED: Final = 1          # FRAME_CONFIG 1, SUB_FRAME_VECTORED: BlueROV2, 6 thrusters
FRAME_VECTORED_6DOF: Final = 2     # FRAME_CONFIG 2, SUB_FRAME_VECTORED_6DOF: BlueROV2 Heavy, 8 thrusters

# AP_Motors6DOF factor tables (roll, pitch, yaw, throttle, forward, lateral), docs/ardusub.md s. 3
_HZ = ((0, 0, 1, 0, -1, 1), (0, 0, -1, 0, -1, -1), (0, 0, -1, 0, 1, 1), (0, 0, 1, 0, 1, -1))
MIX_FACTORS = {
    FRAME_VECTORED: _HZ + ((1, 0, 0, -1, 0, 0), (-1, 0, 0, -1, 0, 0)),
    FRAME_VECTORED_6DOF: _HZ + ((1, -1, 0, -1, 0, 0), (-1, -1, 0, -1, 0, 0),
                                (1, 1, 0, -1, 0, 0), (-1, 1, 0, -1, 0, 0)),
}
_FWD_COUPLING_DIRECTION: Final = (-1, -1, 1, 1, 0, 0, 0, 0)

# (motors, pilot inputs, wrench axes) of each mixing group, in solve order
_GROUPS = {
    FRAME_VECTORED_6DOF: (((0, 1, 2, 3), (YAW, FWD, LAT), (X, Y, N)),
                          ((4, 5, 6, 7), (ROLL, PITCH, THR), (Z, K, M))),
    FRAME_VECTORED: (((0, 1, 2, 3), (YAW, FWD, LAT), (X, Y, N)),
                     ((4, 5), (ROLL, THR), (Z, K))),
}

_F32 = np.float32

# the per-tick containers (plain tuples; fixed length where the length is fixed)
Floats = tuple[float, ...]
# channel offsets (pwm - 1500) in pilot-input order: ints, floats only in the ablations
Offsets = tuple[Any, ...]
# a command on its way: (arrival time [s], channel offsets, static thrust setpoints [N])
_Inflight = tuple[float, Offsets, Floats]
# a group solution: thrusts F, motor outputs y, pilot inputs u, root lambda
_Sol = tuple[list[float], list[float], list[float], float]
# inverse(): u, target, scales, warm starts, setpoint, lead scales
_Inverse = tuple[list[float], list[float], Floats, Floats, list[float], Floats]


def _f32_channel(x: np.ndarray, scale: float, base: float) -> np.ndarray:
    """ArduSub's trunc(float32(x * scale) + base) for arrays of integers x (int16 cast)."""
    v = np.asarray(x, dtype=np.float32) * np.float32(scale) + np.float32(base)
    return np.trunc(v).astype(np.int64)


@dataclass(frozen=True)
class _Group:
    motors: tuple[int, ...]
    inputs: tuple[int, ...]
    axes: tuple[int, ...]
    P: tuple[Floats, ...]       # k x p: F0 = P tau_g (least-norm thrusts)
    n: Floats                   # k: null vector of T_g (empty if k == p)
    m: Floats                   # k: normal of the mixer's range (empty if k == p)
    Apinv: tuple[Floats, ...]   # p x k: u = Apinv y
    dirs: tuple[int, ...]       # MOT_n_DIRECTION of the motors
    mn: Floats = ()             # m_i n_i
    # the inverse thrust curve (Allocation._build_curves: inv_F, inv_Y, inv_S), kept here too
    # so that a group solve needs no lookups
    inv_F: Floats = ()
    inv_Y: Floats = ()
    inv_S: Floats = ()


@dataclass(frozen=True)
class ManualTables:
    """For one pilot gain: per target RC channel value 1100..1900, the MANUAL_CONTROL value that
    makes ArduSub produce it (or the nearest it can) and the channel it really produces."""
    gain: float
    rpy_cmd: tuple[int, ...]
    rpy_chan: tuple[int, ...]
    thr_cmd: tuple[int, ...]
    thr_chan: tuple[int, ...]
    lo: tuple[int, ...]         # per pilot input: lowest channel offset from 1500 reachable
    hi: tuple[int, ...]


@dataclass(frozen=True)
class AllocState:
    k: int = 0                          # ticks since start; the tick's time is k * period_s
    F: Floats = ()                      # modelled thrust of each thruster at t_k [N]
    in_force: Offsets = ()              # channel offsets (pwm - 1500) the vehicle is using
    sp: Floats = ()                     # static thrust of in_force [N]
    inflight: tuple[_Inflight, ...] = ()  # ((arrival_s, offsets, setpoints), ...) not yet read
    lam: Floats = (0.0, 0.0)            # warm starts of the group roots
    tables: Optional[ManualTables] = None
    announced: bool = False
    lead_lp: Floats = ()                # lag compensation: low-passed request (6) [N, N m]


@dataclass(frozen=True)
class ActuationCommands:
    manual: tuple           # MANUAL_CONTROL (x, y, z, r, s, t) (neutral in rc_override mode)
    rc_pwm: tuple           # RC_CHANNELS_OVERRIDE ch1..ch8 with the same effect (65535: untouched)
    channels: tuple         # ch1..ch6 as ArduSub will compute them [us]
    motor_pwm: tuple        # per motor, as AP_Motors6DOF will output them [us]
    tau_target: Floats      # the wrench aimed at after saturation (the request where feasible)
    saturated: tuple[Any, ...]  # per wrench axis X..N: True if its request was reduced (bool;
                                # numpy.bool_ when the request was an array)
    scale: Floats           # per mixing group: the factor its request was scaled by
    notice: Optional[str] = None   # set once (first tick): unactuated axes
    tau_setpoint: Optional[Floats] = None  # the static wrench aimed at: tau_target + lag lead
    lead_scale: Floats = ()  # per mixing group: the share of the lag lead kept (1: all, 0: none)


@dataclass(frozen=True)
class Allocation:
    """ArduSub MANUAL-mode allocation with its forward model; implements the StepParams.actuation
    protocol: initial_state(), allocate(state, tau_req[, pilot_gain]) -> (state, commands,
    tau_applied), tau_applied being the mean wrench the chain delivers over the next period."""
    frame: int
    T: tuple                        # 6 x n allocation matrix: wrench of 1 N along each motor's
                                    # positive-mixer-output direction (MOT_n_DIRECTION applied)
    curve_pwm_us: tuple             # T200 static curve at the working voltage (increasing PWM)
    curve_thrust_N: tuple
    directions: tuple[int, ...] = ()  # MOT_n_DIRECTION, default all +1
    pilot_gain: float = 0.5         # PilotGain in force (JS_GAIN_DEFAULT 0.5 at boot)
    thr_gain: float = 1.0           # JS_THR_GAIN
    fv_cplng_k: float = 1.0         # MOT_FV_CPLNG_K (vectored frame only)
    command_mode: str = "manual_control"    # or "rc_override" (full range, no pilot gain)
    period_s: float = 0.01          # control period L
    lag_s: float = 0.08             # modelled first-order thrust lag (0: none)
    read_period_s: Optional[float] = 0.02  # ArduSub's RC read (None: commands act on arrival)
    read_phase_s: float = 0.0       # time of one RC read on the allocation's clock
    latency_s: float = 0.0          # transport delay of a command
    # Lag compensation (allocate()): time constant of the lead's low-pass in units of lag_s
    # (None: no compensation). 2 = a high-frequency gain of 1 + 1/2 = 1.5. Chosen on table1
    # --chain full (120 s): 0.75 / 1.25 / 2 / 3 gave pitch 0.57 / 0.56 / 0.59 / 0.63 deg
    # (none: 1.11), MTI_pos 201 / 200 / 197 / 189 N/s (none: 157). With the vehicle's real lag
    # half the modelled one (0.04 s against 0.08) 1.25 diverges (pitch 11.5 deg) while 2 keeps
    # 0.59 (none: 1.07); 3 costs 0.04 deg and survives no more (2 and 3 both diverge at a real
    # 0.03 s, which the uncompensated loop survives: 1.07 deg).
    lead_filter_lags: Optional[float] = 2.0
    quantize: bool = True           # False: continuous channels and PWMs (ablation)
    limits: bool = True             # False: no channel, mixer or PWM limits (ablation)
    _c: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    # -- construction ------------------------------------------------------------------------
    @staticmethod
    def from_layout(frame: int, positions: Any, push_directions: Any, curve_pwm_us: Any,
                    curve_thrust_N: Any, **kw: Any) -> "Allocation":
        """T from thruster positions and the directions each motor pushes for a PWM above 1500
        (column i = [d_i; r_i x d_i]); with MOT_n_DIRECTION = -1 that motor's mixer output is
        reversed, so its positive-output direction is -d_i."""
        dirs = kw.get("directions") or (1,) * len(positions)
        cols = []
        for r, d, s in zip(positions, push_directions, dirs):
            d = np.asarray(d, float) * s
            cols.append(np.concatenate((d, np.cross(np.asarray(r, float), d))))
        T = np.array(cols).T
        return Allocation(frame, tuple(tuple(float(v) for v in row) for row in T),
                          tuple(float(p) for p in curve_pwm_us),
                          tuple(float(f) for f in curve_thrust_N), **kw)

    def __post_init__(self) -> None:
        if self.frame not in MIX_FACTORS:
            raise ValueError(f"unsupported FRAME_CONFIG {self.frame!r}: use {FRAME_VECTORED} or "
                             f"{FRAME_VECTORED_6DOF}")
        fac = MIX_FACTORS[self.frame]
        nm = len(fac)
        T = np.array(self.T, float)
        if T.shape != (6, nm):
            raise ValueError(f"T must be 6 x {nm} for FRAME_CONFIG {self.frame}, got {T.shape}")
        dirs = tuple(self.directions) or (1,) * nm
        if len(dirs) != nm or any(d not in (1, -1) for d in dirs):
            raise ValueError(f"directions (MOT_n_DIRECTION) must be {nm} values of +1/-1")
        object.__setattr__(self, "directions", tuple(int(d) for d in dirs))
        if self.command_mode not in ("manual_control", "rc_override"):
            raise ValueError(f"command_mode must be 'manual_control' or 'rc_override', got {self.command_mode!r}")
        if not 0.1 <= self.pilot_gain <= 1.0:
            raise ValueError(f"pilot_gain must be within 0.1..1.0, got {self.pilot_gain}")
        for name in ("period_s",):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if self.lag_s < 0 or self.latency_s < 0:
            raise ValueError("lag_s and latency_s must be >= 0")
        if self.read_period_s is not None and self.read_period_s <= 0:
            raise ValueError("read_period_s must be positive or None")
        if self.lead_filter_lags is not None and not self.lead_filter_lags > 0:
            raise ValueError("lead_filter_lags must be positive or None")
        c: dict[str, Any] = {}
        c["fac"] = fac
        if self.lead_filter_lags is not None and self.lag_s > 0.0:
            c["lead_gain"] = 1.0 / self.lead_filter_lags          # lag_s / tau_f
            c["lead_alpha"] = 1.0 - math.exp(-self.period_s / (self.lead_filter_lags * self.lag_s))
        else:
            c["lead_gain"] = c["lead_alpha"] = 0.0
        c["Trows"] = tuple(tuple(float(v) for v in row) for row in T)
        c.update(self._build_curves())
        groups: list[_Group] = []
        used_axes: set[int] = set()
        for motors, inputs, axes in _GROUPS[self.frame]:
            groups.append(self._build_group(T, fac, motors, inputs, axes, c))
            used_axes.update(axes)
        # the groups must not feed back: later groups may not push on earlier groups' axes
        for gi, g in enumerate(groups):
            for h in groups[gi + 1:]:
                if np.max(np.abs(T[np.ix_(g.axes, h.motors)])) > 1e-9:
                    raise ValueError("the thruster geometry does not decouple into ArduSub's "
                                     "mixing groups (a vertical thruster pushes horizontally)")
        c["groups"] = tuple(groups)
        c["unactuated"] = tuple(a for a in range(6) if a not in used_axes)
        # coupling of each group's thrusts into later groups' axes
        c["coupling"] = tuple(
            tuple(tuple(tuple(float(T[a, i]) for i in g.motors) for a in h.axes)
                  for h in groups[gi + 1:])
            for gi, g in enumerate(groups))
        object.__setattr__(self, "_c", c)

    def _build_curves(self) -> dict[str, Any]:
        pwm = np.asarray(self.curve_pwm_us, float)
        F = np.asarray(self.curve_thrust_N, float)
        if pwm.ndim != 1 or pwm.shape != F.shape or len(pwm) < 4 or np.any(np.diff(pwm) <= 0):
            raise ValueError("thrust curve: PWM must increase and match the thrust column")
        if not (pwm[0] <= 1100 and pwm[-1] >= 1900 and pwm[0] < 1500 < pwm[-1]):
            raise ValueError("thrust curve must cover 1100..1900 us")
        zero = np.nonzero(F == 0.0)[0]
        if len(zero) == 0:
            # no published dead band: treat the 1500 point (interpolated) as the zero
            F0 = float(np.interp(1500.0, pwm, F))
            if abs(F0) > 1e-6:
                raise ValueError("thrust curve has no zero near 1500 us")
            lo_db = hi_db = 1500.0
        else:
            lo_db, hi_db = float(pwm[zero[0]]), float(pwm[zero[-1]])
            if not lo_db <= 1500.0 <= hi_db:
                raise ValueError("the thrust curve's dead band must contain 1500 us")
        # forward: thrust at every integer PWM (the vehicle's outputs are integers)
        ip = np.arange(1100, 1901)
        fwd = np.interp(ip, pwm, F)
        # inverse: a strictly increasing version of each side (the published data at some
        # voltages wobbles by 0.01 kgf), the dead band as a 2e-4 N wide steep step
        eps = 1e-4
        neg = pwm < lo_db
        pos = pwm > hi_db
        Fn = F[neg].copy()
        for j in range(len(Fn) - 2, -1, -1):
            Fn[j] = min(Fn[j], Fn[j + 1] - 1e-6)
        Fp = F[pos].copy()
        for j in range(1, len(Fp)):
            Fp[j] = max(Fp[j], Fp[j - 1] + 1e-6)
        Ft = np.concatenate((Fn, [min(-eps, Fn[-1] * 0.5) if len(Fn) and Fn[-1] > -eps else -eps,
                                  eps], Fp))
        Pt = np.concatenate((pwm[neg], [lo_db, hi_db], pwm[pos]))
        if len(zero) == 0:
            Ft = np.concatenate((Fn, [0.0], Fp))
            Pt = np.concatenate((pwm[neg], [1500.0], pwm[pos]))
        if np.any(np.diff(Ft) <= 0):
            raise ValueError("thrust curve is not monotone enough to invert")
        Yt = (Pt - 1500.0) / 400.0
        slopes = np.diff(Yt) / np.diff(Ft)
        return {
            "fwd_int": tuple(float(v) for v in fwd),
            "curve_p": tuple(float(v) for v in pwm), "curve_F": tuple(float(v) for v in F),
            "inv_F": tuple(float(v) for v in Ft), "inv_Y": tuple(float(v) for v in Yt),
            "inv_S": tuple(float(v) for v in slopes),
            "F_max": float(F[-1]), "F_min": float(F[0]),
        }

    def _build_group(self, T: np.ndarray, fac: Any, motors: tuple[int, ...],
                     inputs: tuple[int, ...], axes: tuple[int, ...], c: dict[str, Any]) -> _Group:
        Tg = T[np.ix_(axes, motors)]
        inv = (c["inv_F"], c["inv_Y"], c["inv_S"])

        def rows(a: np.ndarray) -> tuple[Floats, ...]:
            return tuple(tuple(float(v) for v in row) for row in a)

        A = np.array([[fac[i][j] for j in inputs] for i in motors], float)
        k, p = len(motors), len(inputs)
        dirs = tuple(self.directions[i] for i in motors)
        if np.linalg.matrix_rank(Tg) < p or np.linalg.matrix_rank(A) < p:
            raise ValueError(f"motors {tuple(i + 1 for i in motors)} cannot produce axes "
                             f"{tuple(AXES[a] for a in axes)}")
        if k == p:
            return _Group(motors, inputs, axes, rows(np.linalg.inv(Tg)), (), (),
                          rows(np.linalg.inv(A)), dirs, (), *inv)
        if k != p + 1:
            raise ValueError("a mixing group must have as many motors as inputs, or one more")
        n = np.linalg.svd(Tg)[2][-1]
        mvec = np.linalg.svd(A.T)[2][-1]
        if mvec @ n < 0:
            mvec = -mvec
        if np.any(mvec * n <= 1e-9):
            raise ValueError(f"motors {tuple(i + 1 for i in motors)}: geometry and mixing disagree "
                             "(the scalar root would not be monotone)")
        return _Group(motors, inputs, axes, rows(np.linalg.pinv(Tg)),
                      tuple(float(v) for v in n), tuple(float(v) for v in mvec),
                      rows(np.linalg.pinv(A)), dirs,
                      tuple(float(a * b) for a, b in zip(mvec, n)), *inv)

    # -- what the controller should know -----------------------------------------------------
    @property
    def unactuated_axes(self) -> tuple[str, ...]:
        """Wrench axes no pilot input can command (pitch M on SUB_FRAME_VECTORED)."""
        return tuple(AXES[a] for a in self._c["unactuated"])

    @property
    def allocation_matrix(self) -> np.ndarray:
        return np.array(self.T)

    def manual_tables(self, gain: float) -> ManualTables:
        """The MANUAL_CONTROL values that produce each channel value at this pilot gain,
        computed the way ArduSub computes them (float32, truncation; docs/ardusub.md s. 1, 8)."""
        if not 0.1 <= gain <= 1.0:
            raise ValueError(f"pilot gain must be within 0.1..1.0, got {gain}")
        g32 = float(_F32(gain))
        rpy_scale = float(_F32(0.4 * g32))
        thr_scale = float(_F32(0.8 * g32 * float(_F32(self.thr_gain))))
        thr_base = int(_F32(1500) - _F32(500) * _F32(thr_scale))
        xs = np.arange(-1000, 1001)
        zs = np.arange(0, 1001)
        rc = np.clip(_f32_channel(xs, rpy_scale, 1500), 1100, 1900)
        tc = np.clip(_f32_channel(zs, thr_scale, thr_base), 1100, 1900)
        targets = np.arange(1100, 1901)

        def table(cmds: np.ndarray, chans: np.ndarray, neutral: int
                  ) -> tuple[tuple[int, ...], tuple[int, ...]]:
            idx = np.clip(np.searchsorted(chans, targets, "left"), 0, len(chans) - 1)
            prev = np.clip(idx - 1, 0, len(chans) - 1)
            pick = np.where(np.abs(chans[prev] - targets) < np.abs(chans[idx] - targets), prev, idx)
            cmd = cmds[pick].copy()
            got = chans[pick].copy()
            # at the neutral channel send the neutral command itself
            j = 1500 - 1100
            if got[j] == 1500:
                cmd[j] = neutral
            return tuple(int(v) for v in cmd), tuple(int(v) for v in got)

        rpy_cmd, rpy_chan = table(xs, rc, 0)
        thr_cmd, thr_chan = table(zs, tc, 500)
        lo: list[int] = [-400] * 6
        hi: list[int] = [400] * 6
        for u in (YAW, FWD, LAT):
            lo[u], hi[u] = int(rc[0]) - 1500, int(rc[-1]) - 1500
        lo[THR], hi[THR] = int(tc[0]) - 1500, int(tc[-1]) - 1500
        return ManualTables(gain, rpy_cmd, rpy_chan, thr_cmd, thr_chan, tuple(lo), tuple(hi))

    def initial_state(self) -> AllocState:
        """The chain at rest. Immutable, so it is built once per Allocation: its pilot-gain
        tables cost ~1.6 ms, and every tick the daemon is not engaged starts from rest."""
        rest = self._c.get("rest")
        if rest is None:
            nmot = len(self.directions)
            tables = self.manual_tables(self.pilot_gain) if self.command_mode == "manual_control" else None
            rest = AllocState(0, (0.0,) * nmot, (0,) * 6, (0.0,) * nmot, (), (0.0,) * len(self._c["groups"]),
                              tables, False)
            self._c["rest"] = rest
        return rest

    # -- the inverse, one group ----------------------------------------------------------------
    def _inv_thrust(self, F: float, d: int) -> tuple[float, float]:
        """Motor output y (pre-direction, -1..1 = 1100..1900 us) giving thrust F along the
        motor's positive-output direction, and dy/dF. Linear beyond the table."""
        c = self._c
        Ft: Floats = c["inv_F"]
        Yt: Floats = c["inv_Y"]
        S: Floats = c["inv_S"]
        x = F * d
        j = bisect_right(Ft, x) - 1
        if j < 0:
            j = 0
        elif j > len(S) - 1:
            j = len(S) - 1
        s = S[j]
        return d * (Yt[j] + (x - Ft[j]) * s), s

    def _solve_group(self, g: _Group, tau_g: list[float], lam0: float) -> _Sol:
        """Exact thrusts F, motor outputs y, pilot inputs u for the group wrench tau_g.

        phi(lam) = m . G(F0 + lam n) is piecewise linear and increasing: a Newton step that
        stays inside the same linear piece of every motor's curve is the exact root, so a
        warm start from the previous tick usually needs one evaluation."""
        Ft, Yt, S = g.inv_F, g.inv_Y, g.inv_S
        jmax = len(S) - 1
        kk = len(g.motors)
        F0 = [_dot(row, tau_g) for row in g.P]             # P tau_g
        dirs = g.dirs
        y: list[float]
        F: list[float]
        lam: float
        if not g.n:
            F = F0
            lam = 0.0
            y = []
            for i in range(kk):
                d = dirs[i]
                x = F[i] * d
                j = bisect_right(Ft, x) - 1
                j = 0 if j < 0 else (jmax if j > jmax else j)
                y.append(d * (Yt[j] + (x - Ft[j]) * S[j]))
        else:
            n, m, mn = g.n, g.m, g.mn
            lam = lam0
            lo = -math.inf
            hi = math.inf
            js = [0] * kk
            y = [0.0] * kk
            for _ in range(60):
                ph = 0.0
                dph = 0.0
                for i in range(kk):
                    d = dirs[i]
                    x = (F0[i] + lam * n[i]) * d
                    j = bisect_right(Ft, x) - 1
                    j = 0 if j < 0 else (jmax if j > jmax else j)
                    sj = S[j]
                    yi = d * (Yt[j] + (x - Ft[j]) * sj)
                    y[i] = yi
                    js[i] = j
                    ph += m[i] * yi
                    dph += mn[i] * sj
                if -1e-9 < ph < 1e-9:
                    break
                if ph < 0.0:
                    lo = lam
                else:
                    hi = lam
                new = lam - ph / dph
                # exact if every motor stays on its linear piece
                same = True
                for i in range(kk):
                    x = (F0[i] + new * n[i]) * dirs[i]
                    j = js[i]
                    if not ((j == 0 or x >= Ft[j]) and (j == jmax or x <= Ft[j + 1])):
                        same = False
                        break
                if same:
                    lam = new
                    for i in range(kk):
                        d = dirs[i]
                        j = js[i]
                        y[i] = d * (Yt[j] + ((F0[i] + lam * n[i]) * d - Ft[j]) * S[j])
                    break
                if not lo < new < hi:
                    if lo > -math.inf and hi < math.inf:
                        new = 0.5 * (lo + hi)
                if new == lam:
                    break
                lam = new
            F = [F0[i] + lam * n[i] for i in range(kk)]
        u = [_dot(row, y) for row in g.Apinv]              # Apinv y
        return F, y, u, lam

    def _excess(self, g: _Group, y: list[float], u: list[float], lo: tuple[int, ...],
                hi: tuple[int, ...]) -> float:
        """How far the group's solution is outside its limits (<= 1 inside): motor outputs
        within +-1 (no clipping, no 6DOF normalisation), pilot inputs within their range."""
        if not self.limits:
            return 0.0
        # max(max(y), -min(y)), with max()'s and min()'s comparisons
        ymax = ymin = y[0]
        for v in y:
            if v > ymax:
                ymax = v
            if v < ymin:
                ymin = v
        r = max(ymax, -ymin)
        inputs = g.inputs
        for q in range(min(len(inputs), len(u))):
            a = inputs[q]
            v = u[q] * 400.0
            if v > 0.0:
                h = hi[a]
                e = v / h if h > 0 else math.inf
            elif v < 0.0:
                h = lo[a]
                e = v / h if h < 0 else math.inf
            else:
                continue
            if e > r:
                r = e
        return r

    def _excess_at(self, g: _Group, sol: _Sol, lo: tuple[int, ...], hi: tuple[int, ...],
                   fj: int, fwd_lim: float) -> float:
        """_excess, and with fj >= 0 the forward/vertical coupling limit on pilot input fj
        (|u_fj| within fwd_lim) as an additional excess ratio."""
        e = self._excess(g, sol[1], sol[2], lo, hi)
        if fj >= 0:
            e = max(e, _fwd_excess(sol[2], fj, fwd_lim))
        return e

    def _scaled_solve(self, g: _Group, base: list[float], offset: list[float], lam0: float,
                      lo: tuple[int, ...], hi: tuple[int, ...], fj: int = -1,
                      fwd_lim: float = 0.0, sol1: Optional[_Sol] = None
                      ) -> tuple[Optional[float], _Sol]:
        """Largest s in [0, 1] with the group request s * base - offset within limits (fj >= 0:
        the additional limit |u[fj]| <= fwd_lim, see _fwd_excess). Returns
        (s, (F, y, u, lam)), or (None, the solution at s = 0) if even s = 0 is outside.
        `sol1`: the solution at s = 1 when the caller has it already."""
        nb = len(base)
        # the common case first: the request itself is within limits
        if sol1 is None:
            sol1 = self._solve_group(g, [base[i] - offset[i] for i in range(nb)], lam0)
        e1 = self._excess_at(g, sol1, lo, hi, fj, fwd_lim)
        if e1 <= 1.0:
            return 1.0, sol1

        # the solution at s and its excess
        sol0 = self._solve_group(g, [0.0 * base[i] - offset[i] for i in range(nb)], lam0)
        e0 = self._excess_at(g, sol0, lo, hi, fj, fwd_lim)
        if e0 > 1.0:
            return None, sol0
        # regula falsi (Illinois) on e(s) - 1 between a feasible s_lo and an infeasible s_hi
        s_lo, f_lo, best = 0.0, e0 - 1.0, sol0
        s_hi, f_hi = 1.0, e1 - 1.0
        side = 0
        for _ in range(30):
            s = s_lo - f_lo * (s_hi - s_lo) / (f_hi - f_lo)
            if not s_lo < s < s_hi:
                s = 0.5 * (s_lo + s_hi)
            sol = self._solve_group(g, [s * base[i] - offset[i] for i in range(nb)], lam0)
            e = self._excess_at(g, sol, lo, hi, fj, fwd_lim)
            f = e - 1.0
            if f <= 0.0:
                s_lo, f_lo, best = s, f, sol
                if side == -1:
                    f_hi *= 0.5
                side = -1
                if f > -1e-3:
                    # the busiest output within 0.1 % (0.4 us) of its limit: below the 1 us
                    # channel step, and 1-2 group solves fewer per saturated group than 1e-4
                    break
            else:
                s_hi, f_hi = s, f
                if side == 1:
                    f_lo *= 0.5
                side = 1
            if s_hi - s_lo < 1e-7:
                break
        return s_lo, best

    def _attitude_first(self, g: _Group, base: list[float], offset: list[float], lam0: float,
                        lo: tuple[int, ...], hi: tuple[int, ...], fj: int, fwd_lim: float,
                        sol1: Optional[_Sol]) -> tuple[tuple[Optional[float], _Sol], bool]:
        """A group request out of reach keeps its rotational axes (K, M, N) whole and scales
        only its translational ones, if the rotation alone is within limits; else the whole
        request is scaled along its ray. Returns (_scaled_solve's (s, solution), whether the
        rotation was kept). Why: the vertical thrusters make heave, roll and pitch together;
        scaling all three when heave asks too much (a weak or heavy vehicle following a large
        heave) takes roll and pitch authority away exactly when the vehicle needs it, and the
        attitude errors then feed back into every axis. Depth may lag; the vehicle stays level."""
        na = len(base)
        rot = [g.axes[j] >= K for j in range(na)]
        if sol1 is None:
            sol1 = self._solve_group(g, [base[j] - offset[j] for j in range(na)], lam0)
        if any(rot) and not all(rot):
            trans = [0.0 if rot[j] else base[j] for j in range(na)]
            held = [offset[j] - base[j] if rot[j] else offset[j] for j in range(na)]
            res = self._scaled_solve(g, trans, held, lam0, lo, hi, fj, fwd_lim, sol1)
            if res[0] is not None:
                return res, res[0] < 1.0
        return self._scaled_solve(g, base, offset, lam0, lo, hi, fj, fwd_lim, sol1), False

    def inverse(self, tau_req: Any, state: AllocState, lead: Optional[list[float]] = None
                ) -> _Inverse:
        """Pilot inputs u (6, in units of 400 us of channel), the target wrench after
        saturation, the scale of each group, the new warm starts, the static wrench the
        commands aim at (the target plus what was kept of `lead`) and the share of `lead`
        kept per group.

        `lead` (6, or None) is the lag compensation added on top of the request. The request
        has priority: each group takes tau + s lead with the largest s in [0, 1] its limits
        allow, and only if the request alone is out of reach is it scaled as without lead."""
        tables = state.tables
        lo: tuple[int, ...]
        hi: tuple[int, ...]
        if self.command_mode == "manual_control":
            assert tables is not None
            lo, hi = tables.lo, tables.hi
        else:
            lo, hi = (-400,) * 6, (400,) * 6
        tau = [float(v) for v in tau_req]
        for v in tau:
            if not math.isfinite(v):
                raise ValueError(f"requested wrench is not finite: {tau}")
        res = self._request_first(tau, state, lo, hi, None, lead)
        if self.frame == FRAME_VECTORED and self.limits and res is not None:
            # forward/vertical coupling limit (vectored only): the motors whose coupling
            # direction matches get forward clamped to 1 - K |throttle|. Keep |forward| within
            # it, with the throttle this request needs, so the mixer passes u unchanged.
            u = res[0]
            lim = max(0.0, 1.0 - self.fv_cplng_k * abs(u[THR]))
            if abs(u[FWD]) > lim + 1e-12:
                res = self._request_first(tau, state, lo, hi, lim, lead)
        if res is None:
            # even the coupling from earlier groups alone is out of reach: scale everything
            return self._inverse_uniform(tau, state, lo, hi)
        return res

    def _request_first(self, tau: list[float], state: AllocState, lo: tuple[int, ...],
                       hi: tuple[int, ...], fwd_lim: Optional[float],
                       lead: Optional[list[float]]) -> Optional[_Inverse]:
        """_inverse_pass with the lead, unless the lead cuts the request: within a group the
        lead only takes what the request leaves, but an earlier group's lead also couples into
        later groups' axes (the horizontals sit 8.5 cm below the centre: K, M)."""
        res = self._inverse_pass(tau, state, lo, hi, fwd_lim, lead)
        if lead is not None and (res is None or _lead_may_cut(res[2], res[5])):
            plain = self._inverse_pass(tau, state, lo, hi, fwd_lim, None)
            if res is None:
                res = plain
            elif plain is not None:
                ps, rs = plain[2], res[2]
                for i in range(min(len(ps), len(rs))):
                    if ps[i] > rs[i]:
                        res = plain
                        break
        return res

    def _inverse_pass(self, tau: list[float], state: AllocState, lo: tuple[int, ...],
                      hi: tuple[int, ...], fwd_lim: Optional[float],
                      lead: Optional[list[float]]) -> Optional[_Inverse]:
        c = self._c
        groups: tuple[_Group, ...] = c["groups"]
        coupling: tuple[tuple[tuple[Floats, ...], ...], ...] = c["coupling"]
        u = [0.0] * 6
        target = [0.0] * 6
        setpoint = [0.0] * 6
        scales: list[float] = []
        lead_scales: list[float] = []
        lams: list[float] = []
        offsets = [[0.0] * len(g.axes) for g in groups]   # wrench earlier groups put on later ones
        sol_F: list[list[float]] = []
        for gi in range(len(groups)):
            g = groups[gi]
            axes = g.axes
            na = len(axes)
            base = [tau[a] for a in axes]
            # the forward/vertical coupling limit on the forward input, if this group has it
            fj = -1
            if fwd_lim is not None and FWD in g.inputs:
                fj = g.inputs.index(FWD)
            flim = 0.0 if fwd_lim is None else fwd_lim
            res: Optional[tuple[Optional[float], _Sol]] = None
            sl = 0.0
            request_sol: Optional[_Sol] = None      # the request's own solution, once solved
            lead_g: Optional[list[float]] = None
            if lead is not None:
                lead_g = [lead[a] for a in axes]
            if lead_g is not None and _any_nonzero(lead_g):
                # tau_g + sl lead_g - offset: sl = 0 is the request itself
                og = offsets[gi]
                s_lead, sol = self._scaled_solve(g, lead_g, [og[j] - base[j] for j in range(na)],
                                                 state.lam[gi], lo, hi, fj, flim)
                if s_lead is not None:
                    sl = s_lead
                    res = (1.0, sol)
                else:
                    request_sol = sol
            rot_kept = False
            if res is None:
                sl = 0.0
                res, rot_kept = self._attitude_first(g, base, offsets[gi], state.lam[gi], lo, hi, fj, flim,
                                                     request_sol)
            s_opt, (F, y, ug, lam) = res
            if s_opt is None:
                return None
            s = s_opt
            scales.append(s)
            lead_scales.append(sl)
            lams.append(lam)
            inputs = g.inputs
            for j in range(min(len(inputs), len(ug))):
                u[inputs[j]] = ug[j]
            for j in range(na):
                a = axes[j]
                target[a] = base[j] if rot_kept and a >= K else s * base[j]
                setpoint[a] = target[a] + (sl * lead_g[j] if sl and lead_g is not None else 0.0)
            cg = coupling[gi]
            for hj in range(len(cg)):
                cpl = cg[hj]
                oh = offsets[gi + 1 + hj]
                for ai in range(len(groups[gi + 1 + hj].axes)):
                    row = cpl[ai]
                    acc = 0.0
                    for q in range(min(len(row), len(F))):
                        acc += row[q] * F[q]
                    oh[ai] += acc
            sol_F.append(F)
        # unactuated axes get whatever the actuated ones produce
        unactuated: tuple[int, ...] = c["unactuated"]
        if unactuated:
            Trows: tuple[Floats, ...] = c["Trows"]
            for a in unactuated:
                Ta = Trows[a]
                acc = 0.0
                for gi in range(len(sol_F)):
                    motors = groups[gi].motors
                    Fg = sol_F[gi]
                    for q in range(min(len(motors), len(Fg))):
                        acc += Ta[motors[q]] * Fg[q]
                target[a] = setpoint[a] = acc
        return u, target, tuple(scales), tuple(lams), setpoint, tuple(lead_scales)

    def _inverse_uniform(self, tau: list[float], state: AllocState, lo: tuple[int, ...],
                         hi: tuple[int, ...]) -> _Inverse:
        """Fallback: one factor on the whole (actuated) request, by bisection (zero is always
        feasible)."""
        groups: tuple[_Group, ...] = self._c["groups"]

        def at(s: float) -> Optional[tuple[list[float], dict[int, tuple[list[float], float]]]]:
            u = [0.0] * 6
            offsets = [[0.0] * len(g.axes) for g in groups]
            Fs: dict[int, tuple[list[float], float]] = {}
            for gi, g in enumerate(groups):
                tg = [s * tau[a] - o for a, o in zip(g.axes, offsets[gi])]
                F, y, ug, lam = self._solve_group(g, tg, state.lam[gi])
                if self._excess(g, y, ug, lo, hi) > 1.0:
                    return None
                Fs[gi] = (F, lam)
                for j, a in enumerate(g.inputs):
                    u[a] = ug[j]
                for hj, cpl in enumerate(self._c["coupling"][gi]):
                    h = groups[gi + 1 + hj]
                    for ai in range(len(h.axes)):
                        offsets[gi + 1 + hj][ai] += sum(cc * f for cc, f in zip(cpl[ai], F))
            return u, Fs

        s_lo, s_hi = 0.0, 1.0
        best = at(0.0)
        for _ in range(30):
            s = 0.5 * (s_lo + s_hi)
            r = at(s)
            if r is None:
                s_hi = s
            else:
                s_lo, best = s, r
            if s_hi - s_lo < 1e-6:
                break
        assert best is not None     # s = 0 is always feasible
        u, Fs = best
        target = [s_lo * v for v in tau]
        for a in self._c["unactuated"]:
            target[a] = sum(self._c["Trows"][a][i] * f for gi, (F, _) in Fs.items()
                            for i, f in zip(groups[gi].motors, F))
        return (u, target, tuple(s_lo for _ in groups), tuple(Fs[gi][1] for gi in range(len(groups))),
                list(target), tuple(0.0 for _ in groups))

    # -- commands ------------------------------------------------------------------------------
    def commands_for(self, u: Sequence[float], tables: Optional[ManualTables]
                     ) -> tuple[Offsets, tuple[Any, ...], tuple[Any, ...]]:
        """Pilot inputs -> (channel offsets the vehicle will use, MANUAL_CONTROL, RC override).

        The channel wanted is rounded to the nearest microsecond and the MANUAL_CONTROL value
        chosen that makes ArduSub's truncating float32 formula land on it exactly."""
        mc = self.command_mode == "manual_control"
        if self.quantize and self.limits:
            # 1100..1900 -> 0..800
            r0 = _channel_index(u[ROLL])
            p0 = _channel_index(u[PITCH])
            y0 = _channel_index(u[YAW])
            t0 = _channel_index(u[THR])
            f0 = _channel_index(u[FWD])
            l0 = _channel_index(u[LAT])
            offs: tuple[int, int, int, int, int, int]
            manual: tuple[int, int, int, int, int, int]
            if mc:
                assert tables is not None
                rcm, rch, tcm, tch = tables.rpy_cmd, tables.rpy_chan, tables.thr_cmd, tables.thr_chan
                offs = (r0 - 400, p0 - 400, rch[y0] - 1500, tch[t0] - 1500, rch[f0] - 1500,
                        rch[l0] - 1500)
                manual = (rcm[f0], rcm[l0], tcm[t0], rcm[y0], p0 - 400, r0 - 400)
            else:
                offs = (r0 - 400, p0 - 400, y0 - 400, t0 - 400, f0 - 400, l0 - 400)
                manual = (0, 0, 500, 0, 0, 0)
            rc = (1500 + offs[1], 1500 + offs[0], 1500 + offs[3], 1500 + offs[2], 1500 + offs[4],
                  1500 + offs[5], 65535, 65535)
            return offs, manual, rc
        return self._commands_ablation(u, tables, mc)

    def _commands_ablation(self, u: Sequence[float], tables: Optional[ManualTables], mc: bool
                           ) -> tuple[Offsets, tuple[Any, ...], tuple[Any, ...]]:
        """commands_for() without quantization and/or limits (ablations)."""
        offs: list[Any] = [0] * 6
        manual: list[Any] = [0, 0, 500, 0, 0, 0]
        if mc and tables is not None:
            g32 = float(_F32(tables.gain))
            rpy_scale = float(_F32(0.4 * g32))
            thr_scale = float(_F32(0.8 * g32 * float(_F32(self.thr_gain))))
        for a in range(6):
            want = u[a] * 400.0
            slot = (FWD, LAT, THR, YAW, PITCH, ROLL).index(a)
            if not (self.quantize and self.limits):
                # ablations: continuous (no truncation) and/or unlimited channels
                if self.limits:
                    want = min(max(want, -400.0), 400.0)
                if self.quantize:
                    want = float(math.floor(want + 0.5))
                offs[a] = want
                if mc:
                    scale = rpy_scale if a in (YAW, FWD, LAT) else thr_scale if a == THR else 1.0
                    cmd: Any = want / scale + (500.0 if a == THR else 0.0)
                    if self.quantize:   # unlimited but integer: the int16 ArduSub would truncate
                        cmd = int(math.floor(cmd + 0.5))
                        base = 1500 if a != THR else int(_F32(1500) - _F32(500) * _F32(thr_scale))
                        offs[a] = (int(_F32(cmd) * _F32(scale) + _F32(base)) - 1500
                                   if a in (YAW, FWD, LAT, THR) else cmd)
                    manual[slot] = cmd
                continue
            cval = min(max(int(math.floor(want + 0.5)) + 1500, 1100), 1900)
            if mc:
                assert tables is not None
                j = cval - 1100
                if a in (YAW, FWD, LAT):
                    cmd, got = tables.rpy_cmd[j], tables.rpy_chan[j]
                elif a == THR:
                    cmd, got = tables.thr_cmd[j], tables.thr_chan[j]
                else:
                    cmd, got = cval - 1500, cval
                offs[a] = got - 1500
                manual[slot] = cmd
            else:
                offs[a] = cval - 1500
        rc = [1500] * 8
        for a in range(6):
            rc[CHANNEL_OF[a] - 1] = 1500 + offs[a]
        rc[6] = rc[7] = 65535
        return tuple(offs), tuple(manual), tuple(rc)

    # -- the forward model -------------------------------------------------------------------
    def motor_pwms(self, offs: Sequence[Any]) -> tuple[Any, ...]:
        """Channel offsets (pwm - 1500, roll..lateral) -> motor PWMs, as AP_Motors6DOF in
        MANUAL mode. Exact integer arithmetic while nothing clips (outputs are then sums of
        +-1 times channel offsets); the float32 formulas when it does."""
        if self.quantize and self.limits:
            # integer channel offsets (a quantized chain has nothing else)
            return self._motor_pwms_int(offs[0], offs[1], offs[2], offs[3], offs[4], offs[5])
        if self.limits:     # norm_input is constrained to -1..1 (an RC override may exceed)
            offs = [o if -400 <= o <= 400 else (400 if o > 0 else -400) for o in offs]
        # ablations: continuous / unlimited, in float64
        norm = [o / 400.0 for o in offs]
        out = self._mix_float(norm)
        return tuple((1500.0 + 400.0 * o) if not self.quantize else int(1500.0 + 400.0 * o)
                     for o in out)

    def _motor_pwms_int(self, o0: int, o1: int, o2: int, o3: int, o4: int, o5: int
                        ) -> tuple[int, ...]:
        """motor_pwms() of a quantized chain with limits, on integer channel offsets."""
        # norm_input is constrained to -1..1 (an RC override may exceed)
        o0 = _clamp400(o0)
        o1 = _clamp400(o1)
        o2 = _clamp400(o2)
        o3 = _clamp400(o3)
        o4 = _clamp400(o4)
        o5 = _clamp400(o5)
        fac: tuple[tuple[int, ...], ...] = self._c["fac"]
        dirs = self.directions
        ys: list[int] = []
        clip = False
        for r in fac:
            v = r[0] * o0 + r[1] * o1 + r[2] * o2 + r[3] * o3 + r[4] * o4 + r[5] * o5
            if abs(v) > 400:
                clip = True
            ys.append(v)
        if self.frame == FRAME_VECTORED:
            lim = 400.0 - self.fv_cplng_k * abs(o3)
            clip = clip or abs(o4) > lim
        if not clip:
            pw: list[int] = []
            for i in range(min(len(dirs), len(ys))):
                pw.append(1500 + dirs[i] * ys[i])
            return tuple(pw)
        return self._motor_pwms_f32([o0, o1, o2, o3, o4, o5])

    def _mix_float(self, nrm: list[float]) -> list[float]:
        fac = self._c["fac"]
        dirs = self.directions
        lim_on = self.limits
        if self.frame == FRAME_VECTORED_6DOF:
            rpt = [nrm[ROLL] * f[0] + nrm[PITCH] * f[1] + nrm[THR] * f[3] for f in fac]
            yfl = [nrm[YAW] * f[2] + nrm[FWD] * f[4] + nrm[LAT] * f[5] for f in fac]
            rm = max(1.0, max(abs(v) for v in rpt)) if lim_on else 1.0
            ym = max(1.0, max(abs(v) for v in yfl)) if lim_on else 1.0
            out = [d * (a / rm + b / ym) for d, a, b in zip(dirs, rpt, yfl)]
        else:
            lim = max(0.0, 1.0 - self.fv_cplng_k * abs(nrm[THR]))
            out = []
            for i, f in enumerate(fac):
                fw = nrm[FWD]
                cd = _FWD_COUPLING_DIRECTION[i]
                if lim_on and fw != 0 and cd != 0 and (fw < 0) == (cd < 0):
                    fw = min(max(fw, -lim), lim)
                v = (nrm[ROLL] * f[0] + nrm[PITCH] * f[1] + nrm[YAW] * f[2]
                     + nrm[THR] * f[3] + fw * f[4] + nrm[LAT] * f[5])
                out.append(dirs[i] * v)
        if lim_on:
            out = [min(max(o, -1.0), 1.0) for o in out]
        return out

    def _motor_pwms_f32(self, offs: list[int]) -> tuple[int, ...]:
        """The clipped / normalised cases in float32, following AP_Motors6DOF's expressions."""
        f = np.array(self._c["fac"], dtype=np.float32)
        nrm = [_F32(o) / _F32(400) for o in offs]
        thr = _F32(2.0) * ((nrm[THR] + _F32(1.0)) / _F32(2.0) - _F32(0.5))
        # MANUAL mode: yaw * ACRO_YAW_P / 4.5 (default 4.5: 1, but not bit-exactly in float32)
        y = nrm[YAW] * _F32(4.5) / _F32(4.5)
        r, p, fw, lt = nrm[ROLL], nrm[PITCH], nrm[FWD], nrm[LAT]
        rev = np.array(self.directions, dtype=np.float32)
        one = _F32(1.0)
        if self.frame == FRAME_VECTORED_6DOF:
            rpt = r * f[:, 0] + p * f[:, 1] + thr * f[:, 3]
            yfl = y * f[:, 2] + fw * f[:, 4] + lt * f[:, 5]
            rm = max(one, _F32(np.max(np.abs(rpt))))
            ym = max(one, _F32(np.max(np.abs(yfl))))
            out = np.clip(rev * (rpt / rm + yfl / ym), -one, one)
        else:
            rpy = r * f[:, 0] + p * f[:, 1] + y * f[:, 2]
            lim = one - _F32(self.fv_cplng_k) * _F32(abs(thr))
            lim = max(lim, _F32(0.0))
            fwi = np.full(len(rpy), fw, dtype=np.float32)
            if fw != 0:
                for i in range(len(rpy)):
                    cd = _FWD_COUPLING_DIRECTION[i]
                    if cd != 0 and (fw < 0) == (cd < 0):
                        fwi[i] = min(max(fw, -lim), lim)
            out = np.clip(rev * (rpy + (thr * f[:, 3] + fwi * f[:, 4] + lt * f[:, 5])), -one, one)
        return tuple(int(_F32(1500) + o * _F32(400)) for o in out)

    def static_thrust(self, pwms: Sequence[Any]) -> Floats:
        """T200 thrust [N] of each motor along its positive-output direction."""
        c = self._c
        dirs = self.directions
        if self.quantize and self.limits:
            tab: Floats = c["fwd_int"]
            res: list[float] = []
            for i in range(min(len(dirs), len(pwms))):
                res.append(dirs[i] * tab[int(pwms[i]) - 1100])
            return tuple(res)
        cp, cF = c["curve_p"], c["curve_F"]
        res = []
        for d, p in zip(dirs, pwms):
            if cp[0] <= p <= cp[-1] or self.limits:
                v = float(np.interp(p, cp, cF))
            else:   # linear extrapolation (ablation without limits)
                i = 0 if p < cp[0] else len(cp) - 2
                v = cF[i] + (cF[i + 1] - cF[i]) * (p - cp[i]) / (cp[i + 1] - cp[i])
            res.append(d * v)
        return tuple(res)

    def static_wrench(self, pwms: Sequence[Any]) -> np.ndarray:
        """The steady-state wrench of a set of motor PWMs (no lag)."""
        Fs = self.static_thrust(pwms)
        return np.array([sum(a * f for a, f in zip(row, Fs)) for row in self._c["Trows"]])

    def forward_static(self, commands: ActuationCommands) -> np.ndarray:
        """The wrench commands produce once the thrusters have settled."""
        return self.static_wrench(self.motor_pwms(tuple(o - 1500 for o in _offsets_of(commands))))

    # -- the protocol --------------------------------------------------------------------------
    def allocate(self, state: AllocState, tau_req: Any, pilot_gain: Optional[float] = None
                 ) -> tuple[AllocState, ActuationCommands, Floats]:
        """One control tick: invert tau_req into commands and predict the mean wrench they
        deliver over [t_k, t_k + period_s] (50 Hz read, lag, everything).

        Lag compensation. The thrust follows its static setpoint through the first-order lag
        (lag_s, 0.08 s), so the wrench reaching the body is the request delayed by ~lag_s. The
        TDE (eq. 25) knows that wrench exactly (tau_applied), but it acts one lag late: with KP = 9,
        KD = 12 the tracking error it leaves is ~ (lag_s / KP) d/dt of the slowly varying
        part of the request, at the trajectory's 0.05-0.2 Hz (table1 --chain actuators: pitch
        0.77 deg, 0.15 with the lag switched off, 85 % of the error power in 0.05-0.2 Hz). The
        setpoint aimed at is therefore tau_req + lag_s d/dt(tau_req) through a low-pass tau_f:
            W_sp = tau_req + (lag_s / tau_f) (tau_req - y),   dy/dt = (tau_target - y) / tau_f,
        i.e. C(s) = (1 + (lag_s + tau_f) s) / (1 + tau_f s) and the delivered wrench
        C(s) / (1 + lag_s s) = 1 - lag_s tau_f s^2 + ...: the lag's delay is cancelled to first
        order at low frequency, while the noise a sensed request carries is amplified by at
        most 1 + lag_s / tau_f at high frequency (a plain inverse of the lag would amplify it
        without bound; where the TDE's margin lives, tens of rad/s, the gain stays small).
        y follows the target after saturation, not the raw request, so a saturated stretch
        leaves no lead behind it. tau_applied stays the prediction of what is really
        delivered, lead included (docs/equations.md section 6: tau(t-L) is the wrench produced)."""
        if pilot_gain is not None and self.command_mode == "manual_control" and \
                (state.tables is None or pilot_gain != state.tables.gain):
            state = _replace(state, self.manual_tables(float(pilot_gain)))
        c = self._c
        Tr: tuple[Floats, ...] = c["Trows"]
        L = self.period_s
        t0 = state.k * L
        t1 = t0 + L
        tau = [float(v) for v in tau_req]
        lead: Optional[list[float]] = None
        ylp = state.lead_lp
        kg: float = c["lead_gain"]
        if kg > 0.0:
            if not ylp:
                ylp = (0.0,) * 6                 # at rest: nothing asked before
            lead = [kg * (tau[i] - ylp[i]) for i in range(min(len(tau), len(ylp)))]
        u, target, scales, lams, setpoint, lead_scales = self.inverse(tau, state, lead)
        offs, manual, rc = self.commands_for(u, state.tables)
        pwms = self.motor_pwms(offs)
        sp_new = self.static_thrust(pwms)
        queue = list(state.inflight)
        queue.append((t0 + self.latency_s, offs, sp_new))
        F = list(state.F)
        acc = [0.0] * len(F)
        in_force, sp = self._walk(F, state.in_force, state.sp, queue, t0, t1, acc)
        Fm = [a / L for a in acc]
        # tuples, not arrays: the first numpy call after the loop's sleep costs ~30 us (cold)
        tau_applied = tuple([_dot(row, Fm) for row in Tr])
        # bool, or numpy.bool_ when tau_req is an array (the comparison is made on tau_req)
        sat: list[Any] = [False] * 6
        groups: tuple[_Group, ...] = c["groups"]
        for gi in range(len(groups)):
            if scales[gi] < 1.0:
                for a in groups[gi].axes:
                    sat[a] = tau_req[a] != 0.0
        notice = None
        if not state.announced and c["unactuated"]:
            notice = (f"FRAME_CONFIG {self.frame}: axis {', '.join(self.unactuated_axes)} is not "
                      "actuated; requests on it are ignored and it takes what the other axes produce")
        cmds = ActuationCommands(manual, rc, rc[:6], pwms, tuple(target), tuple(sat), scales,
                                 notice, tuple(setpoint), lead_scales)
        if lead is not None:
            # the lead's low-pass follows the request as the allocation could take it (after
            # saturation), so that a saturated stretch leaves no lead behind it
            al: float = c["lead_alpha"]
            ylp = tuple([ylp[i] + al * (target[i] - ylp[i])
                         for i in range(min(len(ylp), len(target)))])
        new_state = AllocState(state.k + 1, tuple(F), in_force, sp, tuple(queue), lams,
                               state.tables, True, ylp)
        return new_state, cmds, tau_applied

    def _walk(self, F: list[float], in_force: Offsets, sp: Floats, queue: list[_Inflight],
              t_from: float, t_to: float, acc: list[float]) -> tuple[Offsets, Floats]:
        """Run the modelled chain over [t_from, t_to): the commands in `queue` (arrival order)
        are taken up at each RC read (or on arrival), the newest winning; F (modified in
        place) follows the setpoints through the lag, acc (added to) gets its integral.
        Returns the (in_force, sp) in force at t_to; `queue` keeps what was not read."""
        events: list[float] = []
        rp = self.read_period_s
        if rp is None:
            events = [q[0] for q in queue if q[0] < t_to - 1e-12]
        else:
            n0 = math.ceil((t_from - self.read_phase_s) / rp - 1e-9)
            tr = self.read_phase_s + n0 * rp
            while tr < t_to - 1e-12:
                events.append(tr)
                n0 += 1
                tr = self.read_phase_s + n0 * rp
        tcur = t_from
        lag = self.lag_s
        for te in events:
            te = max(te, t_from)
            if te > tcur:
                _lag_segment(F, sp, te - tcur, lag, acc)
                tcur = te
            newest: Optional[_Inflight] = None
            while queue and queue[0][0] <= te + 1e-12:
                newest = queue.pop(0)
            if newest is not None:
                in_force, sp = newest[1], newest[2]
        if t_to > tcur:
            _lag_segment(F, sp, t_to - tcur, lag, acc)
        return in_force, sp


def _dot(row: Floats, v: list[float]) -> float:
    """sum(a * b for a, b in zip(row, v)): the left fold from 0 that sum() makes."""
    acc = 0.0
    for i in range(min(len(row), len(v))):
        acc += row[i] * v[i]
    return acc


def _any_nonzero(v: list[float]) -> bool:
    """any(v) on floats."""
    for x in v:
        if x != 0.0:
            return True
    return False


def _channel_index(v: float) -> int:
    """Pilot input (units of 400 us) -> channel rounded to 1 us, 1100..1900 as 0..800."""
    return min(max(int(math.floor(v * 400.0 + 0.5)), -400), 400) + 400


def _clamp400(o: int) -> int:
    """An integer channel offset constrained to -400..400 (norm_input within -1..1)."""
    return o if -400 <= o <= 400 else (400 if o > 0 else -400)


def _fwd_excess(u: list[float], fj: int, lim: float) -> float:
    """The forward/vertical coupling limit as an excess ratio: |u[fj]| against lim."""
    return (abs(u[fj]) / lim if lim > 0 else
            (math.inf if abs(u[fj]) > 1e-12 else 0.0))


def _lead_may_cut(scales: Floats, lead_scales: Floats) -> bool:
    """Whether a pass without the lead could keep more of the request: only if a group that
    took some lead (its thrusts then differ from the plain pass's) comes before a group whose
    request was scaled. A group that took none solved exactly the plain pass's request, so
    the plain pass would repeat it (it was half the cost of a saturated tick: 18-40 group
    solves instead of 9-20)."""
    for i in range(len(scales) - 1):
        if lead_scales[i] > 0.0:
            # min(scales[i + 1:]) < 1.0, with min()'s comparisons
            lowest = scales[i + 1]
            for j in range(i + 2, len(scales)):
                if scales[j] < lowest:
                    lowest = scales[j]
            if lowest < 1.0:
                return True
    return False


def _lag_segment(F: list[float], sp: Floats, h: float, lag: float, acc: list[float]) -> None:
    """First-order lag over h with constant setpoints: F <- sp + (F - sp) e^{-h/lag};
    acc += integral of F over the segment (exact)."""
    if lag <= 0.0:
        for i in range(len(F)):
            F[i] = sp[i]
            acc[i] += sp[i] * h
        return
    e = math.exp(-h / lag)
    g = lag * (1.0 - e)
    for i in range(len(F)):
        d = F[i] - sp[i]
        acc[i] += sp[i] * h + d * g
        F[i] = sp[i] + d * e


def _replace(state: AllocState, tables: Optional[ManualTables]) -> AllocState:
    """state with other pilot-gain tables (the constructor: no dataclasses.replace per tick)."""
    return AllocState(state.k, state.F, state.in_force, state.sp, state.inflight, state.lam,
                      tables, state.announced, state.lead_lp)


def _offsets_of(commands: ActuationCommands) -> tuple[Any, ...]:
    """Channel values in pilot-input order (roll, pitch, yaw, throttle, forward, lateral)."""
    ch = commands.channels      # ch1..ch6; CHANNEL_OF = (2, 1, 4, 3, 5, 6)
    return (ch[1], ch[0], ch[3], ch[2], ch[4], ch[5])
