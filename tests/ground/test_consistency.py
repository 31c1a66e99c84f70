"""The ground's consistency rules (pure cores): what the vehicles report against the mission
the ground runs, and what the mission does about each mismatch, within seconds."""

from __future__ import annotations

import math

from ground.consistency import ConsistencyConfig, ConsistencyMonitor
from ground.mission_core import AgentView, GroundConfig, MissionCore
from protocol.messages import AgentPhase, CommandName, MissionPhase

ALL = frozenset({0, 1, 2})


def view(phase: str, t: float, gains: int = 1, alt: float = 20.0, slot: int = -1,
         err: float = math.nan) -> AgentView:
    return AgentView(AgentPhase(phase), err, (), gains, alt, t, (), slot)


def team(phases: dict[int, str] | str, t: float, **kw) -> dict[int, AgentView]:
    if isinstance(phases, str):
        phases = {i: phases for i in range(3)}
    return {i: view(p, t, **kw) for i, p in phases.items()}


def in_formation(n: int = 3, **cfg) -> tuple[MissionCore, float]:
    """A core in the formation phase at t = 2 s (start sent and acknowledged)."""
    core = MissionCore(n, GroundConfig(**cfg))
    core.gains_ready(1, tuple(range(n)))
    every = frozenset(range(n))
    out = core.step(0.0, every, {i: view("ready", 0.0) for i in range(n)})
    acks = tuple((i, out.commands[0].seq, True, "") for i in range(n))
    out = core.step(1.0, every, {i: view("hover", 1.0) for i in range(n)}, acks)
    assert core.phase == MissionPhase.FORMATION
    start = next(c for c in out.commands if c.name == CommandName.START)
    acks = tuple((i, start.seq, True, "") for i in range(n))
    core.step(2.0, every, {i: view("formation", 2.0) for i in range(n)}, acks)
    return core, 2.0


def names(out) -> list[str]:
    return [c.name for c in out.commands]


def test_every_vehicle_landing_without_a_command_ends_the_mission_within_5_s() -> None:
    """The case found by a user: a replayed land put all three down while the ground stayed
    in formation until its 240 s timeout."""
    core, t0 = in_formation()
    t = t0
    while not core.finished and t < t0 + 10.0:
        t += 0.5
        core.step(t, ALL, team("landed", t, alt=0.0))
    assert core.finished and t - t0 <= 5.0, (t, core.phase)
    assert not core.success
    assert "without a ground command" in core.result


def test_a_vehicle_that_never_gets_ready_ends_the_mission_with_the_reason() -> None:
    """Found in the grid9 campaign: vehicle 2's autopilot never answered (its MAVLink port
    got another swarm's traffic), it never reported, and the ground waited 1000 s."""
    core = MissionCore(3, GroundConfig(ready_timeout_s=60.0))
    core.gains_ready(1, (0, 1, 2))
    t = 0.0
    while t < 59.0:
        t += 0.5
        core.step(t, ALL, {0: view("ready", t), 1: view("boot", t)})
    assert core.phase == MissionPhase.WAIT_AGENTS  # still waiting within the limit
    out = core.step(60.5, ALL, {0: view("ready", 60.5), 1: view("boot", 60.5)})
    assert core.finished and core.phase == MissionPhase.ABORTED and not core.success
    assert core.result == "vehicle [1, 2] not ready after 60 s (1: boot, 2: no report)"
    assert CommandName.ABORT in names(out)
    # waiting for the operator's start: the limit counts from the start
    core = MissionCore(3, GroundConfig(ready_timeout_s=60.0, auto_start=False))
    core.gains_ready(1, (0, 1, 2))
    for k in range(1, 400):
        core.step(0.5 * k, ALL, {0: view("ready", 0.5 * k)})
    assert core.phase == MissionPhase.WAIT_AGENTS
    core.step(200.0, ALL, {0: view("ready", 200.0)}, operator=("start",))
    core.step(261.0, ALL, {0: view("ready", 261.0)})
    assert core.phase == MissionPhase.ABORTED


