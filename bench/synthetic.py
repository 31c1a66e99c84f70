"""Synthetic two-view relative-pose problems and a validator (shared by tests and bench).

Convention everywhere: ``X_cam2 = R @ X_cam1 + t`` with OpenCV camera frames (x right,
y down, z forward). ``t`` is stored as a unit vector; the metric baseline is kept apart.
Pixel coordinates are ``(u, v)`` with the pinhole model ``x = K @ X / X_z``.

Also the test oracles of the estimators: numpy reference versions of the compiled Sampson
scoring and LM refinement (:mod:`agent.vision.ransac_kernels`) and of the upright refinement
(:mod:`agent.vision.upright_kernels`), and the ground truth of a
neighbour pose from simulator positions (:func:`true_relative`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.vision import quest, ransac_kernels, upright_kernels
from agent.vision.epipolar import cross3
from agent.vision.homography import PlanarFit
from agent.vision.upright import UprightRefinement
from agent.vision.view import ViewInfo
from deploy.report import true_relative_level
from protocol.geometry import wrap_pi

SCENES = ("random", "planar", "forward", "rotation")

FAIL_ROT_DEG = 5.0
FAIL_TDIR_DEG = 20.0


@dataclass(frozen=True)
class RelPoseProblem:
    """One generated problem.

    x1, x2: ``(N, 2)`` float64 pixel coordinates in image 1 / image 2 (noise and outliers in).
    K1, K2: ``(3, 3)`` float64 intrinsics (pixels).
    R: ``(3, 3)`` ground-truth rotation, ``t``: ``(3,)`` unit translation direction,
    baseline: metric ``|t|`` before normalisation (scene units).
    points_cam1: ``(N, 3)`` true scene points in camera-1 frame (for outliers: the point
    whose view-1 projection is ``x1``; its ``x2`` is random).
    inlier: ``(N,)`` bool, True where ``x2`` is the true projection plus noise.
    """

    x1: np.ndarray
    x2: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    R: np.ndarray
    t: np.ndarray
    baseline: float
    points_cam1: np.ndarray
    inlier: np.ndarray


def intrinsics(f_px: float, width: int, height: int) -> np.ndarray:
    """``(3, 3)`` pinhole K with focal ``f_px`` and the principal point at the image centre."""
    return np.array([[f_px, 0.0, width / 2.0], [0.0, f_px, height / 2.0], [0.0, 0.0, 1.0]])


def axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix (3x3) for ``angle_rad`` about ``axis`` (any non-zero length)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1.0 - math.cos(angle_rad)) * (k @ k)


def random_rotation(rng: np.random.Generator, max_angle_deg: float) -> np.ndarray:
    """Rotation about a uniform random axis by an angle uniform in ``[0, max_angle_deg]``."""
    return axis_angle(rng.normal(size=3), math.radians(rng.uniform(0.0, max_angle_deg)))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle (degrees) between two rotations; accurate for tiny angles."""
    d = R_est @ R_gt.T
    # sin from the skew part, cos from the trace: atan2 keeps precision near 0 and 180.
    s = 0.5 * math.sqrt((d[2, 1] - d[1, 2]) ** 2 + (d[0, 2] - d[2, 0]) ** 2
                        + (d[1, 0] - d[0, 1]) ** 2)
    c = 0.5 * (np.trace(d) - 1.0)
    return math.degrees(math.atan2(s, c))


def tdir_error_deg(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle (degrees) between two translation directions, sign included."""
    a = np.asarray(t_est, dtype=np.float64)
    b = np.asarray(t_gt, dtype=np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0.0 or nb == 0.0 or not np.isfinite(na):
        return 180.0
    s = np.linalg.norm(np.cross(a, b))
    return math.degrees(math.atan2(s, float(a @ b)))


def pose_errors(R_est: np.ndarray, t_est: np.ndarray, problem: RelPoseProblem
                ) -> tuple[float, float]:
    """``(rotation error deg, translation-direction error deg)`` against the ground truth."""
    return rotation_error_deg(R_est, problem.R), tdir_error_deg(t_est, problem.t)


def is_failure(rot_err_deg: float, tdir_err_deg: float) -> bool:
    """The benchmark's failure rule: rotation > 5 deg or translation direction > 20 deg."""
    return not (rot_err_deg <= FAIL_ROT_DEG and tdir_err_deg <= FAIL_TDIR_DEG)


def _project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    return (X[:, :2] / X[:, 2:3]) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]


