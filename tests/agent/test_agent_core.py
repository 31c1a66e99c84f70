"""Agent state machine and failsafes (pure core, time passed in)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.controller import GainsController
from agent.core import AgentCore, CoreConfig, local_formation_error
from agent.odometry import Odometry
from agent.shell import AgentShell
from agent.status import build_report
from agent.types import AgentInputs, Command, ControlResult, Mode, NeighbourFix, Telemetry
from agent.vision_link import LinkCounters
from deploy.report import true_relative_level
from ground.gains import design_gains
from protocol.budget import wire_bytes
from protocol.errors import DecodeError
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.geometry import rot2
from protocol.messages import AgentPhase as Phase
from protocol.messages import AgentReport
from protocol.mission import FlightConfig, load_mission

SHAPE = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 5.196]])


class TowardsShape:
    """Test controller for the seam: steers to the desired offsets (a known answer); flies
    slot 0 of vehicles (0, 1, 2) and takes no part in gridlock resolution."""

    neighbours = (1, 2)
    active = (0, 1, 2)
    slot = 0
    resolves_gridlock = False

    def __init__(self, gains: object) -> None:
        if gains != "ok":
            raise ValueError("bad gains")
        self.calls = 0

    def slot_of(self, vehicle_id: int) -> int | None:
        return vehicle_id if vehicle_id in self.active else None

    def compute(self, t_s, q_local, others=None, *, law=True):
        self.calls += 1
        if not law:  # the core withholds the law (a neighbour without an estimate)
            return ControlResult((0.0, 0.0))
        u = sum(np.asarray(q) - (SHAPE[j] - SHAPE[0]) for j, q in q_local.items())
        return ControlResult((float(u[0]) * 0.2, float(u[1]) * 0.2))

    def coordinate(self, t_s, inbox, q_local, others, forming):
        return []


def tel(alt: float = 0.0, in_air: bool = False, **kw) -> Telemetry:
    return Telemetry(connected=kw.pop("connected", True), healthy=True, armed=in_air,
                     in_air=in_air, altitude_m=alt, **kw)


class Sim:
    """Drives an AgentCore through a scripted flight with a trivial vertical model."""

    def __init__(self, flight: FlightConfig | None = None, factory=TowardsShape) -> None:
        self.core = AgentCore(0, SHAPE, CoreConfig(flight=flight or FlightConfig(altitude_m=20)),
                              controller_factory=factory)
        self.t = 0.0
        self.alt = 0.0
        self.seq = 0
        self.events: list[str] = []

    def cmd(self, name: str) -> Command:
        self.seq += 1
        return Command(epoch=7, seq=self.seq, name=name)

    def tick(self, *, commands=(), fixes=(), alive=frozenset({1, 2}), ground=True,
             connected=True, dt=0.1, vision_ready=True, stamp_us=0, resync=frozenset()):
        self.t += dt
        out = self.core.step(AgentInputs(
            t_s=self.t, telemetry=tel(self.alt, self.alt > 0.2, connected=connected,
                                      stamp_us=stamp_us),
            fixes=tuple(fixes), alive=alive, ground_alive=ground, commands=tuple(commands),
            vision_ready=vision_ready, resync=resync))
        sp = out.setpoint
        if sp.mode == Mode.TAKEOFF:
            self.alt = min(self.alt + 0.5, 3.0)
        elif sp.mode == Mode.VELOCITY:
            self.alt -= sp.down_mps * dt * 3
        elif sp.mode == Mode.LAND:
            self.alt = max(0.0, self.alt - 1.0)
        self.events += out.events
        return out

    def fly_to_hover(self):
        self.tick()
        assert self.core.phase == Phase.READY
        assert self.core.set_gains("ok", 1) is None
        out = self.tick(commands=[self.cmd("takeoff")])
        assert out.acks[0].ok
        for _ in range(400):
            self.tick()
            if self.core.phase == Phase.HOVER:
                break
        assert self.core.phase == Phase.HOVER
        assert abs(self.alt - 20) <= 1.0

    def fixes(self, stamp=None):
        s = self.t if stamp is None else stamp
        return [NeighbourFix(1, (5.0, 1.0), s, 0.9), NeighbourFix(2, (3.0, 4.0), s, 0.8)]


def test_full_flight_and_acks() -> None:
    s = Sim()
    s.fly_to_hover()
    out = s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    assert out.acks[0].ok and s.core.phase == Phase.FORMATION
    out = s.tick(fixes=s.fixes())
    assert out.setpoint.mode == Mode.VELOCITY
    assert math.hypot(out.setpoint.forward_mps, out.setpoint.right_mps) > 0
    assert math.hypot(out.setpoint.forward_mps, out.setpoint.right_mps) <= 1.0 + 1e-9
    out = s.tick(commands=[s.cmd("hold")], fixes=s.fixes())
    assert s.core.phase == Phase.HOVER and out.setpoint.forward_mps == 0
    s.tick(commands=[s.cmd("land")])
    for _ in range(50):
        s.tick()
    assert s.core.phase == Phase.LANDED
    assert any("phase landing -> landed" in e for e in s.events)


def test_repeated_command_is_reacked_once_executed() -> None:
    s = Sim()
    s.tick()
    c = s.cmd("takeoff")
    a1 = s.tick(commands=[c]).acks
    a2 = s.tick(commands=[c]).acks
    assert a1 == a2 and a1[0].ok
    assert s.core.phase in (Phase.TAKEOFF, Phase.CLIMB)


def test_refuses_formation_without_gains() -> None:
    s = Sim()
    s.tick()
    s.tick(commands=[s.cmd("takeoff")])
    for _ in range(400):
        s.tick()
    assert s.core.phase == Phase.HOVER
    out = s.tick(commands=[s.cmd("start")])
    assert not out.acks[0].ok and "gains" in out.acks[0].reason
    assert s.core.phase == Phase.HOVER
    assert s.core.set_gains("garbage", 3) is not None  # invalid gains are refused too
    assert s.core.controller is None


def test_unknown_command_refused() -> None:
    s = Sim()
    s.tick()
    out = s.tick(commands=[Command(1, 1, "selfdestruct")])
    assert not out.acks[0].ok


def test_no_estimate_failsafe_hovers_then_recovers() -> None:
    s = Sim(FlightConfig(altitude_m=20, no_estimate_hover_s=2.0, estimate_max_age_s=1.0))
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    for _ in range(25):
        out = s.tick()
    assert "no_estimate" in s.core.failsafes
    assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
    assert s.core.snapshot().failsafes == ("no_estimate",)
    out = s.tick(fixes=s.fixes())
    assert "no_estimate" not in s.core.failsafes
    assert out.setpoint.forward_mps != 0.0


def test_vision_restart_holds_then_resumes() -> None:
    """While the vision worker restarts (vision not ready) the agent holds in formation, with
    fresh fixes still queued; it moves again once vision is back."""
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    out = s.tick(fixes=s.fixes(), vision_ready=False)
    assert "vision_down" in s.core.failsafes
    assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
    assert s.core.phase == Phase.FORMATION
    out = s.tick(fixes=s.fixes())
    assert "vision_down" not in s.core.failsafes
    assert out.setpoint.forward_mps != 0.0


def test_stale_estimates_are_not_used() -> None:
    s = Sim(FlightConfig(altitude_m=20, estimate_max_age_s=1.0))
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    ctrl = s.core.controller
    calls = ctrl.calls
    for _ in range(5):  # fixes 0.5 s old: still fresh, the law runs on every tick
        s.tick()
    assert ctrl.calls >= calls + 5
    for _ in range(10):
        s.tick()
    # fixes are 1.5 s old now: the controller is no longer called, the agent hovers
    calls = ctrl.calls
    for _ in range(5):
        out = s.tick()
        assert out.setpoint.forward_mps == 0.0 and out.setpoint.right_mps == 0.0
    assert ctrl.calls == calls


def test_neighbour_lost_hovers() -> None:
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    out = s.tick(fixes=s.fixes(), alive=frozenset({1}))
    assert "neighbour_lost:2" in s.core.failsafes
    assert out.setpoint.forward_mps == 0.0 and out.setpoint.mode == Mode.VELOCITY


def test_ground_lost_hover_then_land() -> None:
    s = Sim(FlightConfig(altitude_m=20, ground_lost_land_s=5.0))
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    for k in range(1, 41):
        out = s.tick(fixes=s.fixes(), ground=False)
        if k == 10:  # 1.0 s (ground_timeout_s): not yet
            assert "ground_lost" not in s.core.failsafes
        if k == 12:  # a killed ground (its token gone at once) is flagged within 1.2 s
            assert "ground_lost" in s.core.failsafes
    assert "ground_lost" in s.core.failsafes and s.core.phase == Phase.FORMATION
    assert out.setpoint.forward_mps == 0.0
    for _ in range(30):
        out = s.tick(fixes=s.fixes(), ground=False)
    assert s.core.phase in (Phase.LANDING, Phase.LANDED)
    assert any("ground lost timeout" in e for e in s.events)


def test_mavlink_lost_is_flagged_and_recovers() -> None:
    s = Sim()
    s.fly_to_hover()
    for _ in range(30):
        s.tick(connected=False)
    assert "mavlink_lost" in s.core.failsafes
    s.tick()
    assert "mavlink_lost" not in s.core.failsafes
    assert any("failsafe on: mavlink_lost" in e for e in s.events)


def test_non_finite_fix_dropped() -> None:
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")])
    out = s.tick(fixes=[NeighbourFix(1, (math.nan, 0.0), s.t), NeighbourFix(2, (1.0, 1.0),
                                                                            math.inf)])
    assert any("non-finite" in e for e in out.events)
    assert s.core.snapshot().neighbours == ()


def test_formation_queued_during_climb() -> None:
    s = Sim()
    s.tick()
    s.core.set_gains("ok", 1)
    s.tick(commands=[s.cmd("takeoff")])
    out = s.tick(commands=[s.cmd("start")])
    assert out.acks[0].ok and "queued" in out.acks[0].reason
    for _ in range(400):
        s.tick(fixes=s.fixes())
        if s.core.phase == Phase.FORMATION:
            break
    assert s.core.phase == Phase.FORMATION


def test_local_error_is_similarity_invariant() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        th, sc = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 3)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        pos = {j: sc * R @ (SHAPE[j] - SHAPE[0]) for j in (1, 2)}
        assert local_formation_error(pos, SHAPE, 0) < 1e-9
    bad = {1: np.array([6.0, 0.0]), 2: np.array([12.0, 0.1])}
    assert local_formation_error(bad, SHAPE, 0) > 0.2
    assert math.isnan(local_formation_error({1: np.ones(2)}, SHAPE, 0))


def test_odometry_carries_fix_through_own_motion() -> None:
    odo = Odometry()
    # fly north at 1 m/s while yawing 90 degrees over 2 s
    for k in range(21):
        t = k * 0.1
        odo.update(t, 1.0, 0.0, math.pi / 2 * t / 2.0)
    # a neighbour 5 m ahead (north) at t = 0 ...
    q = odo.carry(np.array([5.0, 0.0]), 0.0, 2.0)
    # ... is 3 m north of us at t = 2; we face east, so it is on our left (-y)
    assert np.allclose(q, [0.0, -3.0], atol=0.15)


def test_report_round_trip_and_rejects() -> None:
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    rep = build_report(s.core.snapshot(), 5, 123456, 2100.0, 1800.0, 3)
    data = rep.encode()
    assert len(data) < 300
    back = AgentReport.decode(data)
    assert back.phase == "formation" and back.sender == 0 and back.rejects == 3
    assert [n[0] for n in back.neighbours] == [1, 2]
    rng = np.random.default_rng(0)
    for _ in range(3000):
        b = bytearray(data)
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(len(b))] = rng.integers(256)
        try:
            AgentReport.decode(bytes(b))
        except DecodeError:
            pass
    for junk in (b"", b"\x00" * 10, b"\xff" * 5000, 42):
        with pytest.raises(DecodeError):
            AgentReport.decode(junk)


def test_gains_controller_forms_the_shape_not_its_mirror() -> None:
    """Single integrators in an ENU world, each agent measuring its neighbours in its own
    level frame (x forward, y right, random unknown heading): the team must reach the
    mission's shape as drawn (a mirror image would be a frame bug)."""
    flight = FlightConfig(max_speed_mps=1.0)
    shape = np.array([[0.0, 0.0], [6.0, 0.0], [2.0, 5.0], [7.0, 6.0]])  # chiral shape
    adj = ~np.eye(4, dtype=bool)
    text = dumps_gains(design_gains(shape, adj)).encode()
    ctrls = [GainsController(text, (0, 1, 2, 3), i, flight) for i in range(4)]
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 12, (4, 2))  # ENU (east, north)
    yaw = rng.uniform(-np.pi, np.pi, 4)  # NED heading of each agent
    dt = 0.1
    for k in range(1500):
        u_enu = np.zeros((4, 2))
        for i, c in enumerate(ctrls):
            q = {}
            for j in c.neighbours:
                d_ne = np.array([p[j, 1] - p[i, 1], p[j, 0] - p[i, 0]])  # (north, east)
                q[j] = rot2(yaw[i]).T @ d_ne  # level frame (forward, right)
            r = c.compute(k * dt, q)
            v_ne = rot2(yaw[i]) @ np.asarray(r.u_mps)
            u_enu[i] = (v_ne[1], v_ne[0])
        p = p + dt * u_enu
    assert formation_error(p, shape) < 0.01


