"""Central finite differences used as independent references in the tests."""
from __future__ import annotations

import numpy as np

from relsvc.core.so3 import vee


def fd(f, t, h=1e-5):
    return (np.asarray(f(t + h)) - np.asarray(f(t - h))) / (2 * h)


def angvel_world(Rf, t, h=1e-5):
    """w in the frame R maps into, from dR/dt R^T = [w]x."""
    dR = (Rf(t + h) - Rf(t - h)) / (2 * h)
    return vee(dR @ Rf(t).T)


def angvel_body(Rf, t, h=1e-5):
    """w in the rotated frame, from R^T dR/dt = [w]x."""
    dR = (Rf(t + h) - Rf(t - h)) / (2 * h)
    return vee(Rf(t).T @ dR)
