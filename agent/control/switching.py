"""Switching sensing graphs (pure): the formation controller over a scripted schedule of
graphs (``protocol.mission.SwitchingConfig``).

Every agent reads the same schedule from the mission file and plays it on its own clock
from the moment it starts flying formation (the ground's ``start`` reaches the team within
a control tick or two, so the agents switch together to within that). At each tick the
current graph gives this agent its sensing neighbours and its row of gains:

- ``gains: joint`` — the ground designed the family jointly
  (``ground.gains.design_switching_gains``): one gain set per graph, all with the same
  kernel (the formation's similarity directions) and one common Lyapunov function
  ``V = 1/2 ||Q^T q||^2``, and an agent whose neighbour set is the same in two graphs has
  the same gains in both. The agent flies graph ``g``'s row: the formation is an
  equilibrium of every graph and converges whatever the switching.
- ``gains: single`` — one design for the union graph (``formation.graph``); the agent
  leaves the absent links out of its sum. Its row then no longer annihilates the shape:
  while a link is down the formation's equilibrium moves (the comparison the joint design
  is measured against).

**When a link appears** the agent has no fresh estimate of the new neighbour yet (its
feature stream starts when the link does). Every row of every graph's gains annihilates the
formation's similarity directions *on its own*, so an agent may keep flying the previous
graph's row while all of that row's links are still up, and switches to the new row once it
has a fix of each new neighbour (at most a frame or two later): the formation stays an
equilibrium through the switch. A link that goes down is dropped at once (a row that needs
it is left at once for the scheduled one).

Agents outside the current graph are still avoided (their positions go to the avoidance
as "others"). Gridlock slot swaps and a leader are not combined with switching.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from agent.controller import GainsController
from agent.types import ControlResult
from protocol.coord import CoordMessage
from protocol.gains_file import dumps_gains, is_gains_family, loads_gains_family
from protocol.mission import FlightConfig, SwitchingConfig


def scheduled_graph(switching: SwitchingConfig, t_s: float) -> int:
    """Index of the graph the schedule holds ``t_s`` seconds into formation flight (the
    first one before 0)."""
    g = switching.schedule[0][1]
    for t, k in switching.schedule:
        if t_s >= t:
            g = k
    return int(g)


def graph_neighbours(edges: tuple[tuple[int, int], ...], i: int) -> tuple[int, ...]:
    """Sorted neighbours of ``i`` in the undirected edge list ``edges``."""
    return tuple(sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i}))


class SwitchingController:
    """A :class:`agent.types.FormationController` following a switching schedule.

    ``gains_text``: a gains family (``protocol.gains_file.dumps_gains_family``, one design
    per graph: ``joint``) or one gains file for the union graph (``single``); ``active``
    must be the whole team in id order (slot = vehicle id); ``switching`` the mission's
    schedule and graphs. Raises ValueError for gains that do not fit."""

    def __init__(self, gains_text: bytes, active: tuple[int, ...], vehicle_id: int,
                 flight: FlightConfig, switching: SwitchingConfig) -> None:
        if tuple(active) != tuple(range(len(active))):
            raise ValueError("switching graphs need the whole team (active = 0..n-1)")
        self.switching = switching
        self.vehicle_id = int(vehicle_id)
        self._active = tuple(active)
        self.joint = is_gains_family(gains_text)
        if self.joint:
            designs = loads_gains_family(gains_text)
            if len(designs) != len(switching.graphs):
                raise ValueError(f"gains for {len(designs)} graphs, the mission has "
                                 f"{len(switching.graphs)}")
            for g, d in enumerate(designs):
                if sorted(d.edges) != sorted(switching.graphs[g]):
                    raise ValueError(f"gains of graph {g} are for other edges")
            self._ctrls = [GainsController(dumps_gains(d).encode(), active, vehicle_id, flight)
                           for d in designs]
        else:
            self._ctrls = [GainsController(gains_text, active, vehicle_id, flight)]
        self._nbrs = [graph_neighbours(g, self.vehicle_id) for g in switching.graphs]
        for g, nb in enumerate(self._nbrs):
            if not nb:
                raise ValueError(f"vehicle {vehicle_id} has no neighbour in graph {g}")
        self._origin_s: float | None = None
        #: the graph flown now (index into ``switching.graphs``), the schedule's graph at
        #: the last :meth:`compute`, and the switches made so far
        self.graph = scheduled_graph(switching, 0.0)
        self.scheduled = self.graph
        self.switches = 0

    # ------------------------------------------------------------ FormationController
    @property
    def neighbours(self) -> tuple[int, ...]:
        """The sensing neighbours: the scheduled graph's, and while a switch waits for the
        first fix of a new neighbour, also the flown graph's (a subset of them)."""
        if self.scheduled == self.graph:
            return self._nbrs[self.graph]
        return tuple(sorted(set(self._nbrs[self.scheduled]) | set(self._nbrs[self.graph])))

    @property
    def slot(self) -> int:
        return self.vehicle_id

    @property
    def active(self) -> tuple[int, ...]:
        return self._active

    @property
    def resolves_gridlock(self) -> bool:
        return False

    def slot_of(self, vehicle_id: int) -> int | None:
        return vehicle_id if vehicle_id in self._active else None

    def coordinate(self, t_s: float, inbox: tuple[CoordMessage, ...],
                   q_local: Mapping[int, np.ndarray], others: Mapping[int, np.ndarray] | None,
                   forming: bool) -> list[CoordMessage]:
        return []

    def graph_at(self, t_s: float) -> int:
        """The schedule's graph at ``t_s`` (the agent's clock; the schedule starts at the
        first :meth:`compute`, i.e. when this agent starts flying formation)."""
        if self._origin_s is None:
            return scheduled_graph(self.switching, 0.0)
        return scheduled_graph(self.switching, t_s - self._origin_s)

    def compute(self, t_s: float, q_local: Mapping[int, np.ndarray],
                others: Mapping[int, np.ndarray] | None = None, *,
                feedforward_mps: tuple[float, float] | None = None,
                law: bool = True, dz_m: Mapping[int, float] | None = None) -> ControlResult:
        """Switch to the schedule's graph at ``t_s``, then the graph's controller
        (:meth:`agent.controller.GainsController.compute`) on the current neighbours;
        the other agents seen are avoided."""
        if self._origin_s is None:
            self._origin_s = float(t_s)
        g = self.scheduled = self.graph_at(t_s)
        seen = set(q_local)
        flown_ok = set(self._nbrs[self.graph]) <= set(self._nbrs[g]) & seen
        if g != self.graph and (set(self._nbrs[g]) <= seen or not flown_ok):
            self.graph = g
            self.switches += 1
        g = self.graph
        nb = set(self._nbrs[g])
        q = {j: v for j, v in q_local.items() if j in nb}
        rest = dict(others or {})
        rest.update({j: v for j, v in q_local.items() if j not in nb})
        ctrl = self._ctrls[g] if self.joint else self._ctrls[0]
        return ctrl.compute(t_s, q, rest, feedforward_mps=feedforward_mps, law=law, dz_m=dz_m)
