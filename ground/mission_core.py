"""The ground station's mission state machine: pure (time passed in, no I/O).

:class:`MissionCore` watches which agents are alive and what their reports say, issues
mission commands (takeoff, start, hold, land, abort) and resends each until every
participating agent acknowledged it, decides convergence from the agents' own estimates
(the ground station has no ground truth), and asks for a gain redesign when a participant
is lost in flight. The Zenoh shell around it is ``ground.station.GroundStation``.

Convergence criterion. With ``GroundConfig.shape`` set (the shell sets it from the mission),
the ground assembles the team's formation from the agents' reported relative estimates
(:func:`team_formation_error`: headings from the reported relative yaws, positions by least
squares over every reported edge) and applies the *same* metric
(``protocol.formation.formation_error``) and threshold the evaluation applies to the truth;
converged when its median over the hold window plus the verdict margin
(``ground.verdict.verdict_margin``) is below the threshold, and so is the window's robust trend line
at both ends (``ground.verdict.window_settled``: settled, not still falling through it), while every
participant flies formation with the current gains. Without a shape (or without enough
estimates) it falls back to each agent's own local error figure (every agent's median below
the threshold), which is stricter: a neighbourhood is smaller than the team, so the same
estimate noise is a larger fraction of it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ground.consistency import ConsistencyConfig, ConsistencyMonitor, Mismatch
from ground.verdict import window_settled
from protocol.formation import formation_error
from protocol.geometry import wrap_pi
from protocol.messages import AgentPhase, CommandName, MissionPhase


@dataclass(frozen=True)
class AgentView:
    """What the ground knows about one agent, from its latest report
    (``protocol.messages.AgentReport``) received at ``seen_s`` (the core's clock, s)."""

    phase: AgentPhase
    local_error: float  # the agent's own neighbourhood formation error; NaN when unknown
    failsafes: tuple[str, ...] = ()
    gains_version: int = 0
    altitude_m: float = float("nan")
    seen_s: float = 0.0
    #: the agent's estimates ``(id, age_s, quality, x_m, y_m, relative_yaw_rad)`` in its
    #: level frame (x forward, y right); relative yaw NaN when unknown
    neighbours: tuple[tuple[int, float, float, float, float, float], ...] = ()
    slot: int = -1  # formation slot the agent flies (gridlock swaps change it); -1 unknown


def team_formation_error(views: Mapping[int, AgentView], shape: ArrayLike,
                         ids: tuple[int, ...], max_age_s: float = 3.0) -> float:
    """The team's formation error (``protocol.formation``) of :func:`team_layout`'s
    positions against ``shape`` rows ``ids``; NaN when the estimates do not connect ``ids``
    (details: :func:`team_layout`)."""
    xy_enu = team_layout(views, ids, max_age_s)
    if xy_enu is None:
        return float("nan")
    return float(formation_error(xy_enu, np.asarray(shape, float)[list(ids), :2]))


def team_layout(views: Mapping[int, AgentView], ids: tuple[int, ...], max_age_s: float = 3.0
                ) -> np.ndarray | None:
    """``(len(ids), 2)`` horizontal positions (metres, ENU-like x-y, ``ids[0]`` at the
    origin and heading 0) of the team solved from the agents' relative estimates only (no
    positions, no truth); None when the estimates do not connect ``ids``.

    Headings: ``yaw_j - yaw_i`` per reported edge (relative
    yaw), least squares on a tree start (``ids[0]`` at 0). Positions:
    ``p_j - p_i = R(yaw_i) q_ij`` (level -> a common NED-like frame) for every reported
    ``q_ij`` fresher than ``max_age_s`` (s), weighted by its quality, least squares with
    ``p[ids[0]] = 0``. :func:`team_formation_error` compares them (as ENU x-y) with the
    desired shape: the figure the evaluation computes from the truth.
    """
    ids = tuple(ids)
    idx = {v: k for k, v in enumerate(ids)}
    n = len(ids)
    if n < 3:
        return None
    edges = []  # (i, j, q(2,), psi, w)
    for i in ids:
        v = views.get(i)
        if v is None:
            continue
        for j, age, qual, x, y, psi in v.neighbours:
            if j in idx and j != i and age <= max_age_s and math.isfinite(x) and \
                    math.isfinite(y):
                edges.append((idx[i], idx[j], np.array([x, y], float), psi, max(qual, 0.05)))
    # headings: BFS tree over edges with a relative yaw, then one least-squares polish
    yaw = np.full(n, np.nan)
    yaw[0] = 0.0
    yaw_edges = [(a, b, psi, w) for a, b, _, psi, w in edges if math.isfinite(psi)]
    for _ in range(n):
        for a, b, psi, _w in yaw_edges:
            if math.isfinite(yaw[a]) and not math.isfinite(yaw[b]):
                yaw[b] = yaw[a] + psi
            elif math.isfinite(yaw[b]) and not math.isfinite(yaw[a]):
                yaw[a] = yaw[b] - psi
    if not np.all(np.isfinite(yaw)):
        return None
    if len(yaw_edges) >= n - 1:
        A = np.zeros((len(yaw_edges) + 1, n))
        r = np.zeros(len(yaw_edges) + 1)
        for k, (a, b, psi, w) in enumerate(yaw_edges):
            A[k, a], A[k, b] = -w, w
            r[k] = w * wrap_pi(psi - (yaw[b] - yaw[a]))
        A[-1, 0] = 1.0
        yaw = yaw + np.linalg.lstsq(A, r, rcond=None)[0]
    # positions
    if len(edges) < n - 1:
        return None
    A = np.zeros((2 * len(edges) + 2, 2 * n))
    r = np.zeros(2 * len(edges) + 2)
    for k, (a, b, q, _psi, w) in enumerate(edges):
        c, s_ = math.cos(yaw[a]), math.sin(yaw[a])
        d = np.array([c * q[0] - s_ * q[1], s_ * q[0] + c * q[1]])
        for ax in (0, 1):
            A[2 * k + ax, 2 * b + ax], A[2 * k + ax, 2 * a + ax] = w, -w
            r[2 * k + ax] = w * d[ax]
    A[-2, 0] = A[-1, 1] = 1.0
    sol, _, rank, _ = np.linalg.lstsq(A, r, rcond=None)
    if rank < 2 * n:
        return None
    p_ned = sol.reshape(n, 2)
    return np.asarray(p_ned[:, ::-1])  # (north, east) -> (east, north)


@dataclass(frozen=True)
class OutCommand:
    """A command the shell must send: sequence number, name, target vehicle (-1: all)."""

    seq: int
    name: CommandName
    target: int = -1


@dataclass
class _Pending:
    """A command still waiting for acks from ``waiting`` (first and last sent at, s)."""

    cmd: OutCommand
    waiting: set[int]
    sent_s: float
    first_s: float
    acks: dict[int, tuple[bool, str]] = field(default_factory=dict)


@dataclass(frozen=True)
class GroundOutput:
    """What one :meth:`MissionCore.step` asks of the shell: commands to send (new ones and
    resends), human-readable events to log, and a gain redesign for a reduced team."""

    commands: tuple[OutCommand, ...] = ()
    events: tuple[str, ...] = ()
    redesign_for: tuple[int, ...] | None = None  # ask the shell for gains for these ids


@dataclass
class GroundConfig:
    """Mission thresholds and timeouts; every time is in seconds of the core's clock (the
    shell runs on wall time and divides the mission's simulated times by the speed
    factor). ``converge_error`` is a formation error (``protocol.formation``)."""

    converge_error: float = 0.05
    converge_hold_s: float = 3.0
    hold_after_converged_s: float = 5.0
    formation_timeout_s: float = 120.0
    takeoff_timeout_s: float = 90.0
    #: every participant ready (gains taken) within this long after the start was asked
    #: for, else the mission ends with who is not ready and why (0: wait for ever; a
    #: vehicle whose autopilot never answered kept a grid9 run waiting 1000 s)
    ready_timeout_s: float = 180.0
    landing_timeout_s: float = 90.0
    resend_s: float = 1.0
    ack_timeout_s: float = 15.0
    report_timeout_s: float = 5.0
    auto_start: bool = True
    reform_on_loss: bool = False  # redesign gains for the rest (>= 3) instead of holding
    #: held for a lost vehicle: resume the formation when every lost vehicle reports again
    #: within this many seconds (a link partition healed), else land (0: land after
    #: ``hold_after_converged_s`` as before; issue 13)
    rejoin_s: float = 0.0
    #: desired formation ``(n, 2)``: enables the team criterion (module docstring)
    shape: ArrayLike | None = None
    estimate_max_age_s: float = 5.0  # reported estimates older than this (s) are not used
    #: grace times of the report/mission consistency checks (``ground.consistency``)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    idle_restarts: int = 3  # re-sent starts to a hovering participant before it is dropped
    #: leader-follower (``ground.steering``): seconds of the operator's script played after
    #: the first convergence (0: none); the formation then has to converge again
    steer_duration_s: float = 0.0
    #: verdict margin (:func:`verdict_margin`): the estimate bias the ground cannot see
    #: (formation-error units; the shell sets it per camera, :func:`camera_verdict_margin`)
    #: and the factor on the standard error of the window's median
    converge_margin: float = 0.0
    converge_spread_k: float = 0.0
    #: a converged verdict is judged again while the team holds: the formation counts as
    #: disturbed (back to formation, a new verdict needed) when a participant reports a
    #: failsafe for ``disturbed_s``, or the team figure's median over the hold window
    #: exceeds ``hold_reform_factor`` x ``converge_error``; after ``max_reforms`` of those
    #: the mission lands with the reason (issue 18: the team landed at a true 8.5 % after a
    #: MAVLink cut on a verdict given before it)
    disturbed_s: float = 1.0
    hold_reform_factor: float = 1.5
    max_reforms: int = 3


class MissionCore:
    """Mission state machine of the ground station (pure: time passed in)."""

    def __init__(self, n: int, config: GroundConfig | None = None) -> None:
        self.n = int(n)
        self.cfg = config or GroundConfig()
        self.phase = MissionPhase.WAIT_AGENTS
        self.active: tuple[int, ...] = tuple(range(self.n))
        self.gains_version = 0
        self.seq = 0
        self.pending: list[_Pending] = []
        self.converged = False
        self.converged_at_s: float | None = None
        self.altitude_at_s: float | None = None
        self.success = False
        self.result = ""
        self.lost: set[int] = set()
        self._held_for_loss = False  # in HOLD because a vehicle was lost (rejoin_s)
        self._phase_why = ""  # why the mission entered its current phase (_goto)
        self._start_asked_s: float | None = None  # when the start was first asked for
        self._phase_since = 0.0
        self._below_since: float | None = None
        self._err_hist: dict[int, list[tuple[float, float]]] = {}
        self._team_hist: list[tuple[float, float]] = []
        self.team_error = float("nan")  # the team criterion's latest figure
        self._start_requested = self.cfg.auto_start
        self._redesign_pending = False
        self._t = 0.0
        self.monitor = ConsistencyMonitor(self.cfg.consistency)
        self.mismatches: list[Mismatch] = []  # the latest persistent ones (for the log)
        self.resumed = False  # took over a mission already in flight (a restarted ground)
        self._land_sent = False
        self._idle_restarts: dict[int, int] = {}
        #: leader-follower: when the operator's script started / ended (core clock)
        self.steering_since: float | None = None
        self.steer_done_at: float | None = None
        self.reconverged_at_s: float | None = None
        self._settle_since = 0.0
        self.reforms = 0  # verdicts withdrawn because the formation was disturbed in hold
        self._disturbed_since: float | None = None
        self._hold_hist: list[tuple[float, float]] = []
        self._all_silent = False

    # ---------------------------------------------------------------- gains
    def gains_ready(self, version: int, active: tuple[int, ...]) -> list[str]:
        """The shell designed (or loaded) gains ``version`` for ``active``."""
        self.gains_version = int(version)
        self.active = tuple(sorted(active))
        self._redesign_pending = False
        ev = [f"gains v{version} ready for {list(self.active)}"]
        return ev

    def gains_failed(self, reason: str) -> list[str]:
        """The shell could not design gains; the agents keep what they fly."""
        self._redesign_pending = False
        return [f"gain redesign failed: {reason}; agents keep holding"]

    # ---------------------------------------------------------------- helpers
    def _goto(self, phase: MissionPhase, t: float, events: list[str], why: str = "") -> None:
        if phase != self.phase:
            events.append(f"mission {self.phase.value} -> {phase.value}"
                          + (f" ({why})" if why else ""))
            self.phase = phase
            self._phase_since = t
            self._phase_why = why

    def _issue(self, name: CommandName, t: float, out: list[OutCommand],
               alive: frozenset[int]) -> None:
        self.seq += 1
        cmd = OutCommand(self.seq, name)
        if name in (CommandName.LAND, CommandName.ABORT):
            self._land_sent = True
        waiting = {i for i in self.active if i in alive}
        # a newer command supersedes older pending ones
        self.pending = [p for p in self.pending if p.cmd.name == CommandName.PING]
        self.pending.append(_Pending(cmd, waiting, t, t))
        out.append(cmd)

    def _not_ready(self, alive: frozenset[int], views: Mapping[int, AgentView]
                   ) -> dict[int, str]:
        """``{vehicle: why}`` of the participants not ready on the current gains."""
        out = {}
        for i in self.active:
            v = views.get(i)
            if v is None:
                out[i] = "no report"
            elif i not in alive:
                out[i] = "not alive"
            elif v.phase != AgentPhase.READY:
                out[i] = v.phase.value
            elif v.gains_version != self.gains_version:
                out[i] = f"gains v{v.gains_version}"
        return out

    def _all(self, views: Mapping[int, AgentView], pred: Callable[[AgentView], bool]
             ) -> bool:
        ids = [i for i in self.active if i not in self.lost]
        return bool(ids) and all(i in views and pred(views[i]) for i in ids)

    # ---------------------------------------------------------------- consistency
    def _consistency(self, t: float, alive: frozenset[int], views: Mapping[int, AgentView]
                     ) -> list[Mismatch]:
        """Persistent report/mission mismatches of the participants (``ground.consistency``)."""
        start_acked = (self.phase == MissionPhase.FORMATION and not self._redesign_pending
                       and not any(p.cmd.name == CommandName.START for p in self.pending))
        participants = tuple(i for i in self.active if i not in self.lost)
        return self.monitor.check(t, self.phase, participants, alive, views,
                                  self.gains_version, self._land_sent, start_acked,
                                  len(self.active))

    def _idle_dropouts(self, t: float, out: list[OutCommand], alive: frozenset[int],
                       events: list[str]) -> list[tuple[int, str]]:
        """Hovering participants during formation: ``start`` again (up to ``idle_restarts``
        times each), then drop them as lost."""
        idle = [m for m in self.mismatches if m.kind == "idle" and m.vehicle not in self.lost]
        dropped = []
        resend = False
        for m in idle:
            n = self._idle_restarts.get(m.vehicle, 0)
            if n >= self.cfg.idle_restarts:
                dropped.append((m.vehicle, f"lost: idle after {n} starts ({m.detail})"))
            else:
                self._idle_restarts[m.vehicle] = n + 1
                self.monitor.reset(m.vehicle)
                resend = True
                events.append(f"vehicle {m.vehicle} {m.detail}: start again ({n + 1})")
        if resend:
            self._issue(CommandName.START, t, out, alive)
        return dropped

    def _act_on_mismatches(self, t: float, out: list[OutCommand], alive: frozenset[int],
                           views: Mapping[int, AgentView], events: list[str]) -> None:
        """The mission's answer to a stalled takeoff, a slot-map conflict, and vehicles found
        in the air by a (restarted) ground that waits for agents on the ground."""
        kinds: dict[str, list[Mismatch]] = {}
        for m in self.mismatches:
            kinds.setdefault(m.kind, []).append(m)
        if self.phase == MissionPhase.TAKEOFF and "stuck_takeoff" in kinds:
            ids = sorted(m.vehicle for m in kinds["stuck_takeoff"])
            self.result = f"vehicle {ids} stuck in takeoff"
            self._issue(CommandName.LAND, t, out, alive)
            self._goto(MissionPhase.LANDING, t, events, self.result)
        elif self.phase == MissionPhase.FORMATION and "slot_map" in kinds:
            self.result = "slot map conflict: " + "; ".join(
                f"{m.vehicle}: {m.detail}" for m in kinds["slot_map"])
            self._issue(CommandName.HOLD, t, out, alive)
            self._goto(MissionPhase.HOLD, t, events, "slot map conflict")
        elif self.phase == MissionPhase.WAIT_AGENTS and "airborne_unexpected" in kinds:
            self._resume(t, out, alive, views, events)

    def _resume(self, t: float, out: list[OutCommand], alive: frozenset[int],
                views: Mapping[int, AgentView], events: list[str]) -> None:
        """A ground (re)started while its vehicles fly: take the mission over from what they
        report -- no new takeoff, the same gains -- or, when the reports do not fit one
        mission, bring everybody down."""
        ids = [i for i in self.active if i in alive and i in views]
        if self.gains_version <= 0 or not ids:
            return  # wait for the gains and for a report
        # the airborne reports waited their grace time: who has not reported by now is gone
        missing = [i for i in self.active if i not in ids]
        phases = {views[i].phase for i in ids}
        versions = {views[i].gains_version for i in ids}
        self.monitor.reset()
        if not phases <= {AgentPhase.HOVER, AgentPhase.FORMATION, AgentPhase.CLIMB,
                          AgentPhase.TAKEOFF}:
            self.result = "restart found a partly airborne team"
            self._issue(CommandName.LAND, t, out, alive)
            self._goto(MissionPhase.LANDING, t, events, self.result)
            return
        self.resumed = True
        if versions != {self.gains_version}:
            self.result = (f"resumed in flight on gains {sorted(versions)}, ground has "
                           f"v{self.gains_version}: held, then landed")
            self._issue(CommandName.HOLD, t, out, alive)
            self._goto(MissionPhase.HOLD, t, events, "resumed with other gains")
        elif missing:  # a vehicle lost before the restart: as any loss in flight
            self.lost.update(missing)
            self.result = f"vehicle {missing} lost: held, then landed"
            self._issue(CommandName.HOLD, t, out, alive)
            self._goto(MissionPhase.HOLD, t, events, f"resumed in flight without {missing}")
        elif phases == {AgentPhase.FORMATION}:
            self.altitude_at_s = t
            self._goto(MissionPhase.FORMATION, t, events, "resumed in flight")
        else:  # the takeoff phase starts the formation once every vehicle hovers
            self._goto(MissionPhase.TAKEOFF, t, events, "resumed in flight")

    # ---------------------------------------------------------------- tick
    def step(self, t: float, alive: frozenset[int], views: Mapping[int, AgentView],
             acks: tuple[tuple[int, int, bool, str], ...] = (),
             operator: tuple[str, ...] = ()) -> GroundOutput:
        """One tick. ``acks``: (vehicle, command seq, ok, reason); ``operator``: commands
        typed by the operator (start, hold, land, abort)."""
        self._t = t
        events: list[str] = []
        out: list[OutCommand] = []
        redesign: tuple[int, ...] | None = None

        # acks
        for vid, seq, ok, reason in acks:
            for p in self.pending:
                if p.cmd.seq == seq and vid in p.waiting:
                    p.waiting.discard(vid)
                    p.acks[vid] = (ok, reason)
                    events.append(f"ack {p.cmd.name} #{seq} from {vid}: "
                                  f"{'ok' if ok else 'refused'}" + (f" ({reason})" if reason
                                                                     else ""))
        # resend / expire
        keep = []
        for p in self.pending:
            p.waiting &= set(alive)
            if not p.waiting:
                continue
            if t - p.first_s > self.cfg.ack_timeout_s:
                events.append(f"command {p.cmd.name} #{p.cmd.seq}: no ack from "
                              f"{sorted(p.waiting)}")
                continue
            if t - p.sent_s >= self.cfg.resend_s:
                p.sent_s = t
                out.append(p.cmd)
            keep.append(p)
        self.pending = keep

        airborne = self.phase in (MissionPhase.TAKEOFF, MissionPhase.FORMATION,
                                  MissionPhase.HOLD)
        # participants lost: token gone, or (consistency) down, silent, on other gains
        hold_for_loss = False
        gone = [(i, "lost") for i in self.active
                if i not in alive and i not in self.lost and self.phase != MissionPhase.WAIT_AGENTS]
        self.mismatches = self._consistency(t, alive, views)
        if self.monitor.all_silent and not self._all_silent:
            events.append("every participant silent at once: waiting (time stopped on their "
                          "side, or the ground's own link is down)")
        self._all_silent = self.monitor.all_silent
        gone += [(m.vehicle, f"lost: {m.kind} ({m.detail})") for m in self.mismatches
                 if airborne and m.kind in ("landed", "silent", "gains_version")
                 and m.vehicle not in self.lost and all(g[0] != m.vehicle for g in gone)]
        gone += self._idle_dropouts(t, out, alive, events)
        for i, why in gone:
            self.lost.add(i)
            self.monitor.reset(i)
            events.append(f"vehicle {i} {why}")
            rest = tuple(j for j in self.active if j not in self.lost)
            if airborne and self.cfg.reform_on_loss and len(rest) >= 3:
                redesign = rest
                self._redesign_pending = True
            elif airborne:
                hold_for_loss = True
        if airborne and self.active and all(i in self.lost for i in self.active):
            # nobody left flying the mission: end it now, not at a timeout
            self.result = self.result or "every vehicle lost or down without a ground command"
            self._issue(CommandName.LAND, t, out, alive)
            self._goto(MissionPhase.LANDING, t, events, "no participant left")
            hold_for_loss = False
            redesign = None
            airborne = False
        self._act_on_mismatches(t, out, alive, views, events)

        # operator
        for op in operator:
            op = op.strip().lower()
            if op == CommandName.START:
                self._start_requested = True
                events.append("operator: start")
            elif op == CommandName.HOLD and self.phase == MissionPhase.FORMATION:
                self._issue(CommandName.HOLD, t, out, alive)
                self._goto(MissionPhase.HOLD, t, events, "operator hold")
                self.result = "held by operator"
            elif op == CommandName.LAND and self.phase not in (MissionPhase.DONE,
                                                                MissionPhase.ABORTED):
                self._issue(CommandName.LAND, t, out, alive)
                self._goto(MissionPhase.LANDING, t, events, "operator land")
                self.result = self.result or "landed by operator"
            elif op == CommandName.ABORT:
                self._issue(CommandName.ABORT, t, out, alive)
                self.result = "aborted by operator"
                self._goto(MissionPhase.ABORTED if self.phase == MissionPhase.WAIT_AGENTS
                           else MissionPhase.LANDING, t, events, "operator abort")
            elif op:
                events.append(f"operator: unknown command {op!r} (start, hold, land, abort)")

        if hold_for_loss and self.phase in (MissionPhase.TAKEOFF, MissionPhase.FORMATION):
            # no re-formation: everybody holds where it is (the lost vehicle's autopilot
            # holds too), then the mission lands
            self._issue(CommandName.HOLD, t, out, alive)
            self.result = f"vehicle {sorted(self.lost)} lost: held, then landed"
            self._goto(MissionPhase.HOLD, t, events, "vehicle lost")
            self._held_for_loss = True
        ph = self.phase
        cfg = self.cfg
        if ph == MissionPhase.WAIT_AGENTS:
            ready = (len(alive & set(range(self.n))) == self.n and self.gains_version > 0
                     and self._all(views, lambda v: v.phase == AgentPhase.READY
                                   and v.gains_version == self.gains_version))
            if self._start_requested and self._start_asked_s is None:
                self._start_asked_s = t
            if ready and self._start_requested:
                self._issue(CommandName.TAKEOFF, t, out, alive)
                self._goto(MissionPhase.TAKEOFF, t, events, "all agents ready")
            elif self._start_asked_s is not None and cfg.ready_timeout_s > 0 and \
                    t - self._start_asked_s >= cfg.ready_timeout_s:
                not_ready = self._not_ready(alive, views)
                self.result = (f"no gains after {cfg.ready_timeout_s:.0f} s"
                               if self.gains_version <= 0 else
                               f"vehicle {sorted(not_ready)} not ready after "
                               f"{cfg.ready_timeout_s:.0f} s ("
                               + ", ".join(f"{i}: {w}" for i, w in sorted(not_ready.items())) + ")")
                self._issue(CommandName.ABORT, t, out, alive)
                self._goto(MissionPhase.ABORTED, t, events, self.result)
        elif ph == MissionPhase.TAKEOFF:
            if self._all(views, lambda v: v.phase in (AgentPhase.HOVER, AgentPhase.FORMATION)):
                self.altitude_at_s = t
                self._issue(CommandName.START, t, out, alive)
                self._goto(MissionPhase.FORMATION, t, events, "all at altitude")
            elif t - self._phase_since > cfg.takeoff_timeout_s:
                self._issue(CommandName.LAND, t, out, alive)
                self.result = "takeoff timeout"
                self._goto(MissionPhase.LANDING, t, events, "takeoff timeout")
        elif ph == MissionPhase.FORMATION:
            if self._redesign_pending:
                self._below_since = None
            elif redesign is None and self._needs_restart(views):
                # new gains are out: agents that hover after a loss start again
                self._issue(CommandName.START, t, out, alive)
                events.append(f"restart formation with gains v{self.gains_version}")
            # Each agent's own error figure is noisy (it comes from its vision estimates):
            # converged when, for every participant, the median of the figures it reported
            # over the last converge_hold_s is below the threshold (>= 2 reports, all in
            # formation with the current gains).
            hold = cfg.converge_hold_s
            for i, v in views.items():
                hist = self._err_hist.setdefault(i, [])
                if not hist or hist[-1][0] != v.seen_s:
                    ok_v = v.phase == AgentPhase.FORMATION and v.gains_version == self.gains_version
                    hist.append((v.seen_s, v.local_error if ok_v else math.inf))
                while hist and hist[0][0] < t - hold:
                    hist.pop(0)

            def settled(i: int) -> bool:
                errs = [(ts, e) for ts, e in self._err_hist.get(i, []) if ts >= t - hold]
                if len(errs) < 2 or t - views[i].seen_s > cfg.report_timeout_s:
                    return False
                return window_settled(errs, cfg.converge_error, cfg)

            ids = [i for i in self.active if i not in self.lost]
            if self._failsafes(views, ids) or self.monitor.all_silent:
                # a disturbed team settles again before a verdict: the figures of the hold
                # window must all come after the last failsafe or all-silent gap (campaign
                # runs declared teams converged 1.4 s after a MAVLink cut ended, at 8 % true
                # error, and 1 s after a stalled simulator resumed, at 6 %)
                self._settle_since = t
            started = t - max(self._phase_since, self._settle_since) >= hold
            team_ok = self._team_settled(t, views, ids)
            if team_ok and cfg.shape is not None and np.asarray(cfg.shape).shape[1] == 3:
                # 3-D: the team layout is horizontal; each agent's own figure is 3-D
                # (its camera's and its neighbours' vertical offsets), so both must hold
                team_ok = all(i in views and settled(i) for i in ids)
            if self._steer_step(t, events):
                pass  # the operator steers the leader: no convergence verdict meanwhile
            elif (not self._redesign_pending and ids and started
                    and not self._failsafes(views, ids)
                    and (team_ok if team_ok is not None else
                         all(i in views and settled(i) for i in ids))):
                if self.cfg.steer_duration_s > 0 and self.steering_since is None:
                    self.converged = True
                    self.converged_at_s = t - hold
                    self.steering_since = t
                    events.append("converged: the operator steers the leader")
                else:
                    if self.converged:
                        self.reconverged_at_s = t - hold
                    self.converged = True
                    self.converged_at_s = self.converged_at_s if self.converged_at_s \
                        is not None else t - hold
                    self._issue(CommandName.HOLD, t, out, alive)
                    self._goto(MissionPhase.HOLD, t, events, "converged")
            if self.phase == MissionPhase.FORMATION and \
                    t - self._phase_since > cfg.formation_timeout_s:
                self._issue(CommandName.LAND, t, out, alive)
                self.result = "formation timeout"
                self._goto(MissionPhase.LANDING, t, events, "formation timeout")
        elif ph == MissionPhase.HOLD and self._phase_why == "converged" and \
                not self._held_for_loss and (why := self._hold_disturbed(t, views)):
            # only the verdict's own hold is judged again: one the operator asked for (or
            # a loss, a resume on other gains) is kept whatever the team's figure
            self.reforms += 1
            self.converged, self.converged_at_s = False, None
            if self.reforms > cfg.max_reforms:
                self.result = f"formation disturbed in hold ({why})"
                self._issue(CommandName.LAND, t, out, alive)
                self._goto(MissionPhase.LANDING, t, events, self.result)
            else:
                events.append(f"formation disturbed in hold ({why}): verdict withdrawn")
                self._settle_since, self._disturbed_since = t, None
                self._issue(CommandName.START, t, out, alive)
                self._goto(MissionPhase.FORMATION, t, events, "formation disturbed")
        elif ph == MissionPhase.HOLD:
            back = {i for i in self.lost if i in alive and i in views
                    and t - views[i].seen_s <= cfg.report_timeout_s
                    and views[i].phase in (AgentPhase.HOVER, AgentPhase.FORMATION)}
            if self._held_for_loss and cfg.rejoin_s > 0 and self.lost and back == self.lost:
                # the lost vehicles report again (a healed partition): fly on
                events.append(f"vehicle {sorted(back)} back: formation resumes")
                self.lost.clear()
                for i in back:
                    self.monitor.reset(i)
                self._held_for_loss = False
                self.result = ""
                self._issue(CommandName.START, t, out, alive)
                self._goto(MissionPhase.FORMATION, t, events, "lost vehicles back")
            elif t - self._phase_since >= (cfg.rejoin_s if self._held_for_loss and
                                           cfg.rejoin_s > 0 else cfg.hold_after_converged_s):
                self._issue(CommandName.LAND, t, out, alive)
                self._goto(MissionPhase.LANDING, t, events, "hold done")
        elif ph == MissionPhase.LANDING:
            back = {i for i in self.lost if i in alive and i in views
                    and t - views[i].seen_s <= cfg.report_timeout_s
                    and views[i].phase in (AgentPhase.HOVER, AgentPhase.FORMATION)}
            if back and cfg.rejoin_s > 0:  # back after the land went out: land it too
                events.append(f"vehicle {sorted(back)} back: landing it")
                self.lost -= back
                self._issue(CommandName.LAND, t, out, alive)
            down = all(i not in alive or (i in views and views[i].phase in (AgentPhase.LANDED,
                                                                     AgentPhase.READY))
                       for i in self.active)
            if down or t - self._phase_since > cfg.landing_timeout_s:
                self.success = self.converged and not self.result.startswith(
                    ("aborted", "vehicle"))
                if not self.result:
                    self.result = "converged" if self.converged else "not converged"
                self._goto(MissionPhase.DONE, t, events,
                           "all landed" if down else "landing timeout")
        return GroundOutput(tuple(out), tuple(events), redesign)

    def _failsafes(self, views: Mapping[int, AgentView], ids: list[int]) -> list[str]:
        """The failsafes participants ``ids`` report that the mission has not handled
        already (a neighbour the ground counts lost), as ``"vehicle I: NAME"``."""
        out = []
        for i in ids:
            for f in views[i].failsafes if i in views else ():
                kind, _, j = f.partition(":")
                if kind == "neighbour_lost" and j.isdigit() and int(j) in self.lost:
                    continue
                out.append(f"vehicle {i}: {f}")
        return out

    def _hold_disturbed(self, t: float, views: Mapping[int, AgentView]) -> str:
        """Why the converged team holding at ``t`` no longer is ("" while it is): a
        failsafe reported for ``disturbed_s``, or the team figure's median over the hold
        window above ``hold_reform_factor`` x ``converge_error`` (``GroundConfig``)."""
        cfg = self.cfg
        ids = [i for i in self.active if i not in self.lost]
        fs = self._failsafes(views, ids)
        if not fs:
            self._disturbed_since = None
        else:
            since = self._disturbed_since = self._disturbed_since if \
                self._disturbed_since is not None else t
            if t - since >= cfg.disturbed_s:
                return ", ".join(fs)
        e = self._team_error(views, ids) if cfg.shape is not None and len(ids) >= 3 \
            else float("nan")
        hist = self._hold_hist
        if math.isfinite(e):
            hist.append((t, e))
        while hist and hist[0][0] < max(t - cfg.converge_hold_s, self._phase_since):
            hist.pop(0)  # this hold's figures only
        if len(hist) >= 2 and hist[-1][0] - hist[0][0] >= 0.5 * cfg.converge_hold_s:
            med = float(np.median([h[1] for h in hist]))
            if med > cfg.hold_reform_factor * cfg.converge_error:
                return f"team error {100 * med:.1f} %"
        return ""

    def _team_error(self, views: Mapping[int, AgentView], ids: list[int]) -> float:
        """The team figure (:func:`team_formation_error`) of ``ids`` against the slots they
        report they fly (gridlock swaps permute the shape's rows); NaN when unknown."""
        cfg = self.cfg
        shape = np.array(cfg.shape, float)
        act = self.active
        for i in ids:
            s_i = views[i].slot if i in views else -1
            if 0 <= s_i < len(act) and 0 <= i < len(shape):
                shape[i] = np.asarray(cfg.shape, float)[act[s_i]]
        return team_formation_error(views, shape, tuple(ids), cfg.estimate_max_age_s)

    def _team_settled(self, t: float, views: Mapping[int, AgentView], ids: list[int]
                      ) -> bool | None:
        """Team criterion (module docstring): None when it does not apply (no shape, or the
        estimates do not connect the team), else whether it is met at ``t``."""
        cfg = self.cfg
        if cfg.shape is None or len(ids) < 3:
            return None
        hist = self._team_hist
        flying = all(i in views and views[i].phase == AgentPhase.FORMATION
                     and views[i].gains_version == self.gains_version
                     and t - views[i].seen_s <= cfg.report_timeout_s for i in ids)
        e = self._team_error(views, ids)
        self.team_error = e
        hist.append((t, e if flying and math.isfinite(e) else math.inf))
        while hist and hist[0][0] < t - cfg.converge_hold_s:
            hist.pop(0)
        if not math.isfinite(e) and not flying:
            return False
        if not math.isfinite(e):
            return None
        if len(hist) < 2 or hist[-1][0] - hist[0][0] < 0.5 * cfg.converge_hold_s:
            return False
        return bool(flying and window_settled(hist, cfg.converge_error, cfg))

    def _steer_step(self, t: float, events: list[str]) -> bool:
        """Leader-follower: whether the operator's script is playing at ``t``; at its end
        the convergence memory restarts (the formation must settle again)."""
        if self.steering_since is None or self.steer_done_at is not None:
            return False
        if t - self.steering_since < self.cfg.steer_duration_s:
            return True
        self.steer_done_at = t
        self._settle_since = t
        self._team_hist.clear()
        self._err_hist.clear()
        events.append("operator's path done: waiting for the formation to settle")
        return False

    @property
    def steering(self) -> bool:
        """The operator's script plays (leader-follower missions)."""
        return self.steering_since is not None and self.steer_done_at is None and \
            self.phase == MissionPhase.FORMATION

    def _needs_restart(self, views: Mapping[int, AgentView]) -> bool:
        """After a redesign, agents hover until told to start again with the new gains."""
        if self.gains_version <= 1 or any(p.cmd.name == CommandName.START for p in self.pending):
            return False
        ids = [i for i in self.active if i not in self.lost]
        return any(i in views and views[i].phase == AgentPhase.HOVER
                   and views[i].gains_version == self.gains_version for i in ids)

    @property
    def finished(self) -> bool:
        """The mission is over (done or aborted)."""
        return self.phase in (MissionPhase.DONE, MissionPhase.ABORTED)



