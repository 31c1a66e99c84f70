"""The formation controller the agent flies: the gains file, the control law, collision
avoidance and (optionally) gridlock resolution by slot swaps, behind the
:class:`agent.types.FormationController` seam.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from agent.control.avoidance import SECOND_HAND_MARGIN_M, avoid
from agent.control.gridlock import SwapCoordinator
from agent.control.law import formation_control, saturate
from agent.control.vertical import avoid_3d, layer_term, stack_3d
from agent.types import ControlResult
from protocol.coord import CoordMessage
from protocol.gains_file import loads_gains
from protocol.geometry import LEVEL_TO_SHAPE
from protocol.mission import FlightConfig


class GainsController:
    """Formation controller of one agent built from the ground's gains file.

    ``gains_text``: the gains file (``protocol.gains_file``); ``active`` lists the vehicle
    ids in slot order of the gains design; this agent starts in slot
    ``active.index(vehicle_id)``. :meth:`compute` applies the control law
    (:func:`agent.control.law.formation_control`: ``u_i = k sum_j A_ij q_j^i`` plus a small
    fixed-scale term, since the altitude gives metric distances) and the paper's
    rotation-based collision avoidance (:func:`agent.control.avoidance.avoid`) on the
    agent's own estimated neighbour positions, saturated at the mission's speed limit.
    With ``gridlock`` it runs the slot-swap protocol (:meth:`coordinate`). Raises
    ValueError for gains that do not fit the active set or failed their checks.
    """

    #: level frame (forward, right) <-> the law's (forward, left): see :meth:`compute`
    FLIP = LEVEL_TO_SHAPE

    def __init__(self, gains_text: bytes, active: tuple[int, ...], vehicle_id: int,
                 flight: FlightConfig, gain: float = 0.4, scale_gain: float = 0.15,
                 gridlock: bool = False, swap_period_s: float = 1.0,
                 layer_gain: float = 0.3) -> None:
        design = loads_gains(gains_text)
        if vehicle_id not in active:
            raise ValueError(f"vehicle {vehicle_id} is not in the active set {list(active)}")
        if design.n != len(active):
            raise ValueError(f"gains for {design.n} agents, active set has {len(active)}")
        if not design.eig_ok:
            raise ValueError("gains failed their eigen-checks")
        self.design = design
        self.active = tuple(active)
        self.vehicle_id = int(vehicle_id)
        self.flight = flight
        self.gain = float(gain)
        self.scale_gain = float(scale_gain)
        #: 3-D designs: gain of the layer term (:func:`agent.control.vertical.layer_term`)
        self.layer_gain = float(layer_gain)
        #: gridlock resolution: coordinator agent ``k`` is vehicle ``active[k]``, initially
        #: flying slot ``k``
        self.swaps: SwapCoordinator | None = None
        if gridlock:
            self.swaps = SwapCoordinator(agent_id=self.active.index(vehicle_id),
                                         slots=list(range(design.n)), design=design,
                                         period_s=swap_period_s)
        self._apply_slots(list(range(design.n)))

    @property
    def resolves_gridlock(self) -> bool:
        """True when built with ``gridlock``: it takes part in slot-swap rounds."""
        return self.swaps is not None

    def _apply_slots(self, slots: list[int]) -> None:
        """Fly the slot assignment ``slots`` (slot of ``active[k]`` at index ``k``): own
        slot, its row of the gains, and which vehicles are the sensing neighbours."""
        self.slots = list(slots)
        self._slot_of = {v: self.slots[k] for k, v in enumerate(self.active)}
        vehicle_in = {s: v for v, s in self._slot_of.items()}
        self.slot = self._slot_of[self.vehicle_id]
        self.gains = self.design.agent_gains(self.slot)
        self.neighbours = tuple(vehicle_in[s] for s in self.gains.neighbours)

    def slot_of(self, vehicle_id: int) -> int | None:
        """Formation slot flown by ``vehicle_id`` under the current assignment."""
        return self._slot_of.get(vehicle_id)

    def coordinate(self, t_s: float, inbox: tuple[CoordMessage, ...],
                   q_local: Mapping[int, np.ndarray], others: Mapping[int, np.ndarray] | None,
                   forming: bool) -> list[CoordMessage]:
        """Gridlock resolution step: feed the received coordination messages (already
        decoded; senders are coordinator indices), and while ``forming`` take part in the
        swap rounds with the unsaturated formation term and every placed vehicle (level
        frame positions, flipped like the law). Applies any slot change; returns the
        messages to publish."""
        sw = self.swaps
        if sw is None:
            return []
        for msg in inbox:
            sw.on_message(msg)
        out: list[CoordMessage] = []
        if forming:
            flip = self.FLIP
            by_slot = {self._slot_of[j]: flip * np.asarray(q, float)[:2]
                       for j, q in q_local.items() if self._slot_of.get(j) in
                       self.gains.neighbours}
            u_form = formation_control(by_slot, self.gains)
            index = {v: k for k, v in enumerate(self.active)}
            rel = {index[j]: flip * np.asarray(q, float)[:2]
                   for j, q in [*q_local.items(), *(others or {}).items()] if j in index}
            out = list(sw.step(t_s, u_form, rel, phase_s=min(0.2, 0.3 * sw.period_s)))
        if sw.slots != self.slots:
            self._apply_slots(sw.slots)
        return out

    def compute(self, t_s: float, q_local: Mapping[int, np.ndarray],
                others: Mapping[int, np.ndarray] | None = None, *,
                feedforward_mps: tuple[float, float] | None = None,
                law: bool = True, dz_m: Mapping[int, float] | None = None) -> ControlResult:
        """Velocity command (level frame, m/s) from the neighbours' level-frame positions
        ``q_local`` and, for avoidance only, further agents ``others``.
        ``feedforward_mps``: a velocity (level frame) added to the law before avoidance
        and saturation (leader-follower, ``agent.control.leader``); ``law`` False: the
        law's term is left out (the leader flies only the operator's command; the core
        while a sensing neighbour has no usable estimate).
        ``dz_m``: 3-D designs, each neighbour's height above this agent (m): the law and
        the avoidance run in 3-D (:func:`agent.control.vertical.avoid_3d`) and the result
        carries the vertical velocity (``climb_mps``)."""
        if self.design.dim == 3:
            return self._compute_3d(q_local, others, dz_m or {}, law)
        # The level frame (x forward, y right) seen from above is a mirror image of the
        # mission's right-handed x-y frame (z up); the law runs in (forward, left) so the
        # formation comes out as drawn, not mirrored. FLIP maps both ways.
        flip = self.FLIP
        by_slot = {self._slot_of[j]: flip * np.asarray(q, float)[:2] for j, q in q_local.items()
                   if j in self._slot_of and self._slot_of[j] in self.gains.neighbours}
        u = formation_control(by_slot, self.gains, gain=self.gain,
                              v_max=self.flight.max_speed_mps, scale_gain=self.scale_gain) \
            if law else np.zeros(2)
        if feedforward_mps is not None:
            u = saturate(u + flip * np.asarray(feedforward_mps, float)[:2],
                         self.flight.max_speed_mps)
        seen = [*q_local.values(), *(others or {}).values()]
        rel = np.array([flip * np.asarray(q, float)[:2] for q in seen]).reshape(-1, 2)
        extra = np.r_[np.zeros(len(q_local)), np.full(len(others or {}), SECOND_HAND_MARGIN_M)]
        res = avoid(u, rel, self.flight.safety_radius_m, extra_keep_out_m=extra)
        u_level = flip * np.asarray(res.u, float)[:2]
        return ControlResult((float(u_level[0]), float(u_level[1])), -float(res.angle_rad),
                             bool(res.stopped), "stopped" if res.stopped else
                             ("avoiding" if res.active else "none"))

    def _compute_3d(self, q_local: Mapping[int, np.ndarray],
                    others: Mapping[int, np.ndarray] | None, dz_m: Mapping[int, float],
                    law: bool = True) -> ControlResult:
        """The 3-D path of :meth:`compute`: neighbours as ``(x, y, dz)`` (a neighbour
        without a vertical offset is left out of the law; in the avoidance it counts as
        level with this agent, the cautious guess), law and avoidance in (forward, left,
        up); ``law`` False: no law or layer term, only the avoidance (which then
        has nothing to turn)."""
        flip = np.array([self.FLIP[0], self.FLIP[1], 1.0])
        q3 = stack_3d(q_local, dz_m)
        by_slot = {self._slot_of[j]: flip * q for j, q in q3.items()
                   if j in self._slot_of and self._slot_of[j] in self.gains.neighbours}
        u = formation_control(by_slot, self.gains, gain=self.gain, v_max=None,
                              scale_gain=self.scale_gain)
        own_z = float(self.design.shape[self.slot, 2])
        slots = sorted(by_slot)
        u[2] += layer_term(np.array([by_slot[k][2] for k in slots]),
                           np.array([self.design.shape[k, 2] - own_z for k in slots]),
                           self.layer_gain)
        u = saturate(u, self.flight.max_speed_mps) if law else np.zeros(3)
        seen = [np.array([q[0], q[1], dz_m.get(j, 0.0)], float) for j, q in q_local.items()]
        seen += [np.array([q[0], q[1], 0.0], float) for q in (others or {}).values()]
        rel = np.array([flip * q for q in seen]).reshape(-1, 3)
        res = avoid_3d(u, rel, self.flight.safety_radius_m)
        out = np.asarray(res.u, float)
        u_level = self.FLIP * out[:2]
        return ControlResult((float(u_level[0]), float(u_level[1])), float(res.angle_rad),
                             bool(res.stopped), "stopped" if res.stopped else
                             ("avoiding" if res.active else "none"), climb_mps=float(out[2]))