def test_law_is_withheld_while_a_neighbour_has_no_estimate() -> None:
    """The formation law needs every sensing neighbour: its partial sum is not zero at the
    formation (on a lossy radio, a neighbour whose fixes ran late dropped out and the
    vehicle darted off at 0.8 m/s). The core holds instead (avoidance still on) and counts
    the tick; with both neighbours back it flies the law again."""
    flight = FlightConfig(altitude_m=20, max_speed_mps=1.0)
    text = dumps_gains(design_gains(SHAPE, ~np.eye(3, dtype=bool))).encode()
    s = Sim(flight, factory=lambda g: GainsController(text, (0, 1, 2), 0, flight))
    s.fly_to_hover()
    flip = np.array([1.0, -1.0])  # mission (x, y) -> level (forward, right), heading 0
    at = {j: tuple(flip * (SHAPE[j] - SHAPE[0])) for j in (1, 2)}

    def fixes(ids):
        return [NeighbourFix(j, at[j], s.t, 0.9) for j in ids]

    out = s.tick(commands=[s.cmd("start")], fixes=fixes((1, 2)))
    assert s.core.phase == Phase.FORMATION
    out = s.tick(fixes=fixes((1, 2)))
    assert math.hypot(out.setpoint.forward_mps, out.setpoint.right_mps) < 0.05  # at the shape
    # what the partial sum would fly with neighbour 1 alone, at the formation
    partial = s.core.controller.compute(s.t, {1: np.array(at[1])})
    assert math.hypot(*partial.u_mps) > 0.3
    t_last = s.t  # neighbour 2 (alive) sends no more fixes: its track coasts, then expires
    while s.core.law_waits_total == 0 and s.t < t_last + 10.0:
        out = s.tick(fixes=fixes((1,)))
    assert s.t - t_last >= flight.estimate_max_age_s - 0.05
    for _ in range(5):
        assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
        out = s.tick(fixes=fixes((1,)))
    assert s.core.law_waits_total == 6 and not s.core.failsafes
    out = s.tick(fixes=fixes((1, 2)))
    assert s.core.law_waits_total == 6
    assert math.hypot(out.setpoint.forward_mps, out.setpoint.right_mps) < 0.05


