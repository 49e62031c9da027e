"""The BlueROV2's thrusters as facts: their layout in {B} for both ArduSub frames and the Blue
Robotics T200 thrust table (relsvc/data/t200_thrust_kgf.csv, the published data, 10-20 V).

Both sides use these: the daemon's allocation (relsvc.core.allocation, the controller's model of
ArduSub's chain) and the simulated vehicle (sim/thrusters.py, written independently of that
model so that comparing the two in tests means something). Sources: docs/bluerov2.md
section 2 and docs/ardusub.md section 3.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

FRAME_VECTORED = 1          # FRAME_CONFIG 1: SUB_FRAME_VECTORED, BlueROV2 (6 thrusters)
FRAME_VECTORED_6DOF = 2     # FRAME_CONFIG 2: SUB_FRAME_VECTORED_6DOF, BlueROV2 Heavy (8 thrusters)
FRAMES = {"vectored": FRAME_VECTORED, "vectored_6dof": FRAME_VECTORED_6DOF}

_S2 = 1.0 / math.sqrt(2.0)


def thruster_layout(frame: int) -> tuple[tuple, tuple]:
    """(positions, directions) in {B} (FRD, metres from the CO = CB of the plant) per motor.

    `directions[i]` is the way motor i+1 pushes when its PWM is above 1500 (MOT_n_DIRECTION = 1).
    Numbered and signed so that ArduSub's factors do what their names say: forward pushes +x,
    lateral +y, throttle up (-z), roll starboard-down (+K), pitch nose-up (+M), yaw nose-right
    (+N). From the factor signs (section 3): M1..M4 are front-right, front-left, rear-right,
    rear-left; M1 pushes (-1, 1)/sqrt2 (so it helps forward when reversed), M2 (-1, -1),
    M3 (1, 1), M4 (1, -1); verticals push down (+z) so that throttle factor -1 lifts; on the Heavy
    M5..M8 are front-starboard, front-port, rear-starboard, rear-port (roll factor +1 to starboard,
    pitch factor -1 in front). Positions: Heavy from von Benzon's geometry (docs/bluerov2.md 2a)
    made exactly symmetric (the 1 mm asymmetries there come from rounding the angles); the standard
    frame from the uuv_simulator TAM origins converted to FRD (docs/bluerov2.md 2b).
    """
    h_dirs = ((-_S2, _S2, 0.0), (-_S2, -_S2, 0.0), (_S2, _S2, 0.0), (_S2, -_S2, 0.0))
    down = (0.0, 0.0, 1.0)
    if frame == FRAME_VECTORED_6DOF:
        pos: tuple = ((0.156, 0.111, 0.085), (0.156, -0.111, 0.085), (-0.156, 0.111, 0.085),
               (-0.156, -0.111, 0.085),
               (0.12, 0.218, 0.0), (0.12, -0.218, 0.0), (-0.12, 0.218, 0.0), (-0.12, -0.218, 0.0))
        return pos, h_dirs + (down,) * 4
    if frame == FRAME_VECTORED:
        pos = ((0.1355, 0.1, 0.0725), (0.1355, -0.1, 0.0725), (-0.1475, 0.1, 0.0725),
               (-0.1475, -0.1, 0.0725), (0.0025, 0.1105, 0.005), (0.0025, -0.1105, 0.005))
        return pos, h_dirs + (down,) * 2
    raise ValueError(f"unsupported FRAME_CONFIG {frame!r}: use {FRAME_VECTORED} (vectored) or "
                     f"{FRAME_VECTORED_6DOF} (vectored_6dof)")


def allocation_matrix(positions, directions) -> np.ndarray:
    """T (6 x n): column i = [d_i; r_i x d_i], the body wrench of 1 N of thrust on motor i."""
    cols = []
    for r, d in zip(positions, directions):
        r = np.asarray(r, float)
        d = np.asarray(d, float)
        cols.append(np.concatenate((d, np.cross(r, d))))
    return np.array(cols).T


# ------------------------------------------------------------------------------------------
# T200 thrust table
# ------------------------------------------------------------------------------------------
KGF_TO_N = 9.80665
T200_CSV = Path(__file__).resolve().parent / "data" / "t200_thrust_kgf.csv"


def load_t200_table(path=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pwm_us (m,), voltages (k,), thrust_kgf (m, k)) from the Blue Robotics CSV."""
    path = Path(path) if path is not None else T200_CSV
    rows, header = [], None
    with open(path, newline="") as fh:
        for row in csv.reader(fh):
            if not row or row[0].startswith("#"):
                continue
            if header is None:
                header = row
                continue
            rows.append([float(v) for v in row])
    if header is None or not rows:
        raise ValueError(f"{path}: no T200 table found")
    volts = [float(h.split("_")[1].rstrip("v")) for h in header[1:]]
    a = np.array(rows)
    if np.any(np.diff(a[:, 0]) <= 0):
        raise ValueError(f"{path}: PWM column must increase")
    return a[:, 0], np.array(volts), a[:, 1:]


