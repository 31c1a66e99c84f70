"""Does what the ground and the team say match what this agent does? Pure (time passed in).

The agent's side of the consistency checks (the ground's is ``ground.consistency``). The
ground publishes its mission phase at 2 Hz (``protocol.messages.GroundStatus``); a command
can be lost, refused or never sent (a replay closed by the command gate, a ground that
restarted), so the agent compares its own phase with the mission's and acts when they
disagree for ``grace_s``:

=====================  ================================================  ==============
kind                   mismatch                                          the core does
=====================  ================================================  ==============
``mission_landing``    the ground's mission lands, is done or aborted    land
                       while this vehicle is airborne
``mission_hold``       the ground's mission holds while this vehicle     hover (as the
                       flies formation                                   hold command)
``isolated``           airborne and no other vehicle's liveliness token  failsafe
                       for ``isolated_s`` (a partition, or everybody     ``isolated``:
                       else gone)                                        hover
=====================  ================================================  ==============

A restarted ground waits for its agents (``wait_agents``) while they fly: that is not a
mismatch (the ground takes the mission over, ``ground.mission_core``). The other agent-side
rules have their own single place in ``agent.core.AgentCore``: a command that does not fit
the phase is refused with the reason (``_handle_command``: takeoff while landing, start
without gains or with another gains version, ...), the ground silent past its lease or its
status timeout holds (failsafe ``ground_lost``) then lands after ``ground_lost_land_s``,
a lost neighbour holds (``neighbour_lost:J``), the own vision worker dead holds until it is
back (``vision_down``), the autopilot link lost is flagged (``mavlink_lost``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol.messages import AgentPhase, MissionPhase

AIRBORNE = frozenset({AgentPhase.TAKEOFF, AgentPhase.CLIMB, AgentPhase.HOVER,
                      AgentPhase.FORMATION})
MISSION_DOWN = frozenset({MissionPhase.LANDING.value, MissionPhase.DONE.value,
                          MissionPhase.ABORTED.value})


@dataclass(frozen=True)
class AgentConsistencyConfig:
    """Grace times (s of the core's clock, simulated seconds in simulation)."""

    grace_s: float = 2.0  # mission_landing / mission_hold (status arrives at 2 Hz)
    isolated_s: float = 3.0


@dataclass(frozen=True)
class Finding:
    """One persistent mismatch: ``kind`` (module table), the core's ``action`` (``land``,
    ``hold``, ``flag``), since when (``since_s``) and a readable ``detail``."""

    kind: str
    action: str
    since_s: float
    detail: str


@dataclass
class AgentConsistency:
    """Tracks how long each mismatch has lasted; :meth:`check` returns those past their
    grace time."""

    cfg: AgentConsistencyConfig = field(default_factory=AgentConsistencyConfig)
    first_seen: dict[str, float] = field(default_factory=dict)

    def check(self, t: float, phase: AgentPhase, ground_phase: str, ground_alive: bool,
              alive: frozenset[int], self_id: int, team_size: int) -> list[Finding]:
        """Mismatches at ``t`` (s) that lasted past their grace time.

        ``phase``: this agent's; ``ground_phase``: the ground's mission phase from its newest
        status ("" before one; a ``protocol.messages.MissionPhase`` value); ``ground_alive``:
        the ground's token is present and its status fresh; ``alive``: vehicle ids whose
        liveliness token is present; ``team_size``: vehicles of the mission."""
        raw: dict[str, tuple[str, str, float]] = {}
        airborne = phase in AIRBORNE
        if ground_alive and airborne and phase != AgentPhase.LANDING and \
                ground_phase in MISSION_DOWN:
            raw["mission_landing"] = ("land", f"the mission is {ground_phase} while this "
                                              f"vehicle flies {phase.value}", self.cfg.grace_s)
        if ground_alive and phase == AgentPhase.FORMATION and \
                ground_phase == MissionPhase.HOLD.value:
            raw["mission_hold"] = ("hold", "the mission holds while this vehicle flies "
                                           "formation", self.cfg.grace_s)
        others = alive - {self_id}
        if airborne and team_size > 1 and not others:
            raw["isolated"] = ("flag", "no other vehicle's liveliness token",
                               self.cfg.isolated_s)
        for k in list(self.first_seen):
            if k not in raw:
                del self.first_seen[k]
        out = []
        for kind, (action, detail, grace) in raw.items():
            since = self.first_seen.setdefault(kind, t)
            if t - since >= grace:
                out.append(Finding(kind, action, since, detail))
        return sorted(out, key=lambda f: f.kind)
