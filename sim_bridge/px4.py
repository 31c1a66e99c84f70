"""PX4 behaviour over MAVLink 2 for one simulated vehicle (what MAVSDK needs to fly it).

:class:`Px4Vehicle` is the autopilot's command/mode/offboard/parameter logic and telemetry
streams; :class:`MavlinkEndpoint` is the thin UDP shell (PX4 SITL convention: the vehicle
sends to ``127.0.0.1:14540+i`` where MAVSDK listens with ``udpin://0.0.0.0:14540+i``,
and replies to whoever last sent to it). Times are simulation seconds.

Offboard rules (as PX4): OFFBOARD is refused unless a setpoint arrived within the last
``OFFBOARD_ENTRY_S``; OFFBOARD shows in HEARTBEAT immediately after acceptance; when
setpoints stop for ``COM_OF_LOSS_T`` the vehicle falls back to hold (AUTO_LOITER).
"""

from __future__ import annotations

import math
import socket
import struct
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge import dynamics as dyn
from sim_bridge.setpoint import OffboardSetpoint, decode_setpoint

# PX4 custom modes: custom_mode = main << 16 | sub << 24
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD = 1, 2, 3, 4, 5, 6
MAIN_STABILIZED = 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

HOLD = (MAIN_AUTO, SUB_LOITER)
TAKEOFF = (MAIN_AUTO, SUB_TAKEOFF)
LAND = (MAIN_AUTO, SUB_LAND)
OFFBOARD = (MAIN_OFFBOARD, 0)
POSCTL = (MAIN_POSCTL, 0)

OFFBOARD_ENTRY_S = 0.5
FORCE_DISARM_MAGIC = 21196.0
HOME_LAT_DEG = 47.397742  # PX4 SITL default home
HOME_LON_DEG = 8.545594
HOME_AMSL_M = 488.0
EARTH_R_M = 6378137.0

#: SYS_STATUS sensors (present = enabled = healthy): as PX4 on visual-inertial odometry
#: without magnetometer or GPS (MAVSDK then reads local position ok, global position not)
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
           | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

#: default stream rates (Hz) on the link, as PX4's "normal"/onboard profiles roughly give
DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 30.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,  # off unless requested
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 0.0,
}

