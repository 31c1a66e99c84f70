"""Pure dynamics and controller: hover, step response, tilt under acceleration, ground."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from protocol.geometry import euler_to_rotation
from sim_bridge import dynamics as dyn
from sim_bridge.render import camera_pose_from_vehicle

DT = 1.0 / 200.0
PRM = dyn.QuadParams()


def _run(s: dyn.QuadState, sp: dyn.Setpoints, seconds: float, wind=None, alive=None,
         ground=None, record=None) -> None:
    n = len(s.p)
    wind = np.zeros((n, 3)) if wind is None else wind
    alive = np.ones(n, bool) if alive is None else alive
    ground = np.zeros(n) if ground is None else ground
    for _ in range(int(round(seconds / DT))):
        dyn.step(s, sp, PRM, DT, s.p.copy(), ground, wind, alive)
        if record is not None:
            record.append((s.p.copy(), s.v.copy(), s.att.copy()))


_HOVER: dict[int, tuple[dyn.QuadState, dyn.Setpoints]] = {}


def _hovering(n: int = 1) -> tuple[dyn.QuadState, dyn.Setpoints]:
    """Fresh copies of N vehicles that took off from (0, 0, 0) and hover at 20 m."""
    if n not in _HOVER:
        s = dyn.QuadState.at_rest(np.zeros((n, 3)), np.zeros(n))
        sp = dyn.Setpoints.idle(n)
        sp.kind[:] = dyn.POSITION
        sp.p[:, 2] = -20.0
        _run(s, sp, 15.0)
        _HOVER[n] = (s, sp)
    return copy.deepcopy(_HOVER[n])


def test_takeoff_and_hover_holds_position() -> None:
    s, sp = _hovering(2)
    assert np.allclose(s.p, [[0, 0, -20]] * 2, atol=0.02)
    assert np.allclose(s.v, 0, atol=0.01)
    assert np.allclose(s.thrust, dyn.G, rtol=0.01)  # hover thrust = weight
    assert np.allclose(s.att[:, :2], 0, atol=1e-3)
    assert not s.on_ground.any()


def test_climb_respects_vertical_speed_limit() -> None:
    s = dyn.QuadState.at_rest(np.zeros((1, 3)), np.zeros(1))
    sp = dyn.Setpoints.idle(1)
    sp.kind[:] = dyn.POSITION
    sp.p[:, 2] = -30
    rec: list = []
    _run(s, sp, 8.0, record=rec)
    vz = np.array([v[0, 2] for _, v, _ in rec])
    assert vz.min() >= -PRM.vel_max_up - 0.35  # small overshoot of the limit at most
    assert vz.min() < -0.9 * PRM.vel_max_up


def test_velocity_step_response() -> None:
    s, sp = _hovering()
    sp.kind[:] = dyn.VELOCITY
    sp.v[:] = [2.0, 0.0, 0.0]
    rec: list = []
    _run(s, sp, 8.0, record=rec)
    vn = np.array([v[0, 0] for _, v, _ in rec])
    t90 = np.argmax(vn >= 1.8) * DT
    assert 0.3 < t90 < 2.5
    assert vn.max() < 2.0 * 1.1  # overshoot below 10 %
    assert vn[-1] == pytest.approx(2.0, abs=0.05)
    z = np.array([p[0, 2] for p, _, _ in rec])
    assert np.abs(z + 20.0).max() < 0.3  # altitude kept while accelerating


def test_body_tilts_with_acceleration_and_camera_follows() -> None:
    s, sp = _hovering()
    sp.kind[:] = dyn.ACCELERATION
    sp.a[:] = [0.0, 2.0, 0.0]  # accelerate east
    _run(s, sp, 0.6)
    roll, pitch = s.att[0, 0], s.att[0, 1]
    # east acceleration needs a right roll of about atan(a / g) (drag is small at low speed)
    assert roll == pytest.approx(math.atan2(2.0, dyn.G), abs=0.04)
    assert abs(pitch) < 0.02
    # a downward camera now looks slightly to the left of nadir... the body's right side is
    # down, so the optical axis (body z) tips towards the west (-x ENU)
    _, R = camera_pose_from_vehicle(np.zeros(3), roll, pitch, s.att[0, 2], 90.0)
    assert R[0, 2] < -0.15 and R[2, 2] < -0.9
    sp.a[:] = [3.0, 0.0, 0.0]  # accelerate north: nose down
    _run(s, sp, 0.6)
    assert s.att[0, 1] == pytest.approx(-math.atan2(3.0, dyn.G), abs=0.05)


def test_tilt_is_limited() -> None:
    s, sp = _hovering()
    sp.kind[:] = dyn.VELOCITY
    sp.v[:] = [12.0, 0.0, 0.0]
    rec: list = []
    _run(s, sp, 3.0, record=rec)
    tilt = np.array([math.acos(math.cos(a[0, 0]) * math.cos(a[0, 1])) for _, _, a in rec])
    assert tilt.max() <= PRM.tilt_max_rad + 1e-6
    acc_xy = np.diff(np.array([v[0, 0] for _, v, _ in rec])) / DT
    assert acc_xy.max() <= PRM.acc_max_xy + 0.2


def test_wind_is_rejected_by_tilting_into_it() -> None:
    s, sp = _hovering()
    wind = np.array([[0.0, 5.0, 0.0]])  # 5 m/s air moving east
    _run(s, sp, 15.0, wind=wind)
    assert np.allclose(s.p[0], [0, 0, -20], atol=0.1)  # the integrator removes the offset
    assert s.att[0, 0] < -0.02  # rolled left, into the wind


def test_ground_contact_idle_and_dead_vehicle_falls() -> None:
    s = dyn.QuadState.at_rest(np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), np.zeros(2))
    sp = dyn.Setpoints.idle(2)
    _run(s, sp, 2.0)
    assert np.allclose(s.p[:, 2], 0) and s.on_ground.all()  # disarmed: stays on the ground
    sp.kind[:] = dyn.POSITION
    sp.p[:] = [[0, 0, -10], [5, 0, -10]]
    _run(s, sp, 12.0)
    assert np.allclose(s.p[:, 2], -10, atol=0.05)
    alive = np.array([True, False])
    rec: list = []
    _run(s, sp, 4.0, alive=alive, record=rec)
    assert s.p[0, 2] == pytest.approx(-10, abs=0.05)
    assert s.on_ground[1] and s.p[1, 2] == 0.0
    vz = max(v[1, 2] for _, v, _ in rec)
    assert vz > 5.0  # it fell, hard
    # terrain: ground height under the vehicle is respected
    s2 = dyn.QuadState.at_rest(np.array([[0.0, 0.0, -3.0]]), np.zeros(1))
    _run(s2, dyn.Setpoints.idle(1), 1.0, ground=np.array([-3.0]))
    assert s2.p[0, 2] == -3.0 and s2.on_ground[0]


def test_rotation_matches_camera_seam() -> None:
    att = np.array([[0.1, -0.3, 2.0], [-0.5, 0.2, -1.0]])
    R = dyn.rotation_ned_body(att)
    for k in range(2):
        assert np.allclose(R[k], euler_to_rotation(*att[k]))