def _scene_pose(rng: np.random.Generator, scene: str, max_rot_deg: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth ``(R, c2)``: rotation and camera-2 centre in camera-1 frame (|c2| = 1)."""
    if scene == "forward":
        R = random_rotation(rng, min(max_rot_deg, 5.0))
        c2 = np.array([0.0, 0.0, 1.0]) + 0.05 * rng.normal(size=3)
    else:
        R = random_rotation(rng, max_rot_deg)
        c2 = rng.normal(size=3)
    return R, c2 / np.linalg.norm(c2)


def make_problem(
    rng: np.random.Generator,
    n_points: int = 200,
    *,
    outlier_ratio: float = 0.0,
    noise_px: float = 0.0,
    f_px: float = 300.0,
    width: int = 640,
    height: int = 480,
    scene: str = "random",
    max_rot_deg: float = 30.0,
    depth_range: tuple[float, float] = (2.0, 10.0),
    baseline: float = 1.0,
) -> RelPoseProblem:
    """Generate one problem with ``n_points`` correspondences visible in both images.

    scene: ``random`` (general 3-D points), ``planar`` (a tilted plane), ``forward``
    (camera 2 moves along the optical axis) or ``rotation`` (near-pure rotation: the
    baseline is ``baseline`` scaled by 0.01). Depths in scene units, camera-1 frame.
    ``outlier_ratio`` of the correspondences get a uniform random ``x2``.
    """
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    K = intrinsics(f_px, width, height)
    R, c2 = _scene_pose(rng, scene, max_rot_deg)
    b = baseline * (0.01 if scene == "rotation" else 1.0)
    t_metric = -R @ (c2 * b)
    if scene == "planar":
        normal = np.array([0.0, 0.0, 1.0]) + 0.4 * rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        d_plane = rng.uniform(*depth_range)
    pts: list[np.ndarray] = []
    count = 0
    for _ in range(1000):
        m = 4 * n_points
        uv = rng.uniform([0.0, 0.0], [width, height], size=(m, 2))
        rays = np.column_stack([(uv - K[:2, 2]) / K[0, 0], np.ones(m)])
        if scene == "planar":
            depth = d_plane / (rays @ normal)
            depth[(depth < depth_range[0] * 0.5) | (depth > depth_range[1] * 2.0)] = np.nan
        else:
            depth = rng.uniform(*depth_range, size=m)
        X1 = rays * depth[:, None]
        X1 = X1[np.isfinite(depth)]
        X2 = X1 @ R.T + t_metric
        ok = X2[:, 2] > 0.1
        uv2 = np.full((len(X1), 2), -1.0)
        uv2[ok] = _project(K, X2[ok])
        ok &= (uv2[:, 0] >= 0) & (uv2[:, 0] < width) & (uv2[:, 1] >= 0) & (uv2[:, 1] < height)
        pts.append(X1[ok])
        count += int(ok.sum())
        if count >= n_points:
            break
    else:  # pragma: no cover - geometry too hostile
        raise RuntimeError("could not place enough visible points")
    X1 = np.concatenate(pts)[:n_points]
    X2 = X1 @ R.T + t_metric
    x1 = _project(K, X1) + noise_px * rng.normal(size=(n_points, 2))
    x2 = _project(K, X2) + noise_px * rng.normal(size=(n_points, 2))
    n_out = int(round(outlier_ratio * n_points))
    inlier = np.ones(n_points, dtype=bool)
    if n_out:
        idx = rng.choice(n_points, size=n_out, replace=False)
        x2[idx] = rng.uniform([0.0, 0.0], [width, height], size=(n_out, 2))
        inlier[idx] = False
    return RelPoseProblem(
        x1=x1, x2=x2, K1=K.copy(), K2=K.copy(), R=R, t=t_metric / np.linalg.norm(t_metric),
        baseline=float(np.linalg.norm(t_metric)), points_cam1=X1, inlier=inlier,
    )


def to_rays(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(N, 2)`` pixels -> ``(N, 3)`` homogeneous normalised rays ``K^-1 [u, v, 1]``."""
    xh = np.column_stack([np.asarray(x, dtype=np.float64), np.ones(len(x))])
    return np.linalg.solve(K, xh.T).T


def to_bearings(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(N, 2)`` pixels -> ``(N, 3)`` unit bearing vectors in the camera frame."""
    r = to_rays(x, K)
    return r / np.linalg.norm(r, axis=1, keepdims=True)


# --------------------------------------------------------------------------- oracles
# Numpy reference versions of the compiled kernels (agent.vision.ransac_kernels). Rays come
# in two flavours, chosen by ``spherical``: ``False``: homogeneous normalised image points
# ``[x, y, 1]`` (Sampson error in the normalised image plane, pixels / focal); ``True``: unit
# bearing vectors (Sampson error in the tangent planes of the unit sphere, radians to first
# order). Pose ``X2 = R X1 + t``, ``E = [t]_x R``, ``n^T E m = 0``; ``t`` is kept unit; the
# 5 degrees of freedom are a left rotation increment ``R <- exp([w]_x) R`` and a tangent
# step of ``t`` on the unit sphere.


def skew(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` -> ``(..., 3, 3)`` cross-product matrices."""
    s = np.zeros(v.shape[:-1] + (3, 3))
    s[..., 0, 1], s[..., 0, 2] = -v[..., 2], v[..., 1]
    s[..., 1, 0], s[..., 1, 2] = v[..., 2], -v[..., 0]
    s[..., 2, 0], s[..., 2, 1] = -v[..., 1], v[..., 0]
    return s


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3x3) of the rotation vector ``w`` (radians)."""
    th = float(np.linalg.norm(w))
    k = skew(w)
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + (np.sin(th) / th) * k + ((1.0 - np.cos(th)) / th**2) * (k @ k)


def tangent_basis(t: np.ndarray) -> np.ndarray:
    """``(3, 2)`` orthonormal basis of the plane orthogonal to unit ``t``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(t, b1)])


