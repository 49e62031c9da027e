"""References in the object frame {C}, with analytic velocity and acceleration.

A reference is a frozen dataclass with `sample(t) -> RefSample`; t is seconds since the
reference started (engage time in the daemon, mission start offline).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .views import RefSample

_I3 = np.eye(3)
_Z3 = np.zeros(3)
_I9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_Z3f = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Petal:
    """The project's stand-in for the paper's Figure 3: a rose r = A cos(k theta) in the x-y plane
    of {C} at height z, theta = theta0 + 2 pi t / period; R_d = I."""
    amplitude_m: float = 5.0
    petals_k: int = 2           # k = 2 gives four petals
    period_s: float = 120.0
    z_m: float = -1.0           # NED: 1 m above the object
    theta0_rad: float = math.pi / 2

    def sample(self, t: float) -> RefSample:
        A, k = self.amplitude_m, self.petals_k
        om = 2.0 * math.pi / self.period_s
        th = self.theta0_rad + om * t
        c, s = math.cos(th), math.sin(th)
        ck, sk = math.cos(k * th), math.sin(k * th)
        r, dr, ddr = A * ck, -A * k * sk, -A * k * k * ck      # d/dtheta
        # x = r cos th, y = r sin th; product rule in theta, then chain rule (dtheta/dt = om).
        x, y = r * c, r * s
        dx, dy = dr * c - r * s, dr * s + r * c
        ddx = ddr * c - 2.0 * dr * s - r * c
        ddy = ddr * s + 2.0 * dr * c - r * s
        return RefSample((x, y, self.z_m), (dx * om, dy * om, 0.0),
                         (ddx * om * om, ddy * om * om, 0.0), _I9, _Z3f, _Z3f)


@dataclass(frozen=True)
class Hold:
    """Station keeping: a constant offset and attitude in {C}."""
    P_m: tuple = (0.0, -2.0, -1.0)
    R_d: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def sample(self, t: float) -> RefSample:
        return RefSample(np.array(self.P_m, float), _Z3, _Z3, np.array(self.R_d, float), _Z3, _Z3)


@dataclass(frozen=True)
class Excite:
    """Station keeping with a small excitation on every axis (the tune procedure's reference,
    Remark 5): Hold's offset and attitude in {C}, plus a sinusoid of its own period on each
    position axis (amplitude_m) and on each ZYX Euler angle of R_d (amplitude_rad), so that
    a few seconds of tracking show how well each axis follows a changing acceleration.

    R_d = R_0 Rz(psi) Ry(theta) Rx(phi); in {C} its angular velocity is
    w = R_0 (psi' e_z + theta' Rz e_y + phi' Rz Ry e_x), differentiated term by term."""
    P_m: tuple = (0.0, -2.0, -1.0)
    R_d: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    amplitude_m: float = 0.1
    amplitude_rad: float = 0.05
    periods_s: tuple = (3.0, 3.0, 3.0, 2.0, 2.0, 2.0)   # x, y, z, roll, pitch, yaw

    def sample(self, t: float) -> RefSample:
        P, v, a = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        ang = [0.0] * 3
        dang = [0.0] * 3
        ddang = [0.0] * 3
        for i in range(6):
            om = 2.0 * math.pi / float(self.periods_s[i])
            amp = self.amplitude_m if i < 3 else self.amplitude_rad
            s, c = math.sin(om * t), math.cos(om * t)
            if i < 3:
                P[i] = float(self.P_m[i]) + amp * s
                v[i] = amp * om * c
                a[i] = -amp * om * om * s
            else:
                ang[i - 3], dang[i - 3], ddang[i - 3] = amp * s, amp * om * c, -amp * om * om * s
        phi, th, psi = ang
        dphi, dth, dpsi = dang
        ddphi, ddth, ddpsi = ddang
        R0 = np.array(self.R_d, float)
        Rz = np.array([[math.cos(psi), -math.sin(psi), 0.0], [math.sin(psi), math.cos(psi), 0.0], [0.0, 0.0, 1.0]])
        Ry = np.array([[math.cos(th), 0.0, math.sin(th)], [0.0, 1.0, 0.0], [-math.sin(th), 0.0, math.cos(th)]])
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(phi), -math.sin(phi)], [0.0, math.sin(phi), math.cos(phi)]])
        ez = np.array([0.0, 0.0, 1.0])
        ey_z = Rz[:, 1]                     # Rz e_y
        ex_zy = (Rz @ Ry)[:, 0]             # Rz Ry e_x
        w_zy = dpsi * ez + dth * ey_z       # the angular velocity of Rz Ry
        w = dpsi * ez + dth * ey_z + dphi * ex_zy
        dw = (ddpsi * ez + ddth * ey_z + dth * np.cross(dpsi * ez, ey_z)
              + ddphi * ex_zy + dphi * np.cross(w_zy, ex_zy))
        return RefSample(np.array(P), np.array(v), np.array(a), R0 @ Rz @ Ry @ Rx, R0 @ w, R0 @ dw)


@dataclass(frozen=True)
class Circle:
    """A circle of given radius around the object's z axis at height z, facing the object:
    the desired body x axis points at C's z axis, so the vehicle yaws with the circle."""
    radius_m: float = 3.0
    period_s: float = 60.0
    z_m: float = -1.0
    phase_rad: float = -math.pi / 2
    face_center: bool = True

    def sample(self, t: float) -> RefSample:
        om = 2.0 * math.pi / self.period_s
        a = self.phase_rad + om * t
        c, s = math.cos(a), math.sin(a)
        rr = self.radius_m
        P = np.array([rr * c, rr * s, self.z_m])
        v = np.array([-rr * s * om, rr * c * om, 0.0])
        acc = np.array([-rr * c * om * om, -rr * s * om * om, 0.0])
        if not self.face_center:
            return RefSample(P, v, acc, _I3, _Z3, _Z3)
        psi = a + math.pi      # heading of the vector from the vehicle to the centre
        cp, sp = math.cos(psi), math.sin(psi)
        R_d = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
        return RefSample(P, v, acc, R_d, np.array([0.0, 0.0, om]), _Z3)


REFERENCES = {"petal": Petal, "hold": Hold, "circle": Circle, "excite": Excite}