def test_one_vehicle_down_holds_the_rest_or_reforms_without_it() -> None:
    core, t = in_formation()
    out = None
    for k in range(1, 8):
        out = core.step(t + 0.5 * k, ALL, team({0: "formation", 1: "landed", 2: "formation"},
                                               t + 0.5 * k))
        if core.phase != MissionPhase.FORMATION:
            break
    assert core.phase == MissionPhase.HOLD and 1 in core.lost
    assert "hold" in names(out) and 0.5 * k <= 3.0
    # with re-formation allowed (4 vehicles: 3 remain) the ground asks for new gains instead
    core, t = in_formation(4, reform_on_loss=True)
    every = frozenset(range(4))
    redesign = None
    for k in range(1, 8):
        views = {i: view("landed" if i == 3 else "formation", t + 0.5 * k) for i in range(4)}
        out = core.step(t + 0.5 * k, every, views)
        redesign = redesign or out.redesign_for
    assert redesign == (0, 1, 2) and core.phase == MissionPhase.FORMATION


def test_a_silent_vehicle_with_a_live_token_is_lost_after_silent_s() -> None:
    # (the set-up reports once a second: 3 intervals are the 3 s)
    core, t = in_formation(consistency=ConsistencyConfig(silent_s=3.0, silent_reports=3.0))
    lost_at = None
    for k in range(1, 20):
        tk = t + 0.5 * k
        views = team("formation", tk)
        views[2] = view("formation", t)  # vehicle 2 hung at t: token alive, no report
        core.step(tk, ALL, views)
        if 2 in core.lost:
            lost_at = tk
            break
    assert lost_at is not None and 3.0 < lost_at - t <= 3.6
    assert core.phase == MissionPhase.HOLD


def test_silence_counts_in_report_intervals_when_they_are_spaced_out() -> None:
    # a simulation at a third of real time: reports every 1.5 s of the ground's wall clock
    core, t = in_formation(consistency=ConsistencyConfig(silent_s=3.0, silent_reports=6.0))
    for k in range(1, 9):
        tk = t + 1.5 * k
        core.step(tk, ALL, team("formation", tk))
    t = tk
    assert 7.0 < core.monitor.silent_after_s(2) <= 9.0
    for dt in (2.0, 4.0, 6.0):  # 4 s without a report: not yet silent
        views = team("formation", t + dt)
        views[2] = view("formation", t)
        core.step(t + dt, ALL, views)
    assert 2 not in core.lost
    views[2] = view("formation", t)
    core.step(t + 9.5, ALL, {**team("formation", t + 9.5), 2: view("formation", t)})
    assert 2 in core.lost


def test_a_late_report_inside_the_grace_time_changes_nothing() -> None:
    core, t = in_formation()
    core.step(t + 0.5, ALL, team({0: "formation", 1: "hover", 2: "formation"}, t + 0.5))
    core.step(t + 1.0, ALL, team({0: "formation", 1: "landing", 2: "formation"}, t + 1.0))
    out = core.step(t + 1.5, ALL, team("formation", t + 1.5))
    assert core.phase == MissionPhase.FORMATION and not core.lost and not out.commands


def test_stuck_in_takeoff_lands_with_the_reason() -> None:
    core = MissionCore(3, GroundConfig(consistency=ConsistencyConfig(stuck_takeoff_s=10.0)))
    core.gains_ready(1, (0, 1, 2))
    core.step(0.0, ALL, team("ready", 0.0, alt=0.0))
    assert core.phase == MissionPhase.TAKEOFF
    t = 0.0
    out = None
    while core.phase == MissionPhase.TAKEOFF and t < 30:
        t += 1.0
        alts = {0: min(t, 20.0), 1: min(t, 20.0), 2: 1.2}  # vehicle 2 stays at 1.2 m
        views = {i: view("climb", t, alt=a) for i, a in alts.items()}
        out = core.step(t, ALL, views)
    assert core.phase == MissionPhase.LANDING and "land" in names(out)
    assert core.result == "vehicle [2] stuck in takeoff" and 10.0 <= t <= 12.0


