"""Does what the vehicles report match the mission the ground is running? Pure (time in).

The ground's mission state machine (:mod:`ground.mission_core`) commands phases; each agent
reports its own phase, gains version, slot and altitude (``protocol.messages.AgentReport``).
:class:`ConsistencyMonitor` compares the two every tick and returns the mismatches that have
persisted for their grace time, so one late report or one command still in flight is not a
fault. What the mission does about each kind is the mission core's decision; the kinds are:

========================  ==============================================================
``landed``                a participant is down (``landing``/``landed``/``ready``) while
                          the mission is airborne and no land was commanded
``silent``                its liveliness token is alive but no report came for
                          ``silent_s`` (or ``silent_reports`` of its own report
                          intervals, if longer: a simulation slower than real time
                          spaces the reports out in wall time) while the mission flies
                          (a hung process, a stalled link)
``stuck_takeoff``         in ``takeoff``/``climb`` without gaining 0.5 m for
                          ``stuck_takeoff_s``
``idle``                  hovering while the mission flies formation, after ``start``
                          was acknowledged
``gains_version``         flying formation with another gains version than the ground's
``slot_map``              two participants report the same formation slot, or a slot
                          outside the team
``airborne_unexpected``   airborne while the ground waits for agents on the ground
                          (a restarted ground: see ``MissionCore``'s resume rule)
========================  ==============================================================

Silence counts only against the other participants: a vehicle is ``silent`` when the
others' newest report came ``silent_s`` (its own limit) after its last one, so vehicles
whose reports all stopped together (a stalled simulator, whose clock the agents run on;
the ground's own link down), however their limits differ, are not lost for it; every
participant past its limit at once is ``all_silent``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from protocol.messages import AgentPhase, MissionPhase

#: agent phases in which the vehicle is in the air
AIRBORNE = frozenset({AgentPhase.TAKEOFF, AgentPhase.CLIMB, AgentPhase.HOVER,
                      AgentPhase.FORMATION})
#: agent phases of a vehicle on the ground or on its way down
DOWN = frozenset({AgentPhase.LANDING, AgentPhase.LANDED, AgentPhase.READY})
#: mission phases in which every participant should be in the air
MISSION_AIRBORNE = frozenset({MissionPhase.FORMATION, MissionPhase.HOLD})
#: mission phases in which a silent participant matters (before takeoff an agent may be
#: busy starting up, e.g. compiling its vision kernels, and nothing depends on its reports)
FLYING = frozenset({MissionPhase.TAKEOFF, MissionPhase.FORMATION, MissionPhase.HOLD})


class ReportView(Protocol):
    """What the monitor reads of an agent's latest report (``ground.mission_core.AgentView``)."""

    @property
    def phase(self) -> AgentPhase: ...
    @property
    def gains_version(self) -> int: ...
    @property
    def altitude_m(self) -> float: ...
    @property
    def seen_s(self) -> float: ...
    @property
    def slot(self) -> int: ...


@dataclass(frozen=True)
class ConsistencyConfig:
    """Grace times (s of the core's clock) before a mismatch counts."""

    grace_s: float = 2.0  # landed / idle / gains_version / slot_map / airborne_unexpected
    silent_s: float = 3.0  # no report while the token is alive ...
    silent_reports: float = 6.0  # ... nor for this many of its usual report intervals
    stuck_takeoff_s: float = 20.0  # no altitude gained in takeoff / climb


@dataclass(frozen=True)
class Mismatch:
    """One persistent inconsistency: ``vehicle`` (id), ``kind`` (module table), since when
    (``since_s``, s) and a human-readable ``detail``."""

    vehicle: int
    kind: str
    since_s: float
    detail: str


