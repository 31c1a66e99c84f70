"""Leader-follower flight (pure: no sockets, no clocks; time passed in).

The operator steers one vehicle, the *leader*, with a velocity in its own level frame and a
yaw rate (``protocol.messages.Steer``); the leader has no position either, it just flies
that command (through the collision avoidance). The gains are designed with the leader's
row free (``ground.gains.design_gains(leader=)``): the followers' rows still annihilate
every similarity direction, so the formation is an equilibrium wherever the leader is, and
with the leader standing still the followers' offsets converge as ``e' = A_FF e``.

While the leader moves, a follower applying only the law would lag behind it by
``~ |v| / (gain lambda)``. Each follower therefore adds a **feed-forward**: the velocity
its own place in the formation moves with. It gets it hop by hop, in the frame of the
neighbour it comes from (``protocol.messages.LeadVelocity``), and turns it into its own
frame with what it measures of that neighbour, the relative yaw ``psi`` (the neighbour's
heading minus its own) and the neighbour's position ``q`` (its own level frame):

    v_own = R(psi) v_src + omega J (p_own - p_src),   p_own - p_src = -q,   J (x, y) = (-y, x)

The level frame is (forward, right), "down" completes it: a yaw rate ``omega`` (rad/s,
clockwise seen from above) moves a point at ``r`` with ``omega J r``.

**The formation turns with the leader.** The feed-forward is the velocity of a rigid body
moving with the leader: translation plus rotation about the leader at the operator's yaw
rate, and every follower also yaws at that rate. So the formation keeps its place and
orientation in the leader's frame, like one vehicle: "forward" means the same for the whole
team, a V stays pointed where the leader flies, and the relative headings between
neighbours stay constant (their relative-yaw estimates and, for forward cameras, the view
overlaps stay as they were at the start). The alternative, a formation that keeps its world
orientation while the leader yaws, would leave the leader's forward cameras looking at the
wrong neighbours after a turn and the operator steering a shape whose orientation drifts
with nothing to restore it (rotation is in the kernel of the law).

Why this keeps convergence: the feed-forward of a rigid motion lies in the kernel
directions of the law (translation and rotation), so ``q' = A q + v_ff`` moves the
formation as a whole and leaves the error dynamics ``e' = A_FF e`` (plus the feed-forward's
errors: relative-yaw error times speed, and its delay). Heading invariance: ``R(psi)``
takes the source's frame to the own one whatever the two unknown headings are, and the
rotation term only uses the own measurement ``q``, so no agent needs a shared heading.

Units: m/s, rad/s inside (deg/s on the wire); positions metres in the own level frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from protocol.geometry import rot2


@dataclass(frozen=True)
class FeedForward:
    """A feed-forward: ``v_mps`` (2,) in the level frame of whoever holds it (forward,
    right), the formation's ``yaw_rate_rad_s`` (clockwise +), ``hops`` from the leader (0:
    the leader's own command) and ``stamp_s`` (the holder's clock: when it was made or
    received)."""

    v_mps: tuple[float, float]
    yaw_rate_rad_s: float
    hops: int
    stamp_s: float


def rotation_velocity(yaw_rate_rad_s: float, r_m: np.ndarray) -> np.ndarray:
    """Velocity (2,) m/s of a point at ``r_m`` (2,) (level frame, metres from the centre)
    of a rigid body yawing at ``yaw_rate_rad_s`` (clockwise seen from above)."""
    r = np.asarray(r_m, float)
    return float(yaw_rate_rad_s) * np.array([-r[1], r[0]])


def relay_feedforward(v_src_mps: np.ndarray, yaw_rate_rad_s: float, relative_yaw_rad: float,
                      q_src_m: np.ndarray) -> np.ndarray:
    """The feed-forward (2,) m/s at this agent (own level frame) from a neighbour's: its
    ``v_src_mps`` (2,) in *its* level frame, the formation yaw rate, the neighbour's
    heading minus ours ``relative_yaw_rad`` and its position ``q_src_m`` (2,) m in our
    level frame (module docstring)."""
    v = rot2(float(relative_yaw_rad)) @ np.asarray(v_src_mps, float)
    return np.asarray(v + rotation_velocity(yaw_rate_rad_s, -np.asarray(q_src_m, float)))


@dataclass(frozen=True)
class LeadConfig:
    """``max_age_s``: a neighbour's feed-forward older than this is not used (s);
    ``max_hops``: longest relay chain accepted."""

    max_age_s: float = 1.5
    max_hops: int = 32


class LeadFollow:
    """One agent's part in leader-follower flight (module docstring).

    ``vehicle_id``: this agent; ``leader``: the leader's vehicle id. Feed it the operator's
    commands (leader only, :meth:`on_steer`) and the neighbours' feed-forwards
    (:meth:`on_neighbour`); :meth:`command` gives this tick's feed-forward in the own
    level frame, which is also what the agent shares with its neighbours.
    """

    def __init__(self, vehicle_id: int, leader: int, config: LeadConfig | None = None) -> None:
        self.vehicle_id = int(vehicle_id)
        self.leader = int(leader)
        self.cfg = config or LeadConfig()
        self._steer: tuple[float, float, float, float, float] | None = None
        self._nb: dict[int, FeedForward] = {}
        self.last: FeedForward | None = None
        self.source: int | None = None  # neighbour the last feed-forward came from

    @property
    def is_leader(self) -> bool:
        """Whether this agent is the leader (flies the operator's command, no law)."""
        return self.vehicle_id == self.leader

    def on_steer(self, t_s: float, forward_mps: float, right_mps: float,
                 yaw_rate_dps: float, valid_s: float) -> bool:
        """An operator command received at ``t_s`` (own clock), valid for ``valid_s``;
        ignored (False) when not the leader or not finite."""
        vals = (t_s, forward_mps, right_mps, yaw_rate_dps, valid_s)
        if not self.is_leader or not all(map(math.isfinite, vals)) or valid_s <= 0:
            return False
        if self._steer is not None and t_s < self._steer[0]:
            return False
        self._steer = (float(t_s), float(forward_mps), float(right_mps),
                       math.radians(yaw_rate_dps), float(valid_s))
        return True

    def on_neighbour(self, j: int, t_s: float, forward_mps: float, right_mps: float,
                     yaw_rate_dps: float, hops: int) -> bool:
        """Neighbour ``j``'s feed-forward (its level frame) received at ``t_s``; ignored
        (False) when from ourselves, not finite, or a longer chain than allowed."""
        vals = (t_s, forward_mps, right_mps, yaw_rate_dps)
        if j == self.vehicle_id or not all(map(math.isfinite, vals)) or \
                not 0 <= hops <= self.cfg.max_hops:
            return False
        self._nb[int(j)] = FeedForward((float(forward_mps), float(right_mps)),
                                       math.radians(yaw_rate_dps), int(hops), float(t_s))
        return True

    def operator(self, t_s: float) -> tuple[np.ndarray, float]:
        """The leader's operator command at ``t_s``: velocity (2,) m/s (level frame) and
        yaw rate (rad/s); zero once the last command's ``valid_s`` ran out (deadman)."""
        s = self._steer
        if s is None or t_s - s[0] > s[4]:
            return np.zeros(2), 0.0
        return np.array([s[1], s[2]]), s[3]

    def command(self, t_s: float, q_local: Mapping[int, np.ndarray],
                relative_yaw: Mapping[int, float]) -> FeedForward | None:
        """This tick's feed-forward in the own level frame (None: none available, fly the
        law alone). Leader: the operator's command (hops 0). Follower: from the fresh
        neighbour closest to the leader in hops (then the newest) that it can place
        (``q_local`` position, m, and ``relative_yaw`` rad known and finite)."""
        if self.is_leader:
            v, w = self.operator(t_s)
            self.source = None
            self.last = FeedForward((float(v[0]), float(v[1])), w, 0, t_s)
            return self.last
        best: tuple[int, float, int] | None = None
        for j, ff in self._nb.items():
            if t_s - ff.stamp_s > self.cfg.max_age_s or j not in q_local:
                continue
            psi = relative_yaw.get(j, math.nan)
            if not math.isfinite(psi):
                continue
            key = (ff.hops, -ff.stamp_s, j)
            if best is None or key < best:
                best = key
        if best is None:
            self.source = None
            self.last = None
            return None
        j = best[2]
        ff = self._nb[j]
        v = relay_feedforward(np.array(ff.v_mps), ff.yaw_rate_rad_s, relative_yaw[j],
                              np.asarray(q_local[j], float))
        self.source = j
        self.last = FeedForward((float(v[0]), float(v[1])), ff.yaw_rate_rad_s, ff.hops + 1,
                                t_s)
        return self.last
