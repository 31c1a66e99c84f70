"""Quadrotor rigid-body dynamics and a PX4-like cascaded controller, vectorised over vehicles.

Pure numpy and numba, no clocks or I/O. Frames: local NED (x north, y east, z down, metres) for
positions, velocities and accelerations; attitude as ZYX Euler angles of the FRD body
w.r.t. NED (radians). All arrays have a leading vehicle axis of length N.

Cascade (as PX4's multicopter position controller): position error -> velocity setpoint
(P, with horizontal and vertical speed limits) -> acceleration setpoint (PID on velocity,
plus feed-forward, with acceleration limits) -> thrust vector (tilt-limited) -> roll,
pitch setpoints for the current yaw -> first-order attitude and motor response. So the
body, and its camera, tilts when the vehicle accelerates.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba as nb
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

    Compiled (numba, one loop over vehicles: the numpy form of the same cascade cost ~1 ms
    per step at N = 9 in array-call overhead, at 200 Hz a third of a core).
    """
    n = len(s.p)
    for name in ("p", "v", "att", "integ", "acc", "yaw_rate", "thrust"):
        arr = getattr(s, name)
        if arr.dtype != np.float64 or not arr.flags.c_contiguous:
            setattr(s, name, np.ascontiguousarray(arr, np.float64))
    if s.on_ground.dtype != np.bool_:
        s.on_ground = s.on_ground.astype(bool)
    _step_kernel(
        s.p, s.v, s.att, s.yaw_rate, s.thrust, s.integ, s.acc, s.on_ground,
        _as(sp.kind, (n,), np.int64), _as(sp.p, (n, 3)), _as(sp.v, (n, 3)),
        _as(sp.a, (n, 3)), _as(sp.yaw, (n,)), _as(sp.yaw_rate, (n,)),
        _as(sp.yaw_rate_mode, (n,), np.bool_), _param_vector(prm), float(dt),
        _as(p_est, (n, 3)), _as(ground_z_ned, (n,)), _as(wind_ned, (n, 3)),
        _as(alive, (n,), np.bool_))


def _as(a: np.ndarray, shape: tuple[int, ...], dtype: type = np.float64) -> np.ndarray:
    """``a`` as a C-contiguous array of ``shape`` and ``dtype`` (no copy when it is one)."""
    a = np.asarray(a)
    if a.shape == shape and a.dtype == dtype and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(np.broadcast_to(a, shape), dtype)


@functools.lru_cache(maxsize=8)
def _param_vector_cached(prm: QuadParams) -> np.ndarray:
    return np.array([prm.max_thrust_to_weight, prm.motor_tau_s, prm.attitude_tau_s,
                     prm.max_tilt_rate_rps, prm.drag_linear, prm.drag_quadratic, prm.pos_p,
                     prm.vel_p_xy, prm.vel_i_xy, prm.vel_d_xy, prm.vel_p_z, prm.vel_i_z,
                     prm.vel_max_xy, prm.vel_max_up, prm.vel_max_down, prm.acc_max_xy,
                     prm.acc_max_up, prm.acc_max_down, prm.tilt_max_rad, prm.yaw_p,
                     prm.yaw_rate_max_rps, prm.integ_limit], np.float64)


def _param_vector(prm: QuadParams) -> np.ndarray:
    """The constants :func:`_step_kernel` reads, in its order (read-only, cached)."""
    v = _param_vector_cached(prm)
    v.flags.writeable = False
    return v


_wrap = nb.njit(cache=True, inline="always")(wrap_pi)


@nb.njit(cache=True)
def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