def test_a_hovering_vehicle_gets_start_again_then_is_dropped() -> None:
    core, t = in_formation(idle_restarts=2)
    starts = 0
    for k in range(1, 40):
        tk = t + 0.5 * k
        out = core.step(tk, ALL, team({0: "formation", 1: "formation", 2: "hover"}, tk))
        acks = tuple((i, c.seq, True, "") for c in out.commands for i in range(3))
        if acks:
            core.step(tk + 0.01, ALL, team({0: "formation", 1: "formation", 2: "hover"}, tk),
                      acks)
        starts += names(out).count(CommandName.START)
        if 2 in core.lost:
            break
    assert starts >= 2 and 2 in core.lost
    assert core.phase == MissionPhase.HOLD


def test_other_gains_version_and_slot_conflicts() -> None:
    core, t = in_formation()
    for k in range(1, 8):
        tk = t + 0.5 * k
        views = team("formation", tk)
        views[0] = view("formation", tk, gains=7)
        core.step(tk, ALL, views)
    assert 0 in core.lost and core.phase == MissionPhase.HOLD
    core, t = in_formation()
    for k in range(1, 8):
        tk = t + 0.5 * k
        views = {0: view("formation", tk, slot=0), 1: view("formation", tk, slot=2),
                 2: view("formation", tk, slot=2)}
        core.step(tk, ALL, views)
    assert core.phase == MissionPhase.HOLD and core.result.startswith("slot map conflict")


def test_restarted_ground_resumes_a_mission_in_flight() -> None:
    # every vehicle flies formation on the gains the (re)started ground designs again
    core = MissionCore(3)
    core.gains_ready(1, (0, 1, 2))
    outs = [core.step(t, ALL, team("formation", t)) for t in (0.0, 1.0, 2.0, 2.5)]
    assert core.phase == MissionPhase.FORMATION and core.resumed
    assert all(CommandName.TAKEOFF not in names(o) for o in outs)
    # hovering vehicles: no takeoff again, the formation is started
    core = MissionCore(3)
    core.gains_ready(1, (0, 1, 2))
    outs = [core.step(t, ALL, team("hover", t)) for t in (0.0, 1.0, 2.0, 2.5, 3.0)]
    sent = [n for o in outs for n in names(o)]
    assert CommandName.TAKEOFF not in sent and CommandName.START in sent
    # another gains version in the air: hold, do not fly gains the ground does not have
    core = MissionCore(3)
    core.gains_ready(1, (0, 1, 2))
    outs = [core.step(t, ALL, team("formation", t, gains=4)) for t in (0.0, 1.0, 2.0, 2.5)]
    assert core.phase == MissionPhase.HOLD and any(CommandName.HOLD in names(o) for o in outs)
    # part of the team on the ground, part in the air: bring everybody down
    core = MissionCore(3)
    core.gains_ready(1, (0, 1, 2))
    mixed = {0: "formation", 1: "ready", 2: "formation"}
    outs = [core.step(t, ALL, team(mixed, t)) for t in (0.0, 1.0, 2.0, 2.5)]
    assert core.phase == MissionPhase.LANDING and "partly airborne" in core.result
    # a vehicle gone before the restart (no token, no report): the rest hold, then land
    core = MissionCore(3)
    core.gains_ready(1, (0, 1, 2))
    two = frozenset({0, 2})
    outs = [core.step(t, two, {i: v for i, v in team("formation", t).items() if i != 1})
            for t in (0.0, 1.0, 2.0, 2.5)]
    assert core.phase == MissionPhase.HOLD and core.lost == {1}
    assert "vehicle [1] lost" in core.result and any(CommandName.HOLD in names(o) for o in outs)
    assert all(CommandName.TAKEOFF not in names(o) for o in outs)
    for t in (3.0, 8.0, 9.0):
        core.step(t, two, {i: v for i, v in team("landed", t).items() if i != 1})
    assert core.finished