def test_outlier_fix_is_gated_and_repeated_ones_accepted() -> None:
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    good = s.core.snapshot().neighbours[0].position_m
    s.tick(fixes=[NeighbourFix(1, (-20.0, 15.0), s.t, 0.5)])  # a wrong pose
    assert s.core.snapshot().neighbours[0].position_m == good
    assert s.core.outliers_total == 1
    for _ in range(2):  # the same far answer again and again: the prediction was wrong
        s.tick(fixes=[NeighbourFix(1, (-20.0, 15.0), s.t, 0.5)])
    assert s.core.snapshot().neighbours[0].position_m != good


class Recorder(TowardsShape):
    """A controller that keeps what it was last given (``q_local``, ``others``)."""

    def compute(self, t_s, q_local, others=None, *, law=True):
        self.last = (dict(q_local), dict(others or {}))
        self.law = law
        return super().compute(t_s, q_local, others, law=law)


def test_second_hop_agents_reach_avoidance_only() -> None:
    s = Sim(factory=Recorder)
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    s.tick(fixes=s.fixes(), alive=frozenset({1, 2, 3}))
    hop = NeighbourFix(3, (1.0, -2.0), s.t, 0.5)
    s.core.step(AgentInputs(t_s=s.t + 0.1, telemetry=tel(20.0, True), fixes=tuple(s.fixes()),
                            alive=frozenset({1, 2, 3}), ground_alive=True, second_hop=(hop,)))
    q, others = s.core.controller.last
    assert set(q) == {1, 2} and set(others) == {3}
    assert np.allclose(others[3], [1.0, -2.0], atol=0.05)


