"""The planar model of the neighbour pose: homography decomposition, gravity-aware ground
projection and the robust ground plane.

Frames as in :mod:`agent.vision.view` (camera frames OpenCV, horizontal frames H: x forward,
y right, z down); relative pose ``X_cam_j = R X_cam_i + t``.

- :func:`decompose_homography`: all ``(R, T, N)`` of a calibrated homography (the ``"H"``
  model of :func:`agent.vision.neighbour_pose.estimate_neighbour`);
- :func:`planar_prefilter`: a 2-point RANSAC on the matches' projections onto level ground
  (both IMUs' roll/pitch and altitudes), which removes most wrong matches before the
  relative-pose models run;
- :func:`fit_plane`: a robust plane through triangulated points, whose distance from each
  camera gives the metric scale (:func:`agent.vision.scale.plane_scale`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.vision import plane_kernels
from agent.vision.epipolar import cross3, rays
from agent.vision.view import ViewInfo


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
        U = np.column_stack([v2, u, cross3(v2, u)])
        Hv2, Hu = H @ v2, H @ u
        W = np.column_stack([Hv2, Hu, cross3(Hv2, Hu)])
        R = W @ U.T
        N = cross3(v2, u)
        T = (H - R) @ N
        out.append((R, T, N))
        out.append((R, -T, -N))
    return out


def ground_offsets(x: np.ndarray, view: ViewInfo, min_depression: float = 0.05
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels -> points on a level ground plane ``altitude_m`` below the camera, in the
    view's horizontal frame: ``((N, 2) metres x forward / y right, (N,) bool valid)``.
    Rays less than ``min_depression`` (tan of the angle) below the horizon are invalid."""
    u = rays(x, view.K) @ view.R_H_cam().T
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


def ground_pairs(x_own: np.ndarray, x_nbr: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                 noise_rad: float, relief_m: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The matches :func:`planar_prefilter` works on: the indices ``(K,)`` of the matched
    pixels ``x_own``, ``x_nbr`` ``(N, 2)`` whose rays both hit the ground, their ground
    offsets in each horizontal frame as complex ``(K,)`` (metres), and each match's
    tolerance ``(K,)`` (m: ray noise ``noise_rad`` and relief parallax ``relief_m`` grow
    with range). None with fewer than 6 such matches."""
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
    return idx, zi, zj, tol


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
    pairs = ground_pairs(x_own, x_nbr, own, nbr, noise_rad, relief_m)
    if pairs is None:
        return None
    idx, zi, zj, tol = pairs
    k = len(idx)
    s = rng.integers(0, k, size=(iterations, 2))
    s = np.ascontiguousarray(s[s[:, 0] != s[:, 1]])
    score, a_best, b_best = plane_kernels.similarity_best(zi, zj, tol, s)
    if score < 6:
        return None
    mask_k = np.abs(zi - (a_best * zj + b_best)) < tol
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


def distinct_triples(rng: np.random.Generator, n: int, count: int) -> np.ndarray:
    """``(count, 3)`` int64 index triples, each uniform over the 3-subsets of ``range(n)``
    (``n >= 3``) in random order: three draws of decreasing range, each shifted past the
    indices already taken (one vectorised call instead of ``count`` ``rng.choice`` calls)."""
    i0 = rng.integers(0, n, count)
    i1 = rng.integers(0, n - 1, count)
    i1 += i1 >= i0
    lo, hi = np.minimum(i0, i1), np.maximum(i0, i1)
    i2 = rng.integers(0, n - 2, count)
    i2 += i2 >= lo
    i2 += i2 >= hi
    return np.column_stack([i0, i1, i2])


def plane_hypotheses(P: np.ndarray, down: np.ndarray, rng: np.random.Generator,
                     iters: int = 60) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Candidate planes through ``iters`` random point triples of ``(N, 3)`` points seen
    from the origin (N >= 6), normals within 30 deg of ``down``: ``(normals (H, 3) towards
    the plane, offsets d (H,), inlier tolerance)`` with the tolerance 2 % of the median
    depth along ``down``; None when no triple qualifies or fewer than 6 points."""
    if len(P) < 6:
        return None
    depth = np.median(np.abs(P @ down))
    thr = 0.02 * depth
    s = distinct_triples(rng, len(P), iters)
    a, b_, c = P[s[:, 0]], P[s[:, 1]], P[s[:, 2]]
    nrm = cross3(b_ - a, c - a)
    nn = np.linalg.norm(nrm, axis=1)
    ok = nn > 1e-12
    nrm = nrm[ok] / nn[ok, None]
    nrm *= np.where(nrm @ down < 0, -1.0, 1.0)[:, None]
    ok2 = nrm @ down >= math.cos(math.radians(30))
    nrm, a = nrm[ok2], a[ok][ok2]
    if len(nrm) == 0:
        return None
    return nrm, np.einsum("ij,ij->i", nrm, a), float(thr)


def fit_plane(P: np.ndarray, down: np.ndarray, rng: np.random.Generator, iters: int = 60
              ) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Robust plane ``n^T X = d`` (n towards the plane, ``d > 0``) through ``(N, 3)`` points
    seen from the origin, normal within 30 deg of ``down``. Returns (n, d, inlier mask)."""
    hyp = plane_hypotheses(P, down, rng, iters)
    if hyp is None:
        return None
    nrm, dd, thr = hyp
    k, count = plane_kernels.plane_best(np.ascontiguousarray(P, np.float64),
                                        np.ascontiguousarray(nrm), dd, thr)
    if count < 6:
        return None
    n, d = plane_kernels.plane_refit(np.ascontiguousarray(P, np.float64), nrm[k],
                                     float(dd[k]), np.asarray(down, np.float64), thr, 3)
    return n, d, np.abs(P @ n - d) < thr