#: name -> (default, MAV_PARAM_TYPE)
PARAMS: dict[str, tuple[float, int]] = {
    "MIS_TAKEOFF_ALT": (2.5, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_TKO_SPEED": (1.5, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_SPEED": (0.7, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_ALT2": (5.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_XY_VEL_MAX": (12.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_UP": (3.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_DN": (1.5, mavlink.MAV_PARAM_TYPE_REAL32),
    "MPC_TILTMAX_AIR": (45.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "COM_OF_LOSS_T": (1.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "COM_DISARM_LAND": (2.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "COM_DISARM_PRFLT": (10.0, mavlink.MAV_PARAM_TYPE_REAL32),
    "COM_OBL_RC_ACT": (0, mavlink.MAV_PARAM_TYPE_INT32),
    "MAV_SYS_ID": (1, mavlink.MAV_PARAM_TYPE_INT32),
    "SYS_AUTOSTART": (4001, mavlink.MAV_PARAM_TYPE_INT32),
}


def _encode_param(value: float, ptype: int) -> float:
    """PX4 sends integer parameters bytewise inside the float field."""
    if ptype == mavlink.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _decode_param(value: float, ptype: int) -> float:
    if ptype == mavlink.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


@dataclass(frozen=True)
class Reading:
    """What the vehicle's sensors/estimator report at one instant (never ground truth
    except where PX4 itself would be right). Local NED in the vehicle's own frame."""

    t: float  # simulation seconds
    roll: float
    pitch: float
    yaw: float  # rad, IMU attitude (noisy)
    rates: tuple[float, float, float]  # body rad/s
    pos: tuple[float, float, float]  # reported local NED (horizontal drift/offset applied)
    pos_internal: tuple[float, float, float]  # what the autopilot itself controls against
    vel: tuple[float, float, float]  # local NED m/s (noisy)
    acc_body: tuple[float, float, float]  # specific force FRD m/s^2
    range_m: float  # rangefinder distance along body z (m), inf if out of range
    baro_amsl_m: float  # barometric altitude (m)
    alt_rel_m: float  # altitude above home (m)
    terrain_amsl_m: float
    on_ground: bool


class MavlinkEndpoint:
    """A UDP socket carrying one vehicle's MAVLink 2 (file-like ``write`` for pymavlink).

    ``remote``: where to send until someone sends to us (PX4 SITL: 127.0.0.1:14540+i).
    ``bind``: local address (default: an ephemeral loopback port).
    """

    def __init__(self, sysid: int, remote: tuple[str, int] | None,
                 bind: tuple[str, int] = ("127.0.0.1", 0)) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.remote = remote
        self.cut = False  # fault: link cut (nothing in or out)
        self.mav = mavlink.MAVLink(self, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.bad_packets = 0
        self.rx_bytes = 0
        self.tx_bytes = 0

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound ``(host, port)`` of this endpoint's socket."""
        host, port = self.sock.getsockname()
        return str(host), int(port)

    def write(self, buf: bytes) -> None:
        """Send one MAVLink packet to :attr:`remote` (pymavlink's file interface); nothing
        while the link is cut or nobody is known to send to."""
        if self.cut or self.remote is None:
            return
        try:
            self.sock.sendto(buf, self.remote)
            self.tx_bytes += len(buf)
        except OSError:
            pass  # nobody listening yet (ICMP unreachable) or buffer full

    def poll(self, max_datagrams: int = 64) -> list[mavlink.MAVLink_message]:
        """Decoded messages received since the last poll (bad bytes dropped and counted)."""
        out: list[mavlink.MAVLink_message] = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # e.g. ECONNREFUSED from a previous send
            if self.cut:
                continue
            self.rx_bytes += len(data)
            # a UDP datagram carries whole packets: never let a broken one swallow the next
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            self.mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            self.mav.have_prefix_error = False
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:
                self.bad_packets += 1
                continue
            good = [m for m in msgs if m.get_type() != "BAD_DATA"]
            self.bad_packets += len(msgs) - len(good)
            if good:
                self.remote = addr
            out.extend(good)
        return out

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class Px4Vehicle:
    """PX4 commander, navigator and MAVLink module of one vehicle, minus the physics.

    Positions: the autopilot holds, takes off and lands on ``Reading.pos_internal`` (a good
    estimate); everything it *reports* (LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
    HOME_POSITION) and absolute LOCAL_NED setpoints use ``Reading.pos``, which carries the
    simulated horizontal report error (offset + drift). So agents relying on reported
    positions go wrong in truth, while PX4's own hold stays put.

    Feed received messages to :meth:`handle`; call :meth:`update` every control tick with
    the latest :class:`Reading` (it runs mode logic and returns nothing); read the control
    demand with :meth:`setpoint`; call :meth:`stream` to send due telemetry.
    """

    def __init__(self, index: int, endpoint: MavlinkEndpoint, origin_ned: np.ndarray,
                 takeoff_alt_m: float = 2.5) -> None:
        self.index = index
        self.sysid = index + 1
        self.ep = endpoint
        self.mav = endpoint.mav
        self.out = self.mav  # the link replies go out on (a GCS link while handling its input)
        self.via: str | None = None  # "gcs" while handling a message from a GCS link
        self.origin_ned = np.asarray(origin_ned, float)  # world NED of local origin
        self.params = {k: v for k, (v, _t) in PARAMS.items()}
        self.params["MAV_SYS_ID"] = self.sysid
        self.params["MIS_TAKEOFF_ALT"] = float(takeoff_alt_m)
        self.armed = False
        self.mode = HOLD
        self.alive = True
        self.offboard: OffboardSetpoint | None = None
        self.hold_p = np.zeros(3)
        self.braking = False  # in HOLD: stopping before the hold point is latched
        self.hold_yaw = 0.0
        self.takeoff_z = 0.0
        self.ramp_z = 0.0
        self.home_local = np.zeros(3)
        self.home_set = False
        self.has_flown = False
        self.ground_since: float | None = 0.0
        self.armed_at = 0.0
        self.rates = dict(DEFAULT_RATES_HZ)
        self.next_send = {mid: 0.0 for mid in self.rates}
        self.rejects: Counter[str] = Counter()
        self.last: Reading | None = None
        self.events: list[dict[str, Any]] = []  # mode/arming events for the truth record

    # ------------------------------------------------------------------ state helpers

    @property
    def origin_amsl_m(self) -> float:
        """Altitude above mean sea level of the local frame's origin (world z = 0 is at
        ``HOME_AMSL_M``)."""
        return HOME_AMSL_M - float(self.origin_ned[2])

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT ``custom_mode`` of the current mode (``main << 16 | sub << 24``)."""
        return (self.mode[0] << 16) | (self.mode[1] << 24)

    @property
    def landed(self) -> bool:
        """On the ground for at least 0.3 s (PX4's land detector, simplified)."""
        r = self.last
        return r is not None and r.on_ground and self.ground_since is not None and \
            r.t - self.ground_since >= 0.3

    def landed_state(self) -> int:
        """``MAV_LANDED_STATE_*`` for EXTENDED_SYS_STATE."""
        r = self.last
        if r is None or r.on_ground or not self.armed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode == LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _event(self, kind: str, **kw: Any) -> None:
        t = self.last.t if self.last else 0.0
        via = {"via": self.via} if self.via else {}
        self.events.append({"t": round(t, 4), "vehicle": self.index, "event": kind, **kw, **via})

    def _set_mode(self, mode: tuple[int, int]) -> None:
        if mode != self.mode:
            self._event("mode", mode=mode_name(mode))
            self.next_send[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = 0.0  # announce it now
        self.mode = mode

    def _hold_here(self, brake: bool = False) -> None:
        """Hold the current position; ``brake``: first stop horizontally, then hold where
        the vehicle stopped (PX4 Hold entered in motion)."""
        r = self.last
        if r is not None:
            self.hold_p = np.array(r.pos_internal, float)
            self.hold_yaw = r.yaw
        self.braking = brake

    def _arm(self, t: float) -> None:
        if not self.armed:
            self.armed = True
            self.armed_at = t
            self.has_flown = False
            self._event("armed")
            self.next_send[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = 0.0
            r = self.last
            if r is not None:  # PX4 sets home on arming
                self.home_local = np.array(r.pos_internal, float)
                self.home_set = True
                self.send_home()

    def _disarm(self, reason: str) -> None:
        if self.armed:
            self.armed = False
            self._event("disarmed", reason=reason)
            self.next_send[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = 0.0
            if self.mode in (LAND, TAKEOFF, OFFBOARD):
                self._set_mode(HOLD)

    def kill(self) -> None:
        """Fault hook: the vehicle dies (motors off, autopilot silent)."""
        self.alive = False
        self.armed = False
        self._event("killed")

    # ------------------------------------------------------------------ inbound

    def handle(self, msg: mavlink.MAVLink_message, t: float,
               link: mavlink.MAVLink | None = None) -> None:
        """Process one received MAVLink message at simulation time ``t``. ``link``: the
        MAVLink instance of the ground-control link it came in on (None: the offboard
        link); replies go back on it and the events it causes are marked ``via: gcs``."""
        if not self.alive:
            return
        if link is not None:
            self.out, self.via = link, "gcs"
        try:
            self._handle(msg, t)
        finally:
            self.out, self.via = self.mav, None

    def _handle(self, msg: mavlink.MAVLink_message, t: float) -> None:
        mtype = msg.get_type()
        try:
            if mtype in ("COMMAND_LONG", "COMMAND_INT"):
                self._on_command(msg, t)
            elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._on_setpoint(msg, t)
            elif mtype in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
                self._on_param(msg)
            elif mtype == "PING":
                if msg.target_system == 0:
                    self.out.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                       msg.get_srcComponent())
            elif mtype == "TIMESYNC":
                if msg.tc1 == 0:
                    self.out.timesync_send(int(t * 1e9), msg.ts1)
            elif mtype == "SET_MODE":
                if msg.target_system == self.sysid:
                    main = (msg.custom_mode >> 16) & 0xFF
                    sub = (msg.custom_mode >> 24) & 0xFF
                    self._request_mode(main, sub, t)
            # HEARTBEAT from GCS and everything else: nothing to do
        except (ValueError, OverflowError, TypeError, struct.error):
            self.rejects["malformed"] += 1

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, 1)

    def _ack(self, msg: mavlink.MAVLink_message, command: int, result: int) -> None:
        self.out.command_ack_send(command, result, 0, 0, msg.get_srcSystem(),
                                  msg.get_srcComponent())

    def _on_command(self, msg: mavlink.MAVLink_message, t: float) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            self.rejects["not_for_me"] += 1
            return
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        is_int = msg.get_type() == "COMMAND_INT"
        p5, p6, p7 = (msg.x, msg.y, msg.z) if is_int else (msg.param5, msg.param6, msg.param7)
        acc, den, uns = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED,
                         mavlink.MAV_RESULT_UNSUPPORTED)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(msg, cmd, self._cmd_arm(p[0], p[1], t))
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            self._ack(msg, cmd, self._cmd_takeoff(p7, is_int, t))
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            if not self.armed or self.landed:
                self._ack(msg, cmd, den)
            else:
                self._hold_here()
                self._set_mode(LAND)
                self._ack(msg, cmd, acc)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]):
                self._ack(msg, cmd, den)
                return
            ok = self._request_mode(int(p[1]), int(p[2]), t)
            self._ack(msg, cmd, acc if ok else den)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(msg, cmd, self._cmd_interval(p[0], p[1]))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            ok = self._send_once(mid)
            self._ack(msg, cmd, acc if ok else den)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, cmd, acc)
            self.send_autopilot_version()
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, cmd, acc)
            self.send_home()
        else:
            self.rejects["unsupported_command"] += 1
            self._ack(msg, cmd, uns)

    def _cmd_arm(self, p1: float, p2: float, t: float) -> int:
        if not math.isfinite(p1) or p1 not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED
        if p1 == 1.0:
            if self.mode not in (HOLD, POSCTL, OFFBOARD, TAKEOFF):
                return mavlink.MAV_RESULT_DENIED
            self._arm(t)
            return mavlink.MAV_RESULT_ACCEPTED
        if p2 == FORCE_DISARM_MAGIC:  # emergency kill / forced disarm
            self._disarm("forced")
            return mavlink.MAV_RESULT_ACCEPTED
        if self.armed and not self.landed:
            return mavlink.MAV_RESULT_DENIED  # PX4 refuses to disarm in flight
        self._disarm("command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p7: float, is_int: bool, t: float) -> int:
        if not self.armed or self.last is None:
            return mavlink.MAV_RESULT_DENIED
        rel = float(self.params["MIS_TAKEOFF_ALT"])
        if math.isfinite(p7):
            amsl = p7 / 1000.0 if is_int and abs(p7) > 1e5 else p7
            rel = amsl - (self.origin_amsl_m - self.home_local[2])
        if not (0.5 <= rel <= 500.0):
            return mavlink.MAV_RESULT_DENIED
        self._hold_here()
        self.takeoff_z = self.home_local[2] - rel
        self.ramp_z = self.last.pos_internal[2]
        self._set_mode(TAKEOFF)
        return mavlink.MAV_RESULT_ACCEPTED

    def _request_mode(self, main: int, sub: int, t: float) -> bool:
        if main == MAIN_OFFBOARD:
            if self.offboard is None or t - self.offboard.t > OFFBOARD_ENTRY_S:
                self.rejects["offboard_without_setpoint"] += 1
                return False
            if self.mode != OFFBOARD:
                self._hold_here()
            self._set_mode(OFFBOARD)
            return True
        if (main, sub) in (HOLD, POSCTL):
            if self.mode != HOLD:
                self._hold_here(brake=True)
            self._set_mode(HOLD if main == MAIN_AUTO else POSCTL)
            return True
        if (main, sub) == LAND:
            if not self.armed:
                return False
            self._hold_here()
            self._set_mode(LAND)
            return True
        if (main, sub) == TAKEOFF:
            return self._cmd_takeoff(float("nan"), False, t) == mavlink.MAV_RESULT_ACCEPTED
        return False  # manual modes need RC; missions/RTL are not simulated

    def _cmd_interval(self, p1: float, p2: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return mavlink.MAV_RESULT_DENIED
        mid = int(p1)
        if mid not in DEFAULT_RATES_HZ:
            return mavlink.MAV_RESULT_DENIED
        us = p2
        if us == -1:
            rate = 0.0
        elif us == 0:
            rate = DEFAULT_RATES_HZ[mid] or 1.0
        elif us > 0:
            rate = min(1e6 / us, 200.0)
        else:
            return mavlink.MAV_RESULT_DENIED
        self.rates[mid] = rate
        self.next_send[mid] = 0.0
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_setpoint(self, msg: mavlink.MAVLink_message, t: float) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            self.rejects["not_for_me"] += 1
            return
        sp = decode_setpoint(msg, t, self.last)
        if isinstance(sp, str):
            self.rejects[sp] += 1
            return
        self.offboard = sp

    def _on_param(self, msg: mavlink.MAVLink_message) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        names = list(PARAMS)
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            for i, name in enumerate(names):
                self._send_param(name, i)
            return
        if mtype == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index < len(names):
                    self._send_param(names[msg.param_index], msg.param_index)
                return
            name = _param_name(msg.param_id)
            if name in PARAMS:
                self._send_param(name, names.index(name))
            return
        name = _param_name(msg.param_id)  # PARAM_SET
        if name not in PARAMS:
            self.rejects["unknown_param"] += 1
            return
        ptype = PARAMS[name][1]
        value = _decode_param(msg.param_value, ptype)
        if not math.isfinite(value):
            self.rejects["nan"] += 1
        elif name != "MAV_SYS_ID":
            self.params[name] = value
        self._send_param(name, names.index(name))

    def _send_param(self, name: str, index: int) -> None:
        ptype = PARAMS[name][1]
        self.out.param_value_send(name.encode(), _encode_param(self.params[name], ptype),
                                  ptype, len(PARAMS), index)

    # ------------------------------------------------------------------ mode logic

    def update(self, r: Reading) -> None:
        """Mode/arming logic for the latest sensor reading (call at the control rate)."""
        dt = r.t - self.last.t if self.last is not None else 0.0
        self.last = r
        if not self.alive:
            return
        if not self.home_set:  # PX4 sets home at the first position fix, again on arming
            self.home_local = np.array(r.pos_internal, float)
            self.home_set = True
        if r.on_ground:
            if self.ground_since is None:
                self.ground_since = r.t
        else:
            self.ground_since = None
            if r.range_m > 1.0:
                self.has_flown = True
        if self.mode == OFFBOARD and (self.offboard is None or
                                      r.t - self.offboard.t > self.params["COM_OF_LOSS_T"]):
            self._event("offboard_lost")
            self._hold_here(brake=True)
            self._set_mode(HOLD)
        if self.braking and (self.mode not in (HOLD, POSCTL) or math.hypot(*r.vel[:2]) < 0.2):
            self.braking = False
            self.hold_p[:2] = r.pos_internal[:2]
        if self.mode == TAKEOFF:
            climb = self.params["MPC_TKO_SPEED"]
            self.ramp_z = max(self.takeoff_z, self.ramp_z - climb * max(dt, 0.0))
            if r.pos_internal[2] - self.takeoff_z < 0.3:
                self.hold_p = np.array([self.hold_p[0], self.hold_p[1], self.takeoff_z])
                self._set_mode(HOLD)
        if self.armed and self.landed:
            wait = self.params["COM_DISARM_LAND"] if self.has_flown else \
                self.params["COM_DISARM_PRFLT"]
            since = max(self.ground_since or r.t, self.armed_at)
            if self.mode == TAKEOFF:
                since = r.t
            if wait > 0 and r.t - since >= wait:
                self._disarm("landed" if self.has_flown else "preflight_timeout")

    def setpoint(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, float, float, bool]:
        """Control demand ``(kind, p, v, a, yaw, yaw_rate, yaw_rate_mode)`` in the local
        (estimate) frame for the dynamics."""
        z3 = np.zeros(3)
        r = self.last
        if not self.alive or not self.armed or r is None:
            return dyn.IDLE, z3, z3, z3, 0.0, 0.0, False
        if self.mode == OFFBOARD and self.offboard is not None:
            o = self.offboard
            if o.yaw is not None:
                return o.kind, o.p, o.v, o.a, o.yaw, 0.0, False
            if o.yaw_rate is not None:
                return o.kind, o.p, o.v, o.a, 0.0, o.yaw_rate, True
            return o.kind, o.p, o.v, o.a, self.hold_yaw, 0.0, False
        on_ground_idle = r.on_ground and self.mode in (HOLD, POSCTL, LAND)
        if on_ground_idle:
            return dyn.GROUND_IDLE, z3, z3, z3, r.yaw, 0.0, False
        if self.mode == TAKEOFF:
            p = np.array([self.hold_p[0], self.hold_p[1], self.ramp_z])
            v = np.array([0.0, 0.0, -self.params["MPC_TKO_SPEED"]]) \
                if self.ramp_z > self.takeoff_z else z3
            return dyn.POSITION, p, v, z3, self.hold_yaw, 0.0, False
        if self.mode == LAND:
            fast = r.range_m > self.params["MPC_LAND_ALT2"]
            vz = self.params["MPC_Z_VEL_MAX_DN"] if fast else self.params["MPC_LAND_SPEED"]
            vxy = 0.95 * (self.hold_p[:2] - np.array(r.pos_internal[:2]))
            return dyn.VELOCITY, z3, np.array([vxy[0], vxy[1], vz]), z3, self.hold_yaw, 0.0, \
                False
        if self.braking:  # no horizontal position error: the velocity loop stops it
            return dyn.POSITION, np.array([*r.pos_internal[:2], self.hold_p[2]]), z3, z3, \
                self.hold_yaw, 0.0, False
        return dyn.POSITION, self.hold_p, z3, z3, self.hold_yaw, 0.0, False

    # ------------------------------------------------------------------ outbound

    def stream(self, t: float) -> None:
        """Send every telemetry message whose interval has elapsed at time ``t``."""
        if not self.alive or self.last is None:
            return
        for mid, rate in self.rates.items():
            if rate <= 0 or t < self.next_send[mid]:
                continue
            nxt = self.next_send[mid] + 1.0 / rate
            self.next_send[mid] = nxt if nxt > t else t + 1.0 / rate
            self._send_once(mid)

    def send_message(self, mid: int, mav: mavlink.MAVLink) -> bool:
        """Send telemetry message ``mid`` now on ``mav`` (a ground-control link); False
        for a message this vehicle does not produce."""
        return self._send_once(mid, mav)

    def _send_once(self, mid: int, out: mavlink.MAVLink | None = None) -> bool:
        r = self.last
        if r is None:
            return False
        mav = out or self.out
        tb = int(r.t * 1000) & 0xFFFFFFFF
        tu = int(r.t * 1e6)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                               self.custom_mode, status)
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            mav.sys_status_send(SENSORS, SENSORS, SENSORS, 150, 16200, 1200, 90, 0, 0, 0, 0,
                                0, 0)
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            mav.attitude_send(tb, r.roll, r.pitch, r.yaw, *r.rates)
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            mav.attitude_quaternion_send(tb, *_quat(r.roll, r.pitch, r.yaw), *r.rates)
        elif mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            mav.local_position_ned_send(tb, *r.pos, *r.vel)
        elif mid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon = self._latlon(r.pos[0], r.pos[1])
            hdg = int(math.degrees(r.yaw) % 360 * 100)
            mav.global_position_int_send(tb, lat, lon, int(r.baro_amsl_m * 1000),
                                         int(r.alt_rel_m * 1000), *(int(v * 100) for v in r.vel),
                                         hdg)
        elif mid == mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            cur = 10001 if not math.isfinite(r.range_m) else int(max(0.0, r.range_m) * 100)
            mav.distance_sensor_send(tb, 10, 10000, min(cur, 10001),
                                     mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
                                     mavlink.MAV_SENSOR_ROTATION_PITCH_270, 255, 0.0, 0.0,
                                     [0.0, 0.0, 0.0, 0.0], 100 if cur <= 10000 else 0)
        elif mid == mavlink.MAVLINK_MSG_ID_ALTITUDE:
            rng = r.range_m if math.isfinite(r.range_m) else -1.0
            mav.altitude_send(tu, r.baro_amsl_m, r.baro_amsl_m, -r.pos[2], r.alt_rel_m,
                              r.terrain_amsl_m, rng)
        elif mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        elif mid == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            cells = [4050] * 4 + [65535] * 6
            mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL,
                                    mavlink.MAV_BATTERY_TYPE_LIPO, 2500, cells, 1200, -1, -1, 90)
        elif mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            if not self.home_set:
                return True
            self.send_home(mav)
        elif mid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            mav.highres_imu_send(tu, *r.acc_body, *r.rates, 0.2, 0.0, 0.4,
                                 1013.0, 0.0, r.baro_amsl_m, 25.0, 0x1FFF)
        elif mid == mavlink.MAVLINK_MSG_ID_VFR_HUD:
            speed = math.hypot(r.vel[0], r.vel[1])
            mav.vfr_hud_send(speed, speed, int(math.degrees(r.yaw) % 360), 50,
                             r.baro_amsl_m, -r.vel[2])
        elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.send_autopilot_version(mav)
        else:
            return False
        return True

    def _latlon(self, x: float, y: float) -> tuple[int, int]:
        n = self.origin_ned[0] + x
        e = self.origin_ned[1] + y
        lat = HOME_LAT_DEG + math.degrees(n / EARTH_R_M)
        lon = HOME_LON_DEG + math.degrees(e / (EARTH_R_M * math.cos(math.radians(HOME_LAT_DEG))))
        return int(lat * 1e7), int(lon * 1e7)

    def send_home(self, out: mavlink.MAVLink | None = None) -> None:
        """Send HOME_POSITION (reported with the simulated position report error)."""
        h = self.home_local
        if self.last is not None:  # reported like every position: with the report error
            h = h + np.array(self.last.pos) - np.array(self.last.pos_internal)
        lat, lon = self._latlon(h[0], h[1])
        t = self.last.t if self.last else 0.0
        (out or self.out).home_position_send(lat, lon, int((self.origin_amsl_m - h[2]) * 1000), *h,
                                    [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(t * 1e6))

    def send_autopilot_version(self, out: mavlink.MAVLink | None = None) -> None:
        """Send AUTOPILOT_VERSION (PX4 v1.14.0 capabilities MAVSDK checks for)."""
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        sw = (1 << 24) | (14 << 16) | (0 << 8) | 255  # PX4 v1.14.0 official
        (out or self.out).autopilot_version_send(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                        0x5353_0000 + self.sysid)

    def heartbeat_now(self) -> None:
        """Send a HEARTBEAT immediately (after a mode or arming change)."""
        self._send_once(mavlink.MAVLINK_MSG_ID_HEARTBEAT)


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def mode_name(mode: tuple[int, int]) -> str:
    """Display name of a PX4 ``(main, sub)`` custom mode (``HOLD``, ``OFFBOARD``, ...;
    ``"main:sub"`` for modes the simulator does not name), as the truth record writes it."""
    names = {HOLD: "HOLD", TAKEOFF: "TAKEOFF", LAND: "LAND", OFFBOARD: "OFFBOARD",
             POSCTL: "POSCTL"}
    return names.get(mode, f"{mode[0]}:{mode[1]}")