def test_neighbour_without_an_estimate_is_avoided_where_a_neighbour_places_it() -> None:
    """A sensing neighbour we have no usable estimate of (just swapped in, or its fixes
    stopped) still reaches the avoidance, placed second hand by a common neighbour (before,
    neighbours were never taken second hand: a pure-core team with fixes at 1 Hz closed to
    0.44 m after a slot swap made two near vehicles neighbours without a fix of each
    other)."""
    s = Sim(factory=Recorder)
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes()[:1])  # never a fix of neighbour 2
    hop = NeighbourFix(2, (0.9, 0.3), s.t, 0.5)
    s.core.step(AgentInputs(t_s=s.t + 0.1, telemetry=tel(20.0, True), fixes=tuple(s.fixes()[:1]),
                            alive=frozenset({1, 2}), ground_alive=True, second_hop=(hop,)))
    q, others = s.core.controller.last
    assert set(q) == {1} and set(others) == {2}
    assert np.allclose(others[2], [0.9, 0.3], atol=0.05)
    assert s.core.controller.law is False  # no partial law: neighbour 2 has no estimate
    # with an estimate of its own, the neighbour is no longer taken second hand
    s.core.step(AgentInputs(t_s=s.t + 0.2, telemetry=tel(20.0, True), fixes=tuple(s.fixes()),
                            alive=frozenset({1, 2}), ground_alive=True, second_hop=(hop,)))
    q, others = s.core.controller.last
    assert set(q) == {1, 2} and not others and s.core.controller.law


