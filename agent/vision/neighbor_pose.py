"""A neighbour's metric position in the agent's own horizontal frame, from matched features.

Frames (all right-handed):
- camera frame (OpenCV): x right, y down, z forward;
- body frame (FRD) and attitude as in :mod:`agent.camera`;
- **horizontal frame H of a vehicle**: origin at its camera (= body origin), x forward along
  its heading projected on the level plane, y right (level), z down (gravity). It is the
  body frame with roll and pitch removed: ``R_H_cam = euler_to_rotation(roll, pitch, 0) @
  mount_rotation(mount_pitch_deg)``. No vehicle's yaw is used: headings are never
  compared across vehicles, only measured relative to each other from the images.

View 1 is always the agent's own (i), view 2 the neighbour's (j); the relative pose is
``X_cam_j = R @ X_cam_i + t`` (the estimator's convention).

Outputs (:class:`NeighborPose`): ``position_m`` = neighbour's camera position in H_i
(x forward, y right, z down; metres), ``bearing_rad = atan2(y, x)`` (clockwise from own
heading seen from above), ``relative_yaw_rad`` = neighbour heading minus own heading
(clockwise positive, wrapped to (-pi, pi]).

Models: ``"E"`` = QuEst LO-RANSAC (:func:`agent.vision.relpose.estimate_relative_pose`) for
general 3-D scenes; ``"H"`` = a plane-induced homography (``cv2.findHomography``) decomposed
here, the plane normal chosen by gravity (both IMUs' roll/pitch). Candidates whose relative
rotation is not a pure yaw to within the IMUs' tilt accuracy are rejected; the remaining
candidate with the lowest robust epipolar cost over all matches wins.
``"U"`` = gravity-constrained model (:func:`_upright_candidate`): the 3-point upright RANSAC
(:func:`upright_ransac_model`, inliers counted only in front of both cameras) refined by
:func:`upright_refine` with the IMU tilt prior. It is tried when no 5-point model passes
the tilt gate and, on downward views, when the best one is weak (under 40 inliers or over
0.7 deg tilt); it must explain >= 0.8x the 5-point models' inliers (so a wrong IMU attitude
still gives "impossible_rotation"). Downward views then pick by truncated cost / (1 px)^2 +
(tilt / (sqrt 2 x 0.3 deg))^2: the IMU's prior on the relative tilt. Why (bench/
down_diagnose.py, 400 pairs of tuning worlds 3001-3008): with 8-20 right matches on
near-planar ground the free 5-point rotation is off by 1-12 deg even on the true matches
("impossible_rotation"), or passes the gate with a few tenths of a degree of false tilt
that the translation absorbs (relpos 5-7 %); success 0.9425 -> 0.975 (another 200 tuning
pairs: 0.98, 0.97 without U), estimate CPU 10.4 -> 12-20 ms mean (machine load). Left:
7/400 "no_model" views with 2-11 right matches among 70-100 (forest), which only more
features per frame fix, and ~3 scale errors of 5-10 % (plane fit).

Metric scale: the ground plane (from the homography, or robustly fitted to the E model's
triangulated inliers) at a distance from each camera fixed by that vehicle's altitude above
ground: two equations (one per vehicle) solved in least squares for the baseline length.
Oblique (forward) views instead take a low quantile of per-point ratios altitude /
triangulated depth below the camera (:func:`nadir_quantile_scale`, points with under 4 px
parallax left out): the ground they see is 50-200 m away and mostly under trees, where a
plane fit lands on the canopy.

Oblique views, direction: the chosen model is refined by :func:`upright_refine` (yaw, tilt
with the IMU prior, neighbour direction with a vertical prior from both altitudes) on
inlier sets of tightening thresholds. ``sigma_m`` there combines the refinement's
direction covariance with a terrain term (see :class:`PoseOptions`).
What limits forward views at 40 m (bench/fwd_diagnose.py, tuning worlds): the scale, even
with the true pose, is off by the terrain height between the vehicle's nadir and the
ground 50-200 m ahead (3-3.5 % median); the direction of a 3-15 m baseline seen against
ground that far is weakly conditioned (t-dir ~1.4 deg with only true matches, 0.15 px
noise), and the metric error the pair of them leaves is ~7 % even from the true matches.
A camera pitched 30 deg down sees ground from ~17 m ahead: ~3 % there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from agent.camera import euler_to_rotation, mount_rotation
from agent.vision import ransac_kernels as kernels
from agent.vision.relpose import RansacOptions, estimate_relative_pose

E3 = np.array([0.0, 0.0, 1.0])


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
        """``(3, 3)``: camera axes expressed in this vehicle's horizontal frame H."""
        return euler_to_rotation(self.roll_rad, self.pitch_rad, 0.0) @ mount_rotation(
            self.mount_pitch_deg)

    @staticmethod
    def from_feature_frame(f: object) -> ViewInfo:
        """From a :class:`protocol.messages.FeatureFrame`."""
        return ViewInfo(K=f.K(), roll_rad=f.roll_rad, pitch_rad=f.pitch_rad,  # type: ignore[attr-defined]
                        mount_pitch_deg=f.mount_pitch_deg,  # type: ignore[attr-defined]
                        altitude_m=f.altitude_m, stamp_us=f.stamp_us)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class PoseOptions:
    """threshold_px: inlier threshold (px) for both models; max_tilt_deg: largest allowed
    non-yaw part of the relative rotation between the two horizontal frames (IMU accuracy
    plus margin); min_inliers: fewer -> no estimate; ransac: options of the E estimator."""

    threshold_px: float = 1.5
    max_tilt_deg: float = 1.5
    min_inliers: int = 8
    prefilter: bool = True
    ransac: RansacOptions = field(default_factory=lambda: RansacOptions(max_iterations=400))
    use_homography: bool = True
    use_essential: bool = True
    upright: bool = True  # gravity-aware 3-point fallback when the 5-point RANSAC fails
    # oblique views (both optical axes less than ``oblique_axis_deg`` below the horizon): the
    # metric scale is the ``oblique_scale_quantile`` quantile of per-point scale ratios
    # (altitude / triangulated depth below the camera, both cameras) instead of a plane fit
    oblique_axis_deg: float = 45.0
    oblique_scale_quantile: float = 0.2
    oblique_min_parallax_px: float = 4.0  # scale points need this parallax (px at fx)
    # oblique views: gravity-aware refinement (yaw + tilt with an IMU prior + direction with
    # a vertical prior from both altitudes) on inliers of decreasing thresholds
    upright_refine: bool = True
    upright_refine_rounds: int = 1
    upright_thresholds_px: tuple[float, ...] = (1.0, 0.7, 0.5, 0.4)
    imu_tilt_sigma_deg: float = 0.3
    # no plausible 5-point model (missing, or failing the tilt gate): gravity-constrained
    # model "U" (:func:`_upright_candidate`), refined on inliers of these thresholds
    upright_fallback: bool = True
    down_upright_thresholds_px: tuple[float, ...] = (1.0, 0.7, 0.5, 0.4)
    # downward (non-oblique) views: model "U" is always a candidate, and the candidates are
    # compared on cost / down_select_sigma_px^2 + (tilt / tilt sigma)^2 (tilt sigma =
    # sqrt(2) imu_tilt_sigma_deg: both IMUs), i.e. the truncated epipolar cost plus the
    # IMU's prior on the relative tilt; 0 = plain cost (oblique views always use that)
    # (always: 0.9725 on 400 tuning pairs but ~5x the estimate CPU; by default only when
    # the best plausible 5-point model is weak: under ``down_upright_min_inliers`` inliers
    # or more than ``down_upright_tilt_deg`` of relative tilt)
    down_upright_always: bool = False
    upright_min_inlier_ratio: float = 0.8  # U needs this share of the 5-point inlier count
    down_upright_min_inliers: int = 40
    down_upright_tilt_deg: float = 0.7
    down_select_sigma_px: float = 1.0
    # oblique views' sigma_m: |p| sqrt((k sigma_dir)^2 + (terrain_m / altitude)^2), sigma_dir
    # from the refinement's Gauss-Newton covariance, k for the scale error the direction
    # error brings along, terrain_m the typical height difference between the ground under
    # a vehicle and the ground its forward camera sees; calibrated on tuning worlds (not the
    # benchmark's) so that the median error / sigma_m is ~1 as for the downward camera
    oblique_direction_sigma_k: float = 2.0
    oblique_terrain_m: float = 1.2