@dataclass
class ConsistencyMonitor:
    """Tracks how long each (vehicle, kind) mismatch has lasted; :meth:`check` returns those
    past their grace time. ``first_seen`` is public for the log and the tests."""

    cfg: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    first_seen: dict[tuple[int, str], float] = field(default_factory=dict)
    _climb: dict[int, tuple[float, float]] = field(default_factory=dict)  # vid -> (t, alt)
    #: per vehicle: (latest report time, smoothed interval between its reports), s
    _cadence: dict[int, tuple[float, float]] = field(default_factory=dict)
    all_silent: bool = False  # at the last check every participant was silent (docstring)
    _gap: set[int] = field(default_factory=set)  # next report ends an all-silent gap
    _resumed_s: dict[int, float] = field(default_factory=dict)  # when that gap ended

    def silent_after_s(self, vid: int) -> float:
        """How long vehicle ``vid`` may go without a report (s): ``silent_s``, or
        ``silent_reports`` of its smoothed report interval if longer (capped at 10x)."""
        c = self._cadence.get(vid)
        if c is None:
            return self.cfg.silent_s
        return min(10.0 * self.cfg.silent_s, max(self.cfg.silent_s,
                                                 self.cfg.silent_reports * c[1]))

    def _quiet(self, t: float, mission: MissionPhase, participants: tuple[int, ...],
               alive: frozenset[int], views: Mapping[int, ReportView]
               ) -> tuple[dict[int, float], set[int]]:
        """Each live participant's last report time (s; at least the end of the last
        all-silent gap) and those past their silence limit at ``t``."""
        seen = {i: max(views[i].seen_s, self._resumed_s.get(i, -math.inf))
                for i in participants if i in views and i in alive}
        return seen, {i for i, s in seen.items()
                      if t - s > self.silent_after_s(i) and mission in FLYING}

    def _note_report(self, vid: int, seen_s: float) -> None:
        c = self._cadence.get(vid)
        if c is None:
            self._cadence[vid] = (seen_s, 0.0)
        elif seen_s > c[0] and vid in self._gap:  # the gap of a time stop is no cadence
            self._cadence[vid] = (seen_s, c[1])
            self._gap.discard(vid)
        elif seen_s > c[0]:
            dt = seen_s - c[0]
            self._cadence[vid] = (seen_s, dt if c[1] == 0.0 else 0.8 * c[1] + 0.2 * dt)

    def check(self, t: float, mission: MissionPhase, participants: tuple[int, ...],
              alive: frozenset[int], views: Mapping[int, ReportView], gains_version: int,
              land_commanded: bool, start_acked: bool, team_size: int) -> list[Mismatch]:
        """Mismatches at time ``t`` (s) that have lasted past their grace time.

        ``participants``: vehicles flying this mission (lost ones excluded); ``alive``: ids
        with a live liveliness token; ``land_commanded``: the ground has sent land or abort;
        ``start_acked``: every participant acknowledged the current ``start``;
        ``team_size``: number of formation slots (reported slots must be below it)."""
        raw: dict[tuple[int, str], str] = {}
        # a vehicle's silence restarts when the world does (the end of an all-silent gap:
        # the first to report again must not make the others' stop look like theirs)
        seen, quiet = self._quiet(t, mission, participants, alive, views)
        now_silent = len(seen) >= 2 and quiet == set(seen)
        if self.all_silent and not now_silent:
            self._resumed_s.update({i: t for i in seen})
            seen, quiet = self._quiet(t, mission, participants, alive, views)
        self.all_silent = now_silent
        for i in participants:
            v = views.get(i)
            if v is None:
                continue
            self._note_report(i, v.seen_s)
            if i in quiet:
                # silent only against the others: their newest report came this long after
                # its last one (when every clock stops at once nobody reports after anyone)
                others = [s for j, s in seen.items() if j != i]
                ref = max(others) if others else t
                if ref - seen[i] > self.silent_after_s(i):
                    raw[(i, "silent")] = f"no report for {t - v.seen_s:.1f} s"
                continue
            if mission in MISSION_AIRBORNE and not land_commanded and v.phase in DOWN:
                raw[(i, "landed")] = f"reports {v.phase.value} during {mission.value}"
            if mission == MissionPhase.TAKEOFF and v.phase in (AgentPhase.LANDING,
                                                                AgentPhase.LANDED):
                raw[(i, "landed")] = f"reports {v.phase.value} during takeoff"
            if mission == MissionPhase.WAIT_AGENTS and v.phase in AIRBORNE:
                raw[(i, "airborne_unexpected")] = f"reports {v.phase.value} before takeoff"
            if v.phase in (AgentPhase.TAKEOFF, AgentPhase.CLIMB) and \
                    mission == MissionPhase.TAKEOFF:
                if self._stuck(i, t, v.altitude_m):
                    raw[(i, "stuck_takeoff")] = (f"no climb for {self.cfg.stuck_takeoff_s:g} s"
                                                 f" at {v.altitude_m:.1f} m")
            else:
                self._climb.pop(i, None)
            if mission == MissionPhase.FORMATION and start_acked and v.phase == AgentPhase.HOVER:
                raw[(i, "idle")] = "hovering while the mission flies formation"
            if mission == MissionPhase.FORMATION and v.phase == AgentPhase.FORMATION and \
                    v.gains_version != gains_version:
                raw[(i, "gains_version")] = (f"flies gains v{v.gains_version}, the ground's "
                                             f"are v{gains_version}")
        # every participant silent at once is not so many hung agents but time stopped on
        # their side (a stalled simulator: their clocks stop with it) or the ground's own
        # link down: nothing to decide, so nobody is counted lost for it (``all_silent``)
        if self.all_silent:
            for i in quiet:
                raw.pop((i, "silent"), None)
            self._gap.update(quiet)
        if mission in (MissionPhase.FORMATION, MissionPhase.HOLD):
            slots: dict[int, list[int]] = {}
            for i in participants:
                v = views.get(i)
                if v is not None and v.phase == AgentPhase.FORMATION and v.slot >= 0:
                    slots.setdefault(v.slot, []).append(i)
                    if v.slot >= team_size:
                        raw[(i, "slot_map")] = f"reports slot {v.slot} of {team_size}"
            for s, ids in slots.items():
                if len(ids) > 1:
                    for i in ids:
                        raw[(i, "slot_map")] = f"slot {s} also claimed by {sorted(set(ids) - {i})}"
        # persistence
        for key in list(self.first_seen):
            if key not in raw:
                del self.first_seen[key]
        out = []
        for key, detail in raw.items():
            since = self.first_seen.setdefault(key, t)
            # silence and a stalled climb already waited their own time
            grace = 0.0 if key[1] in ("silent", "stuck_takeoff") else self.cfg.grace_s
            if t - since >= grace:
                out.append(Mismatch(key[0], key[1], since, detail))
        return sorted(out, key=lambda m: (m.vehicle, m.kind))

    def _stuck(self, vid: int, t: float, alt: float) -> bool:
        """No 0.5 m of altitude gained over ``stuck_takeoff_s`` (NaN altitude counts as
        no gain)."""
        a = alt if math.isfinite(alt) else -math.inf
        ref = self._climb.get(vid)
        if ref is None or a > ref[1] + 0.5:
            self._climb[vid] = (t, a if math.isfinite(a) else -1e9)
            return False
        return t - ref[0] >= self.cfg.stuck_takeoff_s

    def reset(self, vehicle: int | None = None) -> None:
        """Forget the history (of one vehicle): after the mission acted on it."""
        if vehicle is None:
            self.first_seen.clear()
            self._climb.clear()
            return
        for key in [k for k in self.first_seen if k[0] == vehicle]:
            del self.first_seen[key]
        self._climb.pop(vehicle, None)
