"""Metric scale of a neighbour pose: the baseline length (m) of a unit-translation
relative pose, from both vehicles' altitudes above ground.

Frames as in :mod:`agent.vision.view`; relative pose ``X_cam_j = R X_cam_i + t_unit``.

- :func:`plane_scale` (downward views): the ground plane (from the homography, or fitted to
  the triangulated inliers by :func:`agent.vision.homography.fit_plane`) lies at a distance
  from each camera fixed by that vehicle's altitude: two equations, solved in least squares
  for the baseline.
- :func:`nadir_quantile_scale` (oblique, forward views): a low quantile of per-point ratios
  altitude / triangulated depth below the camera. The ground such a camera sees is
  50-200 m away and partly under trees, where a plane fit lands on the canopy.
"""

from __future__ import annotations

import math

import numpy as np

from agent.vision.epipolar import triangulate_depths
from agent.vision.view import ViewInfo, down_in_camera


def plane_scale(n_i: np.ndarray, d_unit: float, R: np.ndarray, t_unit: np.ndarray,
                own: ViewInfo, nbr: ViewInfo) -> float:
    """Baseline length (m) from the plane ``n_i^T X_i = d_unit`` (cam i, baseline units) and
    both altitudes: camera i is ``alt_i (n . g_i)`` from the plane, camera j
    ``alt_j (n_j . g_j)`` (g = down in each camera frame)."""
    g_i = down_in_camera(own)
    g_j = down_in_camera(nbr)
    n_j = R @ n_i
    a1 = own.altitude_m * float(n_i @ g_i)
    a2 = nbr.altitude_m * float(n_j @ g_j)
    b1 = d_unit
    b2 = d_unit + float(n_j @ t_unit)
    den = b1 * b1 + b2 * b2
    return (a1 * b1 + a2 * b2) / den if den > 1e-12 else math.nan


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
    lam, mu = triangulate_depths(R, t_unit, m, n)
    hi = lam * (m @ down_in_camera(own))
    hj = mu * (n @ down_in_camera(nbr))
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



def parallax_rad(R: np.ndarray, m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``(N,)`` angle (rad) between the rays ``R m`` and ``n`` of two views related by
    ``X_2 = R X_1 + t``: what a point's triangulated depth rests on."""
    a = m @ R.T
    c = np.einsum("ij,ij->i", a, n) / (np.linalg.norm(a, axis=1) * np.linalg.norm(n, axis=1))
    return np.arccos(np.clip(c, -1.0, 1.0))


def motion_scale(depth_unit: np.ndarray, depth_motion_m: np.ndarray, parallax_pair_rad: np.ndarray,
                 parallax_motion_rad: np.ndarray, min_parallax_rad: float) -> float:
    """Baseline length (m) of a neighbour pose from the agent's own motion, without any
    assumption about the ground: the same own-camera points' depths in baseline units (the
    neighbour pair's triangulation, ``depth_unit``) and in metres (triangulated over the
    agent's own motion between two of its frames, whose length its velocity estimate gives:
    ``depth_motion_m``), all ``(N,)`` along the same rays of the agent's current view. The
    median ratio over the points with at least ``min_parallax_rad`` of parallax in both
    triangulations; NaN with fewer than 4 such points (e.g. hovering: no own motion)."""
    du = np.asarray(depth_unit, float)
    dm = np.asarray(depth_motion_m, float)
    ok = (np.isfinite(du) & np.isfinite(dm) & (du > 0) & (dm > 0)
          & (np.asarray(parallax_pair_rad) >= min_parallax_rad)
          & (np.asarray(parallax_motion_rad) >= min_parallax_rad))
    if ok.sum() < 4:
        return math.nan
    return float(np.median(dm[ok] / du[ok]))
