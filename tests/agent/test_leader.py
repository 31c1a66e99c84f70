"""Leader-follower flight, pure core (``agent.control.leader`` with the agents' controller):
heading invariance, steady tracking of a constant leader velocity, turning with the leader,
feed-forward relayed hop by hop, deadman on the operator's command.

A team of point agents, each with its own unknown heading, flies the law plus the
feed-forward in its own level frame from exact relative measurements (the estimator is
tested elsewhere); the world is NED metres here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.control.leader import LeadFollow, relay_feedforward, rotation_velocity
from agent.controller import GainsController
from ground.gains import design_gains
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.geometry import rot2, wrap_pi
from protocol.mission import FlightConfig
from tests.agent.team import take_off_and_start, telemetry

# a diamond: vehicle 3 does not see the leader 0 (feed-forward reaches it through 1 or 2)
SHAPE = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 5.196], [9.0, 5.196]])
EDGES = [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
LEADER = 0


def _adj(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    a = np.zeros((n, n), bool)
    for i, j in edges:
        a[i, j] = a[j, i] = True
    return a


@pytest.fixture(scope="module")
def gains() -> bytes:
    d = design_gains(SHAPE, _adj(4, EDGES), leader=LEADER)
    assert d.eig_ok and d.info["leader"] == LEADER
    return dumps_gains(d).encode()


def _fly(gains: bytes, headings: np.ndarray, steer: tuple[float, float, float],
         t_end: float, *, feedforward: bool = True, start: np.ndarray | None = None,
         dt: float = 0.05) -> dict[str, np.ndarray]:
    """Fly the team for ``t_end`` s: the leader flies ``steer`` = (forward, right m/s, yaw
    rate deg/s) in its own frame from t = 0; followers the law + feed-forward. Returns the
    NED positions and headings over time."""
    n = len(SHAPE)
    fl = FlightConfig(max_speed_mps=4.0)
    ctrls = [GainsController(gains, tuple(range(n)), i, fl) for i in range(n)]
    leads = [LeadFollow(i, LEADER) for i in range(n)]
    # start: the formation drawn (ENU x-y) rotated by 30 deg, 1.5x, plus a perturbation
    if start is None:
        rng = np.random.default_rng(5)
        enu = 1.5 * SHAPE @ rot2(math.radians(30)).T + rng.normal(0, 0.8, SHAPE.shape)
        start = enu[:, ::-1].copy()
    p = np.array(start, float)
    th = np.array(headings, float)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    shared: list[tuple[float, float, float, int] | None] = [None] * n
    t = 0.0
    while t < t_end:
        leads[LEADER].on_steer(t, *steer, valid_s=1.0)
        u_world = np.zeros((n, 2))
        w = np.zeros(n)
        new_shared: list[tuple[float, float, float, int] | None] = [None] * n
        for i in range(n):
            nbs = ctrls[i].neighbours
            q = {j: rot2(th[i]).T @ (p[j] - p[i]) for j in nbs}
            psi = {j: float(wrap_pi(th[j] - th[i])) for j in nbs}
            for j in nbs:
                if shared[j] is not None:
                    leads[i].on_neighbour(j, t, *shared[j])
            ff = leads[i].command(t, q, psi)
            v_ff = ff.v_mps if (ff is not None and (feedforward or i == LEADER)) else None
            res = ctrls[i].compute(t, q, feedforward_mps=v_ff, law=i != LEADER)
            u_world[i] = rot2(th[i]) @ np.array(res.u_mps)
            if ff is not None:
                w[i] = ff.yaw_rate_rad_s if (feedforward or i == LEADER) else 0.0
                new_shared[i] = (ff.v_mps[0], ff.v_mps[1], math.degrees(ff.yaw_rate_rad_s),
                                 ff.hops)
        shared = new_shared
        p = p + dt * u_world
        th = th + dt * w
        t += dt
        out.append((p.copy(), th.copy()))
    return {"p": np.array([o[0] for o in out]), "th": np.array([o[1] for o in out]),
            "hops": np.array([leads[i].last.hops if leads[i].last else -1 for i in range(n)])}


def _err(p_ned: np.ndarray) -> float:
    return float(formation_error(p_ned[:, ::-1], SHAPE))


def test_relay_rotates_into_own_frame_and_adds_the_rigid_rotation() -> None:
    # source heading 90 deg right of ours: its forward is our right
    v = relay_feedforward(np.array([1.0, 0.0]), 0.0, math.pi / 2, np.array([0.0, 5.0]))
    assert v == pytest.approx([0.0, 1.0], abs=1e-12)
    # yawing clockwise at w, a point 2 m ahead of the centre moves right at 2 w
    assert rotation_velocity(0.1, np.array([2.0, 0.0])) == pytest.approx([0.0, 0.2])
    # we sit 3 m right of a still source yawing at w: we move backwards at 3 w
    v = relay_feedforward(np.zeros(2), 0.1, 0.3, np.array([0.0, -3.0]))
    assert v == pytest.approx([-0.3, 0.0])


def test_invariant_to_each_agents_unknown_heading(gains: bytes) -> None:
    """The same world trajectories whatever heading each agent happens to have."""
    a = _fly(gains, np.zeros(4), (1.0, 0.3, 4.0), 20.0)
    b = _fly(gains, np.array([0.0, 2.1, -1.3, 2.9]), (1.0, 0.3, 4.0), 20.0)
    # the leader's own frame defines the path, so it keeps its heading in both runs
    assert np.max(np.abs(a["p"] - b["p"])) < 1e-6


def test_steady_tracking_of_a_constant_leader_velocity(gains: bytes) -> None:
    heads = np.array([0.4, -1.0, 2.5, 1.2])
    r = _fly(gains, heads, (1.2, 0.0, 0.0), 60.0)
    p = r["p"]
    assert _err(p[0]) > 0.1  # started well off the formation
    late = [_err(x) for x in p[-200:]]
    assert max(late) < 1e-3  # converged while moving and stays
    v = (p[-1] - p[-21]) / (20 * 0.05)  # every agent moves with the leader's velocity
    v_lead = rot2(heads[0]) @ np.array([1.2, 0.0])
    assert np.max(np.abs(v - v_lead)) < 1e-3
    assert float(np.linalg.norm(p[-1, 0] - p[0, 0])) == pytest.approx(1.2 * 60.0, rel=0.01)
    assert list(r["hops"]) == [0, 1, 1, 2]  # vehicle 3 hears it through 1 or 2
    # without the feed-forward the followers lag: a standing error while moving
    lag = _fly(gains, heads, (1.2, 0.0, 0.0), 60.0, feedforward=False)
    assert min(_err(x) for x in lag["p"][-200:]) > 20 * max(late)


def test_turning_the_formation_turns_with_the_leader(gains: bytes) -> None:
    """A constant yaw rate: the formation keeps its shape and its orientation in the
    leader's frame (it turns as one body), every follower yaws with the leader."""
    heads = np.array([0.0, 1.0, -0.5, 2.0])
    settle = _fly(gains, heads, (0.0, 0.0, 0.0), 40.0)
    p0, th0 = settle["p"][-1], settle["th"][-1]
    r = _fly(gains, th0, (1.0, 0.0, 6.0), 60.0, start=p0)
    p, th = r["p"], r["th"]
    assert max(_err(x) for x in p) < 0.01
    turned = th[-1, 0] - th0[0]
    assert turned == pytest.approx(math.radians(6.0) * 60.0, rel=0.01)
    # the direction 0 -> 1 seen in the leader's frame is the same before and after
    def in_leader(pk: np.ndarray, thk: np.ndarray) -> float:
        d = rot2(thk[0]).T @ (pk[1] - pk[0])
        return math.atan2(d[1], d[0])
    assert wrap_pi(in_leader(p[-1], th[-1]) - in_leader(p0, th0)) == pytest.approx(0, abs=0.01)
    # relative headings kept (up to the relay delay: one tick per hop here)
    assert np.allclose(np.diff(th[-1] - th0), 0.0, atol=0.02)
    # the leader's path is the arc its command describes: radius v / w
    chord = float(np.linalg.norm(p[-1, 0] - p0[0]))
    rad = 1.0 / math.radians(6.0)
    assert chord == pytest.approx(2 * rad * abs(math.sin(turned / 2)), rel=0.01)