def test_second_hand_agent_lost_near_us_stops_us() -> None:
    """An agent placed second hand inside the safety radius whose position then expires
    (no neighbour reports it for ``second_hop_age_s``) is not forgotten: the agent stops
    (``proximity:K``) until it is placed again or ``second_hop_blind_s`` passes (before,
    it flew on as if the other were gone: a pure-core team with 40 % of the fixes lost
    closed to 0.22 m that way). One lost far away does not stop it."""
    s = Sim(FlightConfig(altitude_m=20, safety_radius_m=1.5))
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    cfg = s.core.cfg

    def step(hops=()):
        s.t += 0.1
        return s.core.step(AgentInputs(t_s=s.t, telemetry=tel(20.0, True), fixes=tuple(s.fixes()),
                                       alive=frozenset({1, 2}), ground_alive=True,
                                       second_hop=tuple(hops)))

    step([NeighbourFix(3, (0.8, 0.4), s.t + 0.1, 0.5), NeighbourFix(4, (4.0, 3.0), s.t + 0.1, 0.5)])
    while s.t < 2.0 + s.core._second_hop[3].stamp_s:  # placed, not yet expired: avoidance
        out = step()
        assert "proximity:3" not in s.core.failsafes
    while s.t < cfg.second_hop_age_s + 0.5 + s.core._second_hop[3].stamp_s:
        out = step()
    assert "proximity:3" in s.core.failsafes and "proximity:4" not in s.core.failsafes
    assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
    step([NeighbourFix(3, (5.0, 0.0), s.t + 0.1, 0.5)])  # placed again, away from us
    assert "proximity:3" not in s.core.failsafes
    step([NeighbourFix(3, (0.8, 0.4), s.t + 0.1, 0.5)])  # near again, then lost for good
    t_lost = s.t
    while s.t < t_lost + cfg.second_hop_age_s + cfg.second_hop_blind_s + 0.5:
        step()
    assert "proximity:3" not in s.core.failsafes


