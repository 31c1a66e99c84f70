"""Tunables of the agent's pure core (:class:`agent.core.AgentCore`): the mission's flight
limits plus the core's own gains, timeouts and filter settings (seconds, metres, 1/s)."""

from __future__ import annotations

from dataclasses import dataclass, field

from agent.control.heading import HeadingConsensus
from agent.fusion import FusionConfig
from protocol.mission import FlightConfig


@dataclass
class CoreConfig:
    """Tunables of the core (mission flight limits plus shell-level gains)."""

    flight: FlightConfig = field(default_factory=FlightConfig)
    takeoff_altitude_m: float = 3.0  # PX4 takeoff height before the offboard climb
    climb_speed_mps: float = 2.0
    altitude_tolerance_m: float = 1.0
    k_altitude: float = 0.8  # 1/s
    k_yaw: float = 1.0  # 1/s
    max_yawspeed_dps: float = 30.0
    #: the ground counts as lost this long (s) after the shell last saw it alive (its
    #: liveliness token, and a status within 3 s): a killed ground's token goes at once
    #: (flagged after ~1 s), a hung one's with its link lease (2 s, then ~3 s)
    ground_timeout_s: float = 1.0
    #: the autopilot link counts as down this long (s) before ``mavlink_lost``, counted from
    #: MAVSDK's disconnection or from the last fresh telemetry (``agent.link_watch``)
    reconnect_grace_s: float = 2.0
    telemetry_stale_s: float = 1.0  # attitude stamp unchanged this long: stale telemetry
    clock_settle_s: float = 3.0  # hold this long after a clock step (own or a neighbour's)
    gate_m: float = 1.0  # outlier gate on a new fix vs the carried previous one ...
    gate_frac: float = 0.15  # ... or this fraction of the distance, whichever is larger
    gate_resets: int = 3  # this many outliers in a row are accepted
    smoothing: float = 0.4  # weight of a new fix against the prediction
    second_hop_age_s: float = 3.0  # second-hand positions older than this are dropped ...
    second_hop_blind_s: float = 10.0  # ... but one inside the safety radius stops us this long
    #: an agent within the safety radius whose estimate is older than this (or that reports
    #: us within the safety radius while we have no fresh estimate of it): stop
    proximity_stale_s: float = 1.0
    close_call_hold_s: float = 2.0
    #: temporal fusion of the fixes (``agent.fusion``: a Kalman filter per neighbour in the
    #: odometry frame); False = the older gate-and-blend filter (``gate_*``, ``smoothing``)
    fusion: bool = True
    fusion_config: FusionConfig | None = None  # None = defaults + the mission speed limit
    #: with fusion, a track older than ``flight.estimate_max_age_s`` is still used while its
    #: predicted position sigma stays below max(fusion_sigma_m, fusion_sigma_frac * distance),
    #: up to this age (s)
    fusion_max_age_s: float = 8.0
    fusion_sigma_m: float = 0.6
    fusion_sigma_frac: float = 0.1
    #: the law needs every sensing neighbour: while one of them (alive) has no usable
    #: estimate, the law's term is withheld (the agent holds, avoidance stays on) instead
    #: of flying the partial sum, which is not zero at the formation (a lossy radio's late
    #: fixes made vehicles dart off at up to the speed limit). False: the partial sum.
    law_needs_all: bool = True
    #: leader-follower (``agent.control.leader``): the leader's vehicle id (None: none)
    leader: int | None = None
    #: heading consensus (``agent.control.heading``; None: hold the heading)
    heading: HeadingConsensus | None = None
