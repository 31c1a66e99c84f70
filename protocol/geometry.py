"""Frame conventions every process shares, and the small rotations between them.

- world/truth: ENU metres (simulator and evaluation only; no agent ever sees it);
- PX4 local frame NED, body frame FRD (x forward, y right, z down); attitude = aerospace
  ZYX Euler angles of the body w.r.t. local level NED (yaw is each vehicle's own, drifting
  IMU heading: never shared between vehicles);
- camera: OpenCV, x right, y down, z forward (optical axis), mounted pitched
  ``pitch_down_deg`` below body forward (mission file ``camera.mount_pitch_deg``);
- level frame: a vehicle's own horizontal frame, x forward and y right of its IMU heading
  (PX4 ``BODY_NED`` velocity frame); neighbour positions and the control live here.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np

#: level-frame (forward, right) -> the mission shape's right-handed (x, y) frame seen from
#: above with z up: (forward, left). Its own inverse (multiply element-wise).
LEVEL_TO_SHAPE = np.array([1.0, -1.0])


@overload
def wrap_pi(angle_rad: float) -> float: ...


@overload
def wrap_pi(angle_rad: np.ndarray) -> np.ndarray: ...


def wrap_pi(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """``angle_rad`` wrapped to [-pi, pi) (element-wise for an array of angles)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def rot2(yaw_rad: float) -> np.ndarray:
    """``(2, 2)`` rotation taking level-frame (forward, right) vectors to (north, east)
    for a vehicle whose heading is ``yaw_rad`` (clockwise from north, NED)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


def mount_rotation(pitch_down_deg: float) -> np.ndarray:
    """``R_body_cam`` (3x3): columns are the camera axes in the FRD body frame.

    ``pitch_down_deg`` is the optical axis' angle below the body's forward axis: 0 for a
    forward camera, 90 for a downward one (image top then points to body forward).
    """
    th = math.radians(pitch_down_deg)
    c, s = math.cos(th), math.sin(th)
    # columns x = body right, z = (c, 0, s), y = z cross x (written out: np.cross is slow)
    return np.array([[0.0, -s, c], [1.0, 0.0, 0.0], [0.0, c, s]])


def euler_to_rotation(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """``R_ned_body`` (3x3) from aerospace ZYX Euler angles (yaw, then pitch, then roll)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
