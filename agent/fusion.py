"""Temporal fusion of neighbour estimates: one small Kalman filter per neighbour.

Pure module (numpy in, frozen dataclasses out; time passed in). The agent's vision gives
one noisy fix of a neighbour's position per camera frame (error growing with the
distance, heavy-tailed); the neighbour moves at most at the mission speed limit and the
agent knows its own motion from its velocity and IMU yaw. The filter runs in the agent's
*odometry frame* (its own dead-reckoned, NED-aligned frame; see ``agent.odometry.Odometry``),
where the agent's own motion drops out exactly and only the neighbour's motion is modelled.

State of each neighbour ``x = (p_north, p_east, v_north, v_east)``: its position (m) and
velocity (m/s) in the odometry frame, covariance ``P`` (4x4). Model: constant velocity
with white acceleration noise (``accel_sigma_mps2``), velocity clamped to the speed limit.
Measurements:

- a vision fix (level-frame position of the neighbour at the capture time, moved into the
  odometry frame with the agent's own pose at that time). Noise: radial sigma
  ``max(floor, k * distance / quality)`` (fit on recorded grid9 fixes: the error grows with
  distance and falls with the estimator's inlier-based quality), tangential a fraction of
  that. Mahalanobis-gated (chi-square, 2 dof); ``gate_resets`` rejected fixes in a row
  restart the track from the newest fix (the track itself was wrong).
- optionally the neighbour's own velocity (what its autopilot estimates, shared in its
  status message in its level frame), turned into this agent's odometry frame with the
  filtered relative yaw.

The relative yaw (neighbour heading minus own heading, clockwise +) is filtered separately
as a quality-weighted circular mean with exponential forgetting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.geometry import rot2


@dataclass(frozen=True)
class FusionConfig:
    """Tunables (metres, seconds)."""

    speed_limit_mps: float = 1.0  # the neighbours' speed limit (mission max_speed_mps)
    accel_sigma_mps2: float = 0.2  # white acceleration noise of the neighbour's motion
    sigma_floor_m: float = 0.2  # smallest radial fix sigma
    sigma_per_m: float = 0.05  # radial fix sigma per metre of distance at quality 1
    min_quality: float = 0.05
    tangential_ratio: float = 0.7  # tangential sigma / radial sigma
    gate_chi2: float = 11.8  # 2-dof chi-square gate (p ~ 0.997)
    gate_resets: int = 3  # this many gated fixes in a row restart the track
    velocity_sigma_mps: float = 0.25  # noise of a neighbour's shared velocity (+ latency)
    yaw_forget_s: float = 20.0  # time constant of the relative-yaw mean
    max_gap_s: float = 3.0  # no accepted fix this long: the next one restarts the track


@dataclass(frozen=True)
class TrackState:
    """One neighbour's filtered state at ``stamp_s`` (odometry frame)."""

    vehicle_id: int
    stamp_s: float
    position_m: tuple[float, float]  # odometry frame (north, east) m
    velocity_mps: tuple[float, float]  # odometry frame m/s
    position_sigma_m: float  # sqrt of the largest eigenvalue of the position covariance
    relative_yaw_rad: float  # NaN until a yaw measurement arrived
    fixes: int  # accepted fixes since the track (re)started
    quality: float  # last accepted fix's quality


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one fix: accepted (or gated out), whether it restarted the track, and
    its squared Mahalanobis distance to the prediction."""

    accepted: bool
    restarted: bool
    mahalanobis2: float


class NeighbourTrack:
    """Kalman filter of one neighbour in the odometry frame (see the module docstring)."""

    def __init__(self, vehicle_id: int, config: FusionConfig | None = None) -> None:
        self.vehicle_id = int(vehicle_id)
        self.cfg = config or FusionConfig()
        self.x = np.zeros(4)
        self.P = np.eye(4)
        self.t: float | None = None
        self.fixes = 0
        self.quality = 0.0
        self.rejects_in_row = 0
        self._yaw_c = 0.0
        self._yaw_s = 0.0
        self._yaw_w = 0.0
        self._yaw_t: float | None = None

    # ---------------------------------------------------------------- model
    def _F_Q(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self.cfg.accel_sigma_mps2 ** 2
        Q = np.zeros((4, 4))
        for a in (0, 1):
            Q[a, a] = q * dt ** 3 / 3.0
            Q[a, a + 2] = Q[a + 2, a] = q * dt ** 2 / 2.0
            Q[a + 2, a + 2] = q * dt
        return F, Q

    def _predicted(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self.t is None:
            return self.x.copy(), self.P.copy()
        dt = max(0.0, t_s - self.t)
        F, Q = self._F_Q(dt)
        return F @ self.x, F @ self.P @ F.T + Q

    def _clamp_speed(self) -> None:
        v = self.x[2:]
        s = float(np.hypot(*v))
        lim = 1.5 * self.cfg.speed_limit_mps  # some slack: the estimate, not the truth
        if s > lim:
            self.x[2:] = v * (lim / s)

    def _restart(self, t_s: float, z: np.ndarray, Rz: np.ndarray, quality: float) -> None:
        self.x = np.array([z[0], z[1], 0.0, 0.0])
        vs = self.cfg.speed_limit_mps ** 2
        self.P = np.zeros((4, 4))
        self.P[:2, :2] = Rz
        self.P[2, 2] = self.P[3, 3] = vs
        self.t = float(t_s)
        self.fixes = 1
        self.quality = float(quality)
        self.rejects_in_row = 0

    @property
    def started(self) -> bool:
        """Whether the track has had a fix (its state means something)."""
        return self.t is not None

    # ---------------------------------------------------------------- measurements
    def fix_covariance(self, rel_level_m: np.ndarray, own_yaw_rad: float, quality: float
                       ) -> np.ndarray:
        """Noise (2x2, odometry frame, m^2) of a fix at level-frame offset ``rel_level_m``."""
        c = self.cfg
        d = float(np.hypot(*rel_level_m))
        q = max(float(quality) if math.isfinite(quality) else 0.0, c.min_quality)
        sr = max(c.sigma_floor_m, c.sigma_per_m * d / q)
        st = sr * c.tangential_ratio
        if d > 1e-6:
            u = rot2(own_yaw_rad) @ (np.asarray(rel_level_m, float) / d)
        else:
            u = np.array([1.0, 0.0])
        w = np.array([-u[1], u[0]])
        return sr * sr * np.outer(u, u) + st * st * np.outer(w, w)

    def update_fix(self, t_s: float, z_odom_m: np.ndarray, R: np.ndarray, quality: float
                   ) -> UpdateResult:
        """Fuse one fix: neighbour position ``z_odom_m`` (2,) in the odometry frame at
        ``t_s`` with noise ``R`` (2x2). A fix older than the track is applied to the
        current state, moved forward by the estimated velocity (noise inflated)."""
        z = np.asarray(z_odom_m, float)
        R = np.asarray(R, float)
        if self.t is None or t_s - self.t > self.cfg.max_gap_s:
            self._restart(t_s, z, R, quality)
            return UpdateResult(True, True, 0.0)
        if t_s < self.t:
            lag = self.t - t_s
            z = z + self.x[2:] * lag
            R = R + self.P[2:, 2:] * lag * lag
            t_s = self.t
        x, P = self._predicted(t_s)
        H = np.zeros((2, 4))
        H[0, 0] = H[1, 1] = 1.0
        S = H @ P @ H.T + R
        r = z - H @ x
        try:
            Si = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return UpdateResult(False, False, math.inf)
        m2 = float(r @ Si @ r)
        if m2 > self.cfg.gate_chi2:
            self.rejects_in_row += 1
            if self.rejects_in_row >= self.cfg.gate_resets:
                self._restart(t_s, z, R, quality)
                return UpdateResult(True, True, m2)
            return UpdateResult(False, False, m2)
        K = P @ H.T @ Si
        self.x = x + K @ r
        self.P = (np.eye(4) - K @ H) @ P
        self.P = 0.5 * (self.P + self.P.T)
        self.t = float(t_s)
        self._clamp_speed()
        self.fixes += 1
        self.quality = float(quality)
        self.rejects_in_row = 0
        return UpdateResult(True, False, m2)

    def update_velocity(self, t_s: float, v_odom_mps: np.ndarray, sigma_mps: float | None = None
                        ) -> bool:
        """Fuse the neighbour's own velocity (2,) m/s, already in the odometry frame."""
        if self.t is None:
            return False
        v = np.asarray(v_odom_mps, float)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            return False
        s = self.cfg.velocity_sigma_mps if sigma_mps is None else float(sigma_mps)
        t_use = max(float(t_s), self.t)
        x, P = self._predicted(t_use)
        H = np.zeros((2, 4))
        H[0, 2] = H[1, 3] = 1.0
        S = H @ P @ H.T + np.eye(2) * s * s
        K = P @ H.T @ np.linalg.inv(S)
        self.x = x + K @ (v - H @ x)
        self.P = (np.eye(4) - K @ H) @ P
        self.P = 0.5 * (self.P + self.P.T)
        self.t = t_use
        self._clamp_speed()
        return True

    def update_yaw(self, t_s: float, relative_yaw_rad: float, quality: float) -> None:
        """Fuse one relative-yaw measurement (rad) into the circular mean."""
        if not math.isfinite(relative_yaw_rad):
            return
        w = max(float(quality) if math.isfinite(quality) else 0.0, self.cfg.min_quality)
        if self._yaw_t is not None:
            decay = math.exp(-max(0.0, t_s - self._yaw_t) / self.cfg.yaw_forget_s)
            self._yaw_c *= decay
            self._yaw_s *= decay
            self._yaw_w *= decay
        self._yaw_c += w * math.cos(relative_yaw_rad)
        self._yaw_s += w * math.sin(relative_yaw_rad)
        self._yaw_w += w
        self._yaw_t = float(t_s) if self._yaw_t is None else max(self._yaw_t, float(t_s))

    @property
    def relative_yaw_rad(self) -> float:
        """The filtered relative yaw (rad, neighbour heading minus own, clockwise +); NaN
        before any yaw measurement."""
        if self._yaw_w <= 0 or math.hypot(self._yaw_c, self._yaw_s) < 1e-9:
            return float("nan")
        return math.atan2(self._yaw_s, self._yaw_c)

    # ---------------------------------------------------------------- read-out
    def position_at(self, t_s: float) -> np.ndarray:
        """Predicted position (2,) in the odometry frame at ``t_s`` (no state change)."""
        x, _ = self._predicted(t_s)
        return x[:2]

    def state(self, t_s: float | None = None) -> TrackState:
        """The state predicted to ``t_s`` (default: the last update), without changing it."""
        t = self.t if t_s is None else t_s
        if t is None:
            t = 0.0
        x, P = self._predicted(t)
        sig = math.sqrt(max(float(np.linalg.eigvalsh(P[:2, :2])[-1]), 0.0))
        return TrackState(self.vehicle_id, float(t), (float(x[0]), float(x[1])),
                          (float(x[2]), float(x[3])), sig, self.relative_yaw_rad, self.fixes,
                          self.quality)
