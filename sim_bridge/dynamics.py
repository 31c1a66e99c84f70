"""Quadrotor rigid-body dynamics and a PX4-like cascaded controller, vectorised over vehicles.

Pure numpy, no clocks or I/O. Frames: local NED (x north, y east, z down, metres) for
positions, velocities and accelerations; attitude as ZYX Euler angles of the FRD body
w.r.t. NED (radians). All arrays have a leading vehicle axis of length N.

Cascade (as PX4's multicopter position controller): position error -> velocity setpoint
(P, with horizontal and vertical speed limits) -> acceleration setpoint (PID on velocity,
plus feed-forward, with acceleration limits) -> thrust vector (tilt-limited) -> roll,
pitch setpoints for the current yaw -> first-order attitude and motor response. So the
body, and its camera, tilts when the vehicle accelerates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.geometry import wrap_pi

G = 9.80665

#: control kinds per vehicle
IDLE = 0  # motors off (disarmed or killed)
POSITION = 1  # track p_sp (estimate frame) with velocity feed-forward
VELOCITY = 2  # track v_sp with acceleration feed-forward
ACCELERATION = 3  # track a_ff directly
GROUND_IDLE = 4  # armed but staying on the ground (spinning at idle)


@dataclass(frozen=True)
class QuadParams:
    """Vehicle and controller constants (PX4 parameter names in comments)."""

    mass_kg: float = 1.5
    max_thrust_to_weight: float = 2.5
    motor_tau_s: float = 0.03
    attitude_tau_s: float = 0.07
    max_tilt_rate_rps: float = 3.5
    drag_linear: float = 0.12  # 1/s, per unit airspeed
    drag_quadratic: float = 0.02  # 1/m
    pos_p: float = 0.95  # MPC_XY_P / MPC_Z_P
    vel_p_xy: float = 1.8  # MPC_XY_VEL_P_ACC
    vel_i_xy: float = 0.4  # MPC_XY_VEL_I_ACC
    vel_d_xy: float = 0.2  # MPC_XY_VEL_D_ACC
    vel_p_z: float = 4.0  # MPC_Z_VEL_P_ACC
    vel_i_z: float = 2.0  # MPC_Z_VEL_I_ACC
    vel_max_xy: float = 12.0  # MPC_XY_VEL_MAX
    vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP
    vel_max_down: float = 1.5  # MPC_Z_VEL_MAX_DN
    acc_max_xy: float = 5.0  # MPC_ACC_HOR_MAX
    acc_max_up: float = 4.0  # MPC_ACC_UP_MAX
    acc_max_down: float = 3.0  # MPC_ACC_DOWN_MAX
    tilt_max_rad: float = 0.7854  # MPC_TILTMAX_AIR 45 deg
    yaw_p: float = 2.8  # MC_YAW_P
    yaw_rate_max_rps: float = 0.7854  # MPC_YAWRAUTO_MAX 45 deg/s
    integ_limit: float = 3.0  # m/s^2 worth of integrator


@dataclass
class QuadState:
    """Mutable true state of N vehicles (arrays updated in place by :func:`step`)."""

    p: np.ndarray  # (N, 3) NED position, m (world-aligned, common origin)
    v: np.ndarray  # (N, 3) NED velocity, m/s
    att: np.ndarray  # (N, 3) roll, pitch, yaw rad
    yaw_rate: np.ndarray  # (N,) rad/s
    thrust: np.ndarray  # (N,) specific thrust, m/s^2 along -body z
    integ: np.ndarray  # (N, 3) velocity integrator, m/s^2
    acc: np.ndarray  # (N, 3) last NED acceleration, m/s^2
    on_ground: np.ndarray  # (N,) bool

    @classmethod
    def at_rest(cls, p: np.ndarray, yaw: np.ndarray) -> QuadState:
        """N vehicles resting on the ground at ``(N, 3)`` NED positions ``p`` (m) with
        headings ``(N,)`` ``yaw`` (rad), motors off."""
        n = len(p)
        att = np.zeros((n, 3))
        att[:, 2] = yaw
        return cls(p=np.array(p, float), v=np.zeros((n, 3)), att=att, yaw_rate=np.zeros(n),
                   thrust=np.zeros(n), integ=np.zeros((n, 3)), acc=np.zeros((n, 3)),
                   on_ground=np.ones(n, bool))


@dataclass
class Setpoints:
    """Per-vehicle controller inputs (arrays, N leading). Positions are in the frame of
    the vehicle's *own position estimate* (``p_est`` passed to :func:`step`)."""

    kind: np.ndarray  # (N,) int, IDLE/POSITION/VELOCITY/ACCELERATION/GROUND_IDLE
    p: np.ndarray  # (N, 3)
    v: np.ndarray  # (N, 3) velocity setpoint or feed-forward
    a: np.ndarray  # (N, 3) acceleration feed-forward
    yaw: np.ndarray  # (N,) rad, used where yaw_rate_mode is False
    yaw_rate: np.ndarray  # (N,) rad/s, used where yaw_rate_mode is True
    yaw_rate_mode: np.ndarray  # (N,) bool

    @classmethod
    def idle(cls, n: int) -> Setpoints:
        """Setpoints of ``n`` vehicles with motors off (kind IDLE, everything zero)."""
        return cls(kind=np.zeros(n, int), p=np.zeros((n, 3)), v=np.zeros((n, 3)),
                   a=np.zeros((n, 3)), yaw=np.zeros(n), yaw_rate=np.zeros(n),
                   yaw_rate_mode=np.zeros(n, bool))