@dataclass(frozen=True)
class NeighborPose:
    """Result; see the module docstring for frames. When ``ok`` is False only ``reason``,
    counts and stamps are meaningful (arrays are NaN)."""

    ok: bool
    reason: str
    position_m: np.ndarray
    bearing_rad: float
    relative_yaw_rad: float
    distance_m: float
    sigma_m: float
    quality: float
    num_matches: int
    num_inliers: int
    model: str
    R: np.ndarray
    t: np.ndarray
    baseline_m: float
    tilt_residual_deg: float
    stamp_own_us: int
    stamp_neighbor_us: int


def _fail(reason: str, n: int, own: ViewInfo, nbr: ViewInfo, n_inl: int = 0,
          model: str = "") -> NeighborPose:
    nan3 = np.full(3, np.nan)
    return NeighborPose(False, reason, nan3, math.nan, math.nan, math.nan, math.inf, 0.0, n,
                        n_inl, model, np.full((3, 3), np.nan), nan3, math.nan, math.nan,
                        int(own.stamp_us), int(nbr.stamp_us))


def _rays(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(N, 2)`` px -> ``(N, 3)`` normalised homogeneous rays ``K^-1 [u, v, 1]``."""
    h = np.column_stack([x, np.ones(len(x))])
    return h @ np.linalg.inv(K).T


def _sampson_px(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, f: float
                ) -> np.ndarray:
    """Sampson epipolar error (px, approx.) of rays ``m`` (view 1), ``n`` (view 2)."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    Em = m @ E.T
    Etn = n @ E
    num = np.einsum("ij,ij->i", n, Em)
    den = Em[:, 0] ** 2 + Em[:, 1] ** 2 + Etn[:, 0] ** 2 + Etn[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-30)) * f