def test_proximity_stops_when_a_close_agent_cannot_be_placed() -> None:
    s = Sim(FlightConfig(altitude_m=20, safety_radius_m=1.5))
    s.fly_to_hover()
    near = [NeighbourFix(1, (1.0, 0.2), s.t, 0.9), NeighbourFix(2, (3.0, 4.0), s.t, 0.8)]
    s.tick(commands=[s.cmd("start")], fixes=near)
    out = s.tick(fixes=[NeighbourFix(2, (3.0, 4.0), s.t, 0.8)])
    assert "proximity:1" not in s.core.failsafes  # fresh: avoidance handles it
    for _ in range(12):  # 1.2 s without a new fix of the close neighbour
        out = s.tick(fixes=[NeighbourFix(2, (3.0, 4.0), s.t, 0.8)])
    assert "proximity:1" in s.core.failsafes
    assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
    # a neighbour says we are 0.8 m from it, and we have no recent estimate of it: stop
    s2 = Sim()
    s2.fly_to_hover()
    s2.tick(commands=[s2.cmd("start")], fixes=s2.fixes())
    for _ in range(20):  # 2 s with fixes of 1 only
        s2.tick(fixes=(NeighbourFix(1, (5.0, 1.0), s2.t, 0.9),))
    s2.t += 0.1
    out = s2.core.step(AgentInputs(t_s=s2.t, telemetry=tel(20.0, True),
                                   fixes=(NeighbourFix(1, (5.0, 1.0), s2.t, 0.9),),
                                   alive=frozenset({1, 2}), ground_alive=True,
                                   close_calls=((2, 0.8, s2.t - 0.3),)))
    assert "proximity:2" in s2.core.failsafes and out.setpoint.forward_mps == 0.0


def test_reciprocal_estimate_inverts_a_neighbours_view_of_us() -> None:
    m = load_mission("triangle3")
    shell = AgentShell(m, 0, transport=None, autopilot=None, camera=None)
    rng = np.random.default_rng(5)
    for _ in range(10):
        p0, p1 = rng.uniform(-10, 10, 3), rng.uniform(-10, 10, 3)
        y0, y1 = rng.uniform(-3, 3, 2)
        # what agent 1 reports: agent 0 in 1's level frame, and 0's heading relative to 1
        q = true_relative_level(p1, y1, p0)
        psi = math.remainder(y0 - y1, 2 * math.pi)
        shell.use_reciprocal(1, 5.0, round(q[0] * 100), round(q[1] * 100), round(psi * 1000),
                             900)
        fx = shell.take_fixes()[-1]
        truth = true_relative_level(p0, y0, p1)
        assert fx.vehicle_id == 1 and np.allclose(fx.position_m, truth, atol=0.05)
        assert abs(math.remainder(fx.relative_yaw_rad - (y1 - y0), 2 * math.pi)) < 2e-3


def test_link_work_sharing_and_reciprocal_dedup() -> None:
    m = load_mission("grid9")
    clock_us = [10_000_000]
    shell = AgentShell(m, 4, transport=None, autopilot=None, camera=None,
                       clock_us=lambda: clock_us[0])
    now = shell.now()
    assert shell.estimates_link(5) and shell.estimates_link(7)  # the lower id estimates
    assert shell.estimates_link(1)  # 1 has not reported an estimate of us: we do it
    shell.note_estimate_of_us(1, now)
    assert not shell.estimates_link(1)  # 1 estimates this link; we use its reciprocal
    clock_us[0] += round((shell.SHARE_STALE_S + 0.5) * 1e6)  # 1 reports no newer estimate
    assert shell.estimates_link(1)  # its estimates stopped: back to estimating ourselves
    now = shell.now()
    shell.share_links = False
    shell.note_estimate_of_us(3, now)
    assert shell.estimates_link(3)
    # the same estimate repeated in two status messages is fused once
    shell.use_reciprocal(1, 5.0, 420, -310, 12, 800)
    shell.use_reciprocal(1, 5.4, 420, -310, 12, 800)
    shell.use_reciprocal(1, 5.6, 400, -300, 10, 800)
    assert len(shell.take_fixes()) == 2