def test_monitor_reports_only_after_grace_and_forgets_resolved_mismatches() -> None:
    mon = ConsistencyMonitor(ConsistencyConfig(grace_s=2.0))
    args = dict(participants=(0, 1, 2), alive=ALL, gains_version=1, land_commanded=False,
                start_acked=True, team_size=3)
    views = team({0: "formation", 1: "landed", 2: "formation"}, 0.0)
    assert mon.check(0.0, MissionPhase.FORMATION, views=views, **args) == []
    views = team({0: "formation", 1: "landed", 2: "formation"}, 1.9)
    assert mon.check(1.9, MissionPhase.FORMATION, views=views, **args) == []
    views = team({0: "formation", 1: "landed", 2: "formation"}, 2.0)
    (m,) = mon.check(2.0, MissionPhase.FORMATION, views=views, **args)
    assert (m.vehicle, m.kind, m.since_s) == (1, "landed", 0.0)
    assert mon.check(2.5, MissionPhase.FORMATION, views=team("formation", 2.5), **args) == []
    assert not mon.first_seen
    # a commanded landing is not a mismatch
    views = team("landing", 3.0)
    assert mon.check(9.0, MissionPhase.HOLD, views=views,
                     **{**args, "land_commanded": True, "alive": frozenset()}) == []


def test_agents_slow_to_report_before_takeoff_are_not_lost() -> None:
    """Found by the wheel demo: agents compiling their vision kernels on a fresh install
    report rarely during boot; the ground must wait for them, not drop them."""
    core = MissionCore(3)
    core.gains_ready(1, (0, 1, 2))
    for t in (0.0, 5.0, 30.0, 120.0):
        core.step(t, ALL, team("boot", 0.0, alt=0.0))  # last report long ago
    assert not core.lost and core.phase == MissionPhase.WAIT_AGENTS
    out = core.step(121.0, ALL, team("ready", 121.0, alt=0.0))
    assert CommandName.TAKEOFF in names(out) and core.phase == MissionPhase.TAKEOFF


def test_no_verdict_while_a_participant_reports_a_failsafe() -> None:
    """Estimates that look converged are not trusted while a vehicle says its own flight is
    not normal (here its MAVLink is lost: PX4 holds it wherever the cut left it)."""
    core, t = in_formation(converge_hold_s=2.0)
    for k in range(1, 21):
        views = team("formation", t + 0.5 * k, err=0.01)
        views[0] = AgentView(AgentPhase.FORMATION, 0.01, ("mavlink_lost",), 1, 20.0,
                             t + 0.5 * k)
        core.step(t + 0.5 * k, ALL, views)
    assert core.phase == MissionPhase.FORMATION and not core.converged
    t += 10.0
    held_at = None
    for k in range(1, 10):  # the failsafe cleared: the verdict comes a hold window later
        core.step(t + 0.5 * k, ALL, team("formation", t + 0.5 * k, err=0.01))
        if held_at is None and core.phase == MissionPhase.HOLD:
            held_at = 0.5 * k
    assert core.phase == MissionPhase.HOLD and core.converged
    # the window's figures all come after the failsafe (not the ones reported beside it)
    assert held_at is not None and 2.0 <= held_at <= 3.0, held_at


def hold_after_verdict(**cfg) -> tuple[MissionCore, float]:
    core, t = in_formation(converge_hold_s=2.0, **cfg)
    while core.phase != MissionPhase.HOLD:
        t += 0.5
        core.step(t, ALL, team("formation", t, err=0.01))
        assert t < 10.0
    return core, t


