"""The agent's data types: what flows between its pure core and its shells.

Each control tick the shell hands :class:`agent.core.AgentCore` an :class:`AgentInputs`
(telemetry, neighbour fixes, liveliness, ground commands; stamped with the caller's time
``t_s`` in seconds) and gets back an :class:`AgentOutput` (the autopilot :class:`Setpoint`,
acks, events, coordination messages). :class:`AgentSnapshot` is the status content the
shell publishes (as a ``protocol.messages.AgentReport``, see ``agent.status``).

Frames (``protocol.geometry``):

- *level frame*: the vehicle's own horizontal frame, x forward and y right of its IMU
  heading projected on the level plane (PX4 ``BODY_NED`` velocity frame). Neighbour
  positions and the control ``u`` live here; no frame is shared between vehicles.
- *odometry frame*: the vehicle's own dead-reckoned NED-aligned frame (``agent.odometry``);
  it only carries neighbour fixes from their capture time to now and never leaves the
  agent.

:class:`FormationController` is the formation-control seam: everything the core asks of a
controller (``agent.controller.GainsController`` implements it).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np

from protocol.coord import CoordMessage


class Mode(StrEnum):
    """What the autopilot shell should be doing."""

    IDLE = "idle"  # on the ground, nothing
    TAKEOFF = "takeoff"  # arm and take off (PX4 AUTO.TAKEOFF)
    VELOCITY = "velocity"  # offboard, body-frame velocity setpoint
    LAND = "land"  # PX4 AUTO.LAND


@dataclass(frozen=True)
class Telemetry:
    """Autopilot state at one instant. Velocity is the autopilot's own estimate in NED m/s;
    attitude radians (NED/FRD); altitude metres above ground (NaN if unknown)."""

    connected: bool = False
    healthy: bool = False
    armed: bool = False
    in_air: bool = False
    altitude_m: float = float("nan")
    velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    #: PX4's mode when it took the vehicle out of the agent's offboard control (an
    #: operator's hold or land from a ground-control station, or a PX4 failsafe); "" while
    #: the agent is in control. Reported as the ``px4_takeover`` failsafe.
    px4_takeover: str = ""
    #: the vehicle's own time stamp of its newest attitude message (µs of its clock, e.g.
    #: PX4's ``time_boot_ms`` of ATTITUDE); 0 when not reported. An unchanged stamp is stale
    #: telemetry (``agent.link_watch``).
    stamp_us: int = 0


@dataclass(frozen=True)
class Setpoint:
    """Autopilot intent: ``mode`` plus, for VELOCITY, a body-frame setpoint
    (forward, right, down m/s; yaw rate deg/s, PX4 ``VelocityBodyYawspeed`` units)."""

    mode: Mode
    forward_mps: float = 0.0
    right_mps: float = 0.0
    down_mps: float = 0.0
    yawspeed_dps: float = 0.0


@dataclass(frozen=True)
class NeighbourFix:
    """One estimate of neighbour ``vehicle_id``: ``position_m`` (2,) metres in this agent's
    level frame at ``stamp_s`` (this agent's clock: when its own image was captured),
    ``quality`` in [0, 1], ``relative_yaw_rad`` the neighbour's heading minus the own
    (clockwise +; NaN when unknown)."""

    vehicle_id: int
    position_m: tuple[float, float]
    stamp_s: float
    quality: float = 1.0
    relative_yaw_rad: float = float("nan")
    #: 3-D formations (``agent.control.vertical``): the neighbour camera's height above the
    #: own from the image pair (m), and the neighbour's altitude minus the own (each above
    #: its own ground, m) at the same captures; NaN when unknown
    up_m: float = float("nan")
    alt_diff_m: float = float("nan")


@dataclass(frozen=True)
class Command:
    """A ground command as the core sees it (decoded from ``protocol.messages.Command``).
    ``epoch`` identifies the ground station run, ``seq`` increases; ``name`` is one of
    ``protocol.messages.COMMANDS`` (anything else is refused)."""

    epoch: int
    seq: int
    name: str
    gains_version: int = 0


@dataclass(frozen=True)
class Ack:
    """Acknowledgement of one command by this agent."""

    epoch: int
    seq: int
    name: str
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class ControlResult:
    """What a formation controller returns: ``u`` (2,) m/s in the level frame (saturated),
    the avoidance rotation applied (rad), whether avoidance stopped the agent, and a short
    gridlock-resolution state tag."""

    u_mps: tuple[float, float]
    avoidance_rad: float = 0.0
    stopped: bool = False
    gridlock: str = "none"
    #: 3-D formations: the vertical velocity to fly (m/s, up +); None: hold the altitude
    climb_mps: float | None = None


class FormationController(Protocol):
    """The formation-control seam: maps current neighbour positions (level frame, metres,
    already compensated to now) to a velocity command, and takes part in gridlock
    resolution by slot swaps when :attr:`resolves_gridlock`."""

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Vehicle ids of the current sensing neighbours (slot swaps change them)."""
        ...

    @property
    def slot(self) -> int:
        """The formation slot this agent flies (index into the gains design)."""
        ...

    @property
    def active(self) -> tuple[int, ...]:
        """The vehicle ids of the gains design, in design order: coordinator index ``k``
        (``protocol.coord`` senders) is vehicle ``active[k]``."""
        ...

    @property
    def resolves_gridlock(self) -> bool:
        """Whether this controller runs the slot-swap protocol (``agent.control.gridlock``)."""
        ...

    def slot_of(self, vehicle_id: int) -> int | None:
        """Formation slot flown by ``vehicle_id`` under the current assignment."""
        ...

    def compute(self, t_s: float, q_local: Mapping[int, np.ndarray],
                others: Mapping[int, np.ndarray] | None = None, *,
                feedforward_mps: tuple[float, float] | None = None,
                law: bool = True, dz_m: Mapping[int, float] | None = None) -> ControlResult:
        """Velocity command from the neighbours' level-frame positions ``q_local``
        ``{vehicle: (2,)}``; ``others``: positions of further agents (not sensing
        neighbours) known second hand, for collision avoidance only;
        ``feedforward_mps``: a level-frame velocity added before avoidance (leader-follower);
        ``law`` False: no formation term (the leader); ``dz_m``: 3-D formations, the
        neighbours' heights above this agent (m; ``agent.control.vertical``)."""
        ...

    def coordinate(self, t_s: float, inbox: tuple[CoordMessage, ...],
                   q_local: Mapping[int, np.ndarray], others: Mapping[int, np.ndarray] | None,
                   forming: bool) -> list[CoordMessage]:
        """One gridlock-resolution step: feed the received coordination messages, take part
        in a round while ``forming``; returns the messages to publish."""
        ...


@dataclass(frozen=True)
class AgentInputs:
    """Everything the core sees at one tick; ``t_s`` seconds on the caller's clock."""

    t_s: float
    telemetry: Telemetry
    fixes: tuple[NeighbourFix, ...] = ()
    alive: frozenset[int] = frozenset()  # vehicles whose liveliness token is present
    ground_alive: bool = False
    ground_phase: str = ""  # the ground's mission phase from its newest status ("": none)
    commands: tuple[Command, ...] = ()
    vision_ready: bool = True  # the vision pipeline is warmed up (JIT compiled)
    second_hop: tuple[NeighbourFix, ...] = ()  # non-neighbours from neighbours' reports
    #: (agent, distance_m, stamp_s): a neighbour reported seeing *this* agent that close
    close_calls: tuple[tuple[int, float, float], ...] = ()
    #: (agent, forward_mps, right_mps, stamp_s): a neighbour's own velocity estimate in *its*
    #: level frame, as shared in its status (fused when ``CoreConfig.fusion`` is on)
    neighbour_velocities: tuple[tuple[int, float, float, float], ...] = ()
    #: (agent, altitude_m, stamp_s): a neighbour's altitude above its ground, from its
    #: status (3-D formations: ``agent.control.vertical``)
    neighbour_altitudes: tuple[tuple[int, float, float], ...] = ()
    #: decoded gridlock-coordination messages (``protocol.coord``) received since last tick
    coord: tuple[CoordMessage, ...] = ()
    #: team time minus ``t_s`` (s; ``agent.clock_sync``): gridlock rounds run on team time
    team_clock_offset_s: float = 0.0
    #: neighbours whose clock offset estimate restarted since the last tick (a clock step
    #: on either side, ``agent.clock_sync``): their stamps were mapped off by the step
    resync: frozenset[int] = frozenset()
    #: leader-follower (``agent.control.leader``): the operator's commands to this agent
    #: (leader only) ``(stamp_s, forward_mps, right_mps, yaw_rate_dps, valid_s)``, and the
    #: neighbours' feed-forwards ``(agent, stamp_s, forward_mps, right_mps, yaw_rate_dps,
    #: hops)`` in *their* level frames, received since the last tick
    steer: tuple[tuple[float, float, float, float, float], ...] = ()
    lead: tuple[tuple[int, float, float, float, float, int], ...] = ()


@dataclass(frozen=True)
class AgentOutput:
    """What the core decided at one tick: the autopilot setpoint, the acks to send, logged
    events, and gridlock-coordination messages to publish."""

    setpoint: Setpoint
    acks: tuple[Ack, ...] = ()
    events: tuple[str, ...] = ()
    coord: tuple[CoordMessage, ...] = ()
    #: leader-follower: this agent's feed-forward to share ``(forward_mps, right_mps,
    #: yaw_rate_dps, hops)`` in its own level frame (None: none this tick)
    lead: tuple[float, float, float, int] | None = None


@dataclass(frozen=True)
class NeighbourView:
    """Status view of one neighbour estimate: age (s), quality, level-frame position (m)
    and relative yaw (rad, NaN when unknown)."""

    vehicle_id: int
    age_s: float
    quality: float
    position_m: tuple[float, float]
    relative_yaw_rad: float = float("nan")


@dataclass(frozen=True)
class AgentSnapshot:
    """Status content (published at 1-2 Hz by the shell)."""

    vehicle_id: int
    phase: str  # a protocol.messages.AgentPhase value
    failsafes: tuple[str, ...]
    altitude_m: float
    gains_version: int
    neighbours: tuple[NeighbourView, ...]
    #: formation error of the own neighbourhood (``protocol.formation``), NaN if unknown
    local_error: float
    avoidance_rad: float
    stopped: bool
    gridlock: str
    speed_mps: float
    #: own velocity estimate in the own level frame (forward, right) m/s, shared with the
    #: neighbours so that their filters can predict this agent's motion
    velocity_level_mps: tuple[float, float] = (0.0, 0.0)
    slot: int = -1  # formation slot flown (gains design index); -1 without gains