def sampson_sq(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray,
               spherical: bool) -> np.ndarray:
    """Squared Sampson errors ``(M, N)`` of ``M`` poses ``(M,3,3)``, ``(M,3)`` on ``N`` rays."""
    E = skew(t) @ R
    em = np.einsum("mab,nb->mna", E, m)  # E m
    etn = np.einsum("mba,nb->mna", E, n)  # E^T n
    f = np.einsum("mna,na->mn", em, n)
    if spherical:
        d = np.sum(em * em, axis=2) + np.sum(etn * etn, axis=2) - 2.0 * f * f
    else:
        d = em[..., 0] ** 2 + em[..., 1] ** 2 + etn[..., 0] ** 2 + etn[..., 1] ** 2
    return f * f / np.maximum(d, 1e-300)


def _residuals_jacobian(R: np.ndarray, t: np.ndarray, B: np.ndarray, m: np.ndarray,
                        n: np.ndarray, spherical: bool) -> tuple[np.ndarray, np.ndarray]:
    """Signed Sampson residuals ``(N,)`` and their Jacobian ``(N, 5)`` w.r.t. (w, dt)."""
    u = m @ R.T  # R m
    a = np.cross(n, t)  # n x t, so f = a . u
    g = np.cross(t, u)  # E m
    h = a @ R  # E^T n = R^T (n x t)
    f = np.sum(n * g, axis=1)
    # df/dw = u x (n x t); df/ddt = B^T (u x n).
    df = np.concatenate([np.cross(u, a), np.cross(u, n) @ B], axis=1)
    # dg/dw = -[t]x [u]x ; dg/ddt = -[u]x B ; dh/dw = R^T [a]x ; dh/ddt = R^T [n]x B.
    st = skew(t)
    su = skew(u)
    dg = np.concatenate([-st[None] @ su, -su @ B], axis=2)  # (N, 3, 5)
    rt = R.T
    dh = np.concatenate([rt[None] @ skew(a), rt[None] @ skew(n) @ B], axis=2)
    if spherical:
        d = np.sum(g * g, axis=1) + np.sum(h * h, axis=1) - 2.0 * f * f
        dd = (2.0 * np.einsum("na,nak->nk", g, dg) + 2.0 * np.einsum("na,nak->nk", h, dh)
              - 4.0 * f[:, None] * df)
    else:
        d = g[:, 0] ** 2 + g[:, 1] ** 2 + h[:, 0] ** 2 + h[:, 1] ** 2
        dd = 2.0 * (np.einsum("na,nak->nk", g[:, :2], dg[:, :2])
                    + np.einsum("na,nak->nk", h[:, :2], dh[:, :2]))
    d = np.maximum(d, 1e-300)
    sd = np.sqrt(d)
    r = f / sd
    J = df / sd[:, None] - 0.5 * (f / (d * sd))[:, None] * dd
    return r, J


