"""The gravity-aware (upright) model of the neighbour pose: a 3-point minimal solver inside
RANSAC, and a refinement over yaw, tilt and translation direction with IMU priors.

With both views rotated to their horizontal frames by the IMUs' roll/pitch (frames as in
:mod:`agent.vision.view`), the relative rotation is a yaw about gravity up to the IMUs'
errors, so three matches fix a pose (instead of five): the solver still finds the right
matches when only a few of them are (forests, low texture), and the refinement keeps the
tilt near what the IMUs say where a free 5-point rotation is poorly conditioned (few
matches on near-planar ground, or distant ground seen by a forward camera).

Relative pose convention ``X_cam_j = R X_cam_i + t`` (``t`` unit); rays ``(N, 3)``
(:func:`agent.vision.epipolar.rays`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.vision import upright_kernels
from agent.vision.epipolar import cross3
from agent.vision.view import ViewInfo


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
    A = cross3(a, v)
    B = cross3(b, v)
    C = cross3(e, v)
    # c_k(s) (1 + s^2) = s^2 (C - A) + s (2 B) + (A + C)
    q2, q1, q0 = C - A, 2.0 * B, A + C
    samples = np.argpartition(rng.random((iterations, N)), 3, axis=1)[:, :3]  # distinct
    f = float(own.K[0, 0])
    # adaptive stop (standard RANSAC bound, confidence 0.999 of one clean 3-point sample
    # at the best inlier ratio so far), chunk by chunk: with the ratios of real links the
    # first chunk usually suffices, where all ``iterations`` samples cost ~6x more
    best: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
    done = 0
    while done < iterations:
        chunk = samples[done:done + UPRIGHT_CHUNK]
        done += len(chunk)
        res = _upright_chunk(chunk, q2, q1, q0, u, v, m, n, Ai, Aj, f, threshold_px)
        if res is not None and (best is None or res[0] > best[0]):
            best = res
        if best is not None:
            w = best[0] / N
            if w >= 1.0 or done >= math.log(1e-3) / math.log(max(1e-12, 1.0 - w ** 3)):
                break
    if best is None or best[0] < 6:
        return None
    return best[1], best[2], best[3]


#: samples scored per round of :func:`upright_ransac_model` before the stopping test
UPRIGHT_CHUNK = 50


def upright_yaw_roots(samples: np.ndarray, q2: np.ndarray, q1: np.ndarray, q0: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The yaw hypotheses of the 3-point upright samples ``(S, 3)`` (indices into the rays'
    quadratic coefficient rows ``q2, q1, q0``): the real roots of each sample's sextic in
    ``s = tan(yaw / 2)``, as ``(thetas (H,) rad, owners (H,) sample index)``."""
    svals = np.linspace(-1.5, 1.5, 7)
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
    return np.asarray(thetas, np.float64), np.asarray(owners, np.int64)


def _upright_chunk(samples: np.ndarray, q2: np.ndarray, q1: np.ndarray, q0: np.ndarray,
                   u: np.ndarray, v: np.ndarray, m: np.ndarray, n: np.ndarray,
                   Ai: np.ndarray, Aj: np.ndarray, f: float, threshold_px: float
                   ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray] | None:
    """Hypotheses of ``samples`` ``(S, 3)`` (indices into the rays) scored on all matches:
    the best as ``(inlier count, mask, R, t)`` (camera frames), or None."""
    thetas, owners = upright_yaw_roots(samples, q2, q1, q0)
    if len(thetas) == 0:
        return None
    count, mask, R, t_c = upright_kernels.upright_score(
        thetas, owners, np.ascontiguousarray(samples, np.int64), u, v,
        np.ascontiguousarray(m, np.float64),
        np.ascontiguousarray(n, np.float64), np.ascontiguousarray(Ai, np.float64),
        np.ascontiguousarray(Aj, np.float64), f, threshold_px)
    if count < 0:
        return None
    return count, mask, R, t_c


