"""Temporal fusion of neighbour fixes (agent.fusion) and its use in the agent core."""

from __future__ import annotations

import math

import numpy as np

from agent.core import AgentCore, CoreConfig
from agent.fusion import FusionConfig, NeighbourTrack
from agent.types import AgentInputs, NeighbourFix, Telemetry
from protocol.geometry import rot2
from protocol.mission import FlightConfig


def _scenario(seed: int, share: bool, n: int = 120, dt: float = 1.0):
    """Own vehicle and a neighbour both moving (<= 1 m/s, turning), 1 Hz fixes with a
    10 % / distance noise and 5 % gross outliers; returns (raw errors, fused errors) m."""
    rng = np.random.default_rng(seed)
    trk = NeighbourTrack(1, FusionConfig(speed_limit_mps=1.0))
    own, nb = np.zeros(2), np.array([6.0, 2.0])
    raw, fused = [], []
    for k in range(n):
        t = k * dt
        v_own = 0.8 * np.array([math.cos(0.05 * t), math.sin(0.05 * t)])
        v_nb = 0.7 * np.array([math.cos(0.03 * t + 1), math.sin(0.03 * t + 1)])
        own, nb = own + v_own * dt, nb + v_nb * dt
        yaw = 0.3 + 0.01 * t
        q = rot2(yaw).T @ (nb - own)  # level frame
        d = float(np.hypot(*q))
        z = q + rng.normal(0, 0.1 * d, 2)
        if rng.random() < 0.05:
            z = q + rng.uniform(-15, 15, 2)
        if share and trk.started:
            trk.update_velocity(t - 0.25, v_nb + rng.normal(0, 0.1, 2))
        trk.update_fix(t, own + rot2(yaw) @ z, trk.fix_covariance(z, yaw, 0.6), 0.6)
        est = rot2(yaw).T @ (trk.position_at(t) - own)
        if k >= 10:
            raw.append(float(np.hypot(*(z - q))))
            fused.append(float(np.hypot(*(est - q))))
    return np.array(raw), np.array(fused)


def test_fusion_beats_raw_fixes_and_shared_velocity_helps_more() -> None:
    for seed in (1, 2):
        raw, fused = _scenario(seed, share=False)
        _, shared = _scenario(seed, share=True)
        assert np.median(fused) < 0.8 * np.median(raw)
        assert np.median(shared) < 0.6 * np.median(raw)
        assert np.quantile(shared, 0.95) < 0.5 * np.quantile(raw, 0.95)  # outliers gated


def test_gated_fixes_restart_the_track_when_repeated() -> None:
    trk = NeighbourTrack(2)
    R = np.eye(2) * 0.25
    for k in range(5):
        assert trk.update_fix(float(k), np.array([5.0, 0.0]), R, 0.8).accepted
    far = np.array([-10.0, 8.0])
    assert not trk.update_fix(5.0, far, R, 0.8).accepted
    assert not trk.update_fix(6.0, far, R, 0.8).accepted
    res = trk.update_fix(7.0, far, R, 0.8)
    assert res.accepted and res.restarted
    assert np.allclose(trk.position_at(7.0), far)


def test_out_of_order_fix_and_bad_velocity_do_not_break_the_track() -> None:
    trk = NeighbourTrack(3)
    R = np.eye(2) * 0.1
    trk.update_fix(10.0, np.array([3.0, 4.0]), R, 0.9)
    assert trk.update_fix(9.5, np.array([3.0, 4.0]), R, 0.9).accepted
    assert not trk.update_velocity(10.2, np.array([math.nan, 0.0]))
    s = trk.state(11.0)
    assert np.all(np.isfinite(s.position_m)) and s.stamp_s == 11.0
    assert math.hypot(*s.velocity_mps) <= 1.5 * trk.cfg.speed_limit_mps + 1e-9


