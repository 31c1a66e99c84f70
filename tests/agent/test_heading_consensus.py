"""Heading consensus (``agent.control.heading``, issue 19): the law, when it runs, the
neighbour heading filter it needs (``agent.fusion``), and a small team of real agent cores
that turns into one heading from vision relative yaws only, whatever each vehicle's
unknown local frame yaw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.control.heading import (
    HeadingConsensus,
    consensus_enabled,
    consensus_for,
    consensus_yaw_rate,
    mean_relative_yaw,
)
from agent.fusion import FusionConfig, NeighbourTrack
from agent.shell import AgentShell
from agent.types import AgentInputs, Command, Mode, NeighbourFix, Telemetry
from ground.gains import design_gains
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.geometry import rot2, wrap_pi
from protocol.messages import AgentPhase
from protocol.mission import Mission, load_mission, parse_mission


def test_rate_turns_towards_the_circular_mean_within_its_limits() -> None:
    cfg = HeadingConsensus(gain_per_s=0.2, max_rate_dps=5.0, deadband_deg=0.5)
    assert consensus_yaw_rate([], cfg) == 0.0
    assert consensus_yaw_rate([math.nan], cfg) == 0.0
    assert consensus_yaw_rate([math.radians(0.3)], cfg) == 0.0  # deadband
    assert consensus_yaw_rate([math.radians(10.0)], cfg) == pytest.approx(0.2 * math.radians(10))
    assert consensus_yaw_rate([math.radians(-60.0)], cfg) == pytest.approx(-math.radians(5.0))
    # across +-pi: neighbours at +170 and -170 deg from us are 180 deg away, not 0
    m = mean_relative_yaw([math.radians(170.0), math.radians(-170.0)])
    assert abs(abs(m) - math.pi) < 1e-9
    assert math.isnan(mean_relative_yaw([0.5, 0.5 + math.pi]))  # cancel out: no direction
    with pytest.raises(ValueError):
        HeadingConsensus(gain_per_s=0.0)


def test_runs_by_default_for_forward_cameras_only() -> None:
    assert consensus_enabled("auto", 0.0, None) and consensus_enabled("auto", 30.0, None)
    assert not consensus_enabled("auto", 90.0, None)
    assert consensus_enabled("on", 90.0, None) and not consensus_enabled("off", 0.0, None)
    assert not consensus_enabled("on", 0.0, leader=0)  # the leader turns the team
    assert consensus_for(load_mission("grid9"), 4) is not None
    assert consensus_for(load_mission("triangle3"), 1) is None
    assert consensus_for(_mission("grid9", "off"), 4) is None


def _mission(name: str, heading: str) -> Mission:
    d = load_mission(name).to_dict()
    d["flight"]["heading_consensus"] = heading
    return parse_mission(d)


def test_heading_filter_follows_own_and_neighbour_turns() -> None:
    """In the odometry frame the own turning drops out exactly and the neighbour's smooth
    turn is tracked: the filtered relative yaw stays within 4 deg of the truth (0.5 deg
    median) while both turn in opposite senses at the consensus' rate and slew limits, at
    1 Hz fixes with 0.3 deg noise; the relative yaw itself swings by 135 deg."""
    trk = NeighbourTrack(1, FusionConfig(yaw_rate_limit_dps=10.0))
    rng = np.random.default_rng(2)
    own = nb = 0.0
    r_own = r_nb = 0.0
    errs = []
    for k in range(600):
        t = k * 0.1
        want_own, want_nb = (4.0, -5.0) if 10 <= t < 25 else (0.0, 0.0)
        r_own += max(-0.2, min(0.2, want_own - r_own))  # 2 deg/s^2
        r_nb += max(-0.2, min(0.2, want_nb - r_nb))
        own, nb = own + math.radians(r_own) * 0.1, nb + math.radians(r_nb) * 0.1
        if k % 10 == 0:
            z = wrap_pi(nb - own + rng.normal(0.0, math.radians(0.3)))
            trk.update_yaw(t, z, 0.7, own_yaw_rad=own)
        if k > 20:
            errs.append(abs(wrap_pi(trk.relative_yaw_at(t, own) - (nb - own))))
    assert math.degrees(max(errs)) < 4.0, math.degrees(max(errs))
    assert math.degrees(float(np.median(errs))) < 0.5


def _fly(seed: int, frame: np.ndarray, heading: str, seconds: float = 90.0
         ) -> tuple[np.ndarray, float]:
    """Three real agent shells/cores (triangle3's gains, consensus set by ``heading``) with
    true spawn headings spread +-50 deg and local frame yaws ``frame`` (rad): each measures
    the others at 1 Hz (level-frame position 2 % noise, relative yaw 0.3 deg noise). Returns
    the true headings over time ``(steps, 3)`` and the final true formation error."""
    m = _mission("triangle3", heading)
    n = m.n
    shape = np.asarray(m.formation.shape, float)
    text = dumps_gains(design_gains(shape, ~np.eye(n, dtype=bool))).encode()
    rng = np.random.default_rng(seed)
    p = np.column_stack([np.arange(n) * 4.0, np.zeros(n)]) + rng.normal(0, 0.3, (n, 2))
    yaw = rng.uniform(-1.0, 1.0) + np.radians(rng.uniform(-50.0, 50.0, n))
    v_ne = np.zeros((n, 2))
    alt = np.zeros(n)
    clock = [0]
    shells = [AgentShell(m, i, transport=None, autopilot=None, camera=None,  # type: ignore[arg-type]
                         clock_us=lambda: clock[0]) for i in range(n)]
    for s in shells:
        assert s.core.set_gains((text, tuple(range(n))), 1) is None
    dt, seq, started = 0.1, 0, False
    out_yaw = []
    for k in range(int(seconds / dt)):
        t = k * dt
        clock[0] = int(round(t * 1e6))
        cmds: list[Command] = []
        if k == 2:
            seq += 1
            cmds = [Command(1, seq, "takeoff")]
        if not started and all(s.core.phase == AgentPhase.HOVER for s in shells):
            started, seq = True, seq + 1
            cmds = [Command(1, seq, "start", gains_version=1)]
        if k % 10 == 0 and alt.min() > 2.5:
            for i in range(n):
                for j in range(n):
                    if i == j:
                        continue
                    d = np.array(p[j] - p[i])
                    q = rot2(yaw[i]).T @ d + rng.normal(0, 0.02 * np.hypot(*d), 2)
                    psi = wrap_pi(yaw[j] - yaw[i] + rng.normal(0, math.radians(0.3)))
                    shells[i].push_fix(NeighbourFix(j, (float(q[0]), float(q[1])), t, 0.8,
                                                    psi))
        for i, s in enumerate(shells):
            v_local = rot2(-frame[i]) @ v_ne[i]  # PX4 reports in its turned frame
            tel = Telemetry(connected=True, healthy=True, armed=alt[i] > 0.1,
                            in_air=alt[i] > 0.2, altitude_m=float(alt[i]),
                            velocity_ned_mps=(float(v_local[0]), float(v_local[1]), 0.0),
                            yaw_rad=float(wrap_pi(yaw[i] - frame[i])))
            sp = s.core.step(AgentInputs(
                t_s=t, telemetry=tel, fixes=s.take_fixes(),
                alive=frozenset(j for j in range(n) if j != i), ground_alive=True,
                commands=tuple(cmds))).setpoint
            target = np.zeros(2)
            if sp.mode == Mode.TAKEOFF:
                alt[i] = min(alt[i] + 1.0 * dt, 3.0)
            elif sp.mode == Mode.VELOCITY:
                assert abs(sp.yawspeed_dps) <= 30.0 + 1e-9
                alt[i] = max(0.0, alt[i] - sp.down_mps * dt)
                target = rot2(yaw[i]) @ np.array([sp.forward_mps, sp.right_mps])
                yaw[i] = wrap_pi(yaw[i] + math.radians(sp.yawspeed_dps) * dt)
            v_ne[i] += (target - v_ne[i]) * min(1.0, dt / 0.3)
        p = p + v_ne * dt
        out_yaw.append(yaw.copy())
    return np.array(out_yaw), formation_error(p[:, ::-1], shape)


def _spread_deg(yaws: np.ndarray) -> float:
    """Largest pairwise heading difference (deg) of one row of headings."""
    return max(abs(math.degrees(wrap_pi(a - b))) for a in yaws for b in yaws)


@pytest.mark.parametrize("seed", [1, 2])
def test_team_turns_into_one_heading_whatever_its_local_frames(seed: int) -> None:
    """With the consensus the relative yaws go from tens of degrees to within ~1 deg and the
    formation still converges; the true headings flown are the same whatever the vehicles'
    local frame yaws (the law sees relative yaws only); without it the headings stay."""
    rng = np.random.default_rng(100 + seed)
    frames_a, frames_b = rng.uniform(-math.pi, math.pi, 3), rng.uniform(-math.pi, math.pi, 3)
    yaw_a, err_a = _fly(seed, frames_a, "on")
    yaw_b, _ = _fly(seed, frames_b, "on")
    start = _spread_deg(yaw_a[0])
    assert start > 20.0
    assert _spread_deg(yaw_a[-1]) < 1.5, (start, _spread_deg(yaw_a[-1]))
    assert err_a < 0.05, err_a
    diff = np.abs(wrap_pi(yaw_a - yaw_b))
    assert float(diff.max()) < math.radians(0.5), math.degrees(float(diff.max()))
    yaw_off, _ = _fly(seed, frames_a, "off")
    assert abs(_spread_deg(yaw_off[-1]) - start) < 3.0
