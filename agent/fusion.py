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

The neighbour's heading is filtered separately, as its heading ``phi = own yaw + relative
yaw`` in the frame of the own yaw handed in (the odometry yaw: own turning drops out exactly,
as for positions; or 0: the relative yaw itself, for teams that turn together) with a
small Kalman filter of ``(phi, phi rate)``: the neighbour may turn (heading consensus,
``agent.control.heading``), at most at ``yaw_rate_limit_dps``. Each vision relative yaw
(neighbour heading minus own heading, clockwise +) is one measurement, gated like the fixes.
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
    yaw_sigma_deg: float = 1.5  # relative-yaw measurement sigma at quality 1 (deg)
    #: white noise of the neighbour's yaw acceleration (deg/s^2), with a rate state
    yaw_accel_sigma_dps2: float = 2.0
    #: the neighbour turns no faster (rate estimate clamped); 0: no rate state, the
    #: heading a random walk (a team holding its headings)
    yaw_rate_limit_dps: float = 0.0
    yaw_walk_deg_rt_s: float = 0.2  # heading random walk (deg / sqrt(s))
    yaw_gate_deg: float = 10.0  # innovations beyond max(this, 4 sigma) are gated out ...
    yaw_gate_resets: int = 3  # ... unless this many in a row: restart on the newest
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
        #: heading filter: (phi rad, rate rad/s) in the odometry frame, covariance, time
        self._yaw_x = np.zeros(2)
        self._yaw_P = np.eye(2)
        self._yaw_t: float | None = None
        self._yaw_rejects = 0
        self._own_yaw = 0.0  # own yaw (odometry frame) of the latest yaw measurement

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

    def own_motion_unknown(self, sigma_m: float) -> None:
        """The agent moved by an unmeasured amount (an autopilot link gap: its odometry
        missed it), up to about ``sigma_m`` metres: the position covariance grows by
        ``sigma_m^2`` in every direction, so the next fix re-anchors the track."""
        if self.t is not None and math.isfinite(sigma_m) and sigma_m > 0.0:
            self.P[:2, :2] += sigma_m * sigma_m * np.eye(2)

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

    def update_yaw(self, t_s: float, relative_yaw_rad: float, quality: float,
                   own_yaw_rad: float = 0.0) -> bool:
        """Fuse one relative-yaw measurement (rad, neighbour heading minus own, clockwise +)
        taken at ``t_s`` while the own yaw (odometry frame, rad) was ``own_yaw_rad``.
        Returns False when gated out (or not finite)."""
        if not (math.isfinite(relative_yaw_rad) and math.isfinite(own_yaw_rad)):
            return False
        c = self.cfg
        q = max(float(quality) if math.isfinite(quality) else 0.0, c.min_quality)
        r2 = (math.radians(c.yaw_sigma_deg) / q) ** 2
        z = float(own_yaw_rad) + float(relative_yaw_rad)
        if self._yaw_t is None:
            self._yaw_restart(t_s, z, r2, own_yaw_rad)
            return True
        x, P = self._yaw_predicted(t_s)
        innov = math.remainder(z - x[0], 2 * math.pi)
        s2 = P[0, 0] + r2
        if abs(innov) > max(math.radians(c.yaw_gate_deg), 4.0 * math.sqrt(s2)):
            self._yaw_rejects += 1
            if self._yaw_rejects >= c.yaw_gate_resets:
                self._yaw_restart(t_s, z, r2, own_yaw_rad)
                return True
            return False
        k = P[:, 0] / s2
        self._yaw_x = x + k * innov
        self._yaw_P = P - np.outer(k, P[0, :])
        self._yaw_P = 0.5 * (self._yaw_P + self._yaw_P.T)
        lim = math.radians(c.yaw_rate_limit_dps)
        self._yaw_x[1] = max(-lim, min(lim, float(self._yaw_x[1])))
        self._yaw_x[0] = math.remainder(float(self._yaw_x[0]), 2 * math.pi)
        self._yaw_t = max(self._yaw_t, float(t_s))
        self._yaw_rejects = 0
        self._own_yaw = float(own_yaw_rad)
        return True

    def _yaw_restart(self, t_s: float, z: float, r2: float, own_yaw_rad: float) -> None:
        lim = math.radians(self.cfg.yaw_rate_limit_dps)
        self._yaw_x = np.array([math.remainder(z, 2 * math.pi), 0.0])
        self._yaw_P = np.diag([r2, (0.5 * lim) ** 2])  # lim 0: the rate stays 0
        self._yaw_t = float(t_s)
        self._yaw_rejects = 0
        self._own_yaw = float(own_yaw_rad)

    def _yaw_predicted(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Heading state and covariance at ``t_s`` (a measurement older than the state is
        compared with the state itself)."""
        if self._yaw_t is None:
            return self._yaw_x.copy(), self._yaw_P.copy()
        dt = max(0.0, float(t_s) - self._yaw_t)
        F = np.array([[1.0, dt], [0.0, 1.0]])
        walk = math.radians(self.cfg.yaw_walk_deg_rt_s) ** 2 * dt
        if self.cfg.yaw_rate_limit_dps <= 0:
            return self._yaw_x.copy(), self._yaw_P + np.diag([walk, 0.0])
        qa = math.radians(self.cfg.yaw_accel_sigma_dps2) ** 2
        Q = qa * np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])
        Q[0, 0] += walk
        return F @ self._yaw_x, F @ self._yaw_P @ F.T + Q

    def heading_odom_rad(self, t_s: float | None = None) -> float:
        """The neighbour's heading in the odometry frame (rad) predicted to ``t_s`` (default:
        the latest yaw measurement); NaN before any."""
        if self._yaw_t is None:
            return float("nan")
        t = self._yaw_t if t_s is None else float(t_s)
        return math.remainder(float(self._yaw_predicted(t)[0][0]), 2 * math.pi)

    def relative_yaw_at(self, t_s: float, own_yaw_rad: float) -> float:
        """The filtered relative yaw (rad, neighbour heading minus own, clockwise +) at
        ``t_s`` for an own yaw (odometry frame) of ``own_yaw_rad`` then; NaN before any
        measurement."""
        h = self.heading_odom_rad(t_s)
        return math.remainder(h - float(own_yaw_rad), 2 * math.pi) if math.isfinite(h) \
            else float("nan")

    @property
    def relative_yaw_rad(self) -> float:
        """The filtered relative yaw (rad, neighbour heading minus own, clockwise +) at the
        latest yaw measurement, against the own yaw then; NaN before any measurement
        (:meth:`relative_yaw_at` for another instant)."""
        return self.relative_yaw_at(self._yaw_t, self._own_yaw) if self._yaw_t is not None \
            else float("nan")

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
