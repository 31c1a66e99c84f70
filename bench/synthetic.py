"""Synthetic two-view relative-pose problems and a validator (shared by tests and bench).

Convention everywhere: ``X_cam2 = R @ X_cam1 + t`` with OpenCV camera frames (x right,
y down, z forward). ``t`` is stored as a unit vector; the metric baseline is kept apart.
Pixel coordinates are ``(u, v)`` with the pinhole model ``x = K @ X / X_z``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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
