"""The onboard agent: a pure state machine with failsafes, and the asyncio shell around it.

:class:`AgentCore` is pure: no sockets, no clocks. Each control tick the shell hands it an
:class:`AgentInputs` (telemetry, the neighbours' latest relative-position fixes, liveliness,
ground commands, all stamped with the caller's time ``t_s`` in seconds) and gets back an
:class:`AgentOutput` (what the autopilot should do, the acks to send, logged events).

Frames (see ``agent/camera.py``):
- *level frame*: the vehicle's own horizontal frame, x forward and y right of its IMU heading
  projected on the level plane (PX4 ``BODY_NED`` velocity frame). Neighbour positions and the
  control ``u`` live here; no frame is shared between vehicles.
- *odometry frame*: the vehicle's own dead-reckoned NED-aligned frame, integrated from the
  autopilot's velocity estimate and IMU yaw. It only carries neighbour fixes from their
  capture time to now (a few hundred ms); it never leaves the agent and is never a position
  reported by the autopilot.

Inputs the agent uses: camera, IMU attitude, altitude above ground, own velocity estimate,
neighbours' messages. **Never horizontal position.**

Neighbour estimates are fused over time (``agent.fusion``: a Kalman filter per neighbour in
the odometry frame, predicted with the neighbour's own velocity shared in its status); the
pose of each sensing link is estimated at one end while that end keeps reporting it (the
other end inverts it: :meth:`AgentShell.estimates_link`); with ``flight.gridlock`` the
agents resolve gridlock by agreed slot swaps (``agent.control.gridlock``), which change an
agent's gains row and its sensing neighbours.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from agent.fusion import rot2
from deploy.mission import FlightConfig

# --------------------------------------------------------------------------- data types


class Phase(StrEnum):
    """Agent mission phase (the value is what status shows)."""

    BOOT = "boot"  # waiting for the autopilot link and health
    READY = "ready"  # on the ground, healthy, waiting for takeoff
    TAKEOFF = "takeoff"  # arm + PX4 takeoff issued
    CLIMB = "climb"  # offboard climb to the mission altitude
    HOVER = "hover"  # at altitude, zero horizontal velocity (hold)
    FORMATION = "formation"  # running the formation control law
    LANDING = "landing"  # land issued
    LANDED = "landed"  # back on the ground after a flight


class Mode(StrEnum):
    """What the autopilot shell should be doing."""

    IDLE = "idle"  # on the ground, nothing
    TAKEOFF = "takeoff"  # arm and take off (PX4 AUTO.TAKEOFF)
    VELOCITY = "velocity"  # offboard, body-frame velocity setpoint
    LAND = "land"  # PX4 AUTO.LAND


#: ground commands the agent obeys (names as in protocol.messages.COMMANDS; "start" = fly formation)
COMMANDS = ("takeoff", "start", "hold", "land", "abort", "ping")

#: level-frame (forward, right) -> the mission shape's right-handed (x, y) frame seen from
#: above with z up: (forward, left). Its own inverse.
LEVEL_TO_SHAPE = np.array([1.0, -1.0])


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


@dataclass(frozen=True)
class NeighbourFix:
    """One estimate of neighbour ``vehicle_id``: ``position_m`` (2,) metres in this agent's
    level frame at ``stamp_s`` (this agent's clock: when its own image was captured),
    ``quality`` in [0, 1]."""

    vehicle_id: int
    position_m: tuple[float, float]
    stamp_s: float
    quality: float = 1.0
    relative_yaw_rad: float = float("nan")  # neighbour heading - own heading (clockwise +)


@dataclass(frozen=True)
class Command:
    """A ground command. ``epoch`` identifies the ground station run, ``seq`` increases."""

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


class FormationController(Protocol):
    """The formation-control seam: maps current neighbour positions (level frame, metres,
    already compensated to now) to a velocity command."""

    neighbours: tuple[int, ...]

    def compute(self, t_s: float, q_local: Mapping[int, np.ndarray],
                others: Mapping[int, np.ndarray] | None = None) -> ControlResult:
        """``others``: positions of further agents (not sensing neighbours) known second
        hand, for collision avoidance only."""
        ...


@dataclass(frozen=True)
class AgentInputs:
    """Everything the core sees at one tick; ``t_s`` seconds on the caller's clock."""

    t_s: float
    telemetry: Telemetry
    fixes: tuple[NeighbourFix, ...] = ()
    alive: frozenset[int] = frozenset()  # vehicles whose liveliness token is present
    ground_alive: bool = False
    commands: tuple[Command, ...] = ()
    vision_ready: bool = True  # the vision pipeline is warmed up (JIT compiled)
    second_hop: tuple[NeighbourFix, ...] = ()  # non-neighbours from neighbours' reports
    #: (agent, distance_m, stamp_s): a neighbour reported seeing *this* agent that close
    close_calls: tuple[tuple[int, float, float], ...] = ()
    #: (agent, forward_mps, right_mps, stamp_s): a neighbour's own velocity estimate in *its*
    #: level frame, as shared in its status (fused when ``CoreConfig.fusion`` is on)
    neighbour_velocities: tuple[tuple[int, float, float, float], ...] = ()
    #: decoded gridlock-coordination messages (``protocol.coord``) received since last tick
    coord: tuple[Any, ...] = ()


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
class AgentOutput:
    setpoint: Setpoint
    acks: tuple[Ack, ...] = ()
    events: tuple[str, ...] = ()
    coord: tuple[Any, ...] = ()  # gridlock-coordination messages to publish


@dataclass(frozen=True)
class NeighbourView:
    """Status view of one neighbour estimate."""

    vehicle_id: int
    age_s: float
    quality: float
    position_m: tuple[float, float]
    relative_yaw_rad: float = float("nan")


@dataclass(frozen=True)
class AgentSnapshot:
    """Status content (published at 1-2 Hz by the shell)."""

    vehicle_id: int
    phase: str
    failsafes: tuple[str, ...]
    altitude_m: float
    gains_version: int
    neighbours: tuple[NeighbourView, ...]
    local_error: float  # similarity-aligned error of own neighbourhood / its size, NaN if none
    avoidance_rad: float
    stopped: bool
    gridlock: str
    speed_mps: float
    #: own velocity estimate in the own level frame (forward, right) m/s, shared with the
    #: neighbours so that their filters can predict this agent's motion
    velocity_level_mps: tuple[float, float] = (0.0, 0.0)
    slot: int = -1  # formation slot flown (gains design index); -1 without gains


# --------------------------------------------------------------------------- pure helpers


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def local_formation_error(
    positions_m: Mapping[int, np.ndarray], shape: np.ndarray, self_id: int
) -> float:
    """Similarity-aligned error of an agent's neighbourhood, as a fraction of its size.

    ``positions_m`` maps neighbour id -> (2,) position in a frame of the same handedness as
    ``shape`` (the agent itself at the origin; level-frame positions times
    :data:`LEVEL_TO_SHAPE`); ``shape`` is the desired ``(n, 2)`` formation. Fits
    ``z = a w + b`` (complex a: rotation + scale, b: translation) by least squares between
    desired ``w`` and measured ``z`` and returns RMS residual / RMS size of the desired
    subset about its centroid. NaN with fewer than 2 neighbours (nothing to compare).
    """
    ids = [self_id, *sorted(positions_m)]
    if len(ids) < 3:
        return float("nan")
    z = np.array([0j] + [complex(*np.asarray(positions_m[j], float)[:2]) for j in ids[1:]])
    w = np.array([complex(*shape[j][:2]) for j in ids])
    wc, zc = w - w.mean(), z - z.mean()
    size = math.sqrt(float(np.mean(np.abs(wc) ** 2)))
    if size <= 0 or not np.all(np.isfinite(z)):
        return float("nan")
    a = np.vdot(wc, zc) / np.vdot(wc, wc)
    zsize = math.sqrt(float(np.mean(np.abs(zc) ** 2)))
    if zsize <= 1e-9:
        return 1.0
    # residual measured relative to the measured size: scale-free
    resid = zc - a * wc
    return float(math.sqrt(float(np.mean(np.abs(resid) ** 2))) / zsize)


class Odometry:
    """Dead reckoning in the agent's own NED-aligned frame from its velocity estimate and
    IMU yaw, kept for a few seconds to carry neighbour fixes from capture time to now."""

    def __init__(self, horizon_s: float = 5.0) -> None:
        self._hist: deque[tuple[float, float, float, float]] = deque()
        self._horizon = horizon_s

    def update(self, t_s: float, v_north: float, v_east: float, yaw_rad: float) -> None:
        if self._hist:
            t0, x0, y0, _ = self._hist[-1]
            dt = min(max(t_s - t0, 0.0), 1.0)
            x, y = x0 + v_north * dt, y0 + v_east * dt
        else:
            x = y = 0.0
        self._hist.append((t_s, x, y, yaw_rad))
        while len(self._hist) > 2 and self._hist[0][0] < t_s - self._horizon:
            self._hist.popleft()

    def at(self, t_s: float) -> tuple[float, float, float] | None:
        """(x, y, yaw) at ``t_s`` (linear interpolation; clamped to the kept history)."""
        if not self._hist:
            return None
        h = self._hist
        if t_s <= h[0][0]:
            return h[0][1:]
        if t_s >= h[-1][0]:
            return h[-1][1:]
        for k in range(len(h) - 1, 0, -1):
            ta, tb = h[k - 1][0], h[k][0]
            if ta <= t_s <= tb:
                f = 0.0 if tb <= ta else (t_s - ta) / (tb - ta)
                xa, ya, wa = h[k - 1][1:]
                xb, yb, wb = h[k][1:]
                return (xa + f * (xb - xa), ya + f * (yb - ya), wa + f * wrap_pi(wb - wa))
        return h[-1][1:]

    def carry(self, position_m: np.ndarray, stamp_s: float, now_s: float) -> np.ndarray:
        """A level-frame position fixed at ``stamp_s`` expressed in the level frame at
        ``now_s`` (compensates own translation and yaw since capture)."""
        a, b = self.at(stamp_s), self.at(now_s)
        if a is None or b is None:
            return np.asarray(position_m, float)
        p_world = np.array(a[:2]) + rot2(a[2]) @ np.asarray(position_m, float)
        return rot2(b[2]).T @ (p_world - np.array(b[:2]))


# --------------------------------------------------------------------------- the core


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
    ground_timeout_s: float = 3.0  # ground silent this long -> lost
    reconnect_grace_s: float = 2.0
    gate_m: float = 1.0  # outlier gate on a new fix vs the carried previous one ...
    gate_frac: float = 0.15  # ... or this fraction of the distance, whichever is larger
    gate_resets: int = 3  # this many outliers in a row are accepted
    smoothing: float = 0.4  # weight of a new fix against the prediction
    second_hop_age_s: float = 3.0  # second-hand positions older than this are dropped
    #: an agent within the safety radius whose estimate is older than this (or that reports
    #: us within the safety radius while we have no fresh estimate of it): stop
    proximity_stale_s: float = 1.0
    close_call_hold_s: float = 2.0
    #: temporal fusion of the fixes (``agent.fusion``: a Kalman filter per neighbour in the
    #: odometry frame); False = the older gate-and-blend filter (``gate_*``, ``smoothing``)
    fusion: bool = True
    fusion_config: Any = None  # agent.fusion.FusionConfig; None = defaults + speed limit
    #: with fusion, a track older than ``flight.estimate_max_age_s`` is still used while its
    #: predicted position sigma stays below max(fusion_sigma_m, fusion_sigma_frac * distance),
    #: up to this age (s)
    fusion_max_age_s: float = 8.0
    fusion_sigma_m: float = 0.6
    fusion_sigma_frac: float = 0.1


class AgentCore:
    """The agent's mission state machine and failsafes (pure: time passed in).

    ``controller_factory(gains)`` builds the formation controller from the gains handed out
    by the ground station; :meth:`set_gains` installs them (``None`` = no valid gains: the
    agent refuses the ``formation`` command).
    """

    def __init__(self, vehicle_id: int, shape: np.ndarray, config: CoreConfig | None = None,
                 controller_factory: Callable[[object], FormationController] | None = None
                 ) -> None:
        self.vehicle_id = int(vehicle_id)
        self.shape = np.asarray(shape, float)
        self.cfg = config or CoreConfig()
        self._factory = controller_factory
        self.phase = Phase.BOOT
        self.controller: FormationController | None = None
        self.gains_version = 0
        self.failsafes: set[str] = set()
        self._fixes: dict[int, NeighbourFix] = {}
        self._outliers: dict[int, int] = {}
        self._second_hop: dict[int, NeighbourFix] = {}
        self._close_calls: dict[int, tuple[float, float]] = {}
        self.outliers_total = 0
        self._last_any_fix_s: float | None = None
        self._formation_since_s: float | None = None
        self._ground_seen_s: float | None = None
        self._ground_lost_since_s: float | None = None
        self._last_cmd: tuple[int, int] = (-1, -1)
        self._last_ack: Ack | None = None
        self._formation_pending = False
        self._yaw_ref: float | None = None
        self._airborne_since_s: float | None = None
        self._disconnected_since_s: float | None = None
        self._odom = Odometry()
        from agent.fusion import FusionConfig, NeighbourTrack

        self._track_cls = NeighbourTrack
        self._fusion_cfg = self.cfg.fusion_config or FusionConfig(
            speed_limit_mps=self.cfg.flight.max_speed_mps)
        self.tracks: dict[int, NeighbourTrack] = {}
        #: the estimates kept at the last tick (filtered, at their fix stamps)
        self.accepted: list[NeighbourFix] = []
        self._last_ctrl = ControlResult((0.0, 0.0))
        self._last_error = float("nan")
        self._tel = Telemetry()
        self._t = 0.0

    # ---------------------------------------------------------------- gains
    def set_gains(self, gains: object | None, version: int) -> str | None:
        """Install gains (or clear them with ``None``); returns an error text or None."""
        if gains is None:
            self.controller = None
            self.gains_version = 0
            return None
        if self._factory is None:
            return "no controller factory"
        try:
            ctrl = self._factory(gains)
        except (ValueError, KeyError, TypeError) as exc:
            self.controller = None
            self.gains_version = 0
            return f"invalid gains: {exc}"
        self.controller = ctrl
        self.gains_version = int(version)
        return None

    # ---------------------------------------------------------------- helpers
    def _fail_on(self, name: str, events: list[str]) -> None:
        if name not in self.failsafes:
            self.failsafes.add(name)
            events.append(f"failsafe on: {name}")

    def _fail_off(self, name: str, events: list[str]) -> None:
        if name in self.failsafes:
            self.failsafes.discard(name)
            events.append(f"failsafe off: {name}")

    def _goto(self, phase: Phase, events: list[str], why: str = "") -> None:
        if phase != self.phase:
            events.append(f"phase {self.phase.value} -> {phase.value}" + (f" ({why})" if why
                                                                         else ""))
            self.phase = phase
            if phase == Phase.FORMATION:
                self._formation_since_s = self._t
            if phase in (Phase.CLIMB, Phase.HOVER) and self._yaw_ref is None:
                self._yaw_ref = self._tel.yaw_rad

    def _hold_setpoint(self, tel: Telemetry, u: tuple[float, float] = (0.0, 0.0)) -> Setpoint:
        """Velocity setpoint with altitude and heading hold; ``u`` horizontal (level frame)."""
        target = self.cfg.flight.altitude_m
        down = 0.0
        if math.isfinite(tel.altitude_m):
            down = self.cfg.k_altitude * (tel.altitude_m - target)
            down = max(-self.cfg.climb_speed_mps, min(self.cfg.climb_speed_mps, down))
        yaw_ref = self._yaw_ref if self._yaw_ref is not None else tel.yaw_rad
        yawspeed = -math.degrees(self.cfg.k_yaw * wrap_pi(tel.yaw_rad - yaw_ref))
        lim = self.cfg.max_yawspeed_dps
        yawspeed = max(-lim, min(lim, yawspeed))
        return Setpoint(Mode.VELOCITY, float(u[0]), float(u[1]), down, yawspeed)

    # ---------------------------------------------------------------- commands
    def _handle_command(self, cmd: Command, events: list[str]) -> Ack:
        def ack(ok: bool, reason: str = "") -> Ack:
            return Ack(cmd.epoch, cmd.seq, cmd.name, ok, reason)

        airborne = self.phase in (Phase.TAKEOFF, Phase.CLIMB, Phase.HOVER, Phase.FORMATION)
        name = cmd.name
        if name not in COMMANDS:
            return ack(False, f"unknown command {name!r}")
        if name == "takeoff":
            if self.phase == Phase.READY:
                self._goto(Phase.TAKEOFF, events, "command")
                return ack(True)
            if airborne:
                return ack(True, "already airborne")
            return ack(False, f"cannot take off in phase {self.phase.value}")
        if name == "ping":
            return ack(True, self.phase.value)
        if name == "start":
            if self.controller is None:
                return ack(False, "no valid gains")
            if cmd.gains_version and cmd.gains_version != self.gains_version:
                return ack(False, f"gains version {self.gains_version} != {cmd.gains_version}")
            if self.phase in (Phase.HOVER, Phase.FORMATION):
                self._goto(Phase.FORMATION, events, "command")
                return ack(True)
            if self.phase in (Phase.TAKEOFF, Phase.CLIMB, Phase.READY):
                self._formation_pending = True
                return ack(True, "queued until at altitude")
            return ack(False, f"cannot fly formation in phase {self.phase.value}")
        if name == "hold":
            self._formation_pending = False
            if self.phase == Phase.FORMATION:
                self._goto(Phase.HOVER, events, "hold command")
            return ack(True)
        # land / abort
        self._formation_pending = False
        if airborne:
            self._goto(Phase.LANDING, events, f"{name} command")
            return ack(True)
        return ack(True, f"not airborne ({self.phase.value})")

    # ---------------------------------------------------------------- tick
    def step(self, inp: AgentInputs) -> AgentOutput:
        """Advance the state machine by one control tick."""
        events: list[str] = []
        self.accepted = []
        t, tel = inp.t_s, inp.telemetry
        self._t, self._tel = t, tel
        self._odom.update(t, tel.velocity_ned_mps[0], tel.velocity_ned_mps[1], tel.yaw_rad)

        # --- autopilot link
        if not tel.connected:
            if self._disconnected_since_s is None:
                self._disconnected_since_s = t
            if t - self._disconnected_since_s >= self.cfg.reconnect_grace_s or \
                    self.phase == Phase.BOOT:
                self._fail_on("mavlink_lost", events)
        else:
            self._disconnected_since_s = None
            self._fail_off("mavlink_lost", events)

        if self.phase == Phase.BOOT and tel.connected and tel.healthy and not tel.in_air \
                and inp.vision_ready:
            self._goto(Phase.READY, events, "autopilot healthy, vision ready")

        # --- ground liveness
        if inp.ground_alive or inp.commands:
            self._ground_seen_s = t
        if self._ground_seen_s is not None and t - self._ground_seen_s > \
                self.cfg.ground_timeout_s:
            if self._ground_lost_since_s is None:
                self._ground_lost_since_s = self._ground_seen_s
            self._fail_on("ground_lost", events)
        else:
            self._ground_lost_since_s = None
            self._fail_off("ground_lost", events)

        # --- commands
        acks = []
        for cmd in inp.commands:
            key = (cmd.epoch, cmd.seq)
            if cmd.epoch == self._last_cmd[0] and cmd.seq <= self._last_cmd[1]:
                if cmd.seq == self._last_cmd[1] and self._last_ack is not None:
                    acks.append(self._last_ack)  # repeated command: repeat the ack
                continue
            self._last_cmd = key
            a = self._handle_command(cmd, events)
            self._last_ack = a
            events.append(f"command {cmd.name} #{cmd.seq}: {'ok' if a.ok else 'refused'}"
                          + (f" ({a.reason})" if a.reason else ""))
            acks.append(a)

        # --- neighbour fixes
        for fx in inp.fixes:
            pos = np.asarray(fx.position_m, float)
            if pos.shape != (2,) or not np.all(np.isfinite(pos)) or not math.isfinite(fx.stamp_s):
                events.append(f"dropped non-finite fix of {fx.vehicle_id}")
                continue
            fx = self._fuse_fix(fx, pos) if self.cfg.fusion else self._filter_fix(fx, pos)
            if fx is None:
                continue
            self._fixes[fx.vehicle_id] = fx
            self.accepted.append(fx)
            self._last_any_fix_s = max(self._last_any_fix_s or fx.stamp_s, fx.stamp_s)

        for fx in inp.second_hop:
            pos = np.asarray(fx.position_m, float)
            if pos.shape == (2,) and np.all(np.isfinite(pos)) and math.isfinite(fx.stamp_s):
                old = self._second_hop.get(fx.vehicle_id)
                if old is None or fx.stamp_s >= old.stamp_s:
                    self._second_hop[fx.vehicle_id] = fx

        if self.cfg.fusion:
            for j, vf, vr, stamp in inp.neighbour_velocities:
                self._fuse_velocity(int(j), float(vf), float(vr), float(stamp))

        for j, dist, stamp in inp.close_calls:
            if math.isfinite(dist) and math.isfinite(stamp):
                self._close_calls[int(j)] = (float(dist), float(stamp))

        self._coord_out: list[Any] = []
        sp = self._phase_step(inp, events)
        return AgentOutput(sp, tuple(acks), tuple(events), tuple(self._coord_out))

    def _filter_fix(self, fx: NeighbourFix, pos: np.ndarray) -> NeighbourFix | None:
        """Gate and smooth a new fix against the previous estimate carried to its stamp.

        A fix farther than ``max(gate_m, gate_frac * distance)`` from the prediction is an
        outlier (a wrong pose) and dropped; ``gate_resets`` outliers in a row are accepted
        (the prediction itself was wrong). Accepted fixes are blended with the prediction
        (``smoothing`` = weight of the new fix). Returns the fix to keep, or None.
        """
        old = self._fixes.get(fx.vehicle_id)
        if old is not None and fx.stamp_s < old.stamp_s:
            return None  # out of order
        if old is None or fx.stamp_s - old.stamp_s > self.cfg.flight.estimate_max_age_s:
            self._outliers[fx.vehicle_id] = 0
            return fx
        pred = self._odom.carry(np.asarray(old.position_m, float), old.stamp_s, fx.stamp_s)
        gate = max(self.cfg.gate_m, self.cfg.gate_frac * float(np.hypot(*pred)))
        if float(np.hypot(*(pos - pred))) > gate:
            self._outliers[fx.vehicle_id] = self._outliers.get(fx.vehicle_id, 0) + 1
            self.outliers_total += 1
            if self._outliers[fx.vehicle_id] < self.cfg.gate_resets:
                return None
        self._outliers[fx.vehicle_id] = 0
        a = self.cfg.smoothing
        blended = pred + a * (pos - pred)
        return NeighbourFix(fx.vehicle_id, (float(blended[0]), float(blended[1])), fx.stamp_s,
                            fx.quality, fx.relative_yaw_rad)

    def _fuse_fix(self, fx: NeighbourFix, pos: np.ndarray) -> NeighbourFix | None:
        """Fuse a fix into the neighbour's Kalman track (``agent.fusion``); returns the
        filtered estimate at the fix's stamp (level frame then), or None when gated out."""
        j = fx.vehicle_id
        old = self._fixes.get(j)
        if old is not None and fx.stamp_s < old.stamp_s - self.cfg.flight.estimate_max_age_s:
            return None  # far out of order
        a = self._odom.at(fx.stamp_s)
        if a is None:
            return None
        own, yaw = np.array(a[:2]), float(a[2])
        trk = self.tracks.get(j)
        if trk is None:
            trk = self.tracks[j] = self._track_cls(j, self._fusion_cfg)
        trk.update_yaw(fx.stamp_s, fx.relative_yaw_rad, fx.quality)
        z = own + rot2(yaw) @ pos
        res = trk.update_fix(fx.stamp_s, z, trk.fix_covariance(pos, yaw, fx.quality),
                             fx.quality)
        if not res.accepted:
            self._outliers[j] = self._outliers.get(j, 0) + 1
            self.outliers_total += 1
            return None
        self._outliers[j] = 0
        stamp = max(fx.stamp_s, old.stamp_s) if old is not None else fx.stamp_s
        if stamp != fx.stamp_s:
            b = self._odom.at(stamp)
            if b is not None:
                own, yaw = np.array(b[:2]), float(b[2])
        p = rot2(yaw).T @ (trk.position_at(stamp) - own)
        return NeighbourFix(j, (float(p[0]), float(p[1])), stamp, fx.quality,
                            trk.relative_yaw_rad)

    def _fuse_velocity(self, j: int, v_fwd: float, v_right: float, stamp_s: float) -> None:
        """A neighbour's shared velocity (its level frame) -> our odometry frame, through
        the filtered relative yaw, into its track."""
        trk = self.tracks.get(j)
        if trk is None or not trk.started or not all(map(math.isfinite, (v_fwd, v_right,
                                                                          stamp_s))):
            return
        psi = trk.relative_yaw_rad
        a = self._odom.at(stamp_s)
        if not math.isfinite(psi) or a is None:
            return
        v = rot2(float(a[2])) @ (rot2(psi) @ np.array([v_fwd, v_right]))
        trk.update_velocity(stamp_s, v)

    def _coordinate(self, t: float, inp: AgentInputs, events: list[str]) -> None:
        """Gridlock resolution (slot swaps) when the controller takes part in it: received
        claims are applied in any airborne phase, rounds are joined only in formation."""
        ctrl = self.controller
        if ctrl is None or getattr(ctrl, "swaps", None) is None:
            return
        known = self._fresh_positions(t, tuple(self._fixes))
        others = self._second_hop_positions(t, tuple(known))
        before = (ctrl.slot, ctrl.neighbours)  # type: ignore[attr-defined]
        forming = self.phase == Phase.FORMATION and not self.failsafes
        self._coord_out = list(ctrl.coordinate(t, inp.coord, known, others,  # type: ignore[attr-defined]
                                               forming))
        after = (ctrl.slot, ctrl.neighbours)  # type: ignore[attr-defined]
        if after != before:
            events.append(f"slot swap: slot {before[0]} -> {after[0]}, neighbours "
                          f"{list(before[1])} -> {list(after[1])}")

    def _slot_shape(self) -> np.ndarray:
        """The desired shape indexed by vehicle id under the current slot assignment."""
        ctrl = self.controller
        slot_of = getattr(ctrl, "slot_of", None)
        active = getattr(ctrl, "active", None)
        if slot_of is None or active is None:
            return self.shape
        out = self.shape.copy()
        for v in active:
            s = slot_of(v)
            if s is not None and 0 <= v < len(out):
                out[v] = self.shape[active[s]]
        return out

    def _proximity_blind(self, t: float, fresh: Mapping[int, np.ndarray]) -> set[int]:
        """Agents near us that we cannot currently place: our estimate of it puts it inside
        the safety radius but is stale, or it reported us inside the safety radius and we
        have no recent estimate of it. Avoidance cannot steer around those: stop."""
        radius = self.cfg.flight.safety_radius_m
        stale = self.cfg.proximity_stale_s
        out = set()
        for j, q in fresh.items():
            fx = self._fixes[j]
            if float(np.hypot(*q)) < radius and t - fx.stamp_s > stale:
                out.add(j)
        for j, (dist, stamp) in self._close_calls.items():
            if t - stamp > self.cfg.close_call_hold_s or dist >= radius:
                continue
            fx = self._fixes.get(j)
            if fx is None or t - fx.stamp_s > stale:
                out.add(j)
        return out

    def _second_hop_positions(self, t: float, ids: tuple[int, ...]) -> dict[int, np.ndarray]:
        """Agents that are not sensing neighbours, placed from a neighbour's report of its
        own estimates (for avoidance only), carried to now."""
        out = {}
        for k, fx in self._second_hop.items():
            if k in ids or k == self.vehicle_id or t - fx.stamp_s > self.cfg.second_hop_age_s:
                continue
            out[k] = self._odom.carry(np.asarray(fx.position_m, float), fx.stamp_s, t)
        return out

    def _fresh_positions(self, t: float, ids: tuple[int, ...]) -> dict[int, np.ndarray]:
        """Neighbour positions now (level frame): the fused track predicted to ``t`` (own
        motion from odometry, the neighbour's from its estimated velocity), or the last fix
        carried through own motion only (fusion off)."""
        out = {}
        max_age = self.cfg.flight.estimate_max_age_s
        now = self._odom.at(t)
        c = self.cfg
        for j in ids:
            fx = self._fixes.get(j)
            trk = self.tracks.get(j)
            if c.fusion and fx is not None and trk is not None and trk.started and \
                    now is not None:
                age = t - fx.stamp_s
                if age > max(max_age, c.fusion_max_age_s):
                    continue
                q = rot2(float(now[2])).T @ (trk.position_at(t) - np.array(now[:2]))
                if age > max_age and trk.state(t).position_sigma_m > max(
                        c.fusion_sigma_m, c.fusion_sigma_frac * float(np.hypot(*q))):
                    continue
                out[j] = q
                continue
            if fx is not None and t - fx.stamp_s <= max_age:
                out[j] = self._odom.carry(np.asarray(fx.position_m, float), fx.stamp_s, t)
        return out

    def _phase_step(self, inp: AgentInputs, events: list[str]) -> Setpoint:
        t, tel, fl = inp.t_s, inp.telemetry, self.cfg.flight
        ph = self.phase
        if tel.in_air and self._airborne_since_s is None:
            self._airborne_since_s = t

        # ground lost for too long while airborne -> land
        if (self._ground_lost_since_s is not None and ph in
                (Phase.CLIMB, Phase.HOVER, Phase.FORMATION, Phase.TAKEOFF)
                and t - self._ground_lost_since_s >= fl.ground_lost_land_s):
            self._goto(Phase.LANDING, events, "ground lost timeout")
        # agent-side mission timeout
        if (self._airborne_since_s is not None and ph in (Phase.HOVER, Phase.FORMATION)
                and t - self._airborne_since_s >= fl.mission_timeout_s):
            self._goto(Phase.LANDING, events, "mission timeout")

        ph = self.phase
        if ph in (Phase.BOOT, Phase.READY, Phase.LANDED):
            return Setpoint(Mode.IDLE)
        if ph == Phase.TAKEOFF:
            if tel.in_air and math.isfinite(tel.altitude_m) and \
                    tel.altitude_m >= self.cfg.takeoff_altitude_m - 0.5:
                self._goto(Phase.CLIMB, events, "takeoff done")
            else:
                return Setpoint(Mode.TAKEOFF)
        if self.phase == Phase.LANDING:
            if not tel.in_air and (not math.isfinite(tel.altitude_m) or tel.altitude_m < 0.5):
                self._goto(Phase.LANDED, events, "on ground")
                return Setpoint(Mode.IDLE)
            return Setpoint(Mode.LAND)
        if self.phase == Phase.CLIMB:
            if math.isfinite(tel.altitude_m) and \
                    abs(tel.altitude_m - fl.altitude_m) <= self.cfg.altitude_tolerance_m:
                self._goto(Phase.HOVER, events, "at altitude")
                if self._formation_pending and self.controller is not None:
                    self._formation_pending = False
                    self._goto(Phase.FORMATION, events, "queued formation command")
            else:
                return self._hold_setpoint(tel)

        # HOVER or FORMATION
        ctrl = self.controller
        self._coordinate(t, inp, events)
        ids = ctrl.neighbours if ctrl is not None else ()
        fresh = self._fresh_positions(t, ids)
        self._last_error = local_formation_error(
            {j: q * LEVEL_TO_SHAPE for j, q in fresh.items()}, self._slot_shape(),
            self.vehicle_id) if len(fresh) == len(ids) else float("nan")

        # failsafes that matter in formation
        lost = tuple(j for j in ids if j not in inp.alive)
        for j in ids:
            (self._fail_on if j in lost else self._fail_off)(f"neighbour_lost:{j}", events)
        start = self._formation_since_s if self._formation_since_s is not None else t
        last = max(self._last_any_fix_s or -math.inf, start)
        no_est = self.phase == Phase.FORMATION and t - last > fl.no_estimate_hover_s
        (self._fail_on if no_est else self._fail_off)("no_estimate", events)

        if self.phase != Phase.FORMATION or ctrl is None:
            self._last_ctrl = ControlResult((0.0, 0.0))
            return self._hold_setpoint(tel)
        if lost or no_est or "ground_lost" in self.failsafes or not fresh:
            self._last_ctrl = ControlResult((0.0, 0.0), gridlock=self._last_ctrl.gridlock)
            return self._hold_setpoint(tel)
        blind = self._proximity_blind(t, fresh)
        for j in set(ids) | set(self._close_calls):
            (self._fail_on if j in blind else self._fail_off)(f"proximity:{j}", events)
        if blind:
            self._last_ctrl = ControlResult((0.0, 0.0), stopped=True, gridlock="proximity")
            return self._hold_setpoint(tel)
        res = ctrl.compute(t, fresh, self._second_hop_positions(t, ids))
        u = np.asarray(res.u_mps, float)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            events.append("controller returned non-finite command; hovering")
            u = np.zeros(2)
        speed = float(np.hypot(*u))
        if speed > fl.max_speed_mps:
            u = u * (fl.max_speed_mps / speed)
        self._last_ctrl = ControlResult((float(u[0]), float(u[1])), res.avoidance_rad,
                                        res.stopped, res.gridlock)
        return self._hold_setpoint(tel, (float(u[0]), float(u[1])))

    # ---------------------------------------------------------------- status
    def snapshot(self) -> AgentSnapshot:
        """Status content at the last tick."""
        views = []
        for j, fx in sorted(self._fixes.items()):
            views.append(NeighbourView(j, round(self._t - fx.stamp_s, 3), float(fx.quality),
                                       (float(fx.position_m[0]), float(fx.position_m[1])),
                                       float(fx.relative_yaw_rad)))
        u = self._last_ctrl.u_mps
        tel = self._tel
        v_level = rot2(tel.yaw_rad).T @ np.array(tel.velocity_ned_mps[:2], float)
        if not np.all(np.isfinite(v_level)):
            v_level = np.zeros(2)
        return AgentSnapshot(
            vehicle_id=self.vehicle_id, phase=self.phase.value,
            failsafes=tuple(sorted(self.failsafes)), altitude_m=float(self._tel.altitude_m),
            gains_version=self.gains_version, neighbours=tuple(views),
            local_error=float(self._last_error), avoidance_rad=float(self._last_ctrl.avoidance_rad),
            stopped=bool(self._last_ctrl.stopped), gridlock=self._last_ctrl.gridlock,
            speed_mps=float(math.hypot(*u)),
            velocity_level_mps=(float(v_level[0]), float(v_level[1])),
            slot=int(getattr(self.controller, "slot", -1)) if self.controller is not None
            else -1,
        )


# --------------------------------------------------------------------------- status wire

TYPE_AGENT_REPORT = 20  # protocol.messages reserves 1-4, protocol.coord 10-19


@dataclass(frozen=True)
class AgentReport:
    """The agent's status message on ``FleetKeys.status(id)`` (1-2 Hz, ~100-200 B).

    Carries the :class:`AgentSnapshot` plus link usage: ``tx_bps``/``rx_bps`` wire bytes/s
    this agent sends/receives on the inter-agent streams, and its decoder reject count.
    Neighbour entries are ``(id, age_ms, quality_permille, x_cm, y_cm, yaw_mrad)``: the
    estimate in the sender's level frame and the neighbour's heading relative to the
    sender's (milliradians, clockwise; 32767 = unknown). ``velocity_cmps``: the sender's own
    velocity estimate in its level frame (forward, right), cm/s.
    """

    sender: int
    sequence: int
    stamp_us: int
    phase: str
    failsafes: tuple[str, ...]
    altitude_m: float
    gains_version: int
    local_error: float  # NaN when unknown (sent as -1)
    avoidance_rad: float
    stopped: bool
    gridlock: str
    speed_mps: float
    neighbours: tuple[tuple[int, int, int, int, int, int], ...]
    tx_bps: float = 0.0
    rx_bps: float = 0.0
    rejects: int = 0
    velocity_cmps: tuple[int, int] = (0, 0)
    slot: int = -1  # formation slot flown (-1: none)

    N_FIELDS = 18

    @classmethod
    def from_snapshot(cls, snap: AgentSnapshot, sequence: int, stamp_us: int,
                      tx_bps: float = 0.0, rx_bps: float = 0.0, rejects: int = 0
                      ) -> AgentReport:
        def clip(x: float, lo: int, hi: int) -> int:
            return int(max(lo, min(hi, round(x)))) if math.isfinite(x) else hi

        nb = tuple((v.vehicle_id, clip(v.age_s * 1000, 0, 10**7), clip(v.quality * 1000, 0, 1000),
                    clip(v.position_m[0] * 100, -10**7, 10**7),
                    clip(v.position_m[1] * 100, -10**7, 10**7),
                    clip(v.relative_yaw_rad * 1000, -3142, 32767)) for v in snap.neighbours)
        return cls(snap.vehicle_id, sequence, stamp_us, snap.phase, snap.failsafes,
                   snap.altitude_m if math.isfinite(snap.altitude_m) else -1.0,
                   snap.gains_version, snap.local_error, snap.avoidance_rad, snap.stopped,
                   snap.gridlock, snap.speed_mps, nb, tx_bps, rx_bps, rejects,
                   (clip(snap.velocity_level_mps[0] * 100, -10**5, 10**5),
                    clip(snap.velocity_level_mps[1] * 100, -10**5, 10**5)), int(snap.slot))

    def encode(self) -> bytes:
        from protocol.messages import pack_message

        err = self.local_error if math.isfinite(self.local_error) else -1.0
        return pack_message(TYPE_AGENT_REPORT, [
            int(self.sender), int(self.sequence), int(self.stamp_us), self.phase,
            list(self.failsafes)[:16], float(self.altitude_m), int(self.gains_version),
            float(min(err, 1e6)), float(self.avoidance_rad), bool(self.stopped),
            str(self.gridlock)[:32], float(self.speed_mps),
            [list(n) for n in self.neighbours][:64], float(self.tx_bps), float(self.rx_bps),
            int(self.rejects), [int(self.velocity_cmps[0]), int(self.velocity_cmps[1])],
            int(self.slot)])

    @classmethod
    def decode(cls, data: object) -> AgentReport:
        """Strict decode; raises :class:`protocol.errors.DecodeError` only."""
        from protocol.errors import DecodeError
        from protocol.messages import (
            check_bool,
            check_float,
            check_int,
            check_str,
            unpack_envelope,
        )

        try:
            f = unpack_envelope(data, TYPE_AGENT_REPORT, cls.N_FIELDS, max_bytes=4096)
            if type(f[4]) is not list or len(f[4]) > 16:
                raise DecodeError("schema", "failsafes must be a list of <= 16 names")
            if type(f[12]) is not list or len(f[12]) > 64:
                raise DecodeError("schema", "neighbours must be a list of <= 64 entries")
            nbs = []
            for e in f[12]:
                if type(e) is not list or len(e) != 6:
                    raise DecodeError("schema", "neighbour entry must have 6 integers")
                nbs.append((check_int(e[0], "neighbour id", 0, 65535),
                            check_int(e[1], "age_ms", 0, 10**7),
                            check_int(e[2], "quality", 0, 1000),
                            check_int(e[3], "x_cm", -10**7, 10**7),
                            check_int(e[4], "y_cm", -10**7, 10**7),
                            check_int(e[5], "yaw_mrad", -3142, 32767)))
            if type(f[16]) is not list or len(f[16]) != 2:
                raise DecodeError("schema", "velocity must be [forward_cmps, right_cmps]")
            vel = (check_int(f[16][0], "velocity forward_cmps", -10**5, 10**5),
                   check_int(f[16][1], "velocity right_cmps", -10**5, 10**5))
            err = check_float(f[7], "local_error", -1.0, 1e6)
            return cls(
                sender=check_int(f[0], "sender", 0, 65535),
                sequence=check_int(f[1], "sequence", 0, 2**32 - 1),
                stamp_us=check_int(f[2], "stamp_us", 0, 2**63 - 1),
                phase=check_str(f[3], "phase", 16, tuple(p.value for p in Phase)),
                failsafes=tuple(check_str(s, "failsafe", 32) for s in f[4]),
                altitude_m=check_float(f[5], "altitude_m", -1000.0, 20000.0),
                gains_version=check_int(f[6], "gains_version", 0, 2**31),
                local_error=err if err >= 0 else float("nan"),
                avoidance_rad=check_float(f[8], "avoidance_rad", -7.0, 7.0),
                stopped=check_bool(f[9], "stopped"),
                gridlock=check_str(f[10], "gridlock", 32),
                speed_mps=check_float(f[11], "speed_mps", 0.0, 1000.0),
                neighbours=tuple(nbs),
                tx_bps=check_float(f[13], "tx_bps", 0.0, 1e9),
                rx_bps=check_float(f[14], "rx_bps", 0.0, 1e9),
                rejects=check_int(f[15], "rejects", 0, 2**53),
                velocity_cmps=vel,
                slot=check_int(f[17], "slot", -1, 65535),
            )
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError("internal", f"{type(exc).__name__}: {exc}") from None

    def to_record(self) -> dict[str, object]:
        """Plain dict for the ground's run record."""
        return {"id": self.sender, "seq": self.sequence, "stamp_us": self.stamp_us,
                "phase": self.phase, "failsafes": list(self.failsafes),
                "alt": round(self.altitude_m, 2), "gains": self.gains_version,
                "err": None if not math.isfinite(self.local_error) else round(self.local_error, 4),
                "avoid": round(self.avoidance_rad, 3), "stopped": self.stopped,
                "gridlock": self.gridlock, "speed": round(self.speed_mps, 3),
                "nb": [list(n) for n in self.neighbours], "tx_bps": round(self.tx_bps, 1),
                "rx_bps": round(self.rx_bps, 1), "rejects": self.rejects,
                "vel": list(self.velocity_cmps), "slot": self.slot}


# --------------------------------------------------------------------------- controller glue


class GainsController:
    """Formation controller of one agent built from the ground's gains file.

    ``active`` lists the vehicle ids in slot order of the gains design; this agent flies
    slot ``active.index(vehicle_id)``. ``compute`` applies the control law
    (:func:`agent.control.law.formation_control`: ``u_i = k sum_j A_ij q_j^i`` plus a small
    fixed-scale term, since the altitude gives metric distances) and the paper's
    rotation-based collision avoidance (:func:`agent.control.avoidance.avoid`) on the
    agent's own estimated neighbour positions, saturated at the mission's speed limit.
    """

    FLIP = LEVEL_TO_SHAPE

    def __init__(self, gains_text: bytes, active: tuple[int, ...], vehicle_id: int,
                 flight: FlightConfig, gain: float = 0.4, scale_gain: float = 0.15,
                 gridlock: bool = False, swap_period_s: float = 1.0) -> None:
        from ground.gains import loads_gains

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
        #: gridlock resolution (``agent.control.gridlock.SwapCoordinator``): coordinator
        #: agent ``k`` is vehicle ``active[k]``, initially flying slot ``k``
        self.swaps: Any = None
        if gridlock:
            from agent.control.gridlock import SwapCoordinator

            self.swaps = SwapCoordinator(agent_id=self.active.index(vehicle_id),
                                         slots=list(range(design.n)), design=design,
                                         period_s=swap_period_s)
        self._apply_slots(list(range(design.n)))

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

    def coordinate(self, t_s: float, inbox: tuple[Any, ...], q_local: Mapping[int, np.ndarray],
                   others: Mapping[int, np.ndarray] | None, forming: bool) -> list[Any]:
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
        out: list[Any] = []
        if forming:
            flip = self.FLIP
            by_slot = {self._slot_of[j]: flip * np.asarray(q, float)[:2]
                       for j, q in q_local.items() if self._slot_of.get(j) in
                       self.gains.neighbours}
            from agent.control.law import formation_control

            u_form = formation_control(by_slot, self.gains)
            index = {v: k for k, v in enumerate(self.active)}
            rel = {index[j]: flip * np.asarray(q, float)[:2]
                   for j, q in [*q_local.items(), *(others or {}).items()] if j in index}
            out = list(sw.step(t_s, u_form, rel, phase_s=min(0.2, 0.3 * sw.period_s)))
        if sw.slots != self.slots:
            self._apply_slots(sw.slots)
        return out

    def compute(self, t_s: float, q_local: Mapping[int, np.ndarray],
                others: Mapping[int, np.ndarray] | None = None) -> ControlResult:
        from agent.control.avoidance import avoid
        from agent.control.law import formation_control

        # The level frame (x forward, y right) seen from above is a mirror image of the
        # mission's right-handed x-y frame (z up); the law runs in (forward, left) so the
        # formation comes out as drawn, not mirrored. FLIP maps both ways.
        flip = self.FLIP
        by_slot = {self._slot_of[j]: flip * np.asarray(q, float)[:2] for j, q in q_local.items()
                   if j in self._slot_of and self._slot_of[j] in self.gains.neighbours}
        u = formation_control(by_slot, self.gains, gain=self.gain,
                              v_max=self.flight.max_speed_mps, scale_gain=self.scale_gain)
        seen = [*q_local.values(), *(others or {}).values()]
        rel = np.array([flip * np.asarray(q, float)[:2] for q in seen]).reshape(-1, 2)
        res = avoid(u, rel, self.flight.safety_radius_m)
        u_level = flip * np.asarray(res.u, float)[:2]
        return ControlResult((float(u_level[0]), float(u_level[1])), -float(res.angle_rad),
                             bool(res.stopped), "stopped" if res.stopped else
                             ("avoiding" if res.active else "none"))


# --------------------------------------------------------------------------- the shell


class AgentShell:
    """Wires camera -> features -> transport -> neighbour poses -> core -> autopilot.

    Runs the control loop on asyncio at ``flight.control_rate_hz``; the vision work
    (feature extraction, matching, relative pose) runs on its own thread so the control
    loop never waits for it. Every external input is decoded strictly; rejects are counted
    and reported in status.
    """

    def __init__(self, mission: Any, vehicle_id: int, transport: Any, autopilot: Any,
                 camera: Any | None, out_dir: Path | None = None,
                 log: Callable[[str], None] | None = None,
                 clock_us: Callable[[], int | None] | None = None) -> None:
        import threading

        from protocol.errors import RejectCounter
        from protocol.keys import FleetKeys

        self.mission = mission
        self.vid = int(vehicle_id)
        self.keys = FleetKeys.for_fleet(mission.fleet)
        self.transport = transport
        self.autopilot = autopilot
        self.camera = camera
        self.flight = mission.flight
        self.rejects = RejectCounter()
        self._print = log or (lambda s: print(s, flush=True))
        self._t0 = time.monotonic()
        #: sim clock (microseconds) when flying in simulation: every time the core sees is
        #: then simulated seconds, consistent with frame stamps at any speed factor
        self._clock_us = clock_us
        self.sim_time = clock_us is not None
        shape = np.asarray(mission.formation.shape, float)
        self.core = AgentCore(self.vid, shape, CoreConfig(flight=mission.flight),
                              controller_factory=self._make_controller)
        self.graph_neighbours = mission.formation.neighbours(self.vid)
        self._fix_lock = threading.Lock()
        self._fixes: list[NeighbourFix] = []
        self._stop = threading.Event()
        self._epoch = -1
        self._ground_phase = ""
        self._ground_gains_version = 0
        self._ground_active: tuple[int, ...] = ()
        self._gains_wanted = True
        self._gains_fetching = False
        self._last_ground_status = -1e9
        self._ack_seq = 0
        self._status_seq = 0
        self.vision_stats: dict[str, float] = {"frames": 0, "sent": 0, "skipped": 0,
                                                "received": 0, "fixes": 0, "no_pose": 0}
        self._record = None
        if out_dir is not None:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            self._record = open(Path(out_dir) / f"agent{self.vid}.jsonl", "a",  # noqa: SIM115
                                buffering=1)
        self.drop_features = 0.0  # receive-side loss injected on the feature streams
        self.vision_ready = False
        self.exit_code = 0
        self._close: list[tuple[int, float, float]] = []
        self._nb_vel: list[tuple[int, float, float, float]] = []
        self._vision_fix_s: dict[int, float] = {}  # newest own vision fix stamp per neighbour
        self._last_recip: dict[int, tuple[int, int, int]] = {}
        self._recip_seen_s: dict[int, float] = {}  # newest estimate of us by each neighbour
        #: each sensing link's pose is estimated at one end (the lower id) while that end
        #: keeps reporting fresh estimates of the other; the other end uses the reciprocal
        #: and estimates itself only when the primary's estimates stop
        self.share_links = True
        self._tx_window: deque[tuple[float, int]] = deque()
        self._rx_window: deque[tuple[float, int]] = deque()

    # ---------------------------------------------------------------- logging
    def now(self) -> float:
        """Seconds: simulated time in simulation, else monotonic since start."""
        if self._clock_us is not None:
            t = self._clock_us()
            if t is not None:
                return t * 1e-6
        return time.monotonic() - self._t0

    def log(self, text: str) -> None:
        self._print(f"[agent{self.vid} {self.now():7.1f}s] {text}")
        self.record("event", text=text)

    def record(self, kind: str, **data: Any) -> None:
        if self._record is not None:
            import json

            self._record.write(json.dumps({"t": round(self.now(), 3), "wall": time.time(),
                                           "kind": kind, **data}) + "\n")

    # ---------------------------------------------------------------- gains
    def _make_controller(self, gains: object) -> FormationController:
        text, active = gains  # type: ignore[misc]
        return GainsController(text, active, self.vid, self.flight,
                               gridlock=bool(getattr(self.flight, "gridlock", False)))

    def _fetch_gains(self) -> None:
        """Query the ground's gains queryable (blocking; runs on a worker thread)."""
        from ground.station import GainsReply
        from protocol.errors import DecodeError

        try:
            replies = self.transport.session.get(self.keys.gains(self.vid), timeout=3.0)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    gr = GainsReply.decode(reply.ok.payload.to_bytes())
                except DecodeError as exc:
                    self.rejects.add("gains", exc.reason)
                    continue
                if gr.vehicle_id != self.vid:
                    self.rejects.add("gains", "vehicle")
                    continue
                err = self.core.set_gains((gr.gains, gr.active), gr.gains_version)
                if err:
                    self.log(f"gains v{gr.gains_version} refused: {err}")
                else:
                    ctrl = self.core.controller
                    self.log(f"gains v{gr.gains_version} installed: slot {ctrl.slot}, "  # type: ignore[union-attr]
                             f"neighbours {list(ctrl.neighbours)}")
                    self._gains_wanted = False
                break
        except Exception as exc:  # ground not up yet, session closing, ...
            self.record("gains_fetch_failed", error=f"{type(exc).__name__}: {exc}")
        finally:
            self._gains_fetching = False

    # ---------------------------------------------------------------- inputs
    def _commands(self) -> tuple[Command, ...]:
        from protocol.messages import Command as CmdMsg
        from protocol.messages import decode_counted

        out = []
        for item in self._cmd_inbox.drain():
            msg = decode_counted(item.payload, "cmd", self.rejects, CmdMsg.decode)
            if msg is None:
                continue
            if msg.target not in (-1, self.vid):
                continue
            epoch = int(msg.args.get("epoch", 0))
            out.append(Command(epoch, msg.sequence, msg.command,
                               int(msg.args.get("gains_version", 0))))
        return tuple(out)

    def _ground_status(self) -> None:
        from ground.station import GroundStatus
        from protocol.messages import decode_counted

        for item in self._gstatus_inbox.drain():
            st = decode_counted(item.payload, "ground_status", self.rejects, GroundStatus.decode)
            if st is None:
                continue
            self._last_ground_status = self.now()
            self._ground_phase = st.phase
            self._ground_active = st.active
            if st.gains_version != self.core.gains_version and self.vid in st.active:
                self._gains_wanted = True
            self._ground_gains_version = st.gains_version

    def _alive(self) -> frozenset[int]:
        ids = set()
        for key in self._presence.alive():
            try:
                ids.add(int(key.rsplit("/", 1)[1]))
            except ValueError:
                continue
        return frozenset(ids)

    # ---------------------------------------------------------------- link usage
    def _window_bps(self, win: deque[tuple[float, int]]) -> float:
        now = self.now()
        while win and win[0][0] < now - 1.0:
            win.popleft()
        return float(sum(b for _, b in win))

    # ---------------------------------------------------------------- status
    def _publish_status(self) -> None:
        self._status_seq += 1
        rep = AgentReport.from_snapshot(
            self.core.snapshot(), self._status_seq, int(time.time() * 1e6),
            tx_bps=self._window_bps(self._tx_window), rx_bps=self._window_bps(self._rx_window),
            rejects=self.rejects.total)
        self.transport.publish(self.keys.status(self.vid), rep.encode())

    def _publish_acks(self, acks: tuple[Ack, ...]) -> None:
        from protocol.messages import Ack as AckMsg

        for a in acks:
            self._ack_seq += 1
            msg = AckMsg(self.vid, self._ack_seq, int(time.time() * 1e6), a.seq, a.ok, a.reason)
            self.transport.publish(self.keys.ack(self.vid), msg.encode())

    # ---------------------------------------------------------------- vision thread
    def _vision_loop(self) -> None:
        t0 = time.perf_counter()
        try:
            link = VisionLink(self)
            link.warm_up()
        except Exception as exc:  # cannot see: cannot fly formation; end the agent loudly
            self.log(f"vision pipeline failed to start: {type(exc).__name__}: {exc}")
            self.exit_code = 3
            self._stop.set()
            return
        self.vision_ready = True
        self.log(f"vision ready (warm-up {time.perf_counter() - t0:.1f} s)")
        while not self._stop.is_set():
            try:
                busy = link.step()
            except Exception as exc:  # keep the agent flying; the failure is logged
                self.log(f"vision step failed: {type(exc).__name__}: {exc}")
                busy = False
            if not busy:
                self._stop.wait(0.02)

    def push_fix(self, fix: NeighbourFix) -> None:
        with self._fix_lock:
            self._fixes.append(fix)

    def _take_fixes(self) -> tuple[NeighbourFix, ...]:
        with self._fix_lock:
            out, self._fixes = tuple(self._fixes), []
        return out

    # ---------------------------------------------------------------- main loop
    def open_inputs(self) -> None:
        """Presence token and watchers, ground command and status subscriptions."""
        tr, k = self.transport, self.keys
        tr.declare_token(k.alive_uav(self.vid))
        self._presence = tr.watch_presence(k.alive_uav_all)
        self._ground_presence = tr.watch_presence(k.alive_ground)
        self._cmd_inbox = tr.subscribe(k.command, maxsize=64)
        self._gstatus_inbox = tr.subscribe(k.ground_status, maxsize=16)
        self._nb_status = {j: tr.subscribe(k.status(j), maxsize=4)
                           for j in self.graph_neighbours}
        self._coord_inbox = tr.subscribe(f"{k.prefix}/uav/*/coord", maxsize=256)

    def neighbours_now(self) -> tuple[int, ...]:
        """Current sensing neighbours: the controller's (gridlock swaps change them), else
        the mission graph's."""
        ctrl = self.core.controller
        nb = getattr(ctrl, "neighbours", None)
        return tuple(nb) if nb is not None else tuple(self.graph_neighbours)

    def _ensure_status_subscriptions(self) -> None:
        """Follow slot swaps: subscribe to the status of a vehicle that became a neighbour,
        unsubscribe from one that is no longer a neighbour."""
        now = set(self.neighbours_now())
        for j in now:
            if j not in self._nb_status:
                self._nb_status[j] = self.transport.subscribe(self.keys.status(j), maxsize=4)
        for j in [j for j in self._nb_status if j not in now]:
            self.transport.unsubscribe(self._nb_status.pop(j))

    def _coord_messages(self) -> tuple[Any, ...]:
        """Decoded coordination messages; the sender index must be the vehicle on the key
        (coordinator index k is vehicle ``active[k]`` of the gains)."""
        from protocol import coord

        items = self._coord_inbox.drain()
        active = getattr(self.core.controller, "active", None)
        if not items or active is None or getattr(self.core.controller, "swaps", None) is None:
            return ()
        out = []
        for it in items:
            try:
                msg = coord.decode(it.payload)
            except ValueError as exc:  # DecodeError
                self.rejects.add("coord", getattr(exc, "reason", "schema"))
                continue
            try:
                vid = int(it.key.rsplit("/", 2)[-2])
            except ValueError:
                self.rejects.add("coord", "key")
                continue
            if not 0 <= msg.sender < len(active) or active[msg.sender] != vid:
                self.rejects.add("coord", "sender")
                continue
            if vid != self.vid:
                out.append(msg)
        return tuple(out)

    def _publish_coord(self, msgs: tuple[Any, ...]) -> None:
        from protocol import coord

        for m in msgs:
            data = coord.encode(m)
            self.transport.publish(self.keys.coord(self.vid), data)
            self._tx_window.append((self.now(), len(data) + 63))

    #: use a neighbour's estimate of us (inverted) when our own estimate of it is older
    RECIPROCAL_AFTER_S = 1.0

    def _reciprocal(self, j: int, stamp: float, x_cm: int, y_cm: int, yaw_mrad: int,
                    q_pm: int) -> None:
        """Neighbour j's estimate of us, inverted into our frame: the two images give the
        same relative pose to both ends, and pose estimation often succeeds only one way
        (forward cameras: the one behind sees what the one ahead sees). With
        ``psi = yaw_us - yaw_j`` as j measured it, j is at ``-rot2(-psi) p_us^j`` here."""
        if yaw_mrad == 32767 or j not in self.neighbours_now():
            return
        own = self._vision_fix_s.get(j)
        if own is not None and stamp - own < self.RECIPROCAL_AFTER_S:
            return
        key = (x_cm, y_cm, yaw_mrad)
        if self._last_recip.get(j) == key:
            return  # the same estimate repeated in the next status: fuse it once
        self._last_recip[j] = key
        self._recip_seen_s[j] = stamp
        psi = yaw_mrad * 1e-3
        # invert with the filtered relative yaw when there is one (the raw one still goes
        # into the filter with the fix)
        trk = self.core.tracks.get(j)
        psi_inv = -trk.relative_yaw_rad if trk is not None and \
            math.isfinite(trk.relative_yaw_rad) else psi
        p = -(rot2(-psi_inv) @ np.array([x_cm, y_cm], float)) * 0.01
        self.push_fix(NeighbourFix(j, (float(p[0]), float(p[1])), stamp, q_pm * 1e-3 * 0.8,
                                   -psi))
        self.vision_stats["reciprocal"] = self.vision_stats.get("reciprocal", 0) + 1

    #: the backup end of a link estimates itself when the primary's newest estimate of it
    #: is older than this (s)
    SHARE_STALE_S = 2.0

    def estimates_link(self, j: int) -> bool:
        """Whether this agent runs the pose estimate for neighbour j now (link work
        sharing; see ``share_links``)."""
        if not self.share_links or self.vid < j:
            return True
        seen = self._recip_seen_s.get(j)
        return seen is None or self.now() - seen > self.SHARE_STALE_S

    def _take_neighbour_velocities(self) -> tuple[tuple[int, float, float, float], ...]:
        out, self._nb_vel = tuple(self._nb_vel), []
        return out

    def _take_close_calls(self) -> tuple[tuple[int, float, float], ...]:
        out, self._close = tuple(self._close), []
        return out

    def _second_hop_inputs(self) -> tuple[NeighbourFix, ...]:
        """Agents seen by a neighbour but not by us: from neighbour j's report of its own
        estimates (its level frame), through our estimate of j and of j's relative yaw."""
        out = []
        now = self.now()
        for j, inbox in self._nb_status.items():
            items = inbox.drain()
            if not items:
                continue
            try:
                rep = AgentReport.decode(items[-1].payload)
            except ValueError as exc:  # DecodeError
                self.rejects.add("status", getattr(exc, "reason", "schema"))
                continue
            if rep.sender != j:
                self.rejects.add("status", "sender")
                continue
            # status published every 0.5 s: its velocity is on average ~0.25 s old
            self._nb_vel.append((j, rep.velocity_cmps[0] * 0.01, rep.velocity_cmps[1] * 0.01,
                                 now - 0.25))
            for k, age_ms, q_pm, x_cm, y_cm, yaw_mrad in rep.neighbours:
                if k == self.vid and age_ms <= 2000 and yaw_mrad != 32767:
                    self._recip_seen_s[j] = max(self._recip_seen_s.get(j, -1e9),
                                                now - age_ms * 1e-3)
                if k == self.vid:
                    stamp = now - age_ms * 1e-3
                    self._close.append((j, math.hypot(x_cm, y_cm) * 0.01, stamp))
                    self._reciprocal(j, stamp, x_cm, y_cm, yaw_mrad, q_pm)
            fj = self.core._fixes.get(j)
            if fj is None or not math.isfinite(fj.relative_yaw_rad) or \
                    now - fj.stamp_s > self.flight.estimate_max_age_s:
                continue
            for k, age_ms, _q, x_cm, y_cm, _yaw in rep.neighbours:
                if k in (self.vid, j) or k in self.neighbours_now():
                    continue
                stamp = now - age_ms * 1e-3
                p_j = self.core._odom.carry(np.asarray(fj.position_m, float), fj.stamp_s, stamp)
                p_k = p_j + rot2(fj.relative_yaw_rad) @ np.array([x_cm, y_cm]) * 0.01
                out.append(NeighbourFix(k, (float(p_k[0]), float(p_k[1])), stamp, 0.5))
        return tuple(out)

    async def run(self, max_runtime_s: float | None = None) -> int:
        import asyncio
        import threading

        self.open_inputs()
        self.log(f"connecting to the autopilot on {self.autopilot.url}")
        while not self._stop.is_set():
            try:
                await self.autopilot.connect(timeout_s=10.0)
                break
            except TimeoutError as exc:
                self.log(f"{exc}; retrying")
        vision = threading.Thread(target=self._vision_loop, name="vision", daemon=True)
        if self.camera is not None:
            vision.start()
        period = 1.0 / self.flight.control_rate_hz
        speed = float(getattr(getattr(self.mission, "sim", None), "speed_factor", 1.0) or 1.0)
        if self.sim_time and speed > 0:
            period /= speed  # the control rate is in simulated time (slowed sim: fewer ticks)
        next_tick = time.monotonic()
        last_status = -1e9
        landed_done_since: float | None = None
        try:
            while not self._stop.is_set():
                next_tick += period
                t = self.now()
                self._ground_status()
                if self._gains_wanted and not self._gains_fetching:
                    self._gains_fetching = True
                    threading.Thread(target=self._fetch_gains, daemon=True).start()
                ground_alive = bool(self._ground_presence.alive()) and \
                    t - self._last_ground_status < 3.0
                inp = AgentInputs(t_s=t, telemetry=self.autopilot.telemetry(),
                                  fixes=self._take_fixes(), alive=self._alive(),
                                  ground_alive=ground_alive, commands=self._commands(),
                                  vision_ready=self.vision_ready or self.camera is None,
                                  second_hop=self._second_hop_inputs(),
                                  close_calls=self._take_close_calls(),
                                  neighbour_velocities=self._take_neighbour_velocities(),
                                  coord=self._coord_messages())
                out = self.core.step(inp)
                for e in out.events:
                    self.log(e)
                for fx in self.core.accepted:
                    self.record("est", j=fx.vehicle_id, stamp_us=round(fx.stamp_s * 1e6),
                                x=round(fx.position_m[0], 3), y=round(fx.position_m[1], 3))
                self._publish_acks(out.acks)
                if out.coord:
                    self._publish_coord(out.coord)
                self._ensure_status_subscriptions()
                await self.autopilot.apply(out.setpoint)
                if t - last_status >= 0.5:
                    last_status = t
                    self._publish_status()
                    snap = self.core.snapshot()
                    self.record("status", phase=snap.phase, failsafes=list(snap.failsafes),
                                err=None if math.isnan(snap.local_error) else snap.local_error,
                                alt=snap.altitude_m, vision=dict(self.vision_stats),
                                outliers=self.core.outliers_total, slot=snap.slot,
                                rejects=self.rejects.snapshot())
                if self.core.phase == Phase.LANDED and self._ground_phase in ("done",
                                                                              "aborted"):
                    landed_done_since = landed_done_since or t
                    if t - landed_done_since > 2.0:
                        self.log("mission over: exiting")
                        break
                if max_runtime_s is not None and t > max_runtime_s:
                    break
                await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
                if time.monotonic() - next_tick > 1.0:
                    next_tick = time.monotonic()  # fell far behind: do not burst
        finally:
            self._stop.set()
            if vision.is_alive():
                vision.join(timeout=3.0)
            await self.autopilot.close()
            if self._record is not None:
                self._record.close()
                self._record = None
        return self.exit_code

    def stop(self) -> None:
        self._stop.set()


# --------------------------------------------------------------------------- vision link


@dataclass
class _OwnFrame:
    t_s: float  # agent clock when the frame was taken from the camera
    stamp_us: int  # camera (sim) clock
    features: Any  # agent.vision.features.FeatureSet
    projected: Any  # (N, D) float32 descriptors in the PCA space (for matching)
    frame: Any  # agent.camera.Frame
    altitude_m: float


class VisionLink:
    """The agent's vision loop (runs on the shell's vision thread).

    Own frame: extract RootSIFT, send the budgeted, grid-spread, PCA-compressed subset to
    the neighbours (``FeatureRatePlanner`` keeps every 1 s window inside the stream's share of
    the link budget). Neighbour frames: match against the own frame closest in capture
    time, estimate the neighbour's metric position in this agent's level frame
    (``agent.vision.neighbor_pose``), hand a :class:`NeighbourFix` to the core.
    """

    #: share of the per-link budget given to the feature stream (status, acks and
    #: coordination messages use the rest): 0.55 of 5 KB/s = 2750 B/s, whose mean after the
    #: planner's 0.1 s jitter guard (2500 B/s) carries the benchmarked default, 225 features
    #: at 2 Hz (at 0.5 the planner could fit only 201)
    FEATURE_SHARE = 0.55
    #: at most one pose estimate per neighbour in this many seconds (CPU: ~90 ms each)
    MIN_NEIGHBOUR_INTERVAL_S = 0.4

    def __init__(self, shell: AgentShell) -> None:
        from agent.vision.features import (
            DEFAULT_FEATURES_PER_FRAME,
            ExtractorOptions,
            link_feature_bytes,
            link_frame_bytes,
            load_basis,
        )
        from protocol.budget import FeatureRatePlanner
        from protocol.transport import FaultSpec

        self.shell = shell
        m = shell.mission
        self.vehicle = m.vehicle(shell.vid)
        self.basis = load_basis()
        # 500 own features: matching and pose cost grow with it; 300+ survive on these views
        self.options = ExtractorOptions(max_features=500)
        self._last_nb: dict[int, float] = {}
        #: newest unprocessed feature frame per neighbour (held while rate-limited)
        self._pending: dict[int, bytes] = {}
        cam = self.vehicle.camera
        probe = self._encode_probe()
        self.planner = FeatureRatePlanner(
            budget_bytes_per_s=m.link.budget_bytes_per_s * self.FEATURE_SHARE,
            # the benchmarked default setting: 1/4-px keypoints (y Rice-coded) + 8 PCA dims
            # at 3 bits per feature (bench/featurelink.py `sift_pca8x3b_225_2hz`); the frame
            # size bound covers the variable-length keypoint code
            header_bytes=probe, feature_bytes=link_feature_bytes(cam.width, cam.height),
            frame_bytes=lambda n: link_frame_bytes(probe, n, cam.width, cam.height),
            target_rate_hz=cam.rate_hz, max_features=DEFAULT_FEATURES_PER_FRAME,
            min_features=20)
        self.own: deque[_OwnFrame] = deque(maxlen=6)
        self.seq = 0
        self.seed = 1000 * shell.vid
        drop = getattr(shell, "drop_features", 0.0)
        faults = FaultSpec(drop_prob=drop) if drop > 0 else None
        self._faults = faults
        self._dropped_gone = 0  # fault drops counted by inboxes since unsubscribed
        self.inboxes = {j: shell.transport.subscribe(shell.keys.features(j), maxsize=4,
                                                     faults=faults)
                        for j in shell.graph_neighbours}

    def warm_up(self) -> None:
        """Run the relative-pose estimator once on a synthetic two-view problem so that its
        compiled kernels are loaded (or compiled) on the ground, not in the first second
        of formation flight."""
        from agent.vision.neighbor_pose import ViewInfo, estimate_neighbor

        rng = np.random.default_rng(7)
        cam = self.vehicle.camera
        K = cam.intrinsics()
        mount = cam.effective_pitch_deg
        alt = self.shell.flight.altitude_m
        a = ViewInfo(K, 0.01, -0.01, mount, alt, 1)
        b = ViewInfo(K, -0.01, 0.02, mount, alt, 1)
        # ground points seen by both cameras (camera i at the origin, j 5 m to its right)
        R_i = a.R_H_cam()
        R_j = b.R_H_cam()
        pts_h = np.column_stack([rng.uniform(-12, 12, 150), rng.uniform(-12, 12, 150),
                                 np.full(150, alt) + rng.uniform(-1.5, 1.5, 150)])
        if mount < 45:  # forward camera: points ahead
            pts_h[:, 0] += 60.0
            pts_h[:, 2] = alt
        c_j = np.array([0.0, 5.0, 0.0])

        def project(R: np.ndarray, c: np.ndarray) -> np.ndarray:
            xc = (pts_h - c) @ R  # camera coordinates
            uv = xc @ K.T
            return uv[:, :2] / uv[:, 2:3]

        x_i, x_j = project(R_i, np.zeros(3)), project(R_j, c_j)
        for seed in range(2):
            estimate_neighbor(x_i, x_j, a, b, seed=seed)

    def _timing(self, name: str, t0: float) -> None:
        """Exponential average of a stage's wall time (ms) in the vision stats."""
        ms = (time.perf_counter() - t0) * 1e3
        st = self.shell.vision_stats
        st[name] = round(ms if name not in st else 0.9 * st[name] + 0.1 * ms, 1)

    def _encode_probe(self) -> int:
        """Encoded size of a zero-feature frame (the planner's header cost)."""
        from agent.vision.features import DEFAULT_B3_DIM, DEFAULT_DESCRIPTOR
        from protocol.messages import FeatureFrame

        f = FeatureFrame(sender=self.shell.vid, sequence=2**31, stamp_us=2**50, camera_id=0,
                         intrinsics=(160.0, 160.0, 160.0, 120.0), width=320, height=240,
                         mount_pitch_deg=90.0, altitude_m=20.0, roll_rad=0.01, pitch_rad=0.01,
                         descriptor_kind=DEFAULT_DESCRIPTOR, basis_id=self.basis.basis_id,
                         keypoints_q=np.zeros((0, 2), np.uint16),
                         descriptors=np.zeros((0, DEFAULT_B3_DIM), np.int8),
                         packed_keypoints=True, delta_y=True)
        return len(f.encode())

    def step(self) -> bool:
        """One pass; True if it did any work."""
        busy = False
        cam = self.shell.camera
        frame = cam.latest() if cam is not None else None
        if frame is not None:
            self._own_frame(frame)
            busy = True
        self.shell.vision_stats["dropped_fault"] = self._dropped_gone + sum(
            ib.dropped_fault for ib in self.inboxes.values())
        current = self.shell.neighbours_now()
        for j in current:  # a slot swap made j a neighbour: start receiving its features
            if j not in self.inboxes:
                self.inboxes[j] = self.shell.transport.subscribe(
                    self.shell.keys.features(j), maxsize=4, faults=self._faults)
        for j, inbox in list(self.inboxes.items()):
            if j not in current:  # no longer a neighbour (slot swap): stop the stream
                self.shell.transport.unsubscribe(inbox)
                self._dropped_gone += inbox.dropped_fault
                del self.inboxes[j]
                self._pending.pop(j, None)
                continue
            items = inbox.drain()
            now = self.shell.now()
            if items:
                self.shell.vision_stats["received"] += len(items)
                for it in items:
                    self.shell._rx_window.append((now, len(it.payload) + 63))
                if j in self._pending:
                    items = [None, *items]  # the older pending frame is superseded too
                self.shell.vision_stats["superseded"] = \
                    self.shell.vision_stats.get("superseded", 0) + len(items) - 1
                self._pending[j] = items[-1].payload
            if j not in self._pending:
                continue
            if now - self._last_nb.get(j, -1e9) < self.MIN_NEIGHBOUR_INTERVAL_S:
                continue  # the newest frame waits for its turn instead of being lost
            if not self.shell.estimates_link(j):
                self._pending.pop(j)  # the other end estimates this link: no work here
                self.shell.vision_stats["shared"] = self.shell.vision_stats.get("shared", 0) + 1
                continue
            self._last_nb[j] = now
            t0 = time.perf_counter()
            self._neighbour_frame(j, self._pending.pop(j))
            self._timing("pose_ms", t0)
            busy = True
        return busy

    def _own_frame(self, frame: Any) -> None:
        from agent.vision.features import extract, make_feature_frame

        sh = self.shell
        t = sh.now()
        tel = sh.autopilot.telemetry()
        alt = tel.altitude_m
        t0 = time.perf_counter()
        feats = extract(frame.image, self.options)
        self._timing("extract_ms", t0)
        sh.vision_stats["frames"] += 1
        projected = self.basis.project(feats.descriptors) if feats.n else \
            np.zeros((0, self.basis.dim), np.float32)
        t_cap = frame.stamp_us * 1e-6 if sh.sim_time else t
        self.own.append(_OwnFrame(t_cap, int(frame.stamp_us), feats, projected, frame, alt))
        if not math.isfinite(alt) or alt < 2.0 or feats.n == 0:
            return  # on the ground: nothing worth sending
        now = time.monotonic()
        n = self.planner.features_now(now, feats.n)
        if n == 0:
            sh.vision_stats["skipped"] += 1
            return
        self.seq += 1
        msg = make_feature_frame(
            feats, n, sender=sh.vid, sequence=self.seq, stamp_us=int(frame.stamp_us),
            K=np.asarray(frame.K, float), mount_pitch_deg=float(frame.mount_pitch_deg),
            altitude_m=float(alt), roll_rad=float(frame.roll_rad),
            pitch_rad=float(frame.pitch_rad), camera_id=int(frame.camera_id), basis=self.basis)
        data = msg.encode()
        if not self.planner.commit(now, len(data)):
            sh.vision_stats["skipped"] += 1
            return
        sh.transport.publish(sh.keys.features(sh.vid), data)
        sh.vision_stats["sent"] += 1
        sh._tx_window.append((sh.now(), len(data) + 63))

    def _neighbour_frame(self, j: int, payload: bytes) -> None:
        from protocol.messages import FeatureFrame, decode_counted

        sh = self.shell
        fr = decode_counted(payload, "features", sh.rejects, FeatureFrame.decode)
        if fr is None:
            return
        if fr.sender != j:
            sh.rejects.add("features", "sender")
            return
        if not self.own:
            return
        own = min(self.own, key=lambda o: abs(o.stamp_us - fr.stamp_us))
        if abs(own.stamp_us - fr.stamp_us) > 600_000:
            sh.vision_stats["no_pose"] += 1
            return
        fix = self._estimate(j, fr, own)
        if fix is None:
            sh.vision_stats["no_pose"] += 1
            return
        sh.vision_stats["fixes"] += 1
        sh._vision_fix_s[j] = max(sh._vision_fix_s.get(j, -1e9), fix.stamp_s)
        sh.push_fix(fix)
        sh.record("fix", j=j, stamp_us=own.stamp_us, nb_stamp_us=fr.stamp_us,
                  x=round(fix.position_m[0], 3), y=round(fix.position_m[1], 3),
                  q=round(fix.quality, 3))

    def _estimate(self, j: int, fr: Any, own: _OwnFrame) -> NeighbourFix | None:
        """Match and estimate; None when there is no trustworthy pose."""
        from agent.vision.match import match_frame
        from agent.vision.neighbor_pose import ViewInfo, estimate_neighbor

        x_own, x_nb, _ = match_frame(fr, own.features, self.basis, own_projected=own.projected)
        if len(x_own) < 8:
            return None
        f = own.frame
        mine = ViewInfo(K=np.asarray(f.K, float), roll_rad=float(f.roll_rad),
                        pitch_rad=float(f.pitch_rad), mount_pitch_deg=float(f.mount_pitch_deg),
                        altitude_m=float(own.altitude_m), stamp_us=int(own.stamp_us))
        self.seed += 1
        est = estimate_neighbor(x_own, x_nb, mine, ViewInfo.from_feature_frame(fr),
                                seed=self.seed)
        if not est.ok:
            self.shell.vision_stats[f"fail_{est.reason}"] = \
                self.shell.vision_stats.get(f"fail_{est.reason}", 0) + 1
            return None
        pos = np.asarray(est.position_m, float)[:2]
        if not np.all(np.isfinite(pos)):
            return None
        return NeighbourFix(j, (float(pos[0]), float(pos[1])), own.t_s, float(est.quality),
                            float(est.relative_yaw_rad))