def test_operator_deadman_and_bad_input() -> None:
    lf = LeadFollow(0, 0)
    assert lf.on_steer(10.0, 1.0, 0.5, 3.0, 1.0)
    v, w = lf.operator(10.9)
    assert list(v) == [1.0, 0.5] and w == pytest.approx(math.radians(3.0))
    v, w = lf.operator(11.1)  # not renewed within valid_s: stop
    assert list(v) == [0.0, 0.0] and w == 0.0
    assert not lf.on_steer(9.0, 2.0, 0.0, 0.0, 1.0)  # older than the last one
    assert not lf.on_steer(12.0, math.nan, 0.0, 0.0, 1.0)
    f = LeadFollow(2, 0)
    assert not f.on_steer(1.0, 1.0, 0.0, 0.0, 1.0)  # only the leader obeys the operator
    assert not f.on_neighbour(2, 1.0, 1.0, 0.0, 0.0, 0)  # from itself
    assert not f.on_neighbour(1, 1.0, math.inf, 0.0, 0.0, 0)
    assert f.on_neighbour(1, 1.0, 1.0, 0.0, 0.0, 0)
    # a neighbour it cannot place, or a stale feed-forward: none
    assert f.command(1.1, {}, {1: 0.0}) is None
    assert f.command(1.1, {1: np.array([1.0, 0.0])}, {1: math.nan}) is None
    assert f.command(5.0, {1: np.array([1.0, 0.0])}, {1: 0.0}) is None
    ff = f.command(1.2, {1: np.array([1.0, 0.0])}, {1: 0.0})
    assert ff is not None and ff.hops == 1 and ff.v_mps == pytest.approx((1.0, 0.0))