def t200_curve_at(voltage: float, table=None) -> tuple[np.ndarray, np.ndarray]:
    """(pwm_us, thrust_N) at `voltage`, linear between the published voltage columns."""
    pwm, volts, kgf = table if table is not None else load_t200_table()
    if not volts[0] <= voltage <= volts[-1]:
        raise ValueError(f"T200 voltage {voltage} V outside the published {volts[0]:g}-{volts[-1]:g} V")
    j = int(np.searchsorted(volts, voltage))
    if volts[min(j, len(volts) - 1)] == voltage:
        col = kgf[:, min(j, len(volts) - 1)]
    else:
        w = (voltage - volts[j - 1]) / (volts[j] - volts[j - 1])
        col = (1.0 - w) * kgf[:, j - 1] + w * kgf[:, j]
    return pwm.copy(), col * KGF_TO_N


def close_dead_band(pwm_us, thrust_N) -> tuple[np.ndarray, np.ndarray]:
    """The same curve with the zero-thrust band removed (an ablation, not a real thruster):
    each side is shifted toward 1500 by the band's half-width and held at its end value."""
    pwm = np.asarray(pwm_us, float)
    F = np.asarray(thrust_N, float)
    zero = np.nonzero(F == 0.0)[0]
    lo, hi = pwm[zero[0]], pwm[zero[-1]]
    neg = pwm < lo
    pos = pwm > hi
    new_pwm = np.concatenate((pwm[neg] + (1500.0 - lo), [1500.0], pwm[pos] - (hi - 1500.0)))
    new_F = np.concatenate((F[neg], [0.0], F[pos]))
    # hold the extremes out to the original range
    new_pwm = np.concatenate(([pwm[0]], new_pwm, [pwm[-1]]))
    new_F = np.concatenate(([F[0]], new_F, [F[-1]]))
    keep = np.concatenate(([True], np.diff(new_pwm) > 0))
    return new_pwm[keep], new_F[keep]


def allocation(frame: int, voltage: float = 16.0, *, lag_s: float = 0.08, pilot_gain: float = 0.5,
               command_mode: str = "manual_control", period_s: float = 0.01,
               read_period_s: float | None = 0.02, read_phase_s: float = 0.005, latency_s: float = 0.0,
               directions: tuple = (), quantize: bool = True, limits: bool = True, dead_band: bool = True,
               lag_lead: bool = True):
    """The controller's model of ArduSub's MANUAL-mode chain for this vehicle
    (relsvc.core.allocation.Allocation). `directions` are MOT_n_DIRECTION (default all +1): a
    reversed motor pushes the other way for the same output. `lag_lead` False: no lead against
    the thrust lag (Allocation.lead_filter_lags None)."""
    from relsvc.core.allocation import Allocation
    pos, dirs = thruster_layout(frame)
    sgn = tuple(directions) or (1,) * len(pos)
    push = tuple(tuple(s * v for v in d) for s, d in zip(sgn, dirs))
    pwm, thrust = t200_curve_at(voltage)
    if not dead_band:
        pwm, thrust = close_dead_band(pwm, thrust)
    lead = {} if lag_lead else {"lead_filter_lags": None}   # keep Allocation's tuned lead, or none
    return Allocation.from_layout(
        frame, pos, push, tuple(float(v) for v in pwm), tuple(float(v) for v in thrust),
        directions=sgn, pilot_gain=pilot_gain, command_mode=command_mode, period_s=period_s,
        lag_s=lag_s, read_period_s=read_period_s, read_phase_s=read_phase_s, latency_s=latency_s,
        quantize=quantize, limits=limits, **lead)