def test_relative_yaw_is_filtered_across_the_wrap() -> None:
    trk = NeighbourTrack(4)
    assert math.isnan(trk.relative_yaw_rad)
    rng = np.random.default_rng(3)
    raw, filt = [], []
    for k in range(60):  # around +-pi (a plain mean would give ~0), sigma 0.3 deg
        z = math.remainder(math.pi + rng.normal(0, 0.005), 2 * math.pi)
        if k in (20, 31):  # a wrong pose's yaw: gated out
            assert not trk.update_yaw(float(k), z + 0.5, 0.7)
            continue
        assert trk.update_yaw(float(k), z, 0.7)
        if k >= 10:
            raw.append(abs(math.remainder(z - math.pi, 2 * math.pi)))
            filt.append(abs(math.remainder(trk.relative_yaw_rad - math.pi, 2 * math.pi)))
    assert max(filt) < 0.015 and np.median(filt) < 0.8 * np.median(raw), (filt, raw)


def test_core_flies_on_fused_estimates() -> None:
    """Fixes at 1 Hz with 8 % noise of a neighbour moving at 0.5 m/s (its velocity shared
    at 2 Hz): the core's estimate (what the control law gets and status shows) is much
    closer to the truth with fusion on than with the older gate-and-blend filter."""
    v_nb = np.array([0.3, -0.4])

    def truth(t: float) -> np.ndarray:
        return np.array([6.0, 1.0]) + v_nb * (t % 20.0 if (t // 20.0) % 2 == 0
                                               else 20.0 - t % 20.0)

    def velocity(t: float) -> np.ndarray:
        return v_nb if (t // 20.0) % 2 == 0 else -v_nb

    def run(fusion: bool | None) -> float:
        core = AgentCore(0, np.zeros((3, 2)), CoreConfig(flight=FlightConfig(altitude_m=20),
                                                         fusion=bool(fusion)))
        rng = np.random.default_rng(11)
        tel = Telemetry(connected=True, healthy=True, altitude_m=20.0, in_air=True)
        errs = []
        for k in range(600):
            t = k * 0.1
            fixes = ()
            if k % 10 == 0:
                q = truth(t)
                z = q + rng.normal(0, 0.08 * float(np.hypot(*q)), 2)
                fixes = (NeighbourFix(1, (float(z[0]), float(z[1])), t, 0.6, 0.0),)
            v = velocity(t - 0.25)
            vel = ((1, float(v[0]), float(v[1]), t - 0.25),) if k % 5 == 0 else ()
            core.step(AgentInputs(t_s=t, telemetry=tel, fixes=fixes, ground_alive=True,
                                  neighbour_velocities=vel))
            if k >= 100 and fixes:
                est = np.asarray(fixes[0].position_m) if fusion is None else \
                    np.asarray(core.snapshot().neighbours[0].position_m)
                errs.append(float(np.hypot(*(est - truth(t)))))
        return float(np.median(errs))

    fused, blended, raw = run(True), run(False), run(None)
    assert fused < 0.7 * blended and fused < 0.5 * raw


def test_a_confident_track_outlives_the_fix_age_limit_but_not_forever() -> None:
    """A track with many fixes and the neighbour's shared velocity (still arriving at 2 Hz)
    stays usable for a few seconds past ``estimate_max_age_s`` (its predicted sigma stays
    small); a single fix of a neighbour of unknown velocity does not, and nothing is used
    past ``fusion_max_age_s``."""
    core = AgentCore(0, np.zeros((3, 2)), CoreConfig(flight=FlightConfig(altitude_m=20)))
    tel = Telemetry(connected=True, healthy=True, altitude_m=20.0, in_air=True)
    rng = np.random.default_rng(2)
    fresh = {}
    for k in range(300):
        t = k * 0.1
        fixes = ()
        if k % 10 == 0 and k < 200:
            z = np.array([6.0, 1.0]) + rng.normal(0, 0.3, 2)
            fixes = (NeighbourFix(1, (float(z[0]), float(z[1])), t, 0.7, 0.0),)
        if k == 190:
            fixes += (NeighbourFix(2, (2.0, -5.0), t, 0.7, 0.0),)
        vel = ((1, 0.0, 0.0, t),) if k % 5 == 0 else ()  # 2 shares no velocity
        core.step(AgentInputs(t_s=t, telemetry=tel, fixes=fixes, ground_alive=True,
                              neighbour_velocities=vel))
        fresh[k] = core.positions_now(t, (1, 2))
    assert set(fresh[235]) == {1}  # 4.5 s after the last fixes of both
    assert np.allclose(fresh[235][1], [6.0, 1.0], atol=0.5)
    assert fresh[285] == {}  # 9.5 s
