"""The three places where an agent turns another vehicle's frame into its own with the
vision-measured relative yaw, each at large non-zero relative yaws (issue 19; before, every
test ran them at 0): the neighbour-velocity fusion (``agent.core`` / ``agent.fusion``),
the second-hop path (``AgentShell._second_hop_inputs``) and the filtered reciprocal path
(``AgentShell.use_reciprocal`` with ``AgentCore.filtered_relative_yaw``)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from agent.core import AgentCore, CoreConfig
from agent.shell import AgentShell
from agent.types import AgentInputs, NeighbourFix, Telemetry
from protocol.geometry import rot2, wrap_pi
from protocol.messages import AgentReport
from protocol.mission import FlightConfig, load_mission
from protocol.transport import Inbox, Received


def _level(p_from: np.ndarray, yaw_from: float, p_to: np.ndarray) -> np.ndarray:
    """``p_to`` in the level frame (forward, right) of a vehicle at ``p_from`` (NE, m)
    heading ``yaw_from`` (rad, NED)."""
    return rot2(yaw_from).T @ (np.asarray(p_to, float) - np.asarray(p_from, float))


@pytest.mark.parametrize("psi", [0.0, 2.2, -2.9])
def test_shared_neighbour_velocity_is_turned_by_the_relative_yaw(psi: float) -> None:
    """Own heading 1.1 rad in its local frame, the neighbour's heading ``psi`` from it: its
    shared velocity (in *its* level frame) helps the fused estimate at every ``psi``; turning
    it with 0 instead of ``psi`` (a heading-blind fusion) makes it worse than no sharing."""
    own_yaw = 1.1
    v_nb = np.array([0.3, -0.4])  # in the own level frame

    def truth(t: float) -> np.ndarray:
        s = t % 20.0 if (t // 20.0) % 2 == 0 else 20.0 - t % 20.0
        return np.array([6.0, 1.0]) + v_nb * s

    def velocity(t: float) -> np.ndarray:
        return v_nb if (t // 20.0) % 2 == 0 else -v_nb

    def run(share: bool, psi_used: float) -> float:
        core = AgentCore(0, np.zeros((3, 2)), CoreConfig(flight=FlightConfig(altitude_m=20),
                                                         fusion=True))
        rng = np.random.default_rng(11)
        tel = Telemetry(connected=True, healthy=True, altitude_m=20.0, in_air=True,
                        yaw_rad=own_yaw)
        errs = []
        for k in range(600):
            t = k * 0.1
            fixes = ()
            if k % 10 == 0:
                q = truth(t)
                z = q + rng.normal(0, 0.08 * float(np.hypot(*q)), 2)
                fixes = (NeighbourFix(1, (float(z[0]), float(z[1])), t, 0.6,
                                      float(wrap_pi(psi_used + rng.normal(0, 0.02)))),)
            v_theirs = rot2(-psi) @ velocity(t - 0.25)  # the neighbour's own level frame
            vel = ((1, float(v_theirs[0]), float(v_theirs[1]), t - 0.25),) \
                if share and k % 5 == 0 else ()
            core.step(AgentInputs(t_s=t, telemetry=tel, fixes=fixes, ground_alive=True,
                                  neighbour_velocities=vel))
            if k >= 100 and fixes:
                est = np.asarray(core.snapshot().neighbours[0].position_m)
                errs.append(float(np.hypot(*(est - truth(t)))))
        return float(np.median(errs))

    shared, alone = run(True, psi), run(False, psi)
    assert shared < 0.8 * alone, (shared, alone)
    if abs(psi) > 1.0:
        blind = run(True, 0.0)
        assert blind > shared * 1.3, (blind, shared)


def _shell(mission: str, vid: int, clock: list[int]) -> AgentShell:
    return AgentShell(load_mission(mission), vid, transport=None, autopilot=None,  # type: ignore[arg-type]
                      camera=None, clock_us=lambda: clock[0])


def test_second_hop_agent_is_placed_through_the_neighbours_relative_yaw() -> None:
    """grid9 agent 0 sees neighbour 1; 1 reports agent 2 (not 0's neighbour) in 1's level
    frame; 0 places 2 in its own frame through its estimate of 1 and of 1's relative yaw."""
    rng = np.random.default_rng(4)
    clock = [50_000_000]
    for _ in range(8):
        shell = _shell("grid9", 0, clock)
        p = rng.uniform(-8, 8, (3, 2))  # NE of agents 0, 1, 2
        yaw = rng.uniform(-math.pi, math.pi, 3)
        t = shell.now()
        q1 = _level(p[0], yaw[0], p[1])
        psi = float(wrap_pi(yaw[1] - yaw[0]))
        tel = Telemetry(connected=True, healthy=True, altitude_m=20.0, in_air=True,
                        yaw_rad=float(yaw[0]))
        shell.core.step(AgentInputs(t_s=t, telemetry=tel, ground_alive=True, fixes=(
            NeighbourFix(1, (float(q1[0]), float(q1[1])), t, 0.9, psi),)))
        q21 = _level(p[1], yaw[1], p[2])  # what 1 reports of 2
        rep = AgentReport(1, 3, 0, "formation", (), 20.0, 1, 0.1, 0.0, False, "", 0.5,
                          ((2, 0, 800, round(q21[0] * 100), round(q21[1] * 100), 0),))
        inbox = Inbox(4)
        inbox._put(Received("status/1", rep.encode(), time.monotonic()))
        shell._nb_status = {1: inbox}
        hops = [f for f in shell._second_hop_inputs() if f.vehicle_id == 2]
        assert len(hops) == 1
        want = _level(p[0], yaw[0], p[2])
        assert np.allclose(hops[0].position_m, want, atol=0.05), (hops[0].position_m, want)


def test_filtered_reciprocal_path_uses_the_fused_relative_yaw() -> None:
    """Neighbour 1 estimates agent 0 and reports it with a noisy relative yaw (4 deg); 0
    inverts each report. Once 0's track of 1 holds a fused yaw, the inversion uses it: the
    inverted positions scatter less than with each report's raw yaw, at any yaw."""
    rng = np.random.default_rng(8)
    for psi_true in (2.5, -1.7):
        clock = [10_000_000]
        shell = _shell("triangle3", 0, clock)
        p0, p1 = np.array([0.0, 0.0]), np.array([3.0, 9.0])
        y0, y1 = 0.4, float(wrap_pi(0.4 + psi_true))
        q_us = _level(p1, y1, p0)  # 1's (exact) estimate of us
        truth = _level(p0, y0, p1)
        tel = Telemetry(connected=True, healthy=True, altitude_m=20.0, in_air=True, yaw_rad=y0)
        raw_err, filt_err = [], []
        for k in range(40):
            t = shell.now()
            noisy = float(wrap_pi(-psi_true + rng.normal(0, math.radians(4))))  # yaw_us - yaw_1
            shell.use_reciprocal(1, t, round(q_us[0] * 100) + k % 2, round(q_us[1] * 100),
                                 round(noisy * 1000), 900)
            fixes = shell.take_fixes()
            assert len(fixes) == 1
            fx = fixes[0]
            raw = -(rot2(-noisy) @ q_us)
            (filt_err if k >= 10 else []).append(float(np.hypot(*(np.asarray(fx.position_m)
                                                                  - truth))))
            if k >= 10:
                raw_err.append(float(np.hypot(*(raw - truth))))
            assert abs(wrap_pi(fx.relative_yaw_rad + noisy)) < 1e-3  # the raw yaw (mrad) is fused
            shell.core.step(AgentInputs(t_s=t, telemetry=tel, fixes=(fx,), ground_alive=True))
            clock[0] += 500_000
        assert np.median(filt_err) < 0.5 * np.median(raw_err), (filt_err, raw_err)
        assert abs(wrap_pi(shell.core.filtered_relative_yaw(1) - psi_true)) < math.radians(2)