def _rz(a: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``a`` (rad) about z (a yaw in a horizontal frame)."""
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


@dataclass(frozen=True, eq=False)
class RefineStart:
    """The start of :func:`upright_refine`: the cameras' rotations into their horizontal
    frames ``Ai``, ``Aj`` (3, 3), the focal length ``f`` (px), the yaw-free rotation ``T0``
    (3, 3) the tilt acts on, the parameters ``x`` (5,: yaw, tilt a, tilt b rad, azimuth,
    elevation rad), the vertical prior's mean ``z0`` and sigma ``sz`` (unit baselines)."""

    Ai: np.ndarray
    Aj: np.ndarray
    f: float
    T0: np.ndarray
    x: np.ndarray
    z0: float
    sz: float


def refine_start(own: ViewInfo, nbr: ViewInfo, R: np.ndarray, t: np.ndarray, scale_m: float,
                 sigma_vertical_m: tuple[float, float]) -> RefineStart:
    """:class:`RefineStart` of a camera-frame pose ``R``, ``t`` (module's conventions) with
    the baseline estimate ``scale_m`` (m)."""
    Ai, Aj = own.R_H_cam(), nbr.R_H_cam()
    Q0 = Aj @ R @ Ai.T
    p0 = -Q0.T @ (Aj @ t)
    p0 = p0 / np.linalg.norm(p0)
    psi0 = math.atan2(Q0[1, 0], Q0[0, 0])
    x = np.array([psi0, 0.0, 0.0, math.atan2(p0[1], p0[0]),
                  math.asin(float(np.clip(p0[2], -1.0, 1.0)))])
    s = max(scale_m, 1e-3) if math.isfinite(scale_m) else 10.0
    return RefineStart(Ai, Aj, float(own.K[0, 0]), _rz(-psi0) @ Q0, x,
                       (own.altitude_m - nbr.altitude_m) / s,
                       math.hypot(sigma_vertical_m[0], sigma_vertical_m[1] * s) / s)


def refine_pose(xv: np.ndarray, T0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parameters ``(5,)`` of :class:`RefineStart` -> (``Q = R_Hj_Hi`` (3, 3), the unit
    neighbour direction ``p`` in ``H_i``)."""
    a, b = xv[1], xv[2]
    th = math.hypot(a, b)
    Kx = np.array([[0.0, 0.0, b], [0.0, 0.0, -a], [-b, a, 0.0]])
    tilt = np.eye(3) + (math.sin(th) / th * Kx + (1.0 - math.cos(th)) / th**2 * (Kx @ Kx)
                        if th > 1e-12 else Kx)
    cb = math.cos(xv[4])
    p = np.array([cb * math.cos(xv[3]), cb * math.sin(xv[3]), math.sin(xv[4])])
    return _rz(xv[0]) @ tilt @ T0, p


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
    st = refine_start(own, nbr, R, t, scale_m, sigma_vertical_m)
    Ai, Aj, f, T0, x, z0, sz = st.Ai, st.Aj, st.f, st.T0, st.x, st.z0, st.sz

    ok, x, inl, sig, _spread, info = upright_kernels.upright_lm(
        x, np.ascontiguousarray(T0, np.float64), np.ascontiguousarray(Ai, np.float64),
        np.ascontiguousarray(Aj, np.float64), np.ascontiguousarray(m, np.float64),
        np.ascontiguousarray(n, np.float64), f, np.asarray(thresholds_px, np.float64),
        float(sigma_tilt_rad), float(z0), float(sz), int(iterations))
    if not ok:
        return None
    Q, p = refine_pose(x, T0)
    R_new = Aj.T @ Q @ Ai
    t_new = -(Aj.T @ (Q @ p))
    try:
        cov = np.linalg.inv(info)
        sd = math.sqrt(max(cov[3, 3] * math.cos(x[4]) ** 2 + cov[4, 4], 0.0))
    except np.linalg.LinAlgError:
        sd = math.nan
    return UprightRefinement(R_new, t_new / np.linalg.norm(t_new), inl, sig, sd)