def decompose_homography(G: np.ndarray, m: np.ndarray | None = None,
                         n: np.ndarray | None = None
                         ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All decompositions ``G ~ R + T N^T`` of a calibrated homography (rays 1 -> rays 2).

    ``G`` (3, 3) may have any scale; it is normalised by its middle singular value
    (Ma, Soatto, Kosecka, Sastry, "An Invitation to 3-D Vision", sec. 5.3). Its sign is
    fixed from matched rays ``m`` (view 1) and ``n`` (view 2), ``(N, 3)``, when given
    (points in front of both cameras: ``n . (G m) > 0``); otherwise ``G`` must already have
    the sign of ``R + T N^T``. Returns up to four ``(R, T, N)`` with ``X2 = R X1 + T d``,
    plane ``N^T X1 = d`` (so ``T = t / d``); callers keep solutions with ``N^T m > 0``.
    """
    sv = np.linalg.svd(G, compute_uv=False)
    H = G / sv[1]
    if m is not None and n is not None and len(m):
        if np.sum(np.einsum("ij,ij->i", n, m @ H.T)) < 0:
            H = -H
    w, V = np.linalg.eigh(H.T @ H)  # ascending
    s3, s1 = w[0], w[2]
    v1, v2, v3 = V[:, 2], V[:, 1], V[:, 0]
    if np.linalg.det(V) < 0:
        v2 = -v2
    if s1 - s3 < 1e-9:  # pure rotation: H = R, any plane
        R = H if np.linalg.det(H) > 0 else -H
        return [(R, np.zeros(3), v3)]
    a = math.sqrt(max(1.0 - s3, 0.0))
    b = math.sqrt(max(s1 - 1.0, 0.0))
    den = math.sqrt(s1 - s3)
    out = []
    for u in ((a * v1 + b * v3) / den, (a * v1 - b * v3) / den):
        U = np.column_stack([v2, u, np.cross(v2, u)])
        Hv2, Hu = H @ v2, H @ u
        W = np.column_stack([Hv2, Hu, np.cross(Hv2, Hu)])
        R = W @ U.T
        N = np.cross(v2, u)
        T = (H - R) @ N
        out.append((R, T, N))
        out.append((R, -T, -N))
    return out


def _tilt_and_yaw(R: np.ndarray, own: ViewInfo, nbr: ViewInfo) -> tuple[float, float]:
    """(non-yaw residual deg, relative yaw rad) of ``R_Hi_Hj = A_i R^T A_j^T``."""
    M = own.R_H_cam() @ R.T @ nbr.R_H_cam().T
    tilt = math.degrees(math.acos(float(np.clip(M[2, 2], -1.0, 1.0))))
    yaw = math.atan2(M[1, 0], M[0, 0])
    return tilt, yaw


def ground_offsets(x: np.ndarray, view: ViewInfo, min_depression: float = 0.05
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels -> points on a level ground plane ``altitude_m`` below the camera, in the
    view's horizontal frame: ``((N, 2) metres x forward / y right, (N,) bool valid)``.
    Rays less than ``min_depression`` (tan of the angle) below the horizon are invalid."""
    u = _rays(x, view.K) @ view.R_H_cam().T
    ok = u[:, 2] > min_depression * np.linalg.norm(u[:, :2], axis=1)
    z = np.where(ok, u[:, 2], 1.0)
    return view.altitude_m * u[:, :2] / z[:, None], ok


@dataclass(frozen=True)
class PlanarFit:
    """Ground-projection similarity ``g_i = a g_j + b`` (complex x + iy, metres, H frames):
    ``b`` is the neighbour's nadir in the own horizontal frame, ``arg(a)`` the relative yaw,
    ``|a|`` ~ 1 checks the altitudes. ``inliers``: ``(N,)`` bool over the input matches."""

    inliers: np.ndarray
    a: complex
    b: complex
    residual: np.ndarray  # (N,) residual / tolerance (inf where the ray misses the ground)


def planar_prefilter(x_own: np.ndarray, x_nbr: np.ndarray, own: ViewInfo, nbr: ViewInfo, *,
                     noise_rad: float = 0.01, relief_m: float = 2.0, iterations: int = 200,
                     rng: np.random.Generator | None = None) -> PlanarFit | None:
    """Gravity-aware 2-point RANSAC on the matches' ground projections.

    With both IMUs' roll/pitch and altitudes, a match on level ground maps between the two
    horizontal frames by a 2-D similarity (relative yaw, horizontal offset, scale ~ 1).
    A minimal sample is two matches, so the inlier set is found even at low inlier ratios;
    the tolerance grows with range (relief parallax ``relief_m``, ray noise ``noise_rad``).
    Returns a :class:`PlanarFit` (inlier mask False for rays near or above the horizon), or
    None when no similarity with a plausible scale is supported by 6+ matches.
    """
    rng = rng or np.random.default_rng(0)
    gi, oki = ground_offsets(x_own, own)
    gj, okj = ground_offsets(x_nbr, nbr)
    ok = oki & okj
    idx = np.flatnonzero(ok)
    if len(idx) < 6:
        return None
    zi = gi[idx, 0] + 1j * gi[idx, 1]
    zj = gj[idx, 0] + 1j * gj[idx, 1]
    alt = 0.5 * (own.altitude_m + nbr.altitude_m)
    tol = noise_rad * (alt * alt + np.abs(zi) ** 2) / alt + relief_m * np.abs(zi) / alt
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


def _fit_plane(P: np.ndarray, down: np.ndarray, rng: np.random.Generator, iters: int = 60
               ) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Robust plane ``n^T X = d`` (n towards the plane, ``d > 0``) through ``(N, 3)`` points
    seen from the origin, normal within 30 deg of ``down``. Returns (n, d, inlier mask)."""
    if len(P) < 6:
        return None
    depth = np.median(np.abs(P @ down))
    thr = 0.02 * depth
    s = np.stack([rng.choice(len(P), 3, replace=False) for _ in range(iters)])
    a, b_, c = P[s[:, 0]], P[s[:, 1]], P[s[:, 2]]
    nrm = np.cross(b_ - a, c - a)
    nn = np.linalg.norm(nrm, axis=1)
    ok = nn > 1e-12
    nrm = nrm[ok] / nn[ok, None]
    nrm *= np.where(nrm @ down < 0, -1.0, 1.0)[:, None]
    ok2 = nrm @ down >= math.cos(math.radians(30))
    nrm, a = nrm[ok2], a[ok][ok2]
    if len(nrm) == 0:
        return None
    dd = np.einsum("ij,ij->i", nrm, a)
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


def _metric_scale(n_i: np.ndarray, d_unit: float, R: np.ndarray, t_unit: np.ndarray,
                  own: ViewInfo, nbr: ViewInfo) -> float:
    """Baseline length (m) from the plane ``n_i^T X_i = d_unit`` (cam i, baseline units) and
    both altitudes: camera i is ``alt_i (n . g_i)`` from the plane, camera j
    ``alt_j (n_j . g_j)`` (g = down in each camera frame)."""
    g_i = own.R_H_cam().T @ E3
    g_j = nbr.R_H_cam().T @ E3
    n_j = R @ n_i
    a1 = own.altitude_m * float(n_i @ g_i)
    a2 = nbr.altitude_m * float(n_j @ g_j)
    b1 = d_unit
    b2 = d_unit + float(n_j @ t_unit)
    den = b1 * b1 + b2 * b2
    return (a1 * b1 + a2 * b2) / den if den > 1e-12 else math.nan


def triangulate_depths(m: np.ndarray, n: np.ndarray, R: np.ndarray, t: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint triangulation of rays ``m`` (cam i), ``n`` (cam j), ``(N, 3)``, with
    ``X_j = R X_i + t``: the depths ``(lam, mu)`` (``(N,)`` each, units of ``|t|``) along
    ``m`` and ``n`` minimising ``|lam R m + t - mu n|``; NaN for parallel rays."""
    a = m @ R.T
    aa = np.einsum("ij,ij->i", a, a)
    nn = np.einsum("ij,ij->i", n, n)
    an = np.einsum("ij,ij->i", a, n)
    at, nt = a @ t, n @ t
    det = aa * nn - an * an
    det = np.where(np.abs(det) > 1e-15 * aa * nn, det, np.nan)
    return (an * nt - at * nn) / det, (aa * nt - an * at) / det


def nadir_quantile_scale(m: np.ndarray, n: np.ndarray, R: np.ndarray, t_unit: np.ndarray,
                         own: ViewInfo, nbr: ViewInfo, quantile: float, *,
                         min_parallax_rad: float = 0.0) -> float:
    """Baseline length (m) from matched rays without a plane model (oblique views).

    Each triangulated point's depth below each camera (baseline units) against that
    vehicle's altitude above ground gives one scale ratio per point and camera; points on
    trees (above the ground) give too large ratios, so a low ``quantile`` of all ratios is
    taken (the ground points lowest below the cameras). Points whose parallax (angle
    between ``R m`` and ``n``) is below ``min_parallax_rad`` are left out when at least 4
    others remain: their depth is mostly pixel noise, and noise spreads the ratios into the
    low quantile. NaN with fewer than 4 points."""
    lam, mu = triangulate_depths(m, n, R, t_unit)
    hi = lam * (m @ (own.R_H_cam().T @ E3))
    hj = mu * (n @ (nbr.R_H_cam().T @ E3))
    ok = np.isfinite(hi) & np.isfinite(hj) & (lam > 0) & (mu > 0) & (hi > 0) & (hj > 0)
    if min_parallax_rad > 0.0:
        a = m @ R.T
        cos_par = np.einsum("ij,ij->i", a, n) / (np.linalg.norm(a, axis=1)
                                                 * np.linalg.norm(n, axis=1))
        wide = ok & (cos_par < math.cos(min_parallax_rad))
        if wide.sum() >= 4:
            ok = wide
    if ok.sum() < 4:
        return math.nan
    ratios = np.concatenate([own.altitude_m / hi[ok], nbr.altitude_m / hj[ok]])
    return float(np.quantile(ratios, quantile))


def _axis_depression_deg(view: ViewInfo) -> float:
    """Angle (deg) of the optical axis below the horizon."""
    z = view.R_H_cam()[:, 2]
    return math.degrees(math.asin(float(np.clip(z[2], -1.0, 1.0))))


@dataclass(frozen=True)
class _Candidate:
    model: str
    R: np.ndarray
    t: np.ndarray  # unit
    inliers: np.ndarray
    plane: tuple[np.ndarray, float] | None  # (n in cam i, d in baseline units)
    cost: float
    tilt_deg: float
    yaw_rad: float


def _homography_candidate(x1: np.ndarray, x2: np.ndarray, m: np.ndarray, n: np.ndarray,
                          own: ViewInfo, nbr: ViewInfo, opts: PoseOptions
                          ) -> _Candidate | None:
    H, mask = cv2.findHomography(x1, x2, cv2.RANSAC, opts.threshold_px, maxIters=500,
                                 confidence=0.999)
    if H is None or mask is None:
        return None
    inl = mask.ravel().astype(bool)
    if inl.sum() < opts.min_inliers:
        return None
    G = np.linalg.inv(nbr.K) @ H @ own.K
    g_i = own.R_H_cam().T @ E3
    best: _Candidate | None = None
    for R, T, N in decompose_homography(G, m[inl], n[inl]):
        if np.linalg.norm(T) < 1e-9:
            continue
        # cheirality: inlier rays in front of camera 1 (N^T m > 0 since d > 0)
        if np.mean(m[inl] @ N > 0) < 0.9 or N @ g_i < math.cos(math.radians(35)):
            continue
        tilt, yaw = _tilt_and_yaw(R, own, nbr)
        tn = float(np.linalg.norm(T))
        t_unit = T / tn
        err = _sampson_px(R, t_unit, m, n, float(own.K[0, 0]))
        cost = float(np.sum(np.minimum(err, 2 * opts.threshold_px) ** 2))
        c = _Candidate("H", R, t_unit, inl, (N, 1.0 / tn), cost, tilt, yaw)
        if best is None or abs(tilt) < abs(best.tilt_deg):
            best = c
    return best


def upright_ransac(m: np.ndarray, n: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                   threshold_px: float, *, iterations: int = 300,
                   rng: np.random.Generator | None = None) -> np.ndarray | None:
    """Gravity-aware 3-point RANSAC (known vertical in both views): inlier mask or None.
    See :func:`upright_ransac_model` (which also returns the model)."""
    res = upright_ransac_model(m, n, own, nbr, threshold_px, iterations=iterations, rng=rng)
    return None if res is None else res[0]


def upright_ransac_model(m: np.ndarray, n: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                         threshold_px: float, *, iterations: int = 300,
                         rng: np.random.Generator | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Gravity-aware 3-point RANSAC (known vertical in both views): ``(inlier mask (N,),
    R (3, 3), unit t (3,))`` in the estimator's convention (``X_cam_j = R X_cam_i + t``,
    the sign of ``t`` fixed by cheirality of the inliers), or None.

    With both views rotated to their horizontal frames (IMU roll/pitch), the relative
    rotation is a yaw ``theta`` and the epipolar constraint reads
    ``t . (Rz(theta) u_k x v_k) = 0``. Three matches give ``det[c_1 c_2 c_3](theta) = 0``,
    a degree-6 polynomial in ``tan(theta / 2)``; each real root fixes ``t`` from two of
    them. Needs far fewer clean samples than a 5-point solver, so it still finds the
    inliers when only a few of the matches are right (forests, low texture).
    """
    rng = rng or np.random.default_rng(0)
    N = len(m)
    if N < 5:
        return None
    Ai, Aj = own.R_H_cam(), nbr.R_H_cam()
    u = m @ Ai.T
    v = n @ Aj.T
    a = np.column_stack([u[:, 0], u[:, 1], np.zeros(N)])
    b = np.column_stack([-u[:, 1], u[:, 0], np.zeros(N)])
    e = np.column_stack([np.zeros(N), np.zeros(N), u[:, 2]])
    A = np.cross(a, v)
    B = np.cross(b, v)
    C = np.cross(e, v)
    # c_k(s) (1 + s^2) = s^2 (C - A) + s (2 B) + (A + C)
    q2, q1, q0 = C - A, 2.0 * B, A + C
    samples = np.argpartition(rng.random((iterations, N)), 3, axis=1)[:, :3]  # distinct
    svals = np.linspace(-1.5, 1.5, 7)
    f = float(own.K[0, 0])
    # det of the 3 columns at the 7 sample values of s, all samples at once
    cols = (svals[None, :, None, None] ** 2 * q2[samples][:, None]
            + svals[None, :, None, None] * q1[samples][:, None] + q0[samples][:, None])
    dets = np.linalg.det(cols)  # (iterations, 7)
    V = np.vander(svals, 7)
    coefs = np.linalg.solve(V, dets.T).T  # (iterations, 7) highest power first
    # real roots of all sextics at once: eigenvalues of their companion matrices (rows with
    # a vanishing leading coefficient, i.e. a lower degree, go through np.roots)
    scale = np.max(np.abs(coefs), axis=1)
    full = np.abs(coefs[:, 0]) > 1e-10 * np.maximum(scale, 1e-300)
    thetas, owners = [], []
    if full.any():
        cf = coefs[full]
        comp = np.zeros((len(cf), 6, 6))
        comp[:, 0, :] = -cf[:, 1:] / cf[:, :1]
        comp[:, np.arange(1, 6), np.arange(5)] = 1.0
        roots = np.linalg.eigvals(comp)  # (F, 6)
        real = np.abs(roots.imag) < 1e-6
        rows = np.broadcast_to(np.flatnonzero(full)[:, None], roots.shape)
        thetas.extend(2.0 * np.arctan(roots.real[real]))
        owners.extend(rows[real])
    for it in np.flatnonzero(~full):
        r = np.roots(coefs[it])
        for sr in r[np.abs(r.imag) < 1e-6].real:
            thetas.append(2.0 * math.atan(sr))
            owners.append(it)
    if not thetas:
        return None
    th = np.asarray(thetas, float)
    ow = np.asarray(owners, int)
    c, s_ = np.cos(th), np.sin(th)
    Qs = np.zeros((len(th), 3, 3))
    Qs[:, 0, 0], Qs[:, 0, 1], Qs[:, 1, 0], Qs[:, 1, 1], Qs[:, 2, 2] = c, -s_, s_, c, 1.0
    k0, k1 = samples[ow, 0], samples[ow, 1]
    ck0 = np.cross(np.einsum("hij,hj->hi", Qs, u[k0]), v[k0])
    ck1 = np.cross(np.einsum("hij,hj->hi", Qs, u[k1]), v[k1])
    t = np.cross(ck0, ck1)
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
    best_count = int(counts[k])
    if best_count < 6:
        return None
    flip = bool(cn[k] > cp[k])
    best_mask = neg[k] if flip else pos[k]
    R = Aj.T @ Qs[k] @ Ai  # X_Hj = Q X_Hi + t_h  ->  X_cj = Aj^T Q Ai X_ci + Aj^T t_h
    t_c = Aj.T @ (-t[k] if flip else t[k])
    return best_mask, R, t_c


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class UprightRefinement:
    """Result of :func:`upright_refine`: ``R`` (3, 3), unit ``t`` (3,) in the estimator's
    convention (``X_cam_j = R X_cam_i + t``), ``inliers`` ``(N,)`` bool of the last stage,
    ``sigma_px`` robust residual spread (px) of those inliers, ``direction_sigma_rad`` the
    1-sigma angular uncertainty of the neighbour's direction from the Gauss-Newton
    covariance (residuals scaled by ``sigma_px``, priors included)."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    sigma_px: float
    direction_sigma_rad: float = math.nan


def upright_refine(m: np.ndarray, n: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                   R: np.ndarray, t: np.ndarray, *, scale_m: float,
                   thresholds_px: tuple[float, ...] = (1.0, 0.7, 0.5, 0.4),
                   sigma_tilt_rad: float = math.radians(0.3),
                   sigma_vertical_m: tuple[float, float] = (0.15, 0.05),
                   iterations: int = 8) -> UprightRefinement | None:
    """Gravity-aware refinement of a relative pose over yaw, tilt and translation direction.

    Parameters: the relative rotation of the two horizontal frames ``Q = R_Hj_Hi`` as yaw
    times a small tilt, the tilt with an IMU prior of ``sigma_tilt_rad`` per axis (both
    vehicles' roll/pitch errors combined), and the neighbour's unit direction in ``H_i``
    (azimuth, elevation) with a prior on its vertical part: the neighbour is
    ``alt_i - alt_j`` (+ the unknown terrain difference between the two nadirs) below,
    ``sigma = hypot(sigma_vertical_m[0], sigma_vertical_m[1] * scale_m)`` metres, divided
    by the current baseline estimate ``scale_m`` (m). Gauss-Newton/LM on the signed Sampson
    errors of the matches within each of the decreasing ``thresholds_px`` in turn (the
    inlier set is re-selected from the refined model at each stage; a stage's threshold is
    never below 2.5 robust sigmas of the previous stage's residuals, so noisier images keep
    their inliers), which removes the few wrong matches near the epipolar lines that a
    far-looking camera's flat cost valley is so sensitive to. Rays ``m``, ``n`` ``(N, 3)``
    (cam i / cam j). None when a stage keeps fewer than 6 matches.
    """
    Ai, Aj = own.R_H_cam(), nbr.R_H_cam()
    f = float(own.K[0, 0])
    Q0 = Aj @ R @ Ai.T
    p0 = -Q0.T @ (Aj @ t)
    p0 = p0 / np.linalg.norm(p0)
    psi0 = math.atan2(Q0[1, 0], Q0[0, 0])
    T0 = _rz(-psi0) @ Q0
    x = np.array([psi0, 0.0, 0.0, math.atan2(p0[1], p0[0]),
                  math.asin(float(np.clip(p0[2], -1.0, 1.0)))])
    s = max(scale_m, 1e-3) if math.isfinite(scale_m) else 10.0
    z0 = (own.altitude_m - nbr.altitude_m) / s
    sz = math.hypot(sigma_vertical_m[0], sigma_vertical_m[1] * s) / s

    def pose_of(xv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Parameters ``(5,)`` -> (Q = R_Hj_Hi (3, 3), unit neighbour direction p in H_i)."""
        a, b = xv[1], xv[2]
        th = math.hypot(a, b)
        Kx = np.array([[0.0, 0.0, b], [0.0, 0.0, -a], [-b, a, 0.0]])
        tilt = np.eye(3) + (math.sin(th) / th * Kx + (1.0 - math.cos(th)) / th**2 * (Kx @ Kx)
                            if th > 1e-12 else Kx)
        cb = math.cos(xv[4])
        p = np.array([cb * math.cos(xv[3]), cb * math.sin(xv[3]), math.sin(xv[4])])
        return _rz(xv[0]) @ tilt @ T0, p

    T0c = np.ascontiguousarray(T0, np.float64)
    Aic = np.ascontiguousarray(Ai, np.float64)
    Ajc = np.ascontiguousarray(Aj, np.float64)
    m = np.ascontiguousarray(m, np.float64)
    n = np.ascontiguousarray(n, np.float64)

    def residuals(X: np.ndarray, mm: np.ndarray, nn: np.ndarray, sig: float) -> np.ndarray:
        """``(H, N + 3)``: Sampson errors in units of ``sig`` px, then the three priors."""
        return kernels.upright_residuals(np.ascontiguousarray(X, np.float64), T0c, Aic, Ajc,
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


def _essential_candidate(x1: np.ndarray, x2: np.ndarray, m: np.ndarray, n: np.ndarray,
                         own: ViewInfo, nbr: ViewInfo, opts: PoseOptions,
                         rng: np.random.Generator) -> _Candidate | None:
    rp = estimate_relative_pose(x1, x2, own.K, nbr.K, threshold_px=opts.threshold_px,
                                options=opts.ransac)
    tilt_ok = rp.ok and _tilt_and_yaw(rp.R, own, nbr)[0] <= opts.max_tilt_deg
    if (not rp.ok or rp.num_inliers < opts.min_inliers or not tilt_ok) and opts.upright:
        # few right matches: find them with the gravity-aware 3-point solver, then let the
        # 5-point LO-RANSAC refine on that set
        mask = upright_ransac(m, n, own, nbr, 2.0 * opts.threshold_px, rng=rng)
        if mask is not None and mask.sum() >= opts.min_inliers:
            idx = np.flatnonzero(mask)
            rp2 = estimate_relative_pose(x1[idx], x2[idx], own.K, nbr.K,
                                         threshold_px=opts.threshold_px, options=opts.ransac)
            if rp2.ok:
                full = np.zeros(len(x1), dtype=bool)
                full[idx[np.asarray(rp2.inliers, bool)]] = True
                d1 = np.full(len(x1), np.nan)
                d1[idx] = np.asarray(rp2.depths1, float)
                rp = replace(rp2, inliers=full, depths1=d1, num_inliers=int(full.sum()))
    if not rp.ok or rp.num_inliers < opts.min_inliers or rp.pure_rotation:
        return None
    inl = np.asarray(rp.inliers, bool)
    depths = np.asarray(rp.depths1, float)
    ok = inl & np.isfinite(depths) & (depths > 0)
    P = m[ok] * depths[ok, None]
    g_i = own.R_H_cam().T @ E3
    plane = _fit_plane(P, g_i, rng)
    if plane is None:
        return None
    err = _sampson_px(rp.R, rp.t, m, n, float(own.K[0, 0]))
    cost = float(np.sum(np.minimum(err, 2 * opts.threshold_px) ** 2))
    tilt, yaw = _tilt_and_yaw(rp.R, own, nbr)
    return _Candidate("E", rp.R, rp.t / np.linalg.norm(rp.t), inl, (plane[0], plane[1]),
                      cost, tilt, yaw)


def _upright_candidate(m: np.ndarray, n: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                       opts: PoseOptions, rng: np.random.Generator) -> _Candidate | None:
    """Gravity-constrained model ``"U"``: the 3-point upright RANSAC's inliers and model,
    refined by :func:`upright_refine` (yaw + tilt with the IMU prior + direction), twice:
    the second time with the vertical prior at the plane-fit scale of the first. Used when
    the 5-point models are missing or fail the tilt gate: with 8-20 right matches on
    near-planar ground their free rotation is off by 1-12 deg, the IMU's roll/pitch is not."""
    res = upright_ransac_model(m, n, own, nbr, 2.0 * opts.threshold_px, rng=rng)
    if res is None:
        return None
    _, R, t = res
    f = float(own.K[0, 0])
    g_i = own.R_H_cam().T @ E3
    s = math.nan
    plane = None
    inl = np.zeros(len(m), dtype=bool)
    for _ in range(2):
        ref = upright_refine(m, n, own, nbr, R, t, scale_m=s,
                             thresholds_px=opts.down_upright_thresholds_px,
                             sigma_tilt_rad=math.radians(opts.imu_tilt_sigma_deg))
        if ref is None:
            break
        inl_new = _sampson_px(ref.R, ref.t, m, n, f) < opts.threshold_px
        t_ref = ref.t
        lam, mu = triangulate_depths(m[inl_new], n[inl_new], ref.R, t_ref)
        if np.sum((lam > 0) & (mu > 0)) < np.sum((lam < 0) & (mu < 0)):
            # the epipolar cost does not see the sign of t: keep the points in front
            t_ref, lam, mu = -t_ref, -lam, -mu
        front = np.isfinite(lam) & (lam > 0) & (mu > 0)
        pl = _fit_plane(m[inl_new][front] * lam[front, None], g_i, rng)
        if pl is None:
            break
        R, t, inl, plane = ref.R, t_ref, inl_new, (pl[0], pl[1])
        s = _metric_scale(pl[0], pl[1], R, t, own, nbr)
        if not (math.isfinite(s) and s > 0):
            break
    if plane is None or inl.sum() < opts.min_inliers:
        return None
    err = _sampson_px(R, t, m, n, f)
    cost = float(np.sum(np.minimum(err, 2 * opts.threshold_px) ** 2))
    tilt, yaw = _tilt_and_yaw(R, own, nbr)
    return _Candidate("U", R, t / np.linalg.norm(t), inl, plane, cost, tilt, yaw)


def _oblique_pose(best: _Candidate, s_plane: float, m: np.ndarray, n: np.ndarray,
                  own: ViewInfo, nbr: ViewInfo, opts: PoseOptions
                  ) -> tuple[_Candidate, float, float]:
    """Forward-looking views: gravity-aware refinement (:func:`upright_refine`, alternated
    with the scale it needs for its vertical prior) and the per-point quantile scale
    (:func:`nadir_quantile_scale`). Returns the (possibly refined) candidate, the
    baseline (m; the plane-fit scale ``s_plane`` when no quantile scale exists) and the
    refined direction's 1-sigma (rad; NaN when not refined)."""
    q = opts.oblique_scale_quantile
    par = opts.oblique_min_parallax_px / float(own.K[0, 0])
    s = nadir_quantile_scale(m[best.inliers], n[best.inliers], best.R, best.t, own, nbr, q,
                             min_parallax_rad=par)
    if not (math.isfinite(s) and s > 0):
        s = s_plane
    if not opts.upright_refine:
        return best, s, math.nan
    cand = best
    dir_sigma = math.nan
    for _ in range(opts.upright_refine_rounds):
        ref = upright_refine(m, n, own, nbr, cand.R, cand.t,
                             scale_m=s if math.isfinite(s) else math.nan,
                             thresholds_px=opts.upright_thresholds_px,
                             sigma_tilt_rad=math.radians(opts.imu_tilt_sigma_deg))
        if ref is None:
            break
        inl = _sampson_px(ref.R, ref.t, m, n, float(own.K[0, 0])) < opts.threshold_px
        s_new = nadir_quantile_scale(m[inl], n[inl], ref.R, ref.t, own, nbr, q,
                                     min_parallax_rad=par)
        tilt, yaw = _tilt_and_yaw(ref.R, own, nbr)
        if not (math.isfinite(s_new) and s_new > 0) or tilt > opts.max_tilt_deg:
            break
        cand = replace(cand, R=ref.R, t=ref.t, inliers=inl, tilt_deg=tilt, yaw_rad=yaw)
        s, dir_sigma = s_new, ref.direction_sigma_rad
    return cand, s, dir_sigma


def estimate_neighbor(x_own: np.ndarray, x_nbr: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                      options: PoseOptions | None = None, *, seed: int = 0,
                      matches: Any = None) -> NeighborPose:
    """Neighbour position from ``(N, 2)`` matched pixels in the own / neighbour image.

    ``matches`` (the :class:`agent.vision.match.Matches` the pixels came from) enables
    multi-candidate input: rows sharing a ``query`` are alternatives for one neighbour
    feature; the gravity-aware planar prefilter keeps the best-fitting one per feature
    (without a planar fit, only rank-0 candidates are used).

    Bad input (too few matches, degenerate geometry, impossible rotation, non-finite
    values) gives ``ok=False`` with a reason; it never raises for data-dependent failures.
    """
    opts = options or PoseOptions()
    x1 = np.asarray(x_own, np.float64).reshape(-1, 2)
    x2 = np.asarray(x_nbr, np.float64).reshape(-1, 2)
    nm = len(x1)
    if len(x2) != nm:
        raise ValueError(f"x_own has {nm} points, x_nbr {len(x2)}")
    groups = ranks = None
    if matches is not None and getattr(matches, "rank", None) is not None:
        groups = np.asarray(matches.query)
        ranks = np.asarray(matches.rank)
        if len(groups) != nm:
            raise ValueError("matches do not correspond to the pixel arrays")
        nm = len(np.unique(groups))
    if nm < opts.min_inliers:
        return _fail("too_few_matches", nm, own, nbr)
    if not (np.isfinite(x1).all() and np.isfinite(x2).all()):
        return _fail("non_finite", nm, own, nbr)
    if not (own.altitude_m > 0 and nbr.altitude_m > 0):
        return _fail("no_altitude", nm, own, nbr)
    rng = np.random.default_rng(seed)
    pf = None
    if opts.prefilter:
        pf = planar_prefilter(x1, x2, own, nbr, rng=rng,
                              iterations=200 if groups is None else 800)
        if pf is not None and pf.inliers.sum() >= opts.min_inliers:
            keep = pf.inliers
            if groups is not None:  # best-fitting candidate per neighbour feature
                rows = np.flatnonzero(keep)
                order = rows[np.lexsort((pf.residual[rows], groups[rows]))]
                _, first = np.unique(groups[order], return_index=True)
                keep = np.zeros(len(x1), dtype=bool)
                keep[order[first]] = True
            x1, x2 = x1[keep], x2[keep]
        elif ranks is not None:
            x1, x2 = x1[ranks == 0], x2[ranks == 0]
    elif ranks is not None:
        x1, x2 = x1[ranks == 0], x2[ranks == 0]
    m = _rays(x1, own.K)
    n = _rays(x2, nbr.K)
    cands: list[_Candidate] = []
    if opts.use_essential:
        c = _essential_candidate(x1, x2, m, n, own, nbr, opts, rng)
        if c is not None:
            cands.append(c)
    if opts.use_homography:
        c = _homography_candidate(x1, x2, m, n, own, nbr, opts)
        if c is not None:
            cands.append(c)
    oblique = max(_axis_depression_deg(own), _axis_depression_deg(nbr)) < opts.oblique_axis_deg
    plausible = [c for c in cands if c.tilt_deg <= opts.max_tilt_deg]
    weak = not plausible or all(c.inliers.sum() < opts.down_upright_min_inliers
                                or c.tilt_deg > opts.down_upright_tilt_deg for c in plausible)
    down_all = (opts.down_upright_always or weak) and not oblique
    if opts.upright_fallback and (down_all or not plausible):
        # its own sampler stream: the result does not depend on what E's path drew
        c = _upright_candidate(m, n, own, nbr, opts, np.random.default_rng(seed + 7919))
        # ... and only when it explains about as many matches as the 5-point models: a
        # wrong IMU attitude (or a rotation it rules out) leaves U with far fewer inliers
        most = max((int(c5.inliers.sum()) for c5 in cands), default=0)
        if c is not None and c.inliers.sum() >= opts.upright_min_inlier_ratio * most:
            cands.append(c)
            if c.tilt_deg <= opts.max_tilt_deg:
                plausible.append(c)
    if not cands:
        return _fail("no_model", nm, own, nbr)
    if not plausible:
        best = min(cands, key=lambda c: c.tilt_deg)
        return _fail("impossible_rotation", nm, own, nbr, int(best.inliers.sum()), best.model)
    if not oblique and opts.down_select_sigma_px > 0:
        st = math.sqrt(2.0) * opts.imu_tilt_sigma_deg
        sp2 = opts.down_select_sigma_px ** 2
        best = min(plausible, key=lambda c: c.cost / sp2 + (c.tilt_deg / st) ** 2)
    else:
        best = min(plausible, key=lambda c: c.cost)
    assert best.plane is not None
    s = _metric_scale(best.plane[0], best.plane[1], best.R, best.t, own, nbr)
    dir_sigma = math.nan
    if oblique:
        best, s, dir_sigma = _oblique_pose(best, s, m, n, own, nbr, opts)
    if not (math.isfinite(s) and s > 0):
        return _fail("no_scale", nm, own, nbr, int(best.inliers.sum()), best.model)
    C_i = -best.R.T @ best.t * s  # neighbour camera centre in cam i (m)
    p = own.R_H_cam() @ C_i
    dist = float(math.hypot(p[0], p[1]))
    n_inl = int(best.inliers.sum())
    # uncertainty figure: reprojection noise over the inliers mapped to a direction error
    # through the depth/baseline ratio, plus the plane-distance (scale) spread
    err = _sampson_px(best.R, best.t, m[best.inliers], n[best.inliers], float(own.K[0, 0]))
    rms = float(np.sqrt(np.mean(err**2))) if n_inl else math.inf
    depth_m = s * best.plane[1]
    sigma_dir = rms / float(own.K[0, 0]) / math.sqrt(max(n_inl, 1)) * depth_m / max(s, 1e-6)
    sigma_m = float(np.linalg.norm(p)) * math.sqrt(sigma_dir**2 + 0.01**2)
    if oblique:
        sd = dir_sigma if math.isfinite(dir_sigma) else sigma_dir
        terrain = opts.oblique_terrain_m / (0.5 * (own.altitude_m + nbr.altitude_m))
        sigma_m = float(np.linalg.norm(p)) * math.hypot(opts.oblique_direction_sigma_k * sd,
                                                        terrain)
    quality = float(n_inl / nm) * math.exp(-best.tilt_deg / opts.max_tilt_deg)
    yaw = math.atan2(math.sin(best.yaw_rad), math.cos(best.yaw_rad))
    return NeighborPose(True, "", p, math.atan2(p[1], p[0]), yaw, dist, sigma_m, quality,
                        nm, n_inl, best.model, best.R, best.t, s, best.tilt_deg,
                        int(own.stamp_us), int(nbr.stamp_us))


def true_relative(pos_own_enu: np.ndarray, yaw_own_ned: float, pos_nbr_enu: np.ndarray,
                  yaw_nbr_ned: float) -> tuple[np.ndarray, float]:
    """Ground truth for tests and benchmarks: neighbour position in the own horizontal frame
    (x forward, y right, z down; m) and relative yaw (rad), from ENU positions and NED yaws
    (the camera sits at the body origin)."""
    d = np.asarray(pos_nbr_enu, float) - np.asarray(pos_own_enu, float)
    d_ned = np.array([d[1], d[0], -d[2]])
    c, s = math.cos(yaw_own_ned), math.sin(yaw_own_ned)
    p = np.array([c * d_ned[0] + s * d_ned[1], -s * d_ned[0] + c * d_ned[1], d_ned[2]])
    dy = yaw_nbr_ned - yaw_own_ned
    return p, math.atan2(math.sin(dy), math.cos(dy))