def test_link_counters_count_wire_bytes_over_the_last_second() -> None:
    t = [0.0]
    c = LinkCounters(lambda: t[0])
    c.count_tx(1000)
    c.count_rx(200)
    t[0] = 0.6
    c.count_tx(100)
    assert c.tx_bps() == wire_bytes(1000) + wire_bytes(100)
    assert c.rx_bps() == wire_bytes(200)
    t[0] = 1.3  # the first two fell out of the window
    assert c.tx_bps() == wire_bytes(100) and c.rx_bps() == 0.0


def test_mission_timeout_lands_after_the_stated_airborne_time() -> None:
    s = Sim(FlightConfig(altitude_m=20, mission_timeout_s=30.0))
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    phases = []
    for _ in range(400):  # 40 s of simulated time, fixes kept fresh
        s.tick(fixes=s.fixes())
        phases.append((s.t, s.core.phase))
        if s.core.phase == Phase.LANDING:
            break
    t_land = next(t for t, p in phases if p == Phase.LANDING)
    assert any("mission timeout" in e for e in s.events)
    # airborne from the takeoff command (~t 0.2 s) plus 30 s, within one tick of climb detail
    assert 29.0 <= t_land <= 31.5
    assert all(p == Phase.FORMATION for t, p in phases if t < 29.0)


class NonFinite(TowardsShape):
    """A controller whose output goes NaN after a few calls (a law bug or a bad input)."""

    def compute(self, t_s, q_local, others=None):
        self.calls += 1
        return ControlResult((math.nan, 0.0) if self.calls > 3 else (0.5, 0.0))


def test_non_finite_controller_output_hovers_and_says_so() -> None:
    s = Sim(factory=NonFinite)
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    outs = [s.tick(fixes=s.fixes()) for _ in range(8)]
    assert outs[0].setpoint.forward_mps != 0.0  # finite output is flown
    for out in outs[4:]:
        assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
        assert math.isfinite(out.setpoint.down_mps)
    assert any("non-finite" in e for e in s.events)
    assert s.core.phase == Phase.FORMATION  # it hovers in place, it does not crash or land


def test_start_with_another_gains_version_is_refused() -> None:
    s = Sim()
    s.fly_to_hover()  # gains version 1
    out = s.tick(commands=[Command(epoch=7, seq=99, name="start", gains_version=2)])
    assert not out.acks[0].ok and "gains version 1 != 2" in out.acks[0].reason
    assert s.core.phase == Phase.HOVER
    out = s.tick(commands=[Command(epoch=7, seq=100, name="start", gains_version=1)])
    assert out.acks[0].ok and s.core.phase == Phase.FORMATION


def test_mavlink_reconnect_window_tolerates_short_gaps_only() -> None:
    """A MAVLink gap shorter than ``reconnect_grace_s`` is not a failsafe; one that lasts it
    is (and clears on reconnection). Ticks are 0.1 s."""
    s = Sim()
    s.core.cfg = CoreConfig(flight=s.core.cfg.flight, reconnect_grace_s=2.0)
    s.fly_to_hover()
    for _ in range(19):  # 1.9 s without the link
        s.tick(connected=False)
    assert "mavlink_lost" not in s.core.failsafes
    s.tick()  # link back before the window closed: nothing happened
    assert not any("mavlink_lost" in e for e in s.events)
    ticks = 0
    while "mavlink_lost" not in s.core.failsafes and ticks < 25:
        s.tick(connected=False)
        ticks += 1
    assert 20 <= ticks <= 22  # the window is 2.0 s of lost link, counted from the first tick
    s.tick()
    assert "mavlink_lost" not in s.core.failsafes


