"""Gridlock resolution wired into the agent: AgentCore + GainsController with slot swaps,
a team of pure cores on a kinematic plane, coordination messages through the wire codec."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.controller import GainsController
from agent.core import AgentCore, CoreConfig
from agent.shell import AgentShell
from agent.types import AgentInputs, Command, Mode, NeighbourFix, Telemetry
from ground.gains import design_gains
from protocol import coord
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.geometry import rot2
from protocol.messages import AgentPhase as Phase
from protocol.mission import FlightConfig, load_mission
from protocol.transport import Received


@pytest.fixture(scope="module")
def grid9(grid9_design):
    return np.asarray(grid9_design.shape, float), dumps_gains(grid9_design).encode()


class Team:
    """n pure agent cores flying single integrators in the plane (ENU x-y, all headings
    north). Each core gets exact level-frame fixes of its *current* sensing neighbours at
    ``fix_hz`` and the neighbours' velocities; coordination messages are encoded,
    broadcast and decoded like on the wire."""

    def __init__(self, shape: np.ndarray, gains: bytes, start: np.ndarray, gridlock: bool,
                 fix_hz: float = 2.0) -> None:
        self.n = len(shape)
        self.shape = shape
        self.flight = FlightConfig(altitude_m=20, max_speed_mps=1.0, safety_radius_m=1.5,
                                   gridlock=gridlock)
        active = tuple(range(self.n))
        self.cores = [
            AgentCore(i, shape, CoreConfig(flight=self.flight),
                      controller_factory=lambda g, i=i: GainsController(
                          g, active, i, self.flight, gridlock=gridlock))
            for i in range(self.n)]
        self.p = np.array(start, float)
        self.v = np.zeros_like(self.p)
        self.t = 0.0
        self.fix_every = round(10 / fix_hz)
        self.k = 0
        self.bus: list[bytes] = []
        self.events: list[str] = []
        self.min_sep = math.inf
        for c in self.cores:
            assert c.set_gains(gains, 1) is None

    def tel(self, i: int, in_air: bool = True) -> Telemetry:
        # NED velocity from ENU: (north, east) = (y, x)
        return Telemetry(connected=True, healthy=True, armed=in_air, in_air=in_air,
                         altitude_m=20.0 if in_air else 0.0,
                         velocity_ned_mps=(float(self.v[i, 1]), float(self.v[i, 0]), 0.0))

    def start(self) -> None:
        for i, c in enumerate(self.cores):
            c.step(AgentInputs(t_s=0.0, telemetry=self.tel(i, False), ground_alive=True))
            assert c.phase == Phase.READY
            c.step(AgentInputs(t_s=0.05, telemetry=self.tel(i, False), ground_alive=True,
                               commands=(Command(1, 1, "takeoff"), Command(1, 2, "start"))))
        self.t = 0.1

    def tick(self, dt: float = 0.1) -> None:
        inbox = [coord.decode(b) for b in self.bus]
        self.bus = []
        alive = frozenset(range(self.n))
        u = np.zeros_like(self.p)
        for i, c in enumerate(self.cores):
            fixes = []
            vel = []
            if self.k % self.fix_every == 0:
                for j in c.controller.neighbours:
                    d = self.p[j] - self.p[i]
                    q = rot2(0.0).T @ np.array([d[1], d[0]])  # level frame, heading north
                    fixes.append(NeighbourFix(j, (float(q[0]), float(q[1])), self.t, 0.9, 0.0))
                    vel.append((j, float(self.v[j, 1]), float(self.v[j, 0]), self.t))
            out = c.step(AgentInputs(t_s=self.t, telemetry=self.tel(i), fixes=tuple(fixes),
                                     alive=alive, ground_alive=True,
                                     neighbour_velocities=tuple(vel),
                                     coord=tuple(m for m in inbox if m.sender != i)))
            self.events += [f"{i}: {e}" for e in out.events]
            self.bus += [coord.encode(m) for m in out.coord]
            sp = out.setpoint
            if sp.mode == Mode.VELOCITY:  # level (forward, right) -> ENU (east, north)
                u[i] = (sp.right_mps, sp.forward_mps)
        self.v = u
        self.p = self.p + dt * u
        d = np.linalg.norm(self.p[:, None] - self.p[None], axis=-1)
        self.min_sep = min(self.min_sep, float(np.min(d[np.triu_indices(self.n, 1)])))
        self.t += dt
        self.k += 1

    def slots(self) -> list[list[int]]:
        return [list(c.controller.slots) for c in self.cores]

    def error(self) -> float:
        """Truth formation error under the team's (agreed) slot assignment."""
        slots = self.cores[0].controller.slots
        return formation_error(self.p, self.shape[slots])


