"""Every message between the ground station and the agents, and the agents' status, with
strict decoders; :func:`decode` dispatches on the type code (``protocol.envelope``).

- :class:`Command` (ground -> agents, ``ground/cmd``) and :class:`Ack` (agent -> ground,
  ``uav/<id>/ack``);
- :class:`AgentReport` (each agent's status, ``uav/<id>/status``, read by its neighbours and
  the ground), with the agent phases :class:`AgentPhase`;
- :class:`Steer` (the operator's steering, ground -> leader, ``ground/steer``) and
  :class:`LeadVelocity` (leader-follower feed-forward, ``uav/<id>/lead``);
- :class:`GroundStatus` (the ground's heartbeat, ``ground/status``) with the mission phases
  :class:`MissionPhase`, and :class:`GainsReply` (the gains queryable's answer).

The feature frame lives in ``protocol.feature_frame``, the coordination messages in
``protocol.coord``. Decoders raise :class:`protocol.errors.DecodeError` only;
:func:`decode_counted` also records the reject reason in a
:class:`protocol.errors.RejectCounter`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

from protocol import coord
from protocol.coord import SlotClaim, SwapBid, SwapPropose
from protocol.envelope import (
    I64_MAX,
    U16_MAX,
    U32_MAX,
    MessageType,
    check_bool,
    check_bytes,
    check_float,
    check_int,
    check_str,
    finite_f32,
    guarded,
    pack_message,
    peek_type,
    unpack_envelope,
)
from protocol.errors import DecodeError, RejectCounter
from protocol.feature_delta import DeltaFrame
from protocol.feature_frame import FeatureFrame

# ------------------------------------------------------------------ Command / Ack

class CommandName(StrEnum):
    """The ground's mission commands (what the agent obeys)."""

    TAKEOFF = "takeoff"  # arm and take off, then climb to the mission altitude
    START = "start"  # fly the formation (with the gains version named in the args)
    HOLD = "hold"  # stop the formation law and hover where it is
    LAND = "land"
    ABORT = "abort"  # land now (the mission is over)
    PING = "ping"  # acknowledged with the agent's phase


COMMANDS = tuple(c.value for c in CommandName)
GROUND_SENDER = U16_MAX  # sender id of the ground station


@dataclass(frozen=True)
class Command:
    """A mission command. ``target`` is a vehicle id or -1 for every vehicle; ``args`` is a
    small ``{name: number}`` mapping (e.g. ``{"altitude_m": 20}``)."""

    TYPE: ClassVar[int] = MessageType.COMMAND
    N_FIELDS: ClassVar[int] = 6

    sender: int
    sequence: int
    stamp_us: int
    command: str
    target: int = -1
    args: dict[str, float] = field(default_factory=dict)

    def encode(self) -> bytes:
        if self.command not in COMMANDS:
            raise ValueError(f"unknown command {self.command!r}")
        for k, v in self.args.items():
            finite_f32(v, f"args[{k}]")
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), self.command,
            int(self.target), {str(k): float(v) for k, v in self.args.items()}])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> Command:
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=2048)
        if type(f[5]) is not dict or len(f[5]) > 16:
            raise DecodeError("schema", "args must be a mapping of <= 16 entries")
        args = {check_str(k, "arg name", 32): check_float(v, f"args[{k}]", -1e9, 1e9)
                for k, v in f[5].items()}
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            command=check_str(f[3], "command", 32, COMMANDS),
            target=check_int(f[4], "target", -1, U16_MAX),
            args=args,
        )


@dataclass(frozen=True)
class Ack:
    """Acknowledgement of command ``command_sequence`` by vehicle ``sender``."""

    TYPE: ClassVar[int] = MessageType.ACK
    N_FIELDS: ClassVar[int] = 6

    sender: int
    sequence: int
    stamp_us: int
    command_sequence: int
    ok: bool
    reason: str = ""

    def encode(self) -> bytes:
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us),
            int(self.command_sequence), bool(self.ok), str(self.reason)[:128]])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> Ack:
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=1024)
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            command_sequence=check_int(f[3], "command_sequence", 0, U32_MAX),
            ok=check_bool(f[4], "ok"),
            reason=check_str(f[5], "reason", 128),
        )