def test_frozen_telemetry_is_a_lost_link_counted_from_the_last_fresh_message() -> None:
    """MAVSDK still says "connected" (its heartbeat timeout is 3 s) but the attitude stamp
    has stopped: ``mavlink_lost`` comes ``reconnect_grace_s`` after the last fresh message,
    not after MAVSDK's declaration (issue 18: 4.5-5.2 s after a cut before)."""
    s = Sim()
    s.fly_to_hover()
    stamp = 5_000_000
    for _ in range(10):
        stamp += 100_000
        s.tick(stamp_us=stamp, fixes=s.fixes())
    t_fresh = s.t
    while "mavlink_lost" not in s.core.failsafes and s.t < t_fresh + 5.0:
        s.tick(stamp_us=stamp)  # frozen: the link is cut, MAVSDK has not noticed yet
    assert abs((s.t - t_fresh) - s.core.cfg.reconnect_grace_s) < 0.15, s.t - t_fresh
    assert s.core.tracks, "the set-up's fixes started neighbour tracks"
    before = {j: trk.P[:2, :2].copy() for j, trk in s.core.tracks.items()}
    s.tick(stamp_us=stamp + 100_000)  # telemetry flows again
    assert "mavlink_lost" not in s.core.failsafes
    # the own motion over the gap went unmeasured (PX4 braked and held, the odometry saw
    # none of it): every track widened by what the agent may have moved, so the next fixes
    # re-anchor them
    gap = s.t - t_fresh
    grow = (s.core.cfg.flight.max_speed_mps * gap) ** 2
    for j, trk in s.core.tracks.items():
        assert np.allclose(trk.P[:2, :2] - before[j], grow * np.eye(2), rtol=0.05), j


def test_px4_takeover_is_reported_while_the_operator_has_the_vehicle() -> None:
    """An operator's hold from a ground-control station (PX4 leaves the agent's offboard):
    the agent's report says so (``px4_takeover``) until the vehicle is handed back."""
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    core = s.core

    def step(takeover: str):
        s.t += 0.1
        return core.step(AgentInputs(
            t_s=s.t, telemetry=tel(s.alt, True, px4_takeover=takeover), fixes=tuple(s.fixes()),
            alive=frozenset({1, 2}), ground_alive=True, commands=()))

    out = step("HOLD")
    assert "px4_takeover" in core.snapshot().failsafes
    assert any("failsafe on: px4_takeover" in e for e in out.events)
    assert core.phase == Phase.FORMATION  # the agent keeps its mission state, PX4 flies
    out = step("")
    assert "px4_takeover" not in core.snapshot().failsafes
    assert any("failsafe off: px4_takeover" in e for e in out.events)


def test_a_clock_step_restarts_the_tracks_it_skewed_and_holds_meanwhile() -> None:
    """Found by the campaign: a neighbour's clock stepped 2 s back just as the team
    converged; until the offset estimates restarted, its frames were paired with frames 2 s
    apart, the tracks took those fixes, and the team drifted to 8 % true error in its hold.
    Now a restarted offset (``AgentInputs.resync``) restarts that track and the agent holds
    for ``clock_settle_s``; its own clock going back restarts every track."""
    s = Sim()
    s.fly_to_hover()
    s.tick(commands=[s.cmd("start")], fixes=s.fixes())
    for _ in range(5):
        s.tick(fixes=s.fixes())
    assert set(s.core.tracks) == {1, 2} and s.core.tracks[2].fixes > 1
    out = s.tick(resync=frozenset({2}))  # neighbour 2's offset estimate restarted
    assert set(s.core.tracks) == {1} and "clock_step" in s.core.failsafes
    assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
    t0 = s.t
    while "clock_step" in s.core.failsafes and s.t < t0 + 10.0:
        out = s.tick(fixes=s.fixes())
        if "clock_step" in s.core.failsafes:
            assert (out.setpoint.forward_mps, out.setpoint.right_mps) == (0.0, 0.0)
    assert abs(s.t - t0 - s.core.cfg.clock_settle_s) < 0.15
    assert math.hypot(out.setpoint.forward_mps, out.setpoint.right_mps) > 0  # flies again
    assert s.core.tracks[1].fixes > 5
    s.tick(fixes=s.fixes(), dt=-2.0)  # the own clock stepped 2 s back
    assert "clock_step" in s.core.failsafes
    assert {j: trk.fixes for j, trk in s.core.tracks.items()} == {1: 1, 2: 1}
    for _ in range(40):
        s.tick(fixes=s.fixes())
    assert not s.core.failsafes and s.core.phase == Phase.FORMATION
    # 30 s ahead (a clock set at last): no 30 s silence of the ground, no landing
    s.tick(fixes=s.fixes(), dt=30.0)
    for _ in range(20):
        s.tick(fixes=s.fixes())
    assert s.core.phase == Phase.FORMATION, s.events[-5:]
    assert not any("ground_lost" in e or "mavlink_lost" in e or "no_estimate" in e
                   for e in s.events), s.events[-8:]
    assert "clock_step" in s.core.failsafes
