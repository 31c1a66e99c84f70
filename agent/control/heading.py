"""Heading consensus: agents turn towards their neighbours' mean heading (pure).

Forward cameras see a neighbour's view only where their fields of view overlap: at 40 m,
90 deg FOV, the relative-position error grows from ~5 % at equal headings to ~14 % at a
45 deg relative yaw and fails on half the pairs at 60 deg (``bench/fwd_yaw.py``). With no
magnetometer and no shared heading, each agent still measures every neighbour's relative
yaw ``psi_ij = yaw_j - yaw_i`` by vision; turning at

    r_i = k * arg( sum_j exp(i psi_ij) ),   |r_i| <= r_max

(the circular mean of the neighbours' headings relative to its own, rad/s, clockwise +) is
consensus on the circle: it uses only relative yaws, so it is the same law whatever each
vehicle's unknown local frame yaw, and for headings within an open half circle every agent
turns into the arc its neighbours span, so the spread of headings never grows and (graph
connected) shrinks to zero: the forward views come to overlap.

Safety: a yaw changes no position; the velocity command stays in the level frame, the
neighbour positions are carried through the own yaw by the odometry, and avoidance runs
unchanged on them. The rate is limited (``max_rate_dps``, default 5 deg/s, well inside
the autopilot's yaw-rate limit) and slewed (``max_accel_dps2``; in ``agent.core``), and a
``deadband_deg`` stops needless turning once the headings agree within the vision's yaw
accuracy. It runs while the agent climbs, hovers and flies formation, not in failsafe
holds; the heading it holds is the reference it turned to.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from protocol.mission import Mission


@dataclass(frozen=True)
class HeadingConsensus:
    """Tunables: ``gain_per_s`` (1/s) on the mean relative yaw, the rate limit (deg/s), the
    deadband (deg) on the mean relative yaw below which the agent does not turn."""

    gain_per_s: float = 0.2
    max_rate_dps: float = 5.0
    deadband_deg: float = 0.5
    #: how fast the rate may change (deg/s^2): a neighbour's turn stays smooth enough for
    #: the others' heading filters (``agent.fusion``)
    max_accel_dps2: float = 2.0

    def __post_init__(self) -> None:
        if not (self.gain_per_s > 0 and self.max_rate_dps > 0 and self.deadband_deg >= 0
                and self.max_accel_dps2 > 0):
            raise ValueError("heading consensus: gain, rate and acceleration limits > 0, "
                             "deadband >= 0")


def mean_relative_yaw(relative_yaws_rad: Iterable[float]) -> float:
    """Circular mean (rad, in (-pi, pi]) of the finite relative yaws (neighbour heading
    minus own, clockwise +); NaN when there is none or they cancel out."""
    s = c = 0.0
    n = 0
    for psi in relative_yaws_rad:
        if math.isfinite(psi):
            s += math.sin(psi)
            c += math.cos(psi)
            n += 1
    if n == 0 or math.hypot(s, c) < 1e-6 * n:
        return float("nan")
    return math.atan2(s, c)


def consensus_yaw_rate(relative_yaws_rad: Iterable[float],
                       cfg: HeadingConsensus | None = None) -> float:
    """Yaw rate (rad/s, clockwise +) of one agent towards its neighbours' mean heading, from
    their vision-measured relative yaws (rad); 0 without any, inside the deadband, or when
    they cancel out."""
    cfg = cfg or HeadingConsensus()
    m = mean_relative_yaw(relative_yaws_rad)
    if not math.isfinite(m) or abs(m) <= math.radians(cfg.deadband_deg):
        return 0.0
    lim = math.radians(cfg.max_rate_dps)
    return max(-lim, min(lim, cfg.gain_per_s * m))


def consensus_enabled(setting: str, mount_pitch_deg: float, leader: int | None) -> bool:
    """Whether an agent runs the heading consensus: ``setting`` is the mission's
    ``flight.heading_consensus`` (``on``, ``off``, ``auto`` = on for cameras less than
    60 deg below the horizon, whose views overlap only at similar headings); never with a
    leader (the leader-follower feed-forward turns the team, ``agent.control.leader``)."""
    if leader is not None or setting == "off":
        return False
    return setting == "on" or mount_pitch_deg < 60.0


def consensus_for(mission: Mission, vehicle_id: int) -> HeadingConsensus | None:
    """The heading consensus vehicle ``vehicle_id`` of ``mission`` runs (None: off), see
    :func:`consensus_enabled`."""
    cams = [v.camera for v in mission.vehicles if v.id == vehicle_id]
    pitch = cams[0].effective_pitch_deg if cams else 90.0
    return HeadingConsensus() if consensus_enabled(mission.flight.heading_consensus, pitch,
                                                   mission.formation.leader) else None