def refine_pose(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, *,
                spherical: bool, iterations: int = 10, weights_threshold: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt on the Sampson error over the 5-DOF (R, unit t) manifold.

    m, n: ``(N, 3)`` rays (N >= 5). ``weights_threshold``: if given, Cauchy weights with
    that scale (same units as the error) make the fit robust; otherwise plain least
    squares. Returns the refined ``(R, t, cost)`` (cost: sum of squared residuals, or the
    robust cost).
    """
    R = R.copy()
    t = t / np.linalg.norm(t)
    lam = 1e-4
    c2 = None if weights_threshold is None else weights_threshold**2

    def cost_of(r: np.ndarray) -> float:
        if c2 is None:
            return float(r @ r)
        return float(np.sum(c2 * np.log1p(r * r / c2)))

    B = tangent_basis(t)
    r, J = _residuals_jacobian(R, t, B, m, n, spherical)
    cost = cost_of(r)
    for _ in range(iterations):
        w = np.ones_like(r) if c2 is None else 1.0 / (1.0 + r * r / c2)
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        improved = False
        for _ in range(6):
            Hd = H + lam * np.diag(np.diag(H) + 1e-12)
            try:
                step = -np.linalg.solve(Hd, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            R_new = rodrigues(step[:3]) @ R
            t_new = t + B @ step[3:]
            t_new /= np.linalg.norm(t_new)
            B_new = tangent_basis(t_new)
            r_new, J_new = _residuals_jacobian(R_new, t_new, B_new, m, n, spherical)
            cost_new = cost_of(r_new)
            if cost_new < cost:
                rel = (cost - cost_new) / max(cost, 1e-300)
                R, t, B, r, J, cost = R_new, t_new, B_new, r_new, J_new, cost_new
                lam = max(lam * 0.1, 1e-10)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < 1e-10:
            break
    # Re-orthonormalise against drift.
    u, _, vt = np.linalg.svd(R)
    return u @ vt, t, cost


def true_relative(pos_own_enu: np.ndarray, yaw_own_ned: float, pos_nbr_enu: np.ndarray,
                  yaw_nbr_ned: float) -> tuple[np.ndarray, float]:
    """Ground truth of :func:`agent.vision.neighbour_pose.estimate_neighbour`: the
    neighbour's position in the own horizontal frame (x forward, y right, z down; m) and the
    relative yaw (rad, wrapped), from ENU positions (m) and NED yaws (rad); the camera sits
    at the body origin. The level part is :func:`deploy.report.true_relative_level`."""
    xy = true_relative_level(pos_own_enu, yaw_own_ned, pos_nbr_enu)
    up = float(np.asarray(pos_nbr_enu, float)[2] - np.asarray(pos_own_enu, float)[2])
    return np.array([xy[0], xy[1], -up]), wrap_pi(yaw_nbr_ned - yaw_own_ned)


def upright_refine_reference(m: np.ndarray, n: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                             R: np.ndarray, t: np.ndarray, *, scale_m: float,
                             thresholds_px: tuple[float, ...] = (1.0, 0.7, 0.5, 0.4),
                             sigma_tilt_rad: float = math.radians(0.3),
                             sigma_vertical_m: tuple[float, float] = (0.15, 0.05),
                             iterations: int = 8) -> UprightRefinement | None:
    """Numpy reference of :func:`agent.vision.upright.upright_refine` (its staged LM loop
    in numpy around the compiled residuals; the agent runs the compiled loop
    :func:`agent.vision.upright_kernels.upright_lm`). Same arguments and result."""
    from agent.vision.upright import refine_pose, refine_start
    st = refine_start(own, nbr, R, t, scale_m, sigma_vertical_m)
    Ai, Aj, f, T0, x, z0, sz = st.Ai, st.Aj, st.f, st.T0, st.x, st.z0, st.sz

    def pose_of(xv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return refine_pose(xv, T0)

    T0c = np.ascontiguousarray(T0, np.float64)
    Aic = np.ascontiguousarray(Ai, np.float64)
    Ajc = np.ascontiguousarray(Aj, np.float64)
    m = np.ascontiguousarray(m, np.float64)
    n = np.ascontiguousarray(n, np.float64)

    def residuals(X: np.ndarray, mm: np.ndarray, nn: np.ndarray, sig: float) -> np.ndarray:
        """``(H, N + 3)``: Sampson errors in units of ``sig`` px, then the three priors."""
        return upright_kernels.upright_residuals(np.ascontiguousarray(X, np.float64), T0c, Aic, Ajc,
                                         mm, nn, f / sig, sigma_tilt_rad, z0, sz)

    steps = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-6])
    inl = np.zeros(len(m), dtype=bool)
    sig = spread = 0.0
    for thr in thresholds_px:
        err = np.abs(residuals(x[None], m, n, 1.0)[0, : len(m)])  # px
        inl = err < max(thr, 2.5 * spread)
        if inl.sum() < 6:
            return None
        mm, nn = m[inl], n[inl]
        spread = 1.4826 * float(np.median(err[inl]))
        sig = max(spread, 0.3 * thr, 1e-3)
        lam = 1e-3
        r = residuals(x[None], mm, nn, sig)[0]
        cost = float(r @ r)
        for _ in range(iterations):
            X = np.vstack([x, x + np.diag(steps)])
            rr = residuals(X, mm, nn, sig)
            J = (rr[1:] - rr[0]).T / steps  # (N + 3, 5)
            g = J.T @ rr[0]
            A = J.T @ J
            improved, gain = False, 0.0
            for _ in range(4):
                dx = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
                r_new = residuals((x + dx)[None], mm, nn, sig)[0]
                c_new = float(r_new @ r_new)
                if c_new < cost:
                    gain = cost - c_new
                    x, cost, lam, improved = x + dx, c_new, lam * 0.3, True
                    break
                lam *= 10.0
            if not improved or gain < 1e-6 * cost or np.max(np.abs(dx)) < 1e-9:
                break
    Q, p = pose_of(x)
    R_new = Aj.T @ Q @ Ai
    t_new = -(Aj.T @ (Q @ p))
    X = np.vstack([x, x + np.diag(steps)])
    rr = residuals(X, m[inl], n[inl], max(spread, 1e-3))
    J = (rr[1:] - rr[0]).T / steps
    try:
        cov = np.linalg.inv(J.T @ J)
        sd = math.sqrt(max(cov[3, 3] * math.cos(x[4]) ** 2 + cov[4, 4], 0.0))
    except np.linalg.LinAlgError:
        sd = math.nan
    return UprightRefinement(R_new, t_new / np.linalg.norm(t_new), inl, sig, sd)


def ray_angles_reference(R: np.ndarray, m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Angles (rad) between ``R m`` and ``n`` for batched rays ``(..., P, 3)``."""
    rm = np.einsum("...ab,...pb->...pa", R, m)
    rm = rm / np.linalg.norm(rm, axis=-1, keepdims=True)
    nn = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return np.arctan2(np.linalg.norm(cross3(rm, nn), axis=-1), np.sum(rm * nn, axis=-1))


def rotation_hypotheses_reference(ms: np.ndarray, ns: np.ndarray, max_angle: float
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """Numpy reference of :func:`agent.vision.ransac_kernels.rotation_hypotheses`
    (``relpose._rotation_hypotheses`` before it was compiled)."""
    cand = ransac_kernels.rotation_consistent(ms, ns, max_angle)
    if not np.any(cand):
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    Rr = quest.rotation_only_batch(ms[cand], ns[cand])
    keep = np.max(ray_angles_reference(Rr, ms[cand], ns[cand]), axis=1) < max_angle
    if not np.any(keep):
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    Rr = Rr[keep]
    t, _, _ = quest.translation_and_depths(Rr, ms[cand][keep], ns[cand][keep])
    return Rr, t


def pure_rotation_median_angle_reference(m: np.ndarray, n: np.ndarray) -> float:
    """Numpy reference of :func:`agent.vision.ransac_kernels.pure_rotation_median_angle`."""
    Rr = quest.rotation_only_batch(m[None], n[None])[0]
    return float(np.median(ray_angles_reference(Rr, m, n)))


def planar_prefilter_reference(x_own: np.ndarray, x_nbr: np.ndarray, own: ViewInfo,
                               nbr: ViewInfo, *, noise_rad: float = 0.01,
                               relief_m: float = 2.0, iterations: int = 200,
                               rng: np.random.Generator | None = None) -> PlanarFit | None:
    """Numpy reference of :func:`agent.vision.homography.planar_prefilter` (its 2-point
    scoring in numpy; the agent scores with :mod:`agent.vision.plane_kernels`)."""
    rng = rng or np.random.default_rng(0)
    from agent.vision.homography import ground_pairs
    pairs = ground_pairs(x_own, x_nbr, own, nbr, noise_rad, relief_m)
    if pairs is None:
        return None
    idx, zi, zj, tol = pairs
    k = len(idx)
    s = rng.integers(0, k, size=(iterations, 2))
    s = s[s[:, 0] != s[:, 1]]
    dz = zj[s[:, 0]] - zj[s[:, 1]]
    good = np.abs(dz) > 1e-6
    s, dz = s[good], dz[good]
    a = (zi[s[:, 0]] - zi[s[:, 1]]) / dz
    b = zi[s[:, 0]] - a * zj[s[:, 0]]
    plaus = (np.abs(a) > 0.7) & (np.abs(a) < 1.4)
    if not plaus.any():
        return None
    a, b = a[plaus], b[plaus]
    res = np.abs(zi[None, :] - (a[:, None] * zj[None, :] + b[:, None]))
    inl = res < tol[None, :]
    score = inl.sum(axis=1)
    best = int(np.argmax(score))
    if score[best] < 6:
        return None
    mask_k = inl[best]
    for _ in range(2):  # least-squares similarity refit on the inliers, re-threshold
        A = np.column_stack([zj[mask_k], np.ones(int(mask_k.sum()))])
        sol, *_ = np.linalg.lstsq(A, zi[mask_k], rcond=None)
        mask_k = np.abs(zi - (sol[0] * zj + sol[1])) < tol
        if mask_k.sum() < 6:
            return None
    out = np.zeros(len(x_own), dtype=bool)
    out[idx[mask_k]] = True
    resid = np.full(len(x_own), np.inf)
    resid[idx] = np.abs(zi - (sol[0] * zj + sol[1])) / tol
    return PlanarFit(out, complex(sol[0]), complex(sol[1]), resid)


def fit_plane_reference(P: np.ndarray, down: np.ndarray, rng: np.random.Generator,
                        iters: int = 60) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Numpy reference of :func:`agent.vision.homography.fit_plane`."""
    from agent.vision.homography import plane_hypotheses
    hyp = plane_hypotheses(P, down, rng, iters)  # the same candidates; scoring in numpy
    if hyp is None:
        return None
    nrm, dd, thr = hyp
    counts = (np.abs(P @ nrm.T - dd[None, :]) < thr).sum(axis=0)
    k = int(np.argmax(counts))
    if counts[k] < 6:
        return None
    n, d = nrm[k], float(dd[k])
    for _ in range(3):  # least-squares refit on inliers
        inl = np.abs(P @ n - d) < thr
        if inl.sum() < 3:
            break
        Q = P[inl]
        c = Q.mean(axis=0)
        _, _, Vt = np.linalg.svd(Q - c)
        n = Vt[2] if Vt[2] @ down > 0 else -Vt[2]
        d = float(n @ c)
    return n, d, np.abs(P @ n - d) < thr


def upright_chunk_reference(samples: np.ndarray, q2: np.ndarray, q1: np.ndarray,
                            q0: np.ndarray, u: np.ndarray, v: np.ndarray, m: np.ndarray,
                            n: np.ndarray, Ai: np.ndarray, Aj: np.ndarray, f: float,
                            threshold_px: float
                            ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray] | None:
    """Numpy reference of ``agent.vision.upright._upright_chunk`` (whose scoring is
    compiled: :func:`agent.vision.upright_kernels.upright_score`). Same arguments, same
    ``(count, mask, R, t)`` or None."""
    from agent.vision.upright import upright_yaw_roots
    th, ow = upright_yaw_roots(samples, q2, q1, q0)  # the roots stay numpy's in the agent
    if len(th) == 0:
        return None
    c, s_ = np.cos(th), np.sin(th)
    Qs = np.zeros((len(th), 3, 3))
    Qs[:, 0, 0], Qs[:, 0, 1], Qs[:, 1, 0], Qs[:, 1, 1], Qs[:, 2, 2] = c, -s_, s_, c, 1.0
    k0, k1 = samples[ow, 0], samples[ow, 1]
    ck0 = cross3(np.einsum("hij,hj->hi", Qs, u[k0]), v[k0])
    ck1 = cross3(np.einsum("hij,hj->hi", Qs, u[k1]), v[k1])
    t = cross3(ck0, ck1)
    tn = np.linalg.norm(t, axis=1)
    good = tn > 1e-12
    if not good.any():
        return None
    Qs, t = Qs[good], t[good] / tn[good, None]
    # batch Sampson errors in the horizontal frames' rays (same geometry as the cameras')
    tx = np.zeros((len(t), 3, 3))
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx[:, 1, 0], tx[:, 2, 0], tx[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    E_h = tx @ Qs  # (H, 3, 3) in level coordinates: v^T E_h u = 0
    E = Aj.T @ E_h @ Ai  # camera frames: Aj^T E_h Ai
    Em = np.matmul(m, E.transpose(0, 2, 1))  # (H, N, 3): E m
    Etn = np.matmul(n, E)  # (H, N, 3): E^T n
    num = np.sum(Em * n, axis=2)
    den = Em[..., 0] ** 2 + Em[..., 1] ** 2 + Etn[..., 0] ** 2 + Etn[..., 1] ** 2
    err = np.abs(num) / np.sqrt(np.maximum(den, 1e-30)) * f
    # cheirality: an inlier counts only in front of both cameras (for t or -t); on
    # near-planar ground a wrong yaw root can fit the epipolar constraint as well (as many
    # epipolar inliers, all with depths of opposite signs: checked on every hypothesis)
    inl = err < threshold_px
    a_h = np.matmul(u, Qs.transpose(0, 2, 1))  # (H, N, 3): Q u
    aa = np.sum(a_h * a_h, axis=2)
    vv = np.sum(v * v, axis=1)[None, :]
    av = np.sum(a_h * v, axis=2)
    at = np.sum(a_h * t[:, None, :], axis=2)
    vt = (v @ t.T).T
    det = aa * vv - av * av
    det = np.where(np.abs(det) > 1e-15, det, np.nan)
    lam = (av * vt - at * vv) / det
    mu = (aa * vt - av * at) / det
    pos = inl & (lam > 0) & (mu > 0)
    neg = inl & (lam < 0) & (mu < 0)
    cp, cn = pos.sum(axis=1), neg.sum(axis=1)
    counts = np.maximum(cp, cn)
    k = int(np.argmax(counts))
    flip = bool(cn[k] > cp[k])
    best_mask = neg[k] if flip else pos[k]
    R = Aj.T @ Qs[k] @ Ai  # X_Hj = Q X_Hi + t_h  ->  X_cj = Aj^T Q Ai X_ci + Aj^T t_h
    t_c = Aj.T @ (-t[k] if flip else t[k])
    return int(counts[k]), best_mask, R, t_c
