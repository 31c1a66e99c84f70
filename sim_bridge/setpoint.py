"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED decoded into a vehicle's local NED
frame as PX4 reads it (type_mask, MAV_FRAME, limits). Pure: a message and the vehicle's
current estimate in, an :class:`OffboardSetpoint` or a reject reason out."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge import dynamics as dyn


class Estimate(Protocol):
    """What decoding needs of the vehicle's state (``sim_bridge.px4.Reading`` has it):
    reported and internal local NED positions (m) and the heading (rad)."""

    @property
    def pos(self) -> tuple[float, float, float]: ...

    @property
    def pos_internal(self) -> tuple[float, float, float]: ...

    @property
    def yaw(self) -> float: ...


@dataclass
class OffboardSetpoint:
    """A decoded setpoint already converted to the vehicle's local NED frame."""

    t: float
    kind: int  # dyn.POSITION / VELOCITY / ACCELERATION
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    yaw: float | None
    yaw_rate: float | None


def decode_setpoint(msg: mavlink.MAVLink_message, t: float, r: Estimate | None
                    ) -> OffboardSetpoint | str:
    """SET_POSITION_TARGET_LOCAL_NED -> local-NED setpoint, or a reject reason string.

    Frames: LOCAL_NED (absolute, local), LOCAL_OFFSET_NED (relative to the current
    position), BODY_NED / BODY_FRD / BODY_OFFSET_NED (velocities and offsets rotated by
    the current heading, as PX4 does). Non-finite used fields, velocities above 100 m/s,
    accelerations above 50 m/s^2 and positions beyond 100 km are refused.
    """
    mask = int(msg.type_mask)
    frame = int(msg.coordinate_frame)
    use_p = (mask & 0b111) != 0b111
    use_v = (mask & 0b111000) != 0b111000
    use_a = (mask & 0b111000000) != 0b111000000
    if mask & 512:
        return "force_setpoint"
    use_yaw = not mask & 1024
    use_yaw_rate = not mask & 2048
    p = np.array([msg.x, msg.y, msg.z], float)
    v = np.array([msg.vx, msg.vy, msg.vz], float)
    a = np.array([msg.afx, msg.afy, msg.afz], float)
    if not (use_p or use_v or use_a):
        return "empty_setpoint"
    for used, vec in ((use_p, p), (use_v, v), (use_a, a)):
        if used and not np.all(np.isfinite(vec)):
            return "nan"
    if (use_yaw and not math.isfinite(msg.yaw)) or (use_yaw_rate and
                                                     not math.isfinite(msg.yaw_rate)):
        return "nan"
    if (use_p and np.abs(p).max() > 1e5) or (use_v and np.abs(v).max() > 100.0) or \
            (use_a and np.abs(a).max() > 50.0) or (use_yaw_rate and abs(msg.yaw_rate) > 20):
        return "out_of_range"
    local_frames = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
    body_frames = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_FRD,
                   mavlink.MAV_FRAME_BODY_OFFSET_NED)
    if frame not in local_frames + body_frames:
        return "frame"
    if frame == mavlink.MAV_FRAME_LOCAL_NED and use_p and r is not None:
        # absolute positions are in the frame the vehicle reports: map to its internal one
        p = p - (np.array(r.pos) - np.array(r.pos_internal))
    if frame != mavlink.MAV_FRAME_LOCAL_NED:
        if r is None:
            return "no_estimate"
        cy, sy = math.cos(r.yaw), math.sin(r.yaw)
        if frame in body_frames:
            rot = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
            p, v, a = rot @ p, rot @ v, rot @ a
        if use_p:
            p = p + np.array(r.pos_internal)
    if use_p:
        kind = dyn.POSITION
        if not use_v:
            v = np.zeros(3)
        if not use_a:
            a = np.zeros(3)
    elif use_v:
        kind = dyn.VELOCITY
        p = np.zeros(3)
        if not use_a:
            a = np.zeros(3)
    else:
        kind = dyn.ACCELERATION
        p = np.zeros(3)
        v = np.zeros(3)
    return OffboardSetpoint(t=t, kind=kind, p=p, v=v, a=a,
                            yaw=float(msg.yaw) if use_yaw else None,
                            yaw_rate=float(msg.yaw_rate) if use_yaw_rate else None)
