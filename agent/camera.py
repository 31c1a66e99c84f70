"""The camera seam: what every camera (simulated or real) hands the agent.

Frames (all SI units, radians):
- camera frame: OpenCV convention, x right, y down, z forward (optical axis);
- body frame: PX4 FRD, x forward, y right, z down;
- attitude: roll, pitch, yaw of the body w.r.t. local level NED (yaw is the IMU's own,
  drifting, heading; agents must not rely on it across vehicles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np


def mount_rotation(pitch_down_deg: float) -> np.ndarray:
    """``R_body_cam`` (3x3): columns are the camera axes in the FRD body frame.

    ``pitch_down_deg`` is the optical axis' angle below the body's forward axis: 0 for a
    forward camera, 90 for a downward one (image top then points to body forward).
    """
    th = math.radians(pitch_down_deg)
    c, s = math.cos(th), math.sin(th)
    # columns x = body right, z = (c, 0, s), y = z cross x (written out: np.cross costs ~60 us)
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


@dataclass(frozen=True)
class Frame:
    """One captured image with the metadata the vision pipeline needs.

    image: ``(H, W)`` uint8 grayscale (or ``(H, W, 3)`` uint8 BGR).
    stamp_us: capture time, integer microseconds on the vehicle clock (sim clock in sim).
    K: ``(3, 3)`` float64 pinhole intrinsics in pixels.
    roll_rad, pitch_rad, yaw_rad: IMU attitude of the body at capture (noisy, NED/FRD).
    mount_pitch_deg: optical axis angle below body forward (see :func:`mount_rotation`).
    """

    vehicle_id: int
    camera_id: int
    stamp_us: int
    image: np.ndarray
    K: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    mount_pitch_deg: float
    sequence: int = 0

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    def R_body_cam(self) -> np.ndarray:
        return mount_rotation(self.mount_pitch_deg)


class Camera(Protocol):
    """A source of frames for one vehicle. The simulator and real cameras implement it."""

    def latest(self) -> Frame | None:
        """The newest frame not yet returned, or None if there is none."""
        ...

    def close(self) -> None:
        """Release resources (sessions, devices)."""
        ...