def test_a_failsafe_in_hold_withdraws_the_verdict_and_the_team_forms_again() -> None:
    core, t = hold_after_verdict()
    out = None
    for k in range(1, 5):  # 2 s of hold, vehicle 2 reports mavlink_lost from the start
        views = team("hover", t + 0.5 * k, err=0.01)
        views[2] = AgentView(AgentPhase.HOVER, 0.01, ("mavlink_lost",), 1, 20.0, t + 0.5 * k)
        out = core.step(t + 0.5 * k, ALL, views)
        if core.phase != MissionPhase.HOLD:
            break
    assert core.phase == MissionPhase.FORMATION and 0.5 * k <= 1.5
    assert not core.converged and core.reforms == 1
    assert CommandName.START in names(out)
    assert any("vehicle 2: mavlink_lost" in e for e in out.events)


def test_an_operator_hold_is_kept_however_far_the_team_is_from_its_shape() -> None:
    """Found by the dashboard test: the operator's hold, given before the team converged
    (team error 70 %), was read as a verdict's hold gone bad and the team formed again."""
    core, t = in_formation(converge_hold_s=2.0, hold_after_converged_s=60.0)
    core.step(t + 0.5, ALL, team("formation", t + 0.5, err=0.7), operator=("hold",))
    assert core.phase == MissionPhase.HOLD and core.result == "held by operator"
    for k in range(2, 12):  # 5 s far from the shape, and a 2 s failsafe in the middle
        views = team("hover", t + 0.5 * k, err=0.7)
        if 6 <= k < 10:
            views[1] = AgentView(AgentPhase.HOVER, 0.7, ("mavlink_lost",), 1, 20.0,
                                 t + 0.5 * k)
        out = core.step(t + 0.5 * k, ALL, views)
        assert CommandName.START not in names(out)
    assert core.phase == MissionPhase.HOLD and core.reforms == 0 and not core.converged


def test_repeated_disturbances_land_the_team_with_the_reason() -> None:
    core, t = hold_after_verdict(max_reforms=1)
    for _ in range(2):
        while core.phase == MissionPhase.FORMATION:
            t += 0.5
            core.step(t, ALL, team("formation", t, err=0.01))
        while core.phase == MissionPhase.HOLD:
            t += 0.5
            views = team("hover", t, err=0.01)
            views[1] = AgentView(AgentPhase.HOVER, 0.01, ("px4_takeover",), 1, 20.0, t)
            core.step(t, ALL, views)
    assert core.phase == MissionPhase.LANDING
    assert core.result.startswith("formation disturbed in hold (vehicle 1: px4_takeover")


def test_a_team_figure_drifting_in_hold_withdraws_the_verdict() -> None:
    """The team's own estimates show the formation coming apart while it holds."""
    import numpy as np

    from tests.ground.test_ground_core import grid_in_formation, team_views
    core, shape = grid_in_formation()
    every = frozenset(range(9))
    t = 0.0
    while core.phase == MissionPhase.FORMATION and t < 10.0:
        t += 0.1
        core.step(t, every, team_views(shape + 30.0, np.zeros(9), 0.05, seed=int(t * 10), t=t,
                                       local_error=0.01))
    assert core.phase == MissionPhase.HOLD
    t_hold = t
    d = np.random.default_rng(1).normal(0, 1.0, shape.shape)
    while core.phase == MissionPhase.HOLD and t < t_hold + 5.0:
        t += 0.1
        drift = min(1.0, (t - t_hold) / 2.0) * 1.5  # a vehicle-scale distortion over 2 s
        core.step(t, every, team_views(shape + 30.0 + drift * d, np.zeros(9), 0.05,
                                       seed=int(t * 10), t=t, phase="hover",
                                       local_error=0.01))
    assert core.phase == MissionPhase.FORMATION and core.reforms == 1
    # a steady hold is not disturbed
    core2, _ = grid_in_formation()
    t = 0.0
    while not core2.finished and t < 30.0:
        t += 0.1
        ph = "formation" if core2.phase == MissionPhase.FORMATION else "hover"
        core2.step(t, every, team_views(shape + 30.0, np.zeros(9), 0.05, seed=int(t * 10),
                                        t=t, phase=ph, local_error=0.01))
        if core2.phase == MissionPhase.LANDING:
            break
    assert core2.phase == MissionPhase.LANDING and core2.reforms == 0


