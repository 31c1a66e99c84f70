"""The agent's pure core: its mission state machine and failsafes (no sockets, no clocks).

:class:`AgentCore` takes one :class:`agent.types.AgentInputs` per control tick and returns
an :class:`agent.types.AgentOutput`; time is passed in. Inputs it uses: IMU attitude,
altitude above ground, own velocity estimate, neighbour fixes from the camera, neighbours'
messages. **Never horizontal position.**

Neighbour estimates are fused over time (``agent.fusion``: a Kalman filter per neighbour in
the odometry frame of ``agent.odometry``, predicted with the neighbour's own velocity
shared in its status) or, with ``CoreConfig.fusion`` off, gated and blended. With
``flight.gridlock`` the controller resolves gridlock by agreed slot swaps
(``agent.control.gridlock``), which change the agent's gains row and its sensing
neighbours. Frames: see ``agent.types``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, Generic, TypeVar

import numpy as np

from agent.consistency import AIRBORNE, AgentConsistency
from agent.control.heading import consensus_yaw_rate
from agent.control.leader import LeadFollow
from agent.control.vertical import VerticalOffsets
from agent.core_config import CoreConfig
from agent.fusion import FusionConfig, NeighbourTrack
from agent.link_watch import LinkWatch
from agent.odometry import Odometry
from agent.types import (
    Ack,
    AgentInputs,
    AgentOutput,
    AgentSnapshot,
    Command,
    ControlResult,
    FormationController,
    Mode,
    NeighbourFix,
    NeighbourView,
    Setpoint,
    Telemetry,
)
from protocol.coord import CoordMessage
from protocol.formation import local_formation_error
from protocol.geometry import LEVEL_TO_SHAPE, rot2, wrap_pi
from protocol.messages import COMMANDS, AgentPhase, CommandName

#: what the ground hands out as gains, opaque to the core (the controller factory reads it)
G = TypeVar("G")


class AgentCore(Generic[G]):
    """The agent's mission state machine and failsafes (pure: time passed in).

    ``shape``: the mission's desired ``(n, 2)`` formation (3-D: ``(n, 3)``, z up; metres,
    its right-handed frame; row ``k``: the slot vehicle ``k`` starts in).
    ``controller_factory(gains)`` builds the formation controller from the gains handed
    out by the ground station (``G``: whatever the shell passes; the core never looks
    inside); :meth:`set_gains` installs them (``None`` = no
    valid gains: the agent refuses the ``start`` command).
    """

    def __init__(self, vehicle_id: int, shape: np.ndarray, config: CoreConfig | None = None,
                 controller_factory: Callable[[G], FormationController] | None = None
                 ) -> None:
        self.vehicle_id = int(vehicle_id)
        self.shape = np.asarray(shape, float)
        self.cfg = config or CoreConfig()
        self._factory = controller_factory
        self.phase = AgentPhase.BOOT
        self.controller: FormationController | None = None
        self.gains_version = 0
        self.failsafes: set[str] = set()
        self._fixes: dict[int, NeighbourFix] = {}
        self._outliers: dict[int, int] = {}
        self._second_hop: dict[int, NeighbourFix] = {}
        self._close_calls: dict[int, tuple[float, float]] = {}
        self.outliers_total = 0
        #: control ticks in formation whose law term was withheld: a sensing neighbour had
        #: no usable estimate (``CoreConfig.law_needs_all``)
        self.law_waits_total = 0
        self._last_any_fix_s: float | None = None
        self._formation_since_s: float | None = None
        self._ground_seen_s: float | None = None
        self._ground_lost_since_s: float | None = None
        self._last_cmd: tuple[int, int] = (-1, -1)
        self._last_ack: Ack | None = None
        self._formation_pending = False
        self._yaw_ref: float | None = None
        self._airborne_since_s: float | None = None
        self._link = LinkWatch(self.cfg.telemetry_stale_s)
        self._odom = Odometry()
        self.consistency = AgentConsistency()  # the ground's mission vs this agent's phase
        # heading consensus: neighbours turn (slowly), their headings tracked in the
        # odometry frame; otherwise relative yaws held: filtered as they are, smoothly
        self._yaw_in_odom = self.cfg.heading is not None
        self._fusion_cfg = self.cfg.fusion_config or FusionConfig(
            speed_limit_mps=self.cfg.flight.max_speed_mps,
            yaw_rate_limit_dps=10.0 if self._yaw_in_odom else 0.0, yaw_accel_sigma_dps2=2.0)
        self.tracks: dict[int, NeighbourTrack] = {}
        #: the estimates kept at the last tick (filtered, at their fix stamps)
        self.accepted: list[NeighbourFix] = []
        self._last_ctrl = ControlResult((0.0, 0.0))
        self._last_error = float("nan")
        self._tel = Telemetry()
        self._t, self._resync_s = 0.0, -math.inf
        self._coord_out: list[CoordMessage] = []
        #: leader-follower part (None without a leader) and this tick's feed-forward out
        self.lead = LeadFollow(self.vehicle_id, self.cfg.leader) \
            if self.cfg.leader is not None else None
        self._lead_out: tuple[float, float, float, int] | None = None
        self._yaw_ref_t: float | None = None
        self._heading_rate_rad_s = 0.0  # heading consensus: the last yaw rate (slewed)
        self._heading_t: float | None = None
        #: 3-D formations (shape with 3 columns): neighbours' vertical offsets, and the
        #: altitude held outside formation flight (the layer reached; None: the mission's)
        self.vertical = VerticalOffsets() if self.shape.shape[1] == 3 else None
        self._alt_ref: float | None = None
        #: switching sensing graphs: when each vehicle last became a sensing neighbour, and
        #: when a fix of it was last kept (a neighbour that joins is used from its first
        #: fix after joining, not from a track carried through the time the link was down)
        self._prev_ids: tuple[int, ...] | None = None
        self._joined_s: dict[int, float] = {}
        self._kept_s: dict[int, float] = {}

    # ---------------------------------------------------------------- gains
    def set_gains(self, gains: G | None, version: int) -> str | None:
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

    def _goto(self, phase: AgentPhase, events: list[str], why: str = "") -> None:
        if phase != self.phase:
            events.append(f"phase {self.phase.value} -> {phase.value}" + (f" ({why})" if why
                                                                         else ""))
            self.phase = phase
            if phase == AgentPhase.FORMATION:
                self._formation_since_s = self._t
            if phase in (AgentPhase.CLIMB, AgentPhase.HOVER) and self._yaw_ref is None:
                self._yaw_ref = self._tel.yaw_rad

    def _hold_setpoint(self, tel: Telemetry, u: tuple[float, float] = (0.0, 0.0),
                       yaw_rate_rad_s: float = 0.0, climb_mps: float | None = None
                       ) -> Setpoint:
        """Velocity setpoint with altitude and heading hold; ``u`` horizontal (level frame);
        ``yaw_rate_rad_s``: the heading reference turns at this rate (leader-follower: the
        operator's yaw rate, clockwise +) and the rate is fed forward. ``climb_mps``
        (3-D formations): fly this vertical velocity (up +) instead of holding the
        altitude, never below :attr:`min_altitude_m`; the altitude reached is then held."""
        target = self.cfg.flight.altitude_m if self._alt_ref is None else self._alt_ref
        down = 0.0
        if climb_mps is not None and math.isfinite(climb_mps) and math.isfinite(tel.altitude_m):
            down = -max(-self.cfg.climb_speed_mps, min(self.cfg.climb_speed_mps, climb_mps))
            if tel.altitude_m < self.min_altitude_m:
                down = min(down, 0.0)
            self._alt_ref = float(tel.altitude_m)
        elif math.isfinite(tel.altitude_m):
            down = self.cfg.k_altitude * (tel.altitude_m - target)
            down = max(-self.cfg.climb_speed_mps, min(self.cfg.climb_speed_mps, down))
        dt = 0.0 if self._yaw_ref_t is None else max(0.0, min(1.0, self._t - self._yaw_ref_t))
        self._yaw_ref_t = self._t
        if self._yaw_ref is not None and yaw_rate_rad_s:
            self._yaw_ref = wrap_pi(self._yaw_ref + yaw_rate_rad_s * dt)
        yaw_ref = self._yaw_ref if self._yaw_ref is not None else tel.yaw_rad
        yawspeed = math.degrees(yaw_rate_rad_s) \
            - math.degrees(self.cfg.k_yaw * wrap_pi(tel.yaw_rad - yaw_ref))
        lim = self.cfg.max_yawspeed_dps
        yawspeed = max(-lim, min(lim, yawspeed))
        return Setpoint(Mode.VELOCITY, float(u[0]), float(u[1]), down, yawspeed)

    @property
    def min_altitude_m(self) -> float:
        """3-D formations never descend below this (m above ground): 0.8 of the mission
        altitude, above where the vision pipeline stops working."""
        return max(2.0, 0.8 * self.cfg.flight.altitude_m)

    # ---------------------------------------------------------------- commands
    def _handle_command(self, cmd: Command, events: list[str]) -> Ack:
        def ack(ok: bool, reason: str = "") -> Ack:
            return Ack(cmd.epoch, cmd.seq, cmd.name, ok, reason)

        airborne = self.phase in (AgentPhase.TAKEOFF, AgentPhase.CLIMB, AgentPhase.HOVER,
                                  AgentPhase.FORMATION)
        name = cmd.name
        if name not in COMMANDS:
            return ack(False, f"unknown command {name!r}")
        if name == CommandName.TAKEOFF:
            if self.phase == AgentPhase.READY:
                self._goto(AgentPhase.TAKEOFF, events, "command")
                return ack(True)
            if airborne:
                return ack(True, "already airborne")
            return ack(False, f"cannot take off in phase {self.phase.value}")
        if name == CommandName.PING:
            return ack(True, self.phase.value)
        if name == CommandName.START:
            if self.controller is None:
                return ack(False, "no valid gains")
            if cmd.gains_version and cmd.gains_version != self.gains_version:
                return ack(False, f"gains version {self.gains_version} != {cmd.gains_version}")
            if self.phase in (AgentPhase.HOVER, AgentPhase.FORMATION):
                self._goto(AgentPhase.FORMATION, events, "command")
                return ack(True)
            if self.phase in (AgentPhase.TAKEOFF, AgentPhase.CLIMB, AgentPhase.READY):
                self._formation_pending = True
                return ack(True, "queued until at altitude")
            return ack(False, f"cannot fly formation in phase {self.phase.value}")
        if name == CommandName.HOLD:
            self._formation_pending = False
            if self.phase == AgentPhase.FORMATION:
                self._goto(AgentPhase.HOVER, events, "hold command")
            return ack(True)
        # land / abort
        self._formation_pending = False
        if airborne:
            self._goto(AgentPhase.LANDING, events, f"{name} command")
            return ack(True)
        return ack(True, f"not airborne ({self.phase.value})")

    # ---------------------------------------------------------------- tick
    def step(self, inp: AgentInputs) -> AgentOutput:
        """Advance the state machine by one control tick."""
        events: list[str] = []
        self.accepted = []
        t, tel, jump = inp.t_s, inp.telemetry, inp.t_s - self._t
        self._t, self._tel = t, tel
        stepped = abs(jump) > 1.5 and self._link.started  # the own clock stepped (0.1 s ticks)
        if stepped:  # the timers of silences keep their age (a +30 s step is no 30 s silence)
            self._link.shift(jump)
            for name in ("_ground_seen_s", "_ground_lost_since_s", "_last_any_fix_s",
                         "_formation_since_s"):
                if (v := getattr(self, name)) is not None:
                    setattr(self, name, v + jump)
        # --- autopilot link (agent.link_watch): a stale velocity is not integrated
        link = self._link.update(t, tel.connected, tel.stamp_us)
        for trk in self.tracks.values() if link.blind_s else ():  # own motion unmeasured
            trk.own_motion_unknown(self._fusion_cfg.speed_limit_mps * link.blind_s)
        vel = (0.0, 0.0) if link.stale else tel.velocity_ned_mps[:2]
        self._odom.update(t, vel[0], vel[1], tel.yaw_rad)
        lost = link.down_since_s is not None and (
            t - link.down_since_s >= self.cfg.reconnect_grace_s or self.phase == AgentPhase.BOOT)
        (self._fail_on if lost else self._fail_off)("mavlink_lost", events)

        # PX4 flies another mode than the agent's offboard (an operator took over): say so
        (self._fail_on if tel.px4_takeover else self._fail_off)("px4_takeover", events)
        # a clock step (its own: above; a neighbour's: inp.resync): fixes made across it
        # paired frames by stamps off by the step, so those tracks start again and the
        # agent holds for clock_settle_s meanwhile (the ground's verdict waits)
        for j in set(inp.resync) | (set(self.tracks) if stepped else set()):
            self.tracks.pop(j, None)
            self._resync_s = t
        (self._fail_on if 0.0 <= t - self._resync_s < self.cfg.clock_settle_s else
         self._fail_off)("clock_step", events)

        if self.phase == AgentPhase.BOOT and tel.connected and tel.healthy and not tel.in_air \
                and inp.vision_ready:
            self._goto(AgentPhase.READY, events, "autopilot healthy, vision ready")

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
        acks: list[Ack] = []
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

        self._check_consistency(inp, events)

        # --- neighbour fixes
        for fx in inp.fixes:
            pos = np.asarray(fx.position_m, float)
            if pos.shape != (2,) or not np.all(np.isfinite(pos)) or not math.isfinite(fx.stamp_s):
                events.append(f"dropped non-finite fix of {fx.vehicle_id}")
                continue
            kept = self._fuse_fix(fx, pos) if self.cfg.fusion else self._filter_fix(fx, pos)
            if kept is None:
                continue
            if self.vertical is not None:
                self.vertical.on_vision(fx.vehicle_id, fx.up_m, fx.alt_diff_m, fx.stamp_s)
            self._fixes[kept.vehicle_id] = kept
            self._kept_s[kept.vehicle_id] = t
            self.accepted.append(kept)
            self._last_any_fix_s = max(self._last_any_fix_s or kept.stamp_s, kept.stamp_s)

        for fx in inp.second_hop:
            pos = np.asarray(fx.position_m, float)
            if pos.shape == (2,) and np.all(np.isfinite(pos)) and math.isfinite(fx.stamp_s):
                old = self._second_hop.get(fx.vehicle_id)
                if old is None or fx.stamp_s >= old.stamp_s:
                    self._second_hop[fx.vehicle_id] = fx

        if self.cfg.fusion:
            for j, vf, vr, stamp in inp.neighbour_velocities:
                self._fuse_velocity(int(j), float(vf), float(vr), float(stamp))

        if self.vertical is not None:
            for j, alt, stamp in inp.neighbour_altitudes:
                self.vertical.on_altitude(int(j), float(alt), float(stamp))

        for j, dist, stamp in inp.close_calls:
            if math.isfinite(dist) and math.isfinite(stamp):
                self._close_calls[int(j)] = (float(dist), float(stamp))

        if self.lead is not None:
            for st in inp.steer:
                self.lead.on_steer(*st)
            for j, ts, vf, vr, yr, hops in inp.lead:
                self.lead.on_neighbour(int(j), float(ts), float(vf), float(vr), float(yr),
                                       int(hops))
        self._coord_out = []
        self._lead_out = None
        sp = self._phase_step(inp, events)
        return AgentOutput(sp, tuple(acks), tuple(events), tuple(self._coord_out),
                           self._lead_out)

    def _check_consistency(self, inp: AgentInputs, events: list[str]) -> None:
        """Act on the persistent mismatches of ``agent.consistency`` (its table)."""
        found = self.consistency.check(inp.t_s, self.phase, inp.ground_phase,
                                       inp.ground_alive, inp.alive, self.vehicle_id,
                                       len(self.shape))
        (self._fail_on if any(f.kind == "isolated" for f in found) else
         self._fail_off)("isolated", events)
        for f in found:
            if f.action == "land" and self.phase in AIRBORNE:
                self._formation_pending = False
                self._goto(AgentPhase.LANDING, events, f"{f.kind}: {f.detail}")
            elif f.action == "hold" and self.phase == AgentPhase.FORMATION:
                self._goto(AgentPhase.HOVER, events, f"{f.kind}: {f.detail}")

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
            trk = self.tracks[j] = NeighbourTrack(j, self._fusion_cfg)
        trk.update_yaw(fx.stamp_s, fx.relative_yaw_rad, fx.quality, self._track_yaw(yaw))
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
                            trk.relative_yaw_at(stamp, self._track_yaw(yaw)))

    def _track_yaw(self, odom_yaw_rad: float) -> float:
        """The own yaw the neighbour tracks' headings are kept against (``agent.fusion``):
        the odometry yaw with the heading consensus, else 0 (relative yaws filtered as
        they are: a team that turns together keeps them)."""
        return odom_yaw_rad if self._yaw_in_odom else 0.0

    def _fuse_velocity(self, j: int, v_fwd: float, v_right: float, stamp_s: float) -> None:
        """A neighbour's shared velocity (its level frame) -> our odometry frame, through
        the filtered relative yaw, into its track."""
        trk = self.tracks.get(j)
        if trk is None or not trk.started or not all(map(math.isfinite, (v_fwd, v_right,
                                                                          stamp_s))):
            return
        a = self._odom.at(stamp_s)
        if a is None:
            return
        psi = trk.relative_yaw_at(stamp_s, self._track_yaw(float(a[2])))
        if not math.isfinite(psi):
            return
        v = rot2(float(a[2])) @ (rot2(psi) @ np.array([v_fwd, v_right]))
        trk.update_velocity(stamp_s, v)

    def _coordinate(self, t: float, inp: AgentInputs, events: list[str]) -> None:
        """Gridlock resolution (slot swaps) when the controller takes part in it: received
        claims are applied in any airborne phase, rounds are joined only in formation."""
        ctrl = self.controller
        if ctrl is None or not ctrl.resolves_gridlock:
            return
        known = self._fresh_positions(t, tuple(self._fixes))
        others = self._second_hop_positions(t, tuple(known))
        before = (ctrl.slot, ctrl.neighbours)
        forming = self.phase == AgentPhase.FORMATION and not self.failsafes
        self._coord_out = list(ctrl.coordinate(t + inp.team_clock_offset_s, inp.coord, known,
                                               others, forming))
        after = (ctrl.slot, ctrl.neighbours)
        if after != before:
            events.append(f"slot swap: slot {before[0]} -> {after[0]}, neighbours "
                          f"{list(before[1])} -> {list(after[1])}")

    def _since_joined(self, t: float, ids: tuple[int, ...], fresh: dict[int, np.ndarray],
                      events: list[str]) -> dict[int, np.ndarray]:
        """Switching sensing graphs (``agent.control.switching``): note neighbour-set
        changes (logged) and keep only the neighbours with a fix kept since they last
        joined."""
        if self._prev_ids is not None and ids != self._prev_ids:
            for j in set(ids) - set(self._prev_ids):
                self._joined_s[j] = t
            events.append(f"sensing graph switch: neighbours {list(self._prev_ids)} -> "
                          f"{list(ids)}")
        self._prev_ids = ids
        return {j: q for j, q in fresh.items()
                if j not in self._joined_s or self._kept_s.get(j, -math.inf) >= self._joined_s[j]}

    def _slot_shape(self) -> np.ndarray:
        """The desired shape indexed by vehicle id under the current slot assignment."""
        ctrl = self.controller
        if ctrl is None:
            return self.shape
        active = ctrl.active
        out = self.shape.copy()
        for v in active:
            s = ctrl.slot_of(v)
            if s is not None and 0 <= v < len(out):
                out[v] = self.shape[active[s]]
        return out

    def _proximity_blind(self, t: float, fresh: Mapping[int, np.ndarray],
                         dz: Mapping[int, float] | None = None) -> set[int]:
        """Agents near us that we cannot currently place: our estimate of it puts it inside
        the safety radius but is stale, a second-hand position inside it expired (forgetting
        it let a pure-core team fly into a vehicle 0.36 m away), or it reported us inside the
        safety radius and we have no recent estimate of it. Avoidance cannot steer around
        those: stop. ``dz`` (3-D formations): vertical offsets; the distance is then 3-D."""
        radius = self.cfg.flight.safety_radius_m
        stale = self.cfg.proximity_stale_s
        out = set()
        for j, q in fresh.items():
            fx = self._fixes[j]
            d = math.hypot(float(np.hypot(*q)), (dz or {}).get(j, 0.0))
            if d < radius and t - fx.stamp_s > stale:
                out.add(j)
        for k, fx in self._second_hop.items():  # placed near us second hand, then lost
            age, lost = t - fx.stamp_s, self.cfg.second_hop_age_s
            q = self._odom.carry(np.asarray(fx.position_m, float), fx.stamp_s, t)
            if k not in fresh and lost < age <= lost + self.cfg.second_hop_blind_s and \
                    float(np.hypot(*q)) < radius:
                out.add(k)
        for j, (dist, stamp) in self._close_calls.items():
            if t - stamp > self.cfg.close_call_hold_s or dist >= radius:
                continue
            known = self._fixes.get(j)
            if known is None or t - known.stamp_s > stale:
                out.add(j)
        return out

    def _second_hop_positions(self, t: float, ids: tuple[int, ...]) -> dict[int, np.ndarray]:
        """Agents other than ``ids`` (those placed by an own estimate), placed from a
        neighbour's report of its own estimates (for avoidance only), carried to now."""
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
                (AgentPhase.CLIMB, AgentPhase.HOVER, AgentPhase.FORMATION, AgentPhase.TAKEOFF)
                and t - self._ground_lost_since_s >= fl.ground_lost_land_s):
            self._goto(AgentPhase.LANDING, events, "ground lost timeout")
        # agent-side mission timeout
        if (self._airborne_since_s is not None and ph in (AgentPhase.HOVER, AgentPhase.FORMATION)
                and t - self._airborne_since_s >= fl.mission_timeout_s):
            self._goto(AgentPhase.LANDING, events, "mission timeout")

        ph = self.phase
        if ph in (AgentPhase.BOOT, AgentPhase.READY, AgentPhase.LANDED):
            return Setpoint(Mode.IDLE)
        if ph == AgentPhase.TAKEOFF:
            if tel.in_air and math.isfinite(tel.altitude_m) and \
                    tel.altitude_m >= self.cfg.takeoff_altitude_m - 0.5:
                self._goto(AgentPhase.CLIMB, events, "takeoff done")
            else:
                return Setpoint(Mode.TAKEOFF)
        if self.phase == AgentPhase.LANDING:
            if not tel.in_air and (not math.isfinite(tel.altitude_m) or tel.altitude_m < 0.5):
                self._goto(AgentPhase.LANDED, events, "on ground")
                return Setpoint(Mode.IDLE)
            return Setpoint(Mode.LAND)
        if self.phase == AgentPhase.CLIMB:
            if math.isfinite(tel.altitude_m) and \
                    abs(tel.altitude_m - fl.altitude_m) <= self.cfg.altitude_tolerance_m:
                self._goto(AgentPhase.HOVER, events, "at altitude")
                if self._formation_pending and self.controller is not None:
                    self._formation_pending = False
                    self._goto(AgentPhase.FORMATION, events, "queued formation command")
            else:
                return self._hold_setpoint(tel, yaw_rate_rad_s=self._heading_rate(t))

        # HOVER or FORMATION
        ctrl = self.controller
        self._coordinate(t, inp, events)
        ids = ctrl.neighbours if ctrl is not None else ()
        fresh = self._fresh_positions(t, ids)
        if ctrl is not None and not ctrl.resolves_gridlock:
            fresh = self._since_joined(t, ids, fresh, events)
        dz = self.vertical.offsets(t, tel.altitude_m, ids) if self.vertical is not None \
            else None
        shape_pos = {j: q * LEVEL_TO_SHAPE for j, q in fresh.items()}
        if dz is not None:
            shape_pos = {j: np.array([*q, dz[j]]) for j, q in shape_pos.items() if j in dz}
        self._last_error = local_formation_error(
            shape_pos, self._slot_shape(), self.vehicle_id) if len(shape_pos) == len(ids) \
            else float("nan")

        # failsafes that matter in formation
        lost = tuple(j for j in ids if j not in inp.alive)
        for j in ids:
            (self._fail_on if j in lost else self._fail_off)(f"neighbour_lost:{j}", events)
        start = self._formation_since_s if self._formation_since_s is not None else t
        last = max(self._last_any_fix_s or -math.inf, start)
        no_est = self.phase == AgentPhase.FORMATION and t - last > fl.no_estimate_hover_s
        (self._fail_on if no_est else self._fail_off)("no_estimate", events)
        # the vision pipeline restarts (its worker crashed): hold until it is back
        (self._fail_off if inp.vision_ready else self._fail_on)("vision_down", events)

        if self.phase != AgentPhase.FORMATION or ctrl is None:
            self._last_ctrl = ControlResult((0.0, 0.0))
            return self._hold_setpoint(tel, yaw_rate_rad_s=self._heading_rate(t))
        if lost or no_est or not inp.vision_ready or not fresh or \
                not self.failsafes.isdisjoint(("ground_lost", "clock_step")):
            self._last_ctrl = ControlResult((0.0, 0.0), gridlock=self._last_ctrl.gridlock)
            return self._hold_setpoint(tel)
        blind = self._proximity_blind(t, fresh, dz)
        for j in set(ids) | set(self._close_calls) | set(self._second_hop):
            (self._fail_on if j in blind else self._fail_off)(f"proximity:{j}", events)
        if blind:
            self._last_ctrl = ControlResult((0.0, 0.0), stopped=True, gridlock="proximity")
            return self._hold_setpoint(tel)
        ff, yaw_rate = None, self._heading_rate(t)
        law = not (self.cfg.law_needs_all and any(
            j not in fresh or (dz is not None and j not in dz) for j in ids))
        if not law:
            self.law_waits_total += 1
        if self.lead is not None:  # leader-follower: feed-forward (agent.control.leader)
            lf = self.lead.command(t, fresh, {j: self.filtered_relative_yaw(j) for j in fresh})
            law = law and not self.lead.is_leader
            if lf is not None:
                ff, yaw_rate = lf.v_mps, lf.yaw_rate_rad_s
                self._lead_out = (ff[0], ff[1], math.degrees(yaw_rate), lf.hops)
        # a neighbour without a usable estimate (just swapped in, or its fixes stopped) is
        # still avoided where a common neighbour places it
        others = self._second_hop_positions(t, tuple(fresh))
        kw: dict[str, Any] = {"feedforward_mps": ff} if self.lead is not None else \
            {"dz_m": dz} if dz is not None else {}
        if not law or self.lead is not None:
            kw["law"] = law
        res = ctrl.compute(t, fresh, others, **kw)
        u = np.asarray(res.u_mps, float)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            events.append("controller returned non-finite command; hovering")
            u = np.zeros(2)
        speed = float(np.hypot(*u))
        if speed > fl.max_speed_mps:
            u = u * (fl.max_speed_mps / speed)
        self._last_ctrl = ControlResult((float(u[0]), float(u[1])), res.avoidance_rad,
                                        res.stopped, res.gridlock, res.climb_mps)
        return self._hold_setpoint(tel, (float(u[0]), float(u[1])), yaw_rate, res.climb_mps)

    def _heading_rate(self, t: float) -> float:
        """Heading consensus (``CoreConfig.heading``): yaw rate (rad/s, clockwise +) towards
        the sensing neighbours' mean heading, from their filtered relative yaws of the last
        ``flight.estimate_max_age_s``; 0 when off, with a leader or without any."""
        cfg, now = self.cfg.heading, self._odom.at(t)
        if cfg is None or self.lead is not None or now is None:
            return 0.0
        ids = self.controller.neighbours if self.controller is not None else tuple(self._fixes)
        psis = []
        for j in ids:
            fx, trk = self._fixes.get(j), self.tracks.get(j)
            if fx is None or t - fx.stamp_s > self.cfg.flight.estimate_max_age_s:
                continue
            if trk is not None and trk.started:
                psis.append(trk.relative_yaw_at(t, self._track_yaw(float(now[2]))))
            else:  # fusion off: the fix's yaw, own turning since its stamp taken out
                then = self._odom.at(fx.stamp_s)
                if then is not None:
                    psis.append(fx.relative_yaw_rad - wrap_pi(float(now[2]) - float(then[2])))
        # the rate changes at most max_accel_dps2 (neighbours track it as a smooth turn)
        dt = 0.0 if self._heading_t is None else max(0.0, min(1.0, t - self._heading_t))
        step = math.radians(cfg.max_accel_dps2) * dt
        r = consensus_yaw_rate(psis, cfg)
        self._heading_rate_rad_s = max(self._heading_rate_rad_s - step,
                                       min(self._heading_rate_rad_s + step, r))
        self._heading_t = t
        return self._heading_rate_rad_s

    # ---------------------------------------------------------------- read-out
    def fix(self, vehicle_id: int) -> NeighbourFix | None:
        """The newest kept estimate of ``vehicle_id`` (filtered, level frame at its stamp)."""
        return self._fixes.get(vehicle_id)

    def filtered_relative_yaw(self, vehicle_id: int, at_s: float | None = None) -> float:
        """The fused relative yaw of ``vehicle_id`` (rad, its heading minus the own,
        clockwise +) at ``at_s`` (default: the last tick; both may have turned since an
        older instant); NaN without a track or a yaw measurement."""
        t = self._t if at_s is None else float(at_s)
        trk = self.tracks.get(vehicle_id)
        own = self._odom.at(t)
        if trk is None or own is None:
            return float("nan")
        return trk.relative_yaw_at(t, self._track_yaw(float(own[2])))

    def carry(self, position_m: np.ndarray, stamp_s: float, now_s: float) -> np.ndarray:
        """A level-frame position fixed at ``stamp_s`` in the level frame at ``now_s``
        (own motion compensated by the odometry, :meth:`agent.odometry.Odometry.carry`)."""
        return self._odom.carry(position_m, stamp_s, now_s)

    def positions_now(self, t_s: float, ids: tuple[int, ...]) -> dict[int, np.ndarray]:
        """The usable neighbour positions at ``t_s`` (level frame, (2,) m) among ``ids``:
        what the control law would get."""
        return self._fresh_positions(t_s, ids)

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
            slot=int(self.controller.slot) if self.controller is not None else -1,
        )


