"""Agent-side consistency rules (``agent.consistency``): the pure core, and the agent core
acting on each rule (time passed in, simulated seconds)."""

from __future__ import annotations

import numpy as np

from agent.consistency import AgentConsistency, AgentConsistencyConfig
from agent.core import AgentCore, CoreConfig
from agent.types import AgentInputs, Command, ControlResult, Mode, NeighbourFix, Telemetry
from protocol.messages import AgentPhase as Phase
from protocol.mission import FlightConfig

SHAPE = np.array([[0.0, 0.0], [6.0, 0.0], [3.0, 5.196]])


def test_mission_landing_needs_grace_and_a_live_ground() -> None:
    c = AgentConsistency(AgentConsistencyConfig(grace_s=2.0))
    args = dict(alive=frozenset({0, 1, 2}), self_id=0, team_size=3)
    assert c.check(0.0, Phase.FORMATION, "landing", True, **args) == []
    assert c.check(1.9, Phase.FORMATION, "landing", True, **args) == []
    (f,) = c.check(2.0, Phase.FORMATION, "landing", True, **args)
    assert (f.kind, f.action, f.since_s) == ("mission_landing", "land", 0.0)
    # a dead ground's last phase is not acted on
    c2 = AgentConsistency()
    assert c2.check(0.0, Phase.HOVER, "done", False, **args) == []
    assert c2.check(5.0, Phase.HOVER, "done", False, **args) == []
    # already landing, or on the ground: nothing to do
    assert c2.check(9.0, Phase.LANDING, "done", True, **args) == []
    assert c2.check(19.0, Phase.LANDED, "done", True, **args) == []


def test_mission_hold_only_while_flying_formation_and_resets() -> None:
    c = AgentConsistency()
    args = dict(alive=frozenset({0, 1, 2}), self_id=0, team_size=3)
    assert c.check(0.0, Phase.FORMATION, "hold", True, **args) == []
    assert c.check(1.0, Phase.FORMATION, "formation", True, **args) == []  # agreed again
    assert c.check(2.5, Phase.FORMATION, "hold", True, **args) == []  # timer restarted
    (f,) = c.check(4.5, Phase.FORMATION, "hold", True, **args)
    assert (f.kind, f.action) == ("mission_hold", "hold")
    assert c.check(10.0, Phase.HOVER, "hold", True, **args) == []
    # a restarted ground waiting for its agents is not a mismatch (it resumes the mission)
    assert c.check(20.0, Phase.FORMATION, "wait_agents", True, **args) == []
    assert c.check(30.0, Phase.FORMATION, "wait_agents", True, **args) == []


def test_isolated_when_no_other_token_while_airborne() -> None:
    c = AgentConsistency(AgentConsistencyConfig(isolated_s=3.0))
    assert c.check(0.0, Phase.HOVER, "formation", True, frozenset({0}), 0, 3) == []
    (f,) = c.check(3.0, Phase.HOVER, "formation", True, frozenset({0}), 0, 3)
    assert (f.kind, f.action) == ("isolated", "flag")
    assert c.check(4.0, Phase.HOVER, "formation", True, frozenset({0, 2}), 0, 3) == []
    # on the ground, or alone by design: no finding
    assert c.check(9.0, Phase.READY, "", True, frozenset(), 0, 3) == []
    assert c.check(20.0, Phase.HOVER, "", True, frozenset(), 0, 1) == []


class Towards:
    neighbours = (1, 2)
    active = (0, 1, 2)
    slot = 0
    resolves_gridlock = False

    def __init__(self, gains: object) -> None:
        pass

    def slot_of(self, vehicle_id: int) -> int | None:
        return vehicle_id

    def compute(self, t_s, q_local, others=None, *, law=True):
        return ControlResult((0.3, 0.0) if law else (0.0, 0.0))

    def coordinate(self, t_s, inbox, q_local, others, forming):
        return []


class Flight:
    """An AgentCore on a trivial vertical model, ground phase and alive set given per tick."""

    def __init__(self) -> None:
        self.core = AgentCore(0, SHAPE, CoreConfig(flight=FlightConfig(altitude_m=20)),
                              controller_factory=Towards)
        self.t, self.alt, self.seq = 0.0, 0.0, 0
        self.events: list[str] = []

    def tick(self, cmd: str | None = None, ground_phase: str = "formation",
             alive: frozenset[int] = frozenset({0, 1, 2})):
        self.t += 0.125  # exact in binary: grace times are whole ticks
        cmds = ()
        if cmd:
            self.seq += 1
            cmds = (Command(epoch=1, seq=self.seq, name=cmd),)
        fixes = (NeighbourFix(1, (5.0, 1.0), self.t, 0.9), NeighbourFix(2, (3.0, 4.0), self.t, 0.8))
        out = self.core.step(AgentInputs(
            t_s=self.t, telemetry=Telemetry(connected=True, healthy=True, armed=self.alt > 0.2,
                                            in_air=self.alt > 0.2, altitude_m=self.alt),
            fixes=fixes, alive=alive, ground_alive=True, commands=cmds,
            ground_phase=ground_phase))
        sp = out.setpoint
        if sp.mode == Mode.TAKEOFF:
            self.alt = min(self.alt + 0.5, 3.0)
        elif sp.mode == Mode.VELOCITY:
            self.alt -= sp.down_mps * 0.3
        elif sp.mode == Mode.LAND:
            self.alt = max(0.0, self.alt - 1.0)
        self.events += out.events
        return out

    def to_formation(self) -> None:
        self.tick(ground_phase="wait_agents")
        assert self.core.set_gains("ok", 1) is None
        self.tick("takeoff", ground_phase="takeoff")
        for _ in range(400):
            self.tick(ground_phase="takeoff")
            if self.core.phase == Phase.HOVER:
                break
        self.tick("start")
        assert self.core.phase == Phase.FORMATION


def test_core_lands_when_the_mission_lands_without_a_land_command() -> None:
    f = Flight()
    f.to_formation()
    for _ in range(16):  # 1.875 s: within the grace time
        f.tick(ground_phase="landing")
    assert f.core.phase == Phase.FORMATION
    f.tick(ground_phase="landing")
    assert f.core.phase == Phase.LANDING
    assert any("mission_landing" in e for e in f.events)
    for _ in range(40):
        f.tick(ground_phase="done")
    assert f.core.phase == Phase.LANDED


def test_core_hovers_when_the_mission_holds_without_a_hold_command() -> None:
    f = Flight()
    f.to_formation()
    assert f.tick().setpoint.forward_mps > 0
    for _ in range(17):
        out = f.tick(ground_phase="hold")
    assert f.core.phase == Phase.HOVER and out.setpoint.forward_mps == 0.0
    assert any("mission_hold" in e for e in f.events)


def test_core_flags_isolated_and_holds() -> None:
    f = Flight()
    f.to_formation()
    for _ in range(25):
        out = f.tick(alive=frozenset({0}))
    assert "isolated" in f.core.failsafes and out.setpoint.forward_mps == 0.0
    f.tick()
    assert "isolated" not in f.core.failsafes
