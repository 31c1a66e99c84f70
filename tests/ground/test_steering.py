"""Leader-follower on the ground: the operator's script (``ground.steering``), the mission
core playing it after the first convergence and waiting for the formation to settle
again, the dashboard's steering endpoint."""

from __future__ import annotations

import json
import math

import pytest

from ground.dashboard import DashboardServer, DashboardState
from ground.mission_core import AgentView, GroundConfig, MissionCore
from ground.steering import SteerSource, script_duration_s, script_path_length_m, steer_at
from protocol.messages import MissionPhase
from protocol.mission import load_mission

SCRIPT = ((0.0, 0.0, 0.0, 0.0), (5.0, 1.0, 0.0, 0.0), (10.0, 1.0, 0.0, 6.0),
          (12.0, 0.0, 0.0, 0.0))
ALL = frozenset({0, 1, 2})


def test_script_is_linear_between_points_and_ends() -> None:
    assert steer_at(SCRIPT, 2.5) == pytest.approx((0.5, 0.0, 0.0))
    assert steer_at(SCRIPT, 7.5) == pytest.approx((1.0, 0.0, 3.0))
    assert steer_at(SCRIPT, 12.0) == pytest.approx((0.0, 0.0, 0.0))
    assert steer_at(SCRIPT, 12.01) is None and steer_at((), 0.0) is None
    assert script_duration_s(SCRIPT) == 12.0
    assert script_path_length_m(SCRIPT) == pytest.approx(2.5 + 5.0 + 1.0, abs=0.1)
    lead = load_mission("triangle3_lead").formation
    assert lead.leader == 0 and script_path_length_m(lead.steer) >= 150.0
    # two turns of 90 degrees: right, then left
    pts = list(lead.steer)
    yaw = sum(0.5 * (a[3] + b[3]) * (b[0] - a[0]) for a, b in zip(pts, pts[1:], strict=False))
    assert yaw == pytest.approx(0.0, abs=1e-9)
    right = sum(0.5 * (a[3] + b[3]) * (b[0] - a[0]) for a, b in zip(pts, pts[1:], strict=False)
                if a[3] >= 0 and b[3] >= 0)
    assert right == pytest.approx(90.0)


def test_manual_command_wins_while_fresh_then_the_script() -> None:
    src = SteerSource(SCRIPT, speed=0.5)
    assert src.command(3.0, None) is None  # no script playing, no manual command
    assert src.command(5.0, 0.0) == pytest.approx((0.5, 0.0, 0.0))  # 2.5 s of script
    src.manual(10.0, 0.0, 1.0, -4.0)
    assert src.command(10.5, 0.0) == (0.0, 1.0, -4.0)
    assert src.command(11.0, 0.0) == pytest.approx(steer_at(SCRIPT, 5.5))  # expired


def _views(phase: str, err: float, t: float, gains: int) -> dict[int, AgentView]:
    return {i: AgentView(phase, err, (), gains, 20.0, t) for i in range(3)}


def test_core_steers_after_the_first_convergence_then_settles_again() -> None:
    core = MissionCore(3, GroundConfig(converge_hold_s=2.0, hold_after_converged_s=1.0,
                                       steer_duration_s=12.0))
    core.gains_ready(1, (0, 1, 2))

    def step(t: float, phase: str, err: float = math.nan) -> list[str]:
        out = core.step(t, ALL, _views(phase, err, t, 1))
        return [c.name for c in out.commands]

    step(0.0, "ready")
    step(5.0, "hover")
    assert core.phase == MissionPhase.FORMATION
    for t in (6.0, 7.0):
        assert "hold" not in step(t, "formation", 0.02)
    assert core.steering and core.converged and core.steering_since == 7.0
    assert core.converged_at_s == 5.0
    for t in range(8, 19):  # the error while moving does not end the mission
        assert "hold" not in step(float(t), "formation", 0.3 if t < 14 else 0.02)
        assert core.phase == MissionPhase.FORMATION
    assert core.steering  # until 7 + 12 = 19 s
    step(19.0, "formation", 0.02)
    assert not core.steering and core.steer_done_at == 19.0
    assert "hold" not in step(20.0, "formation", 0.02)  # settles for the hold time again
    assert "hold" in step(21.5, "formation", 0.02)
    assert core.phase == MissionPhase.HOLD and core.reconverged_at_s == pytest.approx(19.5)
    assert core.converged_at_s == 5.0


def test_dashboard_steer_endpoint() -> None:
    got: list[tuple[float, float, float]] = []
    srv = DashboardServer(DashboardState(load_mission("triangle3_lead")),
                          steer_sink=lambda f, r, w: got.append((f, r, w)) or "ok")
    status, doc = srv.steer(json.dumps({"forward": 1.0, "right": -0.5, "yaw_rate": 5}).encode())
    assert status == 202 and got == [(1.0, -0.5, 5.0)]
    for bad in (b"{", b'{"forward": 1}', json.dumps({"forward": 99, "right": 0,
                                                       "yaw_rate": 0}).encode(),
                b'{"forward": NaN, "right": 0, "yaw_rate": 0}'):
        status, doc = srv.steer(bad)
        assert status == 400 and "error" in doc
    assert len(got) == 1 and srv.rejects.total == 4
    ro = DashboardServer(DashboardState(load_mission("triangle3")))
    assert ro.steer(b'{"forward": 0, "right": 0, "yaw_rate": 0}')[0] == 409
    srv.httpd.server_close()
    ro.httpd.server_close()
