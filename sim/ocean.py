"""Currents and the paper's drifting object (Section 4), with analytic derivatives."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relsvc.core.relative import ObjectMotion
from relsvc.core.so3 import euler_to_R


def current_toward(speed_m_s: float, heading_deg: float, down_m_s: float = 0.0) -> tuple:
    """A current in W (NED) flowing toward a compass heading."""
    h = math.radians(heading_deg)
    return (speed_m_s * math.cos(h), speed_m_s * math.sin(h), down_m_s)


@dataclass(frozen=True)
class DriftingObject:
    """The paper's object: drifts with the current, sinks, heaves with the waves, and rolls,
    pitches and yaws sinusoidally about its initial attitude."""
    p0_m: tuple = (0.0, 0.0, 2.0)
    euler0_rad: tuple = (0.0, 0.0, math.pi / 2)
    drift_m_s: float = 0.2
    drift_heading_deg: float = 45.0
    sink_m_s: float = 0.1
    heave_amp_m: float = 0.2
    wave_hz: float = 0.1
    angle_amp_rad: float = 0.1

    def motion(self, t: float) -> ObjectMotion:
        om = 2.0 * math.pi * self.wave_hz
        s, c = math.sin(om * t), math.cos(om * t)
        vx, vy, _ = current_toward(self.drift_m_s, self.drift_heading_deg)
        p = np.array([self.p0_m[0] + vx * t, self.p0_m[1] + vy * t,
                      self.p0_m[2] + self.sink_m_s * t + self.heave_amp_m * s])
        v = np.array([vx, vy, self.sink_m_s + self.heave_amp_m * om * c])
        a = np.array([0.0, 0.0, -self.heave_amp_m * om * om * s])
        A = self.angle_amp_rad
        phi, th, psi = (e + A * s for e in self.euler0_rad)
        d1 = A * om * c           # rate of each Euler angle
        d2 = -A * om * om * s     # its second derivative
        R = euler_to_R(phi, th, psi)
        # body rates from Euler rates: w_C = T^-1(phi, th) [d1, d1, d1] (Fossen, eq. 2.29)
        sf, cf, st, ct = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
        Tinv = np.array([[1.0, 0.0, -st], [0.0, cf, ct * sf], [0.0, -sf, ct * cf]])
        dTinv = np.array([[0.0, 0.0, -ct * d1],
                          [0.0, -sf * d1, -st * d1 * sf + ct * cf * d1],
                          [0.0, -cf * d1, -st * d1 * cf - ct * sf * d1]])
        rates = np.array([d1, d1, d1])
        w_C = Tinv @ rates
        dw_C = dTinv @ rates + Tinv @ np.array([d2, d2, d2])
        # in W: w_W = R w_C and, since d/dt(R w_C) = R([w_C]x w_C + dw_C), dw_W = R dw_C
        return ObjectMotion(p, R, v, a, R @ w_C, R @ dw_C)