# ------------------------------------------------------------------ leader-follower

#: bounds of the steering and feed-forward values (a decoder refuses anything outside)
MAX_STEER_MPS = 50.0
MAX_STEER_DPS = 360.0
MAX_STEER_VALID_S = 10.0


def _check_steer_values(forward: float, right: float, yaw_rate: float) -> None:
    """Encoders: refuse what the decoders would refuse (ValueError)."""
    for name, v, lim in (("forward_mps", forward, MAX_STEER_MPS),
                         ("right_mps", right, MAX_STEER_MPS),
                         ("yaw_rate_dps", yaw_rate, MAX_STEER_DPS)):
        finite_f32(v, name)
        if abs(v) > lim:
            raise ValueError(f"{name} must be within +-{lim:g}, got {v!r}")


@dataclass(frozen=True)
class Steer:
    """The operator's steering of the leader (ground -> leader, ``ground/steer``).

    ``forward_mps``/``right_mps``: the velocity the leader flies in its own level frame
    (x forward, y right of its heading, m/s); ``yaw_rate_dps``: its yaw rate (deg/s,
    clockwise seen from above, NED); ``target``: the leader's vehicle id. A deadman: the
    leader flies it for at most ``valid_s`` seconds after receipt, then stops unless a newer
    one came. Numbered and stamped like :class:`Command` (the agent gates it the same way).
    """

    TYPE: ClassVar[int] = MessageType.STEER
    N_FIELDS: ClassVar[int] = 8

    sender: int
    sequence: int
    stamp_us: int
    target: int
    forward_mps: float
    right_mps: float
    yaw_rate_dps: float
    valid_s: float = 1.0

    def encode(self) -> bytes:
        _check_steer_values(self.forward_mps, self.right_mps, self.yaw_rate_dps)
        if not 0.0 < float(self.valid_s) <= MAX_STEER_VALID_S:
            raise ValueError(f"valid_s must be in (0, {MAX_STEER_VALID_S:g}], got "
                             f"{self.valid_s!r}")
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), int(self.target),
            float(self.forward_mps), float(self.right_mps), float(self.yaw_rate_dps),
            float(self.valid_s)])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> Steer:
        """Strict decode; raises :class:`DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=1024)
        valid = check_float(f[7], "valid_s", 0.0, MAX_STEER_VALID_S)
        if not valid > 0:
            raise DecodeError("range", "valid_s must be > 0")
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            target=check_int(f[3], "target", 0, U16_MAX),
            forward_mps=check_float(f[4], "forward_mps", -MAX_STEER_MPS, MAX_STEER_MPS),
            right_mps=check_float(f[5], "right_mps", -MAX_STEER_MPS, MAX_STEER_MPS),
            yaw_rate_dps=check_float(f[6], "yaw_rate_dps", -MAX_STEER_DPS, MAX_STEER_DPS),
            valid_s=valid,
        )


@dataclass(frozen=True)
class LeadVelocity:
    """Leader-follower feed-forward (``uav/<id>/lead``, ~4 Hz): the velocity the sender's
    place in the formation moves with, in the *sender's* level frame (forward, right m/s),
    and the formation's yaw rate (deg/s, clockwise +). The leader sends the operator's
    command it flies (``hops`` 0); a follower sends its own feed-forward (``hops`` = its
    source's + 1), so followers out of the leader's sight get it hop by hop. Receivers
    rotate it into their frame with the relative yaw they estimate
    (``agent.control.leader``)."""

    TYPE: ClassVar[int] = MessageType.LEAD_VELOCITY
    N_FIELDS: ClassVar[int] = 7

    sender: int
    sequence: int
    stamp_us: int
    forward_mps: float
    right_mps: float
    yaw_rate_dps: float
    hops: int

    def encode(self) -> bytes:
        _check_steer_values(self.forward_mps, self.right_mps, self.yaw_rate_dps)
        if not 0 <= int(self.hops) <= 255:
            raise ValueError(f"hops must be in 0..255, got {self.hops!r}")
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us),
            float(self.forward_mps), float(self.right_mps), float(self.yaw_rate_dps),
            int(self.hops)])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> LeadVelocity:
        """Strict decode; raises :class:`DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=1024)
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            forward_mps=check_float(f[3], "forward_mps", -MAX_STEER_MPS, MAX_STEER_MPS),
            right_mps=check_float(f[4], "right_mps", -MAX_STEER_MPS, MAX_STEER_MPS),
            yaw_rate_dps=check_float(f[5], "yaw_rate_dps", -MAX_STEER_DPS, MAX_STEER_DPS),
            hops=check_int(f[6], "hops", 0, 255),
        )


# ------------------------------------------------------------------ agent status


class AgentPhase(StrEnum):
    """An agent's mission phase (the value is what its status carries)."""

    BOOT = "boot"  # waiting for the autopilot link and health
    READY = "ready"  # on the ground, healthy, waiting for takeoff
    TAKEOFF = "takeoff"  # arm + PX4 takeoff issued
    CLIMB = "climb"  # offboard climb to the mission altitude
    HOVER = "hover"  # at altitude, zero horizontal velocity (hold)
    FORMATION = "formation"  # running the formation control law
    LANDING = "landing"  # land issued
    LANDED = "landed"  # back on the ground after a flight


#: the relative-yaw value of a neighbour entry that means "unknown"
YAW_UNKNOWN_MRAD = 32767


@dataclass(frozen=True)
class AgentReport:
    """The agent's status message on ``FleetKeys.status(id)`` (1-2 Hz, ~100-200 B).

    ``neighbours`` entries are ``(id, age_ms, quality_permille, x_cm, y_cm, yaw_mrad)``: the
    sender's estimate of that neighbour in the sender's level frame (x forward, y right)
    and the neighbour's heading relative to the sender's (milliradians, clockwise;
    :data:`YAW_UNKNOWN_MRAD` = unknown). ``velocity_cmps``: the sender's own velocity
    estimate in its level frame (forward, right), cm/s. ``tx_bps``/``rx_bps``: wire bytes/s
    the sender sends/receives on the inter-agent streams; ``rejects``: its decoder reject
    count; ``local_error``: the formation error of its neighbourhood
    (``protocol.formation``), NaN when unknown (sent as -1); ``slot``: the formation slot
    it flies (-1: none). ``clock`` (optional, ``agent.clock_sync``): ``(send_us, team_ms,
    echoes)`` with the send time on the sender's own clock (µs), its team-clock correction
    (ms) and per neighbour heard from ``(id, its status sequence & 0xFFFF, hold time in
    0.1 ms)``.
    """

    TYPE: ClassVar[int] = MessageType.AGENT_REPORT
    N_FIELDS: ClassVar[int] = 18

    sender: int
    sequence: int
    stamp_us: int
    phase: str
    failsafes: tuple[str, ...]
    altitude_m: float
    gains_version: int
    local_error: float
    avoidance_rad: float
    stopped: bool
    gridlock: str
    speed_mps: float
    neighbours: tuple[tuple[int, int, int, int, int, int], ...]
    tx_bps: float = 0.0
    rx_bps: float = 0.0
    rejects: int = 0
    velocity_cmps: tuple[int, int] = (0, 0)
    slot: int = -1
    clock: tuple[int, int, tuple[tuple[int, int, int], ...]] | None = None

    def encode(self) -> bytes:
        err = self.local_error if math.isfinite(self.local_error) else -1.0
        clock = [] if self.clock is None else [[
            int(self.clock[0]), int(self.clock[1]),
            [[int(j), int(s), int(h)] for j, s, h in self.clock[2]][:64]]]
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), self.phase,
            list(self.failsafes)[:16], float(self.altitude_m), int(self.gains_version),
            float(min(err, 1e6)), float(self.avoidance_rad), bool(self.stopped),
            str(self.gridlock)[:32], float(self.speed_mps),
            [list(n) for n in self.neighbours][:64], float(self.tx_bps), float(self.rx_bps),
            int(self.rejects), [int(self.velocity_cmps[0]), int(self.velocity_cmps[1])],
            int(self.slot), *clock])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> AgentReport:
        """Strict decode; raises :class:`protocol.errors.DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=4096, optional=1)
        if type(f[4]) is not list or len(f[4]) > 16:
            raise DecodeError("schema", "failsafes must be a list of <= 16 names")
        if type(f[12]) is not list or len(f[12]) > 64:
            raise DecodeError("schema", "neighbours must be a list of <= 64 entries")
        nbs = []
        for e in f[12]:
            if type(e) is not list or len(e) != 6:
                raise DecodeError("schema", "neighbour entry must have 6 integers")
            nbs.append((check_int(e[0], "neighbour id", 0, U16_MAX),
                        check_int(e[1], "age_ms", 0, 10**7),
                        check_int(e[2], "quality", 0, 1000),
                        check_int(e[3], "x_cm", -10**7, 10**7),
                        check_int(e[4], "y_cm", -10**7, 10**7),
                        check_int(e[5], "yaw_mrad", -3142, YAW_UNKNOWN_MRAD)))
        if type(f[16]) is not list or len(f[16]) != 2:
            raise DecodeError("schema", "velocity must be [forward_cmps, right_cmps]")
        vel = (check_int(f[16][0], "velocity forward_cmps", -10**5, 10**5),
               check_int(f[16][1], "velocity right_cmps", -10**5, 10**5))
        err = check_float(f[7], "local_error", -1.0, 1e6)
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            phase=check_str(f[3], "phase", 16, tuple(p.value for p in AgentPhase)),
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
            slot=check_int(f[17], "slot", -1, U16_MAX),
            clock=_decode_clock_field(f[18]) if len(f) > cls.N_FIELDS else None,
        )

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