@nb.njit(cache=True)
def _step_kernel(p: np.ndarray, v: np.ndarray, att: np.ndarray, yaw_rate: np.ndarray,
                 thrust: np.ndarray, integ: np.ndarray, acc: np.ndarray,
                 on_ground: np.ndarray, kind_in: np.ndarray, sp_p: np.ndarray,
                 sp_v: np.ndarray, sp_a: np.ndarray, sp_yaw: np.ndarray,
                 sp_yaw_rate: np.ndarray, sp_rate_mode: np.ndarray, prm: np.ndarray,
                 dt: float, p_est: np.ndarray, ground_z: np.ndarray, wind: np.ndarray,
                 alive: np.ndarray) -> None:  # pragma: no cover - compiled
    """The cascade of the module docstring for each vehicle, in place (see :func:`step`)."""
    (ttw, motor_tau, att_tau, tilt_rate, drag_lin, drag_quad, pos_p, vel_p_xy, vel_i_xy,
     vel_d_xy, vel_p_z, vel_i_z, vel_max_xy, vel_max_up, vel_max_down, acc_max_xy, acc_max_up,
     acc_max_down, tilt_max, yaw_p, yaw_rate_max, integ_limit) = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7], prm[8], prm[9],
        prm[10], prm[11], prm[12], prm[13], prm[14], prm[15], prm[16], prm[17], prm[18],
        prm[19], prm[20], prm[21])
    gp = np.array([vel_p_xy, vel_p_xy, vel_p_z])
    gi = np.array([vel_i_xy, vel_i_xy, vel_i_z])
    k_att = min(1.0, dt / att_tau)
    k_mot = min(1.0, dt / motor_tau)
    lim = tilt_rate * dt
    tan_tilt = np.tan(tilt_max)
    v_cmd = np.empty(3)
    e_v = np.empty(3)
    a_raw = np.empty(3)
    a_cmd = np.empty(3)
    f = np.empty(3)
    for i in range(p.shape[0]):
        kind = kind_in[i] if alive[i] else IDLE
        flying = kind == POSITION or kind == VELOCITY or kind == ACCELERATION
        vel_ctrl = kind == POSITION or kind == VELOCITY
        # ---- outer loops: position -> velocity -> acceleration
        for k in range(3):
            v_cmd[k] = pos_p * (sp_p[i, k] - p_est[i, k]) + sp_v[i, k] if kind == POSITION \
                else sp_v[i, k]
        nrm = np.hypot(v_cmd[0], v_cmd[1])
        sc = min(1.0, vel_max_xy / max(nrm, 1e-9))
        v_cmd[0] *= sc
        v_cmd[1] *= sc
        v_cmd[2] = _clip(v_cmd[2], -vel_max_up, vel_max_down)
        for k in range(3):
            e_v[k] = v_cmd[k] - v[i, k]
        if not vel_ctrl or (on_ground[i] and not flying):
            integ[i, 0] = integ[i, 1] = integ[i, 2] = 0.0
        for k in range(3):
            d = vel_d_xy * acc[i, k] if k < 2 else 0.0
            a_raw[k] = gp[k] * e_v[k] + integ[i, k] - d + sp_a[i, k] if vel_ctrl \
                else sp_a[i, k]
        nrm = np.hypot(a_raw[0], a_raw[1])
        sc = min(1.0, acc_max_xy / max(nrm, 1e-9))
        a_cmd[0] = a_raw[0] * sc
        a_cmd[1] = a_raw[1] * sc
        a_cmd[2] = _clip(a_raw[2], -acc_max_up, acc_max_down)
        # anti-windup: integrate only on axes whose acceleration demand is not saturated
        free_xy = abs(a_cmd[0] - a_raw[0]) < 1e-9 and abs(a_cmd[1] - a_raw[1]) < 1e-9
        free_z = abs(a_cmd[2] - a_raw[2]) < 1e-9
        if vel_ctrl and not on_ground[i]:
            for k in range(3):
                if free_xy if k < 2 else free_z:
                    integ[i, k] = _clip(integ[i, k] + gi[k] * e_v[k] * dt, -integ_limit,
                                        integ_limit)
        # ---- thrust vector with tilt limit; desired body z axis (down) is -f/|f|
        f[0] = a_cmd[0]
        f[1] = a_cmd[1]
        f[2] = min(a_cmd[2] - G, -0.1 * G)  # never ask for downward thrust
        max_xy = -f[2] * tan_tilt
        nxy = np.hypot(f[0], f[1])
        sc = min(1.0, max_xy / max(nxy, 1e-9))
        f[0] *= sc
        f[1] *= sc
        nf = np.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        b30, b31, b32 = -f[0] / nf, -f[1] / nf, -f[2] / nf
        yaw = att[i, 2]
        xc0, xc1 = np.cos(yaw), np.sin(yaw)
        b20 = b31 * 0.0 - b32 * xc1
        b21 = b32 * xc0 - b30 * 0.0
        b22 = b30 * xc1 - b31 * xc0
        nb2 = np.sqrt(b20 * b20 + b21 * b21 + b22 * b22)
        b20, b21, b22 = b20 / nb2, b21 / nb2, b22 / nb2
        b12 = b20 * b31 - b21 * b30
        roll_des = np.arctan2(b22, b32)
        pitch_des = -np.arcsin(_clip(b12, -1.0, 1.0))
        cr, sr = np.cos(att[i, 0]), np.sin(att[i, 0])
        cp, spt = np.cos(att[i, 1]), np.sin(att[i, 1])
        cy, sy = np.cos(yaw), np.sin(yaw)
        r02 = cy * spt * cr + sy * sr
        r12 = sy * spt * cr - cy * sr
        r22 = cp * cr
        thrust_cmd = _clip(-(f[0] * r02 + f[1] * r12 + f[2] * r22), 0.0, ttw * G)
        if not flying:
            thrust_cmd = 0.15 * G if kind == GROUND_IDLE else 0.0
            roll_des = 0.0
            pitch_des = 0.0
        # ---- yaw
        yr = sp_yaw_rate[i] if sp_rate_mode[i] else yaw_p * _wrap(sp_yaw[i] - yaw)
        yr = _clip(yr, -yaw_rate_max, yaw_rate_max)
        if not flying:
            yr = 0.0
        # ---- inner loops: first-order attitude (rate-limited) and motor response
        d_roll = _clip((roll_des - att[i, 0]) * k_att, -lim, lim)
        d_pitch = _clip((pitch_des - att[i, 1]) * k_att, -lim, lim)
        if not (not alive[i] and not on_ground[i]):  # a dead vehicle tumbles no further
            att[i, 0] += d_roll
            att[i, 1] += d_pitch
        yaw_rate[i] += (yr - yaw_rate[i]) * k_att
        att[i, 2] = _wrap(att[i, 2] + yaw_rate[i] * dt)
        thrust[i] += (thrust_cmd - thrust[i]) * k_mot
        # ---- translation
        cr, sr = np.cos(att[i, 0]), np.sin(att[i, 0])
        cp, spt = np.cos(att[i, 1]), np.sin(att[i, 1])
        cy, sy = np.cos(att[i, 2]), np.sin(att[i, 2])
        r02 = cy * spt * cr + sy * sr
        r12 = sy * spt * cr - cy * sr
        r22 = cp * cr
        a0 = v[i, 0] - wind[i, 0]
        a1 = v[i, 1] - wind[i, 1]
        a2 = v[i, 2] - wind[i, 2]
        speed = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        ac0 = -thrust[i] * r02 - drag_lin * a0 - drag_quad * speed * a0
        ac1 = -thrust[i] * r12 - drag_lin * a1 - drag_quad * speed * a1
        ac2 = -thrust[i] * r22 + G - drag_lin * a2 - drag_quad * speed * a2
        # ground reaction: resting vehicles are held unless the rotors lift them
        resting = on_ground[i] and ac2 >= 0.0
        if resting:
            ac0 = ac1 = ac2 = 0.0
        v[i, 0] += ac0 * dt
        v[i, 1] += ac1 * dt
        v[i, 2] += ac2 * dt
        if resting:
            v[i, 0] = v[i, 1] = v[i, 2] = 0.0
        for k in range(3):
            p[i, k] += v[i, k] * dt
        below = p[i, 2] >= ground_z[i]
        if below:
            p[i, 2] = ground_z[i]
            if v[i, 2] > 0:
                v[i, 0] = v[i, 1] = v[i, 2] = 0.0
        on_ground[i] = below or resting
        if on_ground[i] and not flying:
            att[i, 0] = att[i, 1] = 0.0
        acc[i, 0], acc[i, 1], acc[i, 2] = ac0, ac1, ac2