def test_every_participant_silent_at_once_is_not_a_loss() -> None:
    """A stalled simulator stops the agents' clocks and with them their reports, all at
    once: the ground waits instead of counting the whole team lost; one silent vehicle
    among reporting ones is still lost."""
    core, t = in_formation()
    last = t
    events = []
    for k in range(1, 15):  # 7 s without any report, tokens alive
        events += core.step(t + 0.5 * k, ALL, team("formation", last)).events
    assert not core.lost and core.phase == MissionPhase.FORMATION
    assert core.monitor.all_silent and any("silent at once" in e for e in events)
    t += 7.0
    core.step(t, ALL, team("formation", t, err=0.01))  # the world runs again, converged
    assert not core.monitor.all_silent and not core.lost
    t0 = t
    while core.phase == MissionPhase.FORMATION and t < t0 + 10.0:
        t += 0.5
        core.step(t, ALL, team("formation", t, err=0.01))
    # the verdict waits a full settle window after the gap (its figures all after it)
    assert core.phase == MissionPhase.HOLD and t - t0 >= core.cfg.converge_hold_s, t - t0
    core, t = in_formation()
    for k in range(1, 17):  # later, only vehicle 1 goes quiet (its cadence: 1 s, so 6 s)
        views = team("formation", t + 0.5 * k)
        views[1] = view("formation", t)
        core.step(t + 0.5 * k, ALL, views)
    assert core.lost == {1}


def test_reports_stopping_together_are_no_loss_whatever_each_vehicle_s_limit() -> None:
    """Found by the campaign (sim_stall during formation): the reports of all three stopped
    within 0.2 s, but vehicle 1's limit (6 of its shorter report intervals) ran out first
    and it alone was counted lost while the others were not yet past theirs."""
    mon = ConsistencyMonitor(ConsistencyConfig(silent_s=3.0, silent_reports=6.0))
    every = (0, 1, 2)
    period = {0: 0.6, 1: 0.5, 2: 0.65}  # limits 3.6, 3.0, 3.9 s
    for k in range(40):
        t = 0.05 * k * 10
        views = {i: view("formation", round(t / p) * p) for i, p in period.items()}
        mon.check(t, MissionPhase.FORMATION, every, ALL, views, 1, False, True, 3)
    assert mon.silent_after_s(1) < mon.silent_after_s(0) < mon.silent_after_s(2)
    stop = {0: 19.8, 1: 19.9, 2: 19.7}  # the stall: last reports within 0.2 s
    frozen = {i: view("formation", s) for i, s in stop.items()}
    kinds = set()
    for k in range(1, 80):  # 8 s stalled, the ground checking every 0.1 s
        out = mon.check(20.0 + 0.1 * k, MissionPhase.FORMATION, every, ALL, frozen, 1, False,
                        True, 3)
        kinds |= {m.kind for m in out}
    assert "silent" not in kinds and mon.all_silent
    # the world runs again: vehicle 0 reports first; the others' first reports come a
    # report interval later, which is no silence of theirs (found by the campaign too)
    for k in range(1, 8):
        t = 28.0 + 0.1 * k
        views = {**frozen, 0: view("formation", t)}
        out = mon.check(t, MissionPhase.FORMATION, every, ALL, views, 1, False, True, 3)
        assert not any(m.kind == "silent" for m in out), (t, out)
    # one vehicle quiet while the others report is still silent after its own limit
    for k in range(1, 60):
        t = 28.7 + 0.1 * k
        views = {i: view("formation", t) for i in (0, 2)}
        views[1] = view("formation", 28.7)
        out = mon.check(t, MissionPhase.FORMATION, every, ALL, views, 1, False, True, 3)
        if any(m.kind == "silent" for m in out):
            break
    assert [m.vehicle for m in out if m.kind == "silent"] == [1]
    assert 3.0 < t - 28.7 <= 3.2
