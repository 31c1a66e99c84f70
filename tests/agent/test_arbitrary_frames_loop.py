"""Issue 19's negative control: the agents' pure cores (``agent.core`` with the gains
controller, fusion, odometry) and the shell's reciprocal path (``AgentShell.use_reciprocal``)
fly a small simulated team whose vehicles have random headings and random local frames.

Links are shared as in the real system (``AgentShell.estimates_link``): the lower id of a
pair measures the other (level-frame position and relative yaw, with noise) and the
higher id uses the inverted estimate. With the real relative yaws the team converges; with
the relative yaw forced to 0 (a bug that assumed aligned headings) the same team does not.
So the end-to-end runs at arbitrary headings (``swarmsight launch --arbitrary-frames``)
test something: an implementation that ignored relative yaw would fail them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.shell import AgentShell
from agent.types import AgentInputs, Command, Mode, NeighbourFix, Telemetry
from ground.gains import design_gains
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.geometry import rot2, wrap_pi
from protocol.messages import AgentPhase
from protocol.mission import load_mission


def _fly_team(seed: int, blind: bool, seconds: float = 100.0) -> tuple[float, bool]:
    """(final true formation error, whether every agent reached formation flight)."""
    m = load_mission("triangle3")
    n = m.n
    shape = np.asarray(m.formation.shape, float)
    text = dumps_gains(design_gains(shape, ~np.eye(n, dtype=bool))).encode()
    rng = np.random.default_rng(seed)
    p = np.column_stack([np.arange(n) * 4.0, np.zeros(n)]) + rng.normal(0, 0.3, (n, 2))  # NE
    yaw = rng.uniform(-math.pi, math.pi, n)  # true headings (NED)
    frame = rng.uniform(-math.pi, math.pi, n)  # each vehicle's local frame yaw
    v_ne = np.zeros((n, 2))
    alt = np.zeros(n)
    clock = [0]
    shells = [AgentShell(m, i, transport=None, autopilot=None, camera=None,  # type: ignore[arg-type]
                         clock_us=lambda: clock[0]) for i in range(n)]
    for s in shells:
        assert s.core.set_gains((text, tuple(range(n))), 1) is None
    dt = 0.1
    seq = 0
    started = False
    for k in range(int(seconds / dt)):
        t = k * dt
        clock[0] = int(round(t * 1e6))
        cmds: list[Command] = []
        if k == 2:
            seq += 1
            cmds = [Command(1, seq, "takeoff")]
        if not started and all(s.core.phase == AgentPhase.HOVER for s in shells):
            started = True
            seq += 1
            cmds = [Command(1, seq, "start", gains_version=1)]
        if k % 5 == 0 and alt.min() > 5.0:  # 2 Hz "vision": the lower id measures the pair
            for i in range(n):
                for j in range(i + 1, n):
                    d = np.array(p[j] - p[i])
                    q = rot2(yaw[i]).T @ d + rng.normal(0, 0.02 * np.hypot(*d), 2)
                    psi = wrap_pi(yaw[j] - yaw[i] + rng.normal(0, 0.01))
                    psi_seen = 0.0 if blind else psi
                    shells[i].push_fix(NeighbourFix(j, (float(q[0]), float(q[1])), t, 0.8,
                                                    psi_seen))
                    shells[j].use_reciprocal(i, t, round(q[0] * 100), round(q[1] * 100),
                                             round(psi_seen * 1000), 800)
        vel = []
        for j, s in enumerate(shells):  # each agent's shared own velocity (its level frame)
            v_level = s.core.snapshot().velocity_level_mps
            vel.append((j, float(v_level[0]), float(v_level[1]), t))
        for i, s in enumerate(shells):
            v_local = rot2(-frame[i]) @ v_ne[i]  # what PX4 reports in its turned frame
            tel = Telemetry(connected=True, healthy=True, armed=alt[i] > 0.1,
                            in_air=alt[i] > 0.2, altitude_m=float(alt[i]),
                            velocity_ned_mps=(float(v_local[0]), float(v_local[1]), 0.0),
                            yaw_rad=float(wrap_pi(yaw[i] - frame[i])))
            out = s.core.step(AgentInputs(
                t_s=t, telemetry=tel, fixes=s.take_fixes(),
                alive=frozenset(j for j in range(n) if j != i), ground_alive=True,
                commands=tuple(cmds), neighbour_velocities=tuple(v for v in vel if v[0] != i)))
            sp = out.setpoint
            target = np.zeros(2)
            if sp.mode == Mode.TAKEOFF:
                alt[i] = min(alt[i] + 1.0 * dt, 3.0)
            elif sp.mode == Mode.VELOCITY:
                alt[i] = max(0.0, alt[i] - sp.down_mps * dt)
                target = rot2(yaw[i]) @ np.array([sp.forward_mps, sp.right_mps])
                yaw[i] = wrap_pi(yaw[i] + math.radians(sp.yawspeed_dps) * dt)
            v_ne[i] += (target - v_ne[i]) * min(1.0, dt / 0.3)  # PX4's velocity loop lag
        p = p + v_ne * dt
    formed = all(s.core.phase == AgentPhase.FORMATION for s in shells)
    return formation_error(p[:, ::-1], shape), formed  # NE -> ENU (the shape is ENU)


@pytest.mark.parametrize("seed", [1, 2])
def test_real_relative_yaw_converges_and_forcing_it_to_zero_does_not(seed: int) -> None:
    err, formed = _fly_team(seed, blind=False)
    assert formed and err < 0.05, err
    err_blind, _ = _fly_team(seed, blind=True)
    assert err_blind > 0.2, err_blind  # the same team, headings assumed aligned: no formation