def test_exchanged_neighbours_swap_slots_instead_of_flying_through_each_other(grid9) -> None:
    shape, gains = grid9
    start = shape.copy() + 20.0
    start[[0, 1]] = start[[1, 0]]  # vehicles 0 and 1 sit in each other's slot
    team = Team(shape, gains, start, gridlock=True)
    team.start()
    for _ in range(60):
        team.tick()
    s = team.slots()
    assert all(x == s[0] for x in s), "every agent holds the same slot map"
    assert s[0][:2] == [1, 0] and s[0][2:] == list(range(2, 9))
    c0 = team.cores[0]
    assert c0.controller.slot == 1 and c0.snapshot().slot == 1
    # vehicle 0 now flies slot 1: its sensing neighbours are the vehicles around slot 1
    assert set(c0.controller.neighbours) == {1, 2, 4, 5}
    assert any("slot swap" in e for e in team.events)
    assert team.error() < 0.01 and team.min_sep > 4.0  # nobody had to move
    assert c0.snapshot().local_error < 0.02  # own figure uses the slot's shape row
    # without gridlock resolution the pair has to cross: it is still far from done
    ref = Team(shape, gains, start, gridlock=False)
    ref.start()
    for _ in range(60):
        ref.tick()
    assert ref.error() > 0.05 and ref.slots()[0] == list(range(9))


def test_swaps_reach_a_constructed_gridlock_and_stay_collision_free(grid9) -> None:
    """Three vehicles of the bottom row rotated (0 -> 1 -> 2 -> 0): swaps sort them out."""
    shape, gains = grid9
    start = shape.copy()
    start[[0, 1, 2]] = shape[[1, 2, 0]]
    start += np.random.default_rng(3).normal(0, 0.3, start.shape)
    team = Team(shape, gains, start, gridlock=True)
    team.start()
    for _ in range(400):
        team.tick()
    s = team.slots()
    assert all(x == s[0] for x in s)
    assert sorted(s[0]) == list(range(9))
    assert team.cores[0].controller.swaps.swaps + team.cores[1].controller.swaps.swaps > 0
    assert team.error() < 0.05
    assert team.min_sep > 0.5


def test_rogue_coordination_messages_are_rejected_by_the_shell() -> None:
    m = load_mission("grid9")
    shell = AgentShell(m, 4, transport=None, autopilot=None, camera=None)
    f = load_mission("grid9").formation
    text = dumps_gains(design_gains(np.array(f.shape, float), f.adjacency())).encode()
    fl = FlightConfig(altitude_m=40, gridlock=True)
    shell.core.controller = GainsController(text, tuple(range(9)), 4, fl, gridlock=True)
    key = shell.keys.coord(3)
    good = coord.encode(coord.SlotClaim(sender=3, epoch=1, slot=4))
    spoof = coord.encode(coord.SlotClaim(sender=5, epoch=1, slot=4))  # not the key's vehicle
    msgs = shell.decode_coord([Received(key, good, 0.0), Received(key, spoof, 0.0),
                               Received(key, b"\xc1junk", 0.0)])
    assert len(msgs) == 1 and msgs[0].sender == 3
    assert shell.rejects.total == 2
