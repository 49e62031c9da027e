"""References in {C} and the drifting object: analytic derivatives against finite differences."""
import math

import numpy as np
import pytest

from relsvc.core.trajectory import Circle, Hold, Petal
from sim.ocean import DriftingObject
from tests.helpers_fd import angvel_world, fd


@pytest.mark.parametrize("ref", [Petal(), Petal(amplitude_m=2.0, petals_k=3, period_s=40.0),
                                 Circle(), Circle(face_center=False), Hold()])
def test_reference_derivatives(ref):
    for t in np.linspace(0.0, 130.0, 17):
        s = ref.sample(t)
        np.testing.assert_allclose(s.v_d, fd(lambda u: ref.sample(u).P_d, t), atol=1e-7)
        np.testing.assert_allclose(s.a_d, fd(lambda u: ref.sample(u).v_d, t), atol=1e-7)
        np.testing.assert_allclose(s.w_d, angvel_world(lambda u: ref.sample(u).R_d, t), atol=1e-7)
        np.testing.assert_allclose(s.dw_d, fd(lambda u: ref.sample(u).w_d, t), atol=1e-7)


def test_petal_starts_where_the_vehicle_starts_and_is_a_rose():
    p = Petal()
    np.testing.assert_allclose(p.sample(0.0).P_d, [0.0, -5.0, -1.0], atol=1e-12)
    for t in np.linspace(0, 120, 50):
        P = p.sample(t).P_d
        th = math.pi / 2 + 2 * math.pi * t / 120
        assert math.hypot(P[0], P[1]) == pytest.approx(abs(5 * math.cos(2 * th)), abs=1e-12)
    np.testing.assert_allclose(p.sample(120.0).P_d, p.sample(0.0).P_d, atol=1e-12)


def test_circle_faces_its_centre():
    c = Circle()
    for t in np.linspace(0, 60, 13):
        s = c.sample(t)
        to_centre = -s.P_d[:2] / np.linalg.norm(s.P_d[:2])
        np.testing.assert_allclose(s.R_d[:2, 0], to_centre, atol=1e-12)


def test_drifting_object_matches_the_paper_and_its_derivatives():
    obj = DriftingObject()
    m0 = obj.motion(0.0)
    np.testing.assert_allclose(m0.p_WC, [0, 0, 2.0])
    # 0.2 m/s toward 45 deg, sinking 0.1 m/s, heave 0.2 m at 0.1 Hz
    m = obj.motion(10.0)
    np.testing.assert_allclose(m.p_WC, [2 / math.sqrt(2), 2 / math.sqrt(2), 2.0 + 1.0], atol=1e-12)
    for t in np.linspace(0.0, 30.0, 11):
        mt = obj.motion(t)
        np.testing.assert_allclose(mt.v_WC, fd(lambda u: obj.motion(u).p_WC, t), atol=1e-8)
        np.testing.assert_allclose(mt.a_WC, fd(lambda u: obj.motion(u).v_WC, t), atol=1e-8)
        np.testing.assert_allclose(mt.w_WC, angvel_world(lambda u: obj.motion(u).R_WC, t), atol=1e-8)
        np.testing.assert_allclose(mt.dw_WC, fd(lambda u: obj.motion(u).w_WC, t), atol=1e-8)