# ------------------------------------------------------------------ through the agent core


def _core_team_run(gains: bytes, t_steer: float, steer: tuple[float, float, float],
                   t_end: float) -> dict[str, object]:
    """Four pure :class:`AgentCore` s (the flight code) on a kinematic plane, each with its
    own heading; exact fixes of the sensing neighbours at 2 Hz with relative yaws, the
    feed-forward through the wire codec (``LeadVelocity``), the operator's command to the
    leader from ``t_steer`` on, at 5 Hz. NED metres."""
    from agent.core import AgentCore, CoreConfig
    from agent.types import AgentInputs, Mode, NeighbourFix, Telemetry
    from protocol.messages import LeadVelocity

    n = len(SHAPE)
    fl = FlightConfig(altitude_m=20, max_speed_mps=2.0, safety_radius_m=1.5)
    active = tuple(range(n))
    cores = [AgentCore(i, SHAPE, CoreConfig(flight=fl, leader=LEADER),
                       controller_factory=lambda g, i=i: GainsController(g, active, i, fl))
             for i in range(n)]
    for c in cores:
        assert c.set_gains(gains, 1) is None
    rng = np.random.default_rng(2)
    p = (1.3 * SHAPE @ rot2(0.5).T + rng.normal(0, 0.5, SHAPE.shape))[:, ::-1].copy()
    th = np.array([0.3, -2.0, 1.1, 2.8])
    v = np.zeros((n, 2))

    def tel(i: int, air: bool = True) -> Telemetry:
        return telemetry((v[i, 0], v[i, 1], 0.0), th[i], 20.0, air)

    take_off_and_start(cores, tel)
    t, dt, k = 0.1, 0.1, 0
    bus: dict[int, bytes] = {}
    errs, lead_v = [], []
    while t < t_end:
        wire = dict(bus)
        bus = {}
        w = np.zeros(n)
        u = np.zeros((n, 2))
        for i, c in enumerate(cores):
            fixes = []
            if k % 5 == 0:
                for j in c.controller.neighbours:
                    q = rot2(th[i]).T @ (p[j] - p[i])
                    fixes.append(NeighbourFix(j, (float(q[0]), float(q[1])), t, 0.9,
                                              float(wrap_pi(th[j] - th[i]))))
            lead = tuple((j, t, m.forward_mps, m.right_mps, m.yaw_rate_dps, m.hops)
                         for j, m in ((j, LeadVelocity.decode(b)) for j, b in wire.items())
                         if j in c.controller.neighbours)
            cmd = ((t, *steer, 1.0),) if i == LEADER and t >= t_steer and k % 2 == 0 \
                else ()
            out = c.step(AgentInputs(t_s=t, telemetry=tel(i), fixes=tuple(fixes),
                                     alive=frozenset(active), ground_alive=True,
                                     steer=cmd, lead=lead))
            if out.lead is not None:
                f, r, yr, hops = out.lead
                bus[i] = LeadVelocity(i, k, 0, f, r, yr, hops).encode()
            sp = out.setpoint
            if sp.mode == Mode.VELOCITY:
                u[i] = rot2(th[i]) @ np.array([sp.forward_mps, sp.right_mps])
                w[i] = math.radians(sp.yawspeed_dps)
        v = u
        p = p + dt * u
        th = th + dt * w
        t += dt
        k += 1
        errs.append((t, _err(p)))
        lead_v.append(rot2(th[LEADER]).T @ v[LEADER])
    return {"errs": np.array(errs), "lead_v": np.array(lead_v), "th": th, "p": p}


def test_core_team_follows_the_steered_leader(gains: bytes) -> None:
    """The agent core's wiring: the team forms around the standing leader, then the
    operator steers it ahead and into a turn; the followers keep the formation (error
    under 2 % while moving once the steering started) and yaw with it."""
    steer = (1.0, 0.0, 4.0)
    r = _core_team_run(gains, 40.0, steer, 100.0)
    errs = r["errs"]
    assert isinstance(errs, np.ndarray)
    formed = errs[(errs[:, 0] > 35) & (errs[:, 0] < 40), 1]
    assert np.max(formed) < 0.01
    moving = errs[errs[:, 0] > 50, 1]
    assert np.median(moving) < 0.02 and np.max(moving) < 0.05
    lv = r["lead_v"]
    assert isinstance(lv, np.ndarray)
    assert np.median(lv[-300:, 0]) == pytest.approx(1.0, abs=0.05)  # flies the command
    th = r["th"]
    assert isinstance(th, np.ndarray)
    # every follower turned with the leader (relative headings kept within a few deg)
    start = np.array([0.3, -2.0, 1.1, 2.8])
    turned = th - start
    assert np.max(np.abs(turned - turned[LEADER])) < math.radians(3.0)
