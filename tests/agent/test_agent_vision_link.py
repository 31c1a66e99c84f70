"""The agent's vision link end to end on rendered frames: extract, budgeted send over real
Zenoh (loopback), decode, match, neighbour pose -> NeighbourFix vs ground truth."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from agent.shell import AgentShell
from agent.types import Telemetry
from agent.vision_link import VisionLink
from deploy.report import true_relative_level
from protocol.camera import Frame
from protocol.mission import load_mission
from protocol.transport import ZenohTransport
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World


class HoverAutopilot:
    """Telemetry of a vehicle hovering at a known altitude (the link only reads it)."""

    url = "test://hover"

    def __init__(self, altitude_m: float) -> None:
        self.altitude_m = altitude_m

    def telemetry(self) -> Telemetry:
        return Telemetry(connected=True, healthy=True, in_air=True, altitude_m=self.altitude_m)


class OneShotCamera:
    def __init__(self) -> None:
        self.frame: Frame | None = None

    def latest(self) -> Frame | None:
        f, self.frame = self.frame, None
        return f


def test_vision_link_estimates_neighbour_from_rendered_frames(
        zenoh_pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    m = load_mission("triangle3")
    world = World(m.sim.world_seed)
    renderer = create_renderer(world, "auto")
    K = m.vehicles[0].camera.intrinsics()

    def frame(vid: int, pos: np.ndarray, yaw: float, stamp: int) -> Frame:
        cp, R = camera_pose_from_vehicle(pos, 0.02, -0.01, yaw, 90.0)
        return Frame(vid, 0, stamp, renderer.render(cp, R, K, 320, 240), K, 0.02, -0.01, yaw,
                     90.0)

    ta, tb = zenoh_pair
    try:
        ca, cb = OneShotCamera(), OneShotCamera()
        sa = AgentShell(m, 0, ta, HoverAutopilot(20.0), ca)
        sb = AgentShell(m, 1, tb, HoverAutopilot(20.0), cb)
        back_s = [0.0]  # b's clock, stepped back below (a clock step)
        la = VisionLink(sa.vision_port())
        lb = VisionLink(dataclasses.replace(sb.vision_port(),
                                            clock=lambda: sb.now() - back_s[0]))
        time.sleep(0.5)
        rng = np.random.default_rng(4)
        errs = []
        for k in range(6):
            pa = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), 0.0])
            pb = pa + np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), 0.0])
            for p in (pa, pb):
                p[2] = float(world.ground_height(p[0], p[1])) + 20.0
            ya, yb = rng.uniform(-3, 3), rng.uniform(-3, 3)
            stamp = 1_000_000 * (k + 1)
            ca.frame, cb.frame = frame(0, pa, ya, stamp), frame(1, pb, yb, stamp)
            la.step()
            lb.step()
            deadline = time.time() + 3
            fixes = ()
            while time.time() < deadline and not fixes:
                lb.step()
                fixes = sb.take_fixes()
                time.sleep(0.02)
            q = true_relative_level(pb, yb, pa)  # agent 0 in agent 1's level frame
            if fixes:
                fx = fixes[-1]
                assert fx.vehicle_id == 0 and 0 < fx.quality <= 1
                errs.append(np.hypot(*(np.array(fx.position_m) - q[:2])) / np.hypot(*q[:2]))
        assert len(errs) >= 3, sb.vision_stats
        assert np.median(errs) < 0.08, errs
        # frames in quick succession: the budget skips some rather than overspend
        assert sa.vision_stats["sent"] + sa.vision_stats["skipped"] == 6
        assert sa.vision_stats["sent"] >= 3
        # a frozen camera hands out its last picture again while the IMU's attitude moved
        # on: neither extracted nor sent, counted; the next live frame is taken again
        last = frame(0, pa, ya, stamp)
        ca.frame = last
        la.step()
        for k in range(2):
            ca.frame = dataclasses.replace(last, stamp_us=stamp + 500_000 * (k + 1),
                                           yaw_rad=ya + 0.01 * (k + 1))
            la.step()
        assert sa.vision_stats.get("frames_frozen") == 2
        assert sa.vision_stats["sent"] + sa.vision_stats["skipped"] == 7
        ca.frame = frame(0, pa + np.array([0.5, 0.0, 0.0]), ya + 0.02, stamp + 2_000_000)
        la.step()
        assert sa.vision_stats["sent"] + sa.vision_stats["skipped"] == 8
        # a rogue frame on the feature key is rejected and counted, nothing escapes
        ta.publish(sa.keys.features(0), b"\x9f\x01\x01garbage")
        deadline = time.time() + 3
        while time.time() < deadline and sb.rejects.total == 0:
            lb.step()
            time.sleep(0.05)
        assert sb.rejects.total >= 1
        # b's clock steps back 30 s: the next neighbour frame is still estimated at once
        # (before, the per-neighbour interval waited out the step: 30 s without fixes)
        back_s[0] = 30.0
        ca.frame, cb.frame = frame(0, pa, ya, stamp + 3_000_000), frame(1, pb, yb,
                                                               stamp + 3_000_000)
        la.step()
        lb.step()
        t0, fixes = time.time(), ()
        while time.time() < t0 + 10 and not fixes:  # loose: a loaded machine estimates slowly
            lb.step()
            fixes = sb.take_fixes()
            time.sleep(0.02)
        assert fixes, (time.time() - t0, sb.vision_stats)
    finally:
        renderer.close()


def test_delta_wire_form_end_to_end(zenoh_pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    """``link.feature_wire: delta``: the sender sends keyframes and tracked deltas over real
    Zenoh, the receiver rebuilds every delta against its keyframe and estimates the
    neighbour from the rebuilt frames as well as from full ones."""
    base = load_mission("triangle3")
    m = dataclasses.replace(base, link=dataclasses.replace(base.link, feature_wire="delta"))
    world = World(m.sim.world_seed)
    renderer = create_renderer(world, "auto")
    K = m.vehicles[0].camera.intrinsics()
    rng = np.random.default_rng(8)

    def frame(vid: int, pos: np.ndarray, yaw: float, stamp: int) -> Frame:
        roll, pitch = (float(x) for x in rng.normal(0.0, 0.015, 2))
        cp, R = camera_pose_from_vehicle(pos, roll, pitch, yaw, 90.0)
        return Frame(vid, 0, stamp, renderer.render(cp, R, K, 320, 240), K, roll, pitch, yaw,
                     90.0)

    ta, tb = zenoh_pair
    try:
        ca, cb = OneShotCamera(), OneShotCamera()
        sa = AgentShell(m, 0, ta, HoverAutopilot(20.0), ca)
        sb = AgentShell(m, 1, tb, HoverAutopilot(20.0), cb)
        la, lb = VisionLink(sa.vision_port()), VisionLink(sb.vision_port())
        time.sleep(0.5)
        errs = []
        ya, yb = 0.4, 0.9
        for k in range(8):  # a hovering pair drifting apart slowly, 2 Hz
            pa = np.array([10.0 + 0.25 * k, -5.0, 0.0])
            pb = np.array([14.0, 1.0 - 0.1 * k, 0.0])
            for p in (pa, pb):
                p[2] = float(world.ground_height(p[0], p[1])) + 20.0
            stamp = 500_000 * (k + 1)
            ca.frame, cb.frame = frame(0, pa, ya, stamp), frame(1, pb, yb, stamp)
            la.step()
            lb.step()
            time.sleep(0.5)  # the link's 1 s windows see 2 Hz, as in flight
            la.step()
            deadline = time.time() + 3
            fixes = ()
            while time.time() < deadline and not fixes:
                lb.step()
                fixes = sb.take_fixes()
                time.sleep(0.02)
            q = true_relative_level(pb, yb, pa)
            if fixes:
                errs.append(np.hypot(*(np.array(fixes[-1].position_m) - q[:2]))
                            / np.hypot(*q[:2]))
        st = sa.vision_stats
        assert st.get("keyframes", 0) >= 2 and st.get("deltas", 0) >= 3, st
        rx = lb.receivers[0].stats
        assert rx.deltas >= 3 and rx.no_keyframe == 0, rx
        assert sb.rejects.total == 0, sb.rejects.snapshot()
        assert len(errs) >= 5, sb.vision_stats
        assert np.median(errs) < 0.08, errs
    finally:
        renderer.close()
