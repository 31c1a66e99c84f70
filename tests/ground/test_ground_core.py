"""Ground mission state machine (pure core, time passed in) and ground wire messages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deploy.report import true_relative_level
from ground.consistency import ConsistencyConfig
from ground.mission_core import AgentView, GroundConfig, MissionCore, team_formation_error
from protocol.errors import DecodeError
from protocol.formation import formation_error
from protocol.messages import GainsReply, GroundStatus, MissionPhase

ALL = frozenset({0, 1, 2})


def views(phase: str, err: float = math.nan, t: float = 0.0, gains: int = 1) -> dict:
    return {i: AgentView(phase, err, (), gains, 20.0, t) for i in range(3)}


def run_to(core: MissionCore, t: float, phase: str, err: float = math.nan, alive=ALL,
           acks=()):
    out = core.step(t, alive, views(phase, err, t, core.gains_version), acks)
    return out


def test_nominal_mission() -> None:
    core = MissionCore(3, GroundConfig(converge_hold_s=2.0, hold_after_converged_s=1.0))
    out = run_to(core, 0.0, "ready")
    assert core.phase == MissionPhase.WAIT_AGENTS and not out.commands  # no gains yet
    core.gains_ready(1, (0, 1, 2))
    out = run_to(core, 0.1, "ready")
    assert [c.name for c in out.commands] == ["takeoff"]
    # every agent acks; no more resends
    acks = tuple((i, out.commands[0].seq, True, "") for i in range(3))
    out = run_to(core, 1.5, "climb", acks=acks)
    assert not out.commands and core.phase == MissionPhase.TAKEOFF
    out = run_to(core, 10.0, "hover")
    assert [c.name for c in out.commands] == ["start"] and core.altitude_at_s == 10.0
    for k, e in enumerate((0.2, 0.2, 0.2, 0.04)):  # reports every 0.5 s
        run_to(core, 10.5 + 0.5 * k, "formation", e)
    assert core.phase == MissionPhase.FORMATION  # median of the last 2 s still 0.2
    run_to(core, 12.5, "formation", 0.04)
    run_to(core, 13.0, "formation", 0.04)
    # the window's median passes, but its older half is still falling: not settled yet
    assert core.phase == MissionPhase.FORMATION
    out = run_to(core, 13.5, "formation", 0.3)  # one noisy figure does not matter
    assert core.phase == MissionPhase.HOLD and core.converged and core.converged_at_s == 11.5
    assert "hold" in [c.name for c in out.commands]
    out = run_to(core, 16.5, "hover")
    assert "land" in [c.name for c in out.commands]
    run_to(core, 30.0, "landed")
    assert core.phase == MissionPhase.DONE and core.success


def test_resend_until_acked() -> None:
    core = MissionCore(3, GroundConfig(resend_s=1.0))
    core.gains_ready(1, (0, 1, 2))
    out = run_to(core, 0.0, "ready")
    seq = out.commands[0].seq
    out = run_to(core, 1.1, "ready", acks=((0, seq, True, ""),))
    assert [c.seq for c in out.commands] == [seq]  # resent for 1 and 2
    out = run_to(core, 2.2, "ready", acks=((1, seq, True, ""), (2, seq, False, "no")))
    assert not out.commands


def test_wait_for_all_alive_and_gains_version() -> None:
    core = MissionCore(3)
    core.gains_ready(2, (0, 1, 2))
    out = core.step(0.0, frozenset({0, 1}), views("ready", gains=2))
    assert not out.commands
    out = core.step(0.1, ALL, views("ready", gains=1))  # old gains on the agents
    assert not out.commands
    out = core.step(0.2, ALL, views("ready", gains=2))
    assert out.commands


def test_lost_agent_holds_then_lands_by_default() -> None:
    core = MissionCore(3, GroundConfig(hold_after_converged_s=2.0))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    run_to(core, 5.0, "hover")
    out = core.step(6.0, frozenset({0, 1}), views("formation", 0.3, 6.0))
    assert out.redesign_for is None and [c.name for c in out.commands][-1] == "hold"
    assert core.phase == MissionPhase.HOLD
    out = core.step(8.5, frozenset({0, 1}), views("hover", math.nan, 8.5))
    assert "land" in [c.name for c in out.commands]
    core.step(20.0, frozenset({0, 1}), views("landed", math.nan, 20.0))
    assert core.phase == MissionPhase.DONE and not core.success and "lost" in core.result


def test_lost_agent_triggers_redesign_and_restart() -> None:
    core = MissionCore(4, GroundConfig(reform_on_loss=True))
    core.gains_ready(1, (0, 1, 2, 3))
    every = frozenset(range(4))

    def v4(phase, err=math.nan, t=0.0, gains=1, ids=range(4)):
        return {i: AgentView(phase, err, (), gains, 20.0, t) for i in ids}

    core.step(0.0, every, v4("ready"))
    core.step(5.0, every, v4("hover", t=5.0))
    assert core.phase == MissionPhase.FORMATION
    out = core.step(6.0, frozenset({0, 1, 2}), v4("formation", 0.3, 6.0))
    assert out.redesign_for == (0, 1, 2) and any("vehicle 3 lost" in e for e in out.events)
    core.gains_ready(2, (0, 1, 2))
    out = core.step(7.0, frozenset({0, 1, 2}), v4("hover", t=7.0, gains=2, ids=range(3)))
    assert "start" in [c.name for c in out.commands]


def test_operator_abort_and_unknown() -> None:
    core = MissionCore(3, GroundConfig(auto_start=False))
    core.gains_ready(1, (0, 1, 2))
    out = run_to(core, 0.0, "ready")
    assert not out.commands  # waits for the operator
    out = core.step(0.1, ALL, views("ready"), (), ("start",))
    assert [c.name for c in out.commands] == ["takeoff"]
    out = core.step(0.2, ALL, views("climb"), (), ("dance",))
    assert any("unknown command" in e for e in out.events)
    out = core.step(0.3, ALL, views("climb"), (), ("abort",))
    assert [c.name for c in out.commands] == ["abort"] and core.phase == MissionPhase.LANDING
    run_to(core, 5.0, "landed")
    assert core.phase == MissionPhase.DONE and not core.success


def test_formation_timeout_lands_unsuccessfully() -> None:
    core = MissionCore(3, GroundConfig(formation_timeout_s=10))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    run_to(core, 1.0, "hover")
    out = run_to(core, 12.0, "formation", 0.5)
    assert "land" in [c.name for c in out.commands]
    run_to(core, 20.0, "landed")
    assert core.phase == MissionPhase.DONE and not core.success
    assert core.result == "formation timeout"


def test_ground_messages_round_trip_and_reject() -> None:
    st = GroundStatus(5, 9, 1000, "formation", 2, (0, 1))
    assert GroundStatus.decode(st.encode()) == st
    gr = GainsReply(1, 2, (0, 1, 2), b"x" * 300)
    assert GainsReply.decode(gr.encode()) == gr
    for junk in (b"", b"\x93\x15\x01\x00", st.encode()[:-1], gr.encode()):
        with pytest.raises(DecodeError):
            GroundStatus.decode(junk)


# --------------------------------------------------------------------------- team criterion

GRID = [[0, 0], [6, 0], [12, 0], [0, 6], [6, 6], [12, 6], [0, 12], [6, 12], [12, 12]]
GRID_EDGES = [(0, 1), (1, 2), (3, 4), (4, 5), (6, 7), (7, 8), (0, 3), (3, 6), (1, 4), (4, 7),
              (2, 5), (5, 8), (0, 4), (1, 5), (3, 7), (4, 8)]


def team_views(pos_enu, yaw_ned, noise_m=0.0, seed=0, phase="formation", t=0.0,
               local_error=0.2, edges=GRID_EDGES) -> dict:
    """Each agent reports its graph neighbours in its level frame, as the agents do."""
    rng = np.random.default_rng(seed)
    nbs: dict[int, list] = {i: [] for i in range(len(pos_enu))}
    for a, b in edges:
        for i, j in ((a, b), (b, a)):
            q = true_relative_level(np.r_[pos_enu[i], 0.0], yaw_ned[i], np.r_[pos_enu[j], 0.0])
            q = q + rng.normal(0, noise_m, 2)
            psi = math.remainder(yaw_ned[j] - yaw_ned[i], 2 * math.pi)
            nbs[i].append((j, 0.5, 0.8, float(q[0]), float(q[1]), psi))
    return {i: AgentView(phase, local_error, (), 1, 40.0, t, tuple(v)) for i, v in nbs.items()}


def test_team_error_from_relative_estimates_matches_the_truth_metric() -> None:
    rng = np.random.default_rng(4)
    shape = np.array(GRID, float)
    ids = tuple(range(9))
    for k in range(5):
        pos = shape * 0.9 + rng.normal(0, 1.0, shape.shape) + 30.0
        yaw = rng.uniform(-3, 3, 9)  # headings differ: the relative yaws tie the frames
        exact = team_formation_error(team_views(pos, yaw, seed=k), shape, ids)
        assert abs(exact - formation_error(pos, shape)) < 1e-6
        noisy = team_formation_error(team_views(pos, yaw, 0.3, seed=k), shape, ids)
        assert abs(noisy - formation_error(pos, shape)) < 0.03
    # a vehicle nobody reports: the estimates do not connect the team
    cut = [e for e in GRID_EDGES if 8 not in e]
    assert math.isnan(team_formation_error(team_views(shape, np.zeros(9), edges=cut), shape,
                                           ids))


def grid_in_formation(**cfg) -> tuple[MissionCore, np.ndarray]:
    """A 9-vehicle core (the :data:`GRID` shape, 2 s hold window) flying formation with
    gains v1; the shape as an array."""
    shape = np.array(GRID, float)
    core = MissionCore(9, GroundConfig(**{"converge_hold_s": 2.0, "shape": shape, **cfg}))
    core.gains_ready(1, tuple(range(9)))
    core.phase, core.gains_version = MissionPhase.FORMATION, 1
    return core, shape


def test_team_criterion_converges_on_the_team_figure_not_the_noisier_local_ones() -> None:
    core, shape = grid_in_formation()
    alive = frozenset(range(9))
    off = shape + np.random.default_rng(1).normal(0, 1.5, shape.shape)  # ~15 % off
    for k in range(30):
        core.step(k * 0.1, alive, team_views(off, np.zeros(9), 0.2, seed=k, t=k * 0.1,
                                             local_error=0.01))
    assert core.phase == MissionPhase.FORMATION and core.team_error > 0.05
    # in shape, with noisy estimates whose per-agent figures (0.07) exceed the threshold
    for k in range(30, 60):
        core.step(k * 0.1, alive, team_views(shape, np.zeros(9), 0.2, seed=k, t=k * 0.1,
                                             local_error=0.07))
    assert core.phase == MissionPhase.HOLD and core.converged


def test_takeoff_timeout_lands_with_the_reason() -> None:
    core = MissionCore(3, GroundConfig(takeoff_timeout_s=20.0))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    assert core.phase == MissionPhase.TAKEOFF
    out = run_to(core, 19.9, "climb")  # still inside the window
    assert core.phase == MissionPhase.TAKEOFF and "land" not in [c.name for c in out.commands]
    out = run_to(core, 20.1, "climb")
    assert "land" in [c.name for c in out.commands] and core.phase == MissionPhase.LANDING
    assert core.result == "takeoff timeout"
    run_to(core, 30.0, "landed")
    assert core.phase == MissionPhase.DONE and not core.success


def test_landing_timeout_ends_the_mission_when_vehicles_never_report_landed() -> None:
    core = MissionCore(3, GroundConfig(formation_timeout_s=5.0, landing_timeout_s=30.0))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    run_to(core, 1.0, "hover")
    run_to(core, 7.0, "formation", 0.5)  # formation timeout: land
    assert core.phase == MissionPhase.LANDING
    out = run_to(core, 36.9, "landing")
    assert core.phase == MissionPhase.LANDING
    out = run_to(core, 37.1, "landing")
    assert core.phase == MissionPhase.DONE and not core.success
    assert any("landing timeout" in e for e in out.events)


def test_unacked_command_is_resent_until_the_ack_timeout_then_dropped() -> None:
    core = MissionCore(3, GroundConfig(resend_s=1.0, ack_timeout_s=4.0))
    core.gains_ready(1, (0, 1, 2))
    out = run_to(core, 0.0, "ready")
    seq = out.commands[0].seq
    acks = ((0, seq, True, ""), (1, seq, True, ""))  # vehicle 2 never answers
    resent = []
    for k in range(1, 8):
        out = run_to(core, float(k), "climb", acks=acks if k == 1 else ())
        resent.append([c.seq for c in out.commands if c.seq == seq])
        if any("no ack" in e for e in out.events):
            assert "[2]" in next(e for e in out.events if "no ack" in e)
            assert k == 5  # first step past 4 s after the first send
            break
    else:
        raise AssertionError("the ack timeout never fired")
    assert resent[:4] == [[seq]] * 4 and resent[4] == []
    out = run_to(core, 6.0, "climb")
    assert not [c for c in out.commands if c.seq == seq]  # dropped for good


def test_stale_reports_do_not_count_towards_convergence() -> None:
    core = MissionCore(3, GroundConfig(converge_hold_s=5.0, report_timeout_s=1.0,
                                       consistency=ConsistencyConfig(silent_s=10.0)))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    run_to(core, 1.0, "hover")
    for t in (2.0, 3.0):
        core.step(t, ALL, views("formation", 0.01, t, 1))
    # reports stop arriving (last seen at 3.0 s): two good figures inside the 5 s window,
    # but older than the report timeout, must not converge the mission
    for t in (6.5, 7.0):
        core.step(t, ALL, views("formation", 0.01, 3.0, 1))
    assert core.phase == MissionPhase.FORMATION and not core.converged
    core.step(7.2, ALL, views("formation", 0.01, 7.2, 1))  # fresh again
    assert core.converged and core.phase == MissionPhase.HOLD


def test_lost_agent_back_within_the_rejoin_window_resumes_the_formation() -> None:
    """A healed partition (issue 13): with ``rejoin_s`` the team holds while a vehicle is
    lost and resumes the formation once it reports again; past the window it lands."""
    core = MissionCore(3, GroundConfig(hold_after_converged_s=2.0, rejoin_s=10.0))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    run_to(core, 5.0, "hover")
    core.step(6.0, frozenset({0, 1}), views("formation", 0.3, 6.0))
    assert core.phase == MissionPhase.HOLD
    out = core.step(9.0, frozenset({0, 1}), views("hover", math.nan, 9.0))
    assert "land" not in [c.name for c in out.commands]  # hold beyond hold_after_converged
    out = core.step(11.0, ALL, views("hover", math.nan, 11.0))
    assert core.phase == MissionPhase.FORMATION and core.lost == set()
    assert "start" in [c.name for c in out.commands]
    assert any("back" in e for e in out.events)
    # lost again and never back: lands when the window ends
    core.step(12.0, frozenset({0, 1}), views("formation", 0.3, 12.0))
    assert core.phase == MissionPhase.HOLD
    core.step(21.0, frozenset({0, 1}), views("hover", math.nan, 21.0))
    assert core.phase == MissionPhase.HOLD
    out = core.step(23.0, frozenset({0, 1}), views("hover", math.nan, 23.0))
    assert "land" in [c.name for c in out.commands]


def test_lost_agent_back_while_the_team_lands_is_landed_too() -> None:
    core = MissionCore(3, GroundConfig(hold_after_converged_s=2.0, rejoin_s=10.0))
    core.gains_ready(1, (0, 1, 2))
    run_to(core, 0.0, "ready")
    run_to(core, 5.0, "hover")
    core.step(6.0, frozenset({0, 1}), views("formation", 0.3, 6.0))
    core.step(17.0, frozenset({0, 1}), views("hover", math.nan, 17.0))
    assert core.phase == MissionPhase.LANDING
    out = core.step(18.0, ALL, views("hover", math.nan, 18.0))
    assert "land" in [c.name for c in out.commands] and core.lost == set()