def _decode_clock_field(c: Any) -> tuple[int, int, tuple[tuple[int, int, int], ...]]:
    """The ``clock`` field of an :class:`AgentReport` (strict)."""
    if type(c) is not list or len(c) != 3 or type(c[2]) is not list or len(c[2]) > 64:
        raise DecodeError("schema", "clock must be [send_us, team_ms, [<= 64 echoes]]")
    echoes = []
    for e in c[2]:
        if type(e) is not list or len(e) != 3:
            raise DecodeError("schema", "clock echo must be [id, seq16, hold]")
        echoes.append((check_int(e[0], "echo id", 0, U16_MAX),
                       check_int(e[1], "echo seq16", 0, U16_MAX),
                       check_int(e[2], "echo hold", 0, U16_MAX)))
    return (check_int(c[0], "clock send_us", -I64_MAX, I64_MAX),
            check_int(c[1], "team_ms", -10**9, 10**9), tuple(echoes))


# ------------------------------------------------------------------ ground status, gains

#: the largest gains file the queryable hands out (bytes)
MAX_GAINS_BYTES = 256 * 1024


class MissionPhase(StrEnum):
    """The ground's mission phase (what its status carries)."""

    WAIT_AGENTS = "wait_agents"  # until every vehicle is alive, ready and has the gains
    TAKEOFF = "takeoff"  # takeoff commanded; until every vehicle hovers at altitude
    FORMATION = "formation"  # start commanded; until converged
    HOLD = "hold"  # converged (or a vehicle lost): hold for a while
    LANDING = "landing"  # land commanded; until every vehicle is down
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True)
class GroundStatus:
    """Ground heartbeat (2 Hz): mission phase, run ``epoch``, current ``gains_version`` and
    the ``active`` vehicles (those the current gains were designed for)."""

    TYPE: ClassVar[int] = MessageType.GROUND_STATUS
    N_FIELDS: ClassVar[int] = 6

    epoch: int
    sequence: int
    stamp_us: int
    phase: str
    gains_version: int
    active: tuple[int, ...]

    def encode(self) -> bytes:
        return pack_message(self.TYPE, [
            int(self.epoch), int(self.sequence), int(self.stamp_us), self.phase,
            int(self.gains_version), [int(i) for i in self.active]])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> GroundStatus:
        """Strict decode; raises :class:`DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=2048)
        if type(f[5]) is not list or len(f[5]) > 256:
            raise DecodeError("schema", "active must be a list of <= 256 ids")
        return cls(
            epoch=check_int(f[0], "epoch", 0, 2**53),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            phase=check_str(f[3], "phase", 32, tuple(p.value for p in MissionPhase)),
            gains_version=check_int(f[4], "gains_version", 0, 2**31),
            active=tuple(check_int(v, "active id", 0, U16_MAX) for v in f[5]),
        )


@dataclass(frozen=True)
class GainsReply:
    """Reply of the gains queryable: ``gains`` is the gains file (``protocol.gains_file``)
    for the ``active`` vehicles, version-stamped; ``vehicle_id`` is the asker."""

    TYPE: ClassVar[int] = MessageType.GAINS_REPLY
    N_FIELDS: ClassVar[int] = 4

    vehicle_id: int
    gains_version: int
    active: tuple[int, ...]
    gains: bytes

    def encode(self) -> bytes:
        return pack_message(self.TYPE, [
            int(self.vehicle_id), int(self.gains_version), [int(i) for i in self.active],
            bytes(self.gains)])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> GainsReply:
        """Strict decode; raises :class:`DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=MAX_GAINS_BYTES + 4096)
        if type(f[2]) is not list or len(f[2]) > 256:
            raise DecodeError("schema", "active must be a list of <= 256 ids")
        return cls(
            vehicle_id=check_int(f[0], "vehicle_id", 0, U16_MAX),
            gains_version=check_int(f[1], "gains_version", 1, 2**31),
            active=tuple(check_int(v, "active id", 0, U16_MAX) for v in f[2]),
            gains=check_bytes(f[3], "gains", max_len=MAX_GAINS_BYTES),
        )


# ------------------------------------------------------------------ dispatch

Message = FeatureFrame | DeltaFrame | Command | Ack | AgentReport | GroundStatus | GainsReply | \
    SwapBid | SwapPropose | SlotClaim | Steer | LeadVelocity

MESSAGE_TYPES: dict[int, Callable[[Any], Any]] = {
    MessageType.FEATURES: FeatureFrame.decode, MessageType.FEATURE_DELTA: DeltaFrame.decode,
    MessageType.COMMAND: Command.decode, MessageType.ACK: Ack.decode,
    MessageType.AGENT_REPORT: AgentReport.decode,
    MessageType.GROUND_STATUS: GroundStatus.decode, MessageType.GAINS_REPLY: GainsReply.decode,
    MessageType.SWAP_BID: coord.decode, MessageType.SWAP_PROPOSE: coord.decode,
    MessageType.SLOT_CLAIM: coord.decode, MessageType.STEER: Steer.decode,
    MessageType.LEAD_VELOCITY: LeadVelocity.decode,
}


@guarded
def decode(data: Any) -> Message:
    """Decode any known message type by its type code; raises :class:`DecodeError` only."""
    code = peek_type(data)
    decoder = MESSAGE_TYPES.get(code)
    if decoder is None:
        raise DecodeError("wrong_type", f"unknown type code {code}")
    result: Message = decoder(data)
    return result


def decode_counted(data: Any, stream: str, counter: RejectCounter,
                   decoder: Callable[[Any], Any] = decode) -> Any | None:
    """``decoder(data)``, or None after counting the reject reason under ``stream``."""
    try:
        return decoder(data)
    except DecodeError as exc:
        counter.add(stream, exc.reason)
        return None
    except Exception:
        counter.add(stream, "internal")
        return None