def rotation_ned_body(att: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` R_ned_body from ``(N, 3)`` roll, pitch, yaw (ZYX)."""
    cr, sr = np.cos(att[:, 0]), np.sin(att[:, 0])
    cp, sp = np.cos(att[:, 1]), np.sin(att[:, 1])
    cy, sy = np.cos(att[:, 2]), np.sin(att[:, 2])
    R = np.empty((len(att), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of ``(N, 3)`` arrays (np.cross is slow for small N)."""
    return np.column_stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]])


def _norm_rows(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def _clip_norm_xy(vec: np.ndarray, limit: float) -> np.ndarray:
    nrm = np.hypot(vec[:, 0], vec[:, 1])
    scale = np.minimum(1.0, limit / np.maximum(nrm, 1e-9))
    out = vec.copy()
    out[:, 0] *= scale
    out[:, 1] *= scale
    return out


def step(s: QuadState, sp: Setpoints, prm: QuadParams, dt: float, p_est: np.ndarray,
         ground_z_ned: np.ndarray, wind_ned: np.ndarray, alive: np.ndarray) -> None:
    """Advance the state ``s`` of N vehicles by ``dt`` seconds in place.

    ``p_est``: (N, 3) the vehicles' own position estimates (what PX4 controls against).
    ``ground_z_ned``: (N,) NED z of the terrain under each vehicle (m, = -height).
    ``wind_ned``: (N, 3) air velocity, m/s. ``alive``: (N,) bool, dead vehicles get no thrust.
    """
    kind = np.where(alive, sp.kind, IDLE)
    flying = (kind == POSITION) | (kind == VELOCITY) | (kind == ACCELERATION)

    # ---- outer loops: position -> velocity -> acceleration
    v_cmd = np.where((kind == POSITION)[:, None], prm.pos_p * (sp.p - p_est) + sp.v, sp.v)
    v_cmd = _clip_norm_xy(v_cmd, prm.vel_max_xy)
    v_cmd[:, 2] = np.clip(v_cmd[:, 2], -prm.vel_max_up, prm.vel_max_down)
    e_v = v_cmd - s.v
    gains_p = np.array([prm.vel_p_xy, prm.vel_p_xy, prm.vel_p_z])
    gains_i = np.array([prm.vel_i_xy, prm.vel_i_xy, prm.vel_i_z])
    vel_ctrl = (kind == POSITION) | (kind == VELOCITY)
    s.integ[~vel_ctrl | s.on_ground & ~flying] = 0.0
    a_raw = gains_p * e_v + s.integ - prm.vel_d_xy * np.array([1.0, 1.0, 0.0]) * s.acc + sp.a
    a_raw = np.where(vel_ctrl[:, None], a_raw, sp.a)
    a_cmd = _clip_norm_xy(a_raw, prm.acc_max_xy)
    a_cmd[:, 2] = np.clip(a_cmd[:, 2], -prm.acc_max_up, prm.acc_max_down)
    # anti-windup: integrate only on axes whose acceleration demand is not saturated
    free = np.abs(a_cmd - a_raw) < 1e-9
    free[:, 0] = free[:, 1] = free[:, 0] & free[:, 1]
    grow = (vel_ctrl & ~s.on_ground)[:, None] & free
    s.integ = np.where(grow, np.clip(s.integ + gains_i * e_v * dt, -prm.integ_limit,
                                     prm.integ_limit), s.integ)

    # ---- thrust vector with tilt limit; desired body z axis (down) is -f/|f|
    f = a_cmd - np.array([0.0, 0.0, G])  # specific force the rotors must produce
    fz = np.minimum(f[:, 2], -0.1 * G)  # never ask for downward thrust
    fxy = f[:, :2]
    max_xy = -fz * np.tan(prm.tilt_max_rad)
    nxy = np.hypot(fxy[:, 0], fxy[:, 1])
    fxy = fxy * np.minimum(1.0, max_xy / np.maximum(nxy, 1e-9))[:, None]
    f = np.column_stack([fxy, fz])
    b3 = -f / _norm_rows(f)[:, None]
    yaw = s.att[:, 2]
    xc = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])
    b2 = _cross(b3, xc)
    b2 /= _norm_rows(b2)[:, None]
    b1 = _cross(b2, b3)
    roll_des = np.arctan2(b2[:, 2], b3[:, 2])
    pitch_des = -np.arcsin(np.clip(b1[:, 2], -1.0, 1.0))

    R = rotation_ned_body(s.att)
    thrust_cmd = np.clip(-np.einsum("ij,ij->i", f, R[:, :, 2]), 0.0,
                         prm.max_thrust_to_weight * G)
    thrust_cmd = np.where(flying, thrust_cmd, np.where(kind == GROUND_IDLE, 0.15 * G, 0.0))
    roll_des = np.where(flying, roll_des, 0.0)
    pitch_des = np.where(flying, pitch_des, 0.0)

    # ---- yaw
    yr = np.where(sp.yaw_rate_mode, sp.yaw_rate, prm.yaw_p * wrap_pi(sp.yaw - yaw))
    yr = np.clip(yr, -prm.yaw_rate_max_rps, prm.yaw_rate_max_rps)
    yr = np.where(flying, yr, 0.0)

    # ---- inner loops: first-order attitude (rate-limited) and motor response
    k_att = min(1.0, dt / prm.attitude_tau_s)
    lim = prm.max_tilt_rate_rps * dt
    dead = ~alive
    d_roll = np.clip((roll_des - s.att[:, 0]) * k_att, -lim, lim)
    d_pitch = np.clip((pitch_des - s.att[:, 1]) * k_att, -lim, lim)
    keep = dead & ~s.on_ground  # a dead vehicle tumbles no further (attitude frozen)
    s.att[:, 0] += np.where(keep, 0.0, d_roll)
    s.att[:, 1] += np.where(keep, 0.0, d_pitch)
    s.yaw_rate += (yr - s.yaw_rate) * min(1.0, dt / prm.attitude_tau_s)
    s.att[:, 2] = wrap_pi(s.att[:, 2] + s.yaw_rate * dt)
    s.thrust += (thrust_cmd - s.thrust) * min(1.0, dt / prm.motor_tau_s)

    # ---- translation
    R = rotation_ned_body(s.att)
    air = s.v - wind_ned
    speed = _norm_rows(air)[:, None]
    acc = -s.thrust[:, None] * R[:, :, 2] + np.array([0.0, 0.0, G]) \
        - prm.drag_linear * air - prm.drag_quadratic * speed * air
    # ground reaction: resting vehicles are held unless the rotors lift them
    resting = s.on_ground & (acc[:, 2] >= 0.0)
    acc[resting] = 0.0
    s.v += acc * dt
    s.v[resting] = 0.0
    s.p += s.v * dt
    below = s.p[:, 2] >= ground_z_ned
    s.p[below, 2] = ground_z_ned[below]
    s.v[below] = np.where(s.v[below, 2:3] > 0, 0.0, s.v[below])
    s.on_ground = below | resting
    s.att[s.on_ground & ~flying, :2] = 0.0
    s.acc = acc
