"""What the neighbour-pose models know about a view besides its pixels, and its frames.

Frames (all right-handed):
- camera frame (OpenCV): x right, y down, z forward;
- body frame (FRD) and attitude as in :mod:`protocol.geometry`;
- **horizontal frame H of a vehicle**: origin at its camera (= body origin), x forward along
  its heading projected on the level plane, y right (level), z down (gravity). It is the
  body frame with roll and pitch removed: ``R_H_cam = euler_to_rotation(roll, pitch, 0) @
  mount_rotation(mount_pitch_deg)``. No vehicle's yaw is used: headings are never
  compared across vehicles, only measured relative to each other from the images.

View 1 (``own``) is always the agent's own (i), view 2 (``nbr``) the neighbour's (j); the
relative pose is ``X_cam_j = R @ X_cam_i + t`` (the estimator's convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from protocol.feature_frame import FeatureFrame
from protocol.geometry import euler_to_rotation, mount_rotation

#: gravity ("down", z) in a horizontal frame H
DOWN_H = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ViewInfo:
    """What is known about one view besides its pixels.

    K: ``(3, 3)`` intrinsics (px); roll_rad, pitch_rad: IMU attitude (FRD w.r.t. level NED);
    mount_pitch_deg: optical axis below body forward; altitude_m: camera height above the
    ground beneath the vehicle (m); stamp_us: capture time (µs, that vehicle's clock).
    """

    K: np.ndarray
    roll_rad: float
    pitch_rad: float
    mount_pitch_deg: float
    altitude_m: float
    stamp_us: int = 0

    def R_H_cam(self) -> np.ndarray:
        """``(3, 3)``: camera axes expressed in this vehicle's horizontal frame H (computed
        once per view: one link's estimate asks ~25 times; read-only)."""
        return self._R_H_cam

    @cached_property
    def _R_H_cam(self) -> np.ndarray:
        R = euler_to_rotation(self.roll_rad, self.pitch_rad, 0.0) @ mount_rotation(
            self.mount_pitch_deg)
        R.flags.writeable = False
        return R

    @staticmethod
    def from_feature_frame(f: FeatureFrame) -> ViewInfo:
        """The sender's view, from the metadata of its feature frame."""
        return ViewInfo(K=f.K(), roll_rad=f.roll_rad, pitch_rad=f.pitch_rad,
                        mount_pitch_deg=f.mount_pitch_deg, altitude_m=f.altitude_m,
                        stamp_us=f.stamp_us)


def down_in_camera(view: ViewInfo) -> np.ndarray:
    """``(3,)`` unit gravity direction in the view's camera frame."""
    return view.R_H_cam().T @ DOWN_H


def tilt_and_yaw(R: np.ndarray, own: ViewInfo, nbr: ViewInfo) -> tuple[float, float]:
    """How far the relative camera rotation ``R`` (``X_cam_j = R X_cam_i + t``) is from a
    pure yaw between the two horizontal frames: ``(tilt deg, yaw rad)`` of
    ``R_Hi_Hj = A_i R^T A_j^T`` (``A = R_H_cam``). ``tilt`` is the angle between the two
    frames' z axes (0 for a pure yaw; the IMUs bound it), ``yaw`` the neighbour's heading
    minus the own (clockwise seen from above, in [-pi, pi])."""
    M = own.R_H_cam() @ R.T @ nbr.R_H_cam().T
    tilt = math.degrees(math.acos(float(np.clip(M[2, 2], -1.0, 1.0))))
    yaw = math.atan2(M[1, 0], M[0, 0])
    return tilt, yaw


def axis_depression_deg(view: ViewInfo) -> float:
    """Angle (deg) of the optical axis below the horizon (90 for a downward camera)."""
    z = view.R_H_cam()[:, 2]
    return math.degrees(math.asin(float(np.clip(z[2], -1.0, 1.0))))
