"""Robust relative pose (public API): QuEst hypotheses, MSAC, LO-RANSAC, LM refinement.

Convention: ``X_cam2 = R @ X_cam1 + t`` (OpenCV camera frames), ``t`` a unit vector.

- :func:`estimate_relative_pose` takes ``(N, 2)`` pixel matches and the two 3x3 pinhole
  intrinsics; errors are Sampson errors in the normalised image plane and the threshold
  is given in pixels (divided by the mean focal length).
- :func:`estimate_relative_pose_bearings` takes ``(N, 3)`` bearing vectors (any central
  camera) and a threshold in radians (tangent-plane Sampson error on the unit sphere).

Pipeline: batches of random 5-point samples -> all QuEst candidates (real and
phase-aligned real parts of complex solutions, plus twisted pairs; compiled fast path
:func:`agent.vision.quest.hypotheses`) and rotation-only candidates for samples without
parallax -> cheirality on the sample -> MSAC score on every point (points behind a
camera count as outliers) -> local optimisation of each new best (LM on the Sampson
error of the inliers, re-threshold, repeat) -> adaptive stopping on the best inlier
ratio -> final LM refinement (Cauchy loss) -> per-point depths for inliers. No peer
library is used at run time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.vision import epipolar, quest
from agent.vision import ransac_kernels as kernels


@dataclass(frozen=True)
class RansacOptions:
    """Options of the robust estimator.

    max_iterations / min_iterations: bounds on the number of 5-point samples drawn.
    confidence: probability of drawing at least one all-inlier sample (adaptive stop).
    batch_size: samples solved together per round (numpy batching).
    lo_iterations: rounds of (refine on inliers, re-threshold) for each new best model.
    refine: final LM refinement on the inliers of the best model.
    lo_inlier_factor: LO refines on points with err^2 < factor * thr^2, with
    ``lo_lm_iterations`` LM steps per round and a loss truncated at ``lo_truncation * thr``
    (0: plain least squares).
    refine_iterations, refine_inlier_factor, refine_loss: final LM on the points with
    err^2 < factor * thr^2, Cauchy loss of scale ``refine_loss * thr`` (0: least squares);
    refine_final_factor: if > 0, a second LM pass on err^2 < factor * thr^2.
    refine_sigma_k: the Cauchy scale is at most ``refine_sigma_k`` times the robust
    spread (1.4826 x median) of the inlier residuals.
    keep_complex: use real parts of complex QuEst solutions as extra hypotheses. Off by
    default: they help a lone minimal sample (``bench/relpose.py`` minimal scenarios), but
    inside LO-RANSAC the accuracy is the same without them and each sample costs ~1.5x
    less (the complex eigenvectors are most of the back-substitution work).
    complex_ratio_max: keep a complex solution only if ``|Im l| / |l|`` is at most this.
    polish_iterations: LM steps polishing complex-solution candidates on their own sample
    (see :func:`agent.vision.quest.solve_batch`). Off by default here: it helps a lone
    minimal sample, but inside RANSAC the LO step does that job, and polishing every
    hypothesis costs time for no accuracy gain (``bench/relpose.py``).
    twisted_real: also score the twisted partners of real QuEst solutions (they are
    themselves real solutions, so off by default: duplicates only).
    prosac_growth: PROSAC schedule length ``T_N`` used when the caller passes a
    per-correspondence ``quality`` (samples are then drawn from the best-ranked
    correspondences first, growing to all of them).
    seed: seed of the sampler (results are deterministic for a given seed).
    """

    max_iterations: int = 1000
    min_iterations: int = 16
    confidence: float = 0.999
    batch_size: int = 8
    lo_iterations: int = 3
    refine: bool = True
    lo_inlier_factor: float = 1.0
    lo_lm_iterations: int = 4
    lo_truncation: float = 0.0
    refine_iterations: int = 25
    refine_inlier_factor: float = 5.0
    refine_loss: float = 1.0
    refine_final_factor: float = 1.0
    refine_sigma_k: float = 2.0
    keep_complex: bool = False
    complex_ratio_max: float = 1.0
    polish_iterations: int = 0
    twisted_real: bool = False
    prosac_growth: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.min_iterations < 0:
            raise ValueError("max_iterations must be >= 1 and min_iterations >= 0")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        if self.batch_size < 1 or self.lo_iterations < 0:
            raise ValueError("batch_size must be >= 1 and lo_iterations >= 0")
        if self.prosac_growth < 1:
            raise ValueError("prosac_growth must be >= 1")


@dataclass(frozen=True)
class RelativePose:
    """Result of the robust estimator.

    ok: False when no pose could be estimated (``reason`` says why; R, t are NaN).
    R: ``(3, 3)`` rotation, t: ``(3,)`` unit translation, ``X_cam2 = R X_cam1 + t``.
    inliers: ``(N,)`` bool; num_inliers; iterations: 5-point samples drawn.
    depths1, depths2: ``(N,)`` depths of each inlier in view 1 / view 2 in units of the
    (unknown) baseline ``|t|``: camera-frame Z for the pixel API, range along the bearing
    for the bearings API; NaN for outliers. Multiply by a metric baseline to get metres,
    or divide a known metric depth by them to recover the baseline.
    score: final MSAC cost (sum over points of min(err^2, thr^2), normalised units).
    pure_rotation: the inliers are explained by the rotation alone (no usable parallax),
    so ``t`` and the depths are not reliable.
    refined: the final nonlinear refinement ran.
    """

    ok: bool
    reason: str
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    iterations: int
    depths1: np.ndarray
    depths2: np.ndarray
    score: float = math.inf
    pure_rotation: bool = False
    refined: bool = False

    @property
    def depths(self) -> np.ndarray:
        """Alias of ``depths1`` (depths in view 1)."""
        return self.depths1


@dataclass(frozen=True)
class GravityPrior:
    """What the IMUs say about the relative rotation: the gravity (down) direction in
    each camera frame and how far ``R g1`` may be from ``g2``.

    g1: ``(3,)`` down direction in camera-1 axes, g2: ``(3,)`` in camera-2 axes (any
    norm); max_angle_rad: largest accepted angle between ``R g1`` and ``g2`` (the
    relative tilt the attitude errors allow).
    """

    g1: np.ndarray
    g2: np.ndarray
    max_angle_rad: float

    def __post_init__(self) -> None:
        for name in ("g1", "g2"):
            g = np.asarray(getattr(self, name), dtype=np.float64)
            if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-12:
                raise ValueError(f"gravity {name} must be a finite non-zero (3,) vector")
        if not 0.0 < self.max_angle_rad <= math.pi:
            raise ValueError(f"max_angle_rad must be in (0, pi], got {self.max_angle_rad}")

    def accepts(self, R: np.ndarray) -> np.ndarray:
        """``(M,)`` bool for rotations ``(M, 3, 3)``: angle(R g1, g2) within the bound."""
        g1 = np.asarray(self.g1, dtype=np.float64)
        g2 = np.asarray(self.g2, dtype=np.float64)
        c = np.einsum("mab,b,a->m", R, g1 / np.linalg.norm(g1), g2 / np.linalg.norm(g2))
        return c >= math.cos(self.max_angle_rad)


def _quality_order(quality: np.ndarray | None, n: int) -> np.ndarray | None:
    """Indices of the correspondences, best quality first (None without a quality)."""
    if quality is None:
        return None
    q = np.asarray(quality, dtype=np.float64)
    if q.shape != (n,):
        raise ValueError(f"quality must be ({n},), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("quality contains NaN or inf")
    return np.argsort(-q, kind="stable")


def _failure(n: int, reason: str, iterations: int = 0) -> RelativePose:
    nan = np.full(n, np.nan)
    return RelativePose(ok=False, reason=reason, R=np.full((3, 3), np.nan),
                        t=np.full(3, np.nan), inliers=np.zeros(n, dtype=bool), num_inliers=0,
                        iterations=iterations, depths1=nan, depths2=nan.copy())


def _check_intrinsics(K: np.ndarray, name: str) -> np.ndarray:
    """``K / K[2, 2]`` of valid ``(3, 3)`` intrinsics; ValueError naming ``name``
    otherwise. The last valid ``K`` is remembered (an agent passes the same two on every
    link): its checks, the condition number's SVD among them, run once."""
    K = np.asarray(K, dtype=np.float64)
    key = (K.shape, K.tobytes())
    hit = _LAST_VALID_K.get(key)
    if hit is not None:
        return hit.copy()
    if K.shape != (3, 3):
        raise ValueError(f"{name} must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{name} contains NaN or inf")
    if abs(K[2, 2]) < 1e-12 or np.any(K[2, :2] != 0.0):
        raise ValueError(f"{name} must have last row [0, 0, k] with k != 0")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"{name} focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
    if np.linalg.cond(K) > 1e12:
        raise ValueError(f"{name} is singular or degenerate")
    out = K / K[2, 2]
    if len(_LAST_VALID_K) >= 8:
        _LAST_VALID_K.clear()
    _LAST_VALID_K[key] = out.copy()
    return out


#: valid intrinsics already checked (key: shape and bytes) -> ``K / K[2, 2]``
_LAST_VALID_K: dict[tuple[tuple[int, ...], bytes], np.ndarray] = {}


def _check_points(x1: np.ndarray, x2: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    x1 = np.asarray(x1, dtype=np.float64)
    x2 = np.asarray(x2, dtype=np.float64)
    if x1.ndim != 2 or x1.shape[1] != dim or x2.shape != x1.shape:
        raise ValueError(f"points must both be (N, {dim}); got {x1.shape} and {x2.shape}")
    if x1.shape[0] < 5:
        raise ValueError(f"need at least 5 correspondences, got {x1.shape[0]}")
    if not (np.all(np.isfinite(x1)) and np.all(np.isfinite(x2))):
        raise ValueError("points contain NaN or inf")
    return x1, x2


def estimate_relative_pose(
    x1: np.ndarray,
    x2: np.ndarray,
    K1: np.ndarray,
    K2: np.ndarray,
    *,
    threshold_px: float = 2.0,
    options: RansacOptions | None = None,
    quality: np.ndarray | None = None,
    gravity: GravityPrior | None = None,
) -> RelativePose:
    """Robust relative pose from pixel matches.

    x1, x2: ``(N, 2)`` float pixel coordinates (u right, v down) of matched points, N >= 5.
    K1, K2: ``(3, 3)`` pinhole intrinsics (pixels). threshold_px: inlier threshold on the
    Sampson error, pixels. quality: optional ``(N,)`` per-correspondence score, higher is
    better (e.g. the matcher's ratio-test margin): PROSAC-style sampling from the best
    first. gravity: optional :class:`GravityPrior` (IMU): hypotheses that disagree with it
    are dropped before scoring. Returns a :class:`RelativePose` (``ok=False`` with a
    reason when the data admit no pose). Raises ``ValueError`` on malformed input.
    """
    x1, x2 = _check_points(x1, x2, 2)
    K1 = _check_intrinsics(K1, "K1")
    K2 = _check_intrinsics(K2, "K2")
    if not (threshold_px > 0 and math.isfinite(threshold_px)):
        raise ValueError(f"threshold_px must be positive, got {threshold_px}")
    m = np.linalg.solve(K1, np.column_stack([x1, np.ones(len(x1))]).T).T
    n = np.linalg.solve(K2, np.column_stack([x2, np.ones(len(x2))]).T).T
    focal = 0.25 * (K1[0, 0] + K1[1, 1] + K2[0, 0] + K2[1, 1])
    return _estimate(m, n, threshold_px / focal, spherical=False,
                     options=options or RansacOptions(),
                     order=_quality_order(quality, len(m)), gravity=gravity)


def estimate_relative_pose_bearings(
    b1: np.ndarray,
    b2: np.ndarray,
    *,
    threshold_rad: float = 2.0 / 300.0,
    options: RansacOptions | None = None,
    quality: np.ndarray | None = None,
    gravity: GravityPrior | None = None,
) -> RelativePose:
    """Robust relative pose from ``(N, 3)`` bearing vectors (any norm, non-zero).

    threshold_rad: inlier threshold on the tangent-plane Sampson error (radians);
    quality, gravity: as for :func:`estimate_relative_pose`.
    """
    b1, b2 = _check_points(b1, b2, 3)
    n1 = np.linalg.norm(b1, axis=1)
    n2 = np.linalg.norm(b2, axis=1)
    if np.any(n1 < 1e-12) or np.any(n2 < 1e-12):
        raise ValueError("bearing vectors must be non-zero")
    if not (threshold_rad > 0 and math.isfinite(threshold_rad)):
        raise ValueError(f"threshold_rad must be positive, got {threshold_rad}")
    return _estimate(b1 / n1[:, None], b2 / n2[:, None], threshold_rad, spherical=True,
                     options=options or RansacOptions(),
                     order=_quality_order(quality, len(b1)), gravity=gravity)


def _spread_ok(r: np.ndarray) -> bool:
    """The rays ``(N, 3)`` are not all the same direction (compiled:
    :func:`agent.vision.ransac_kernels.spread_ok`)."""
    return bool(kernels.spread_ok(np.ascontiguousarray(r, np.float64)))


def _required_iterations(inlier_ratio: float, confidence: float) -> float:
    p = inlier_ratio**5
    if p >= 1.0 - 1e-12:
        return 0.0
    if p <= 1e-12:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - p)


def _prosac_schedule(npts: int, growth: int) -> np.ndarray:
    """PROSAC ``T'_n`` for n = 5..N (Chum & Matas 2005): the sample count from which the
    best ``n`` correspondences form the sampling pool; ``(N - 4,)`` int.
    ``T_n = growth * C(n, 5) / C(N, 5)``, ``T'_{n+1} = T'_n + ceil(T_{n+1} - T_n)``."""
    sizes = np.arange(5, npts + 1, dtype=np.float64)
    t = np.full(len(sizes), float(growth))
    for i in range(5):
        t *= (sizes - i) / (npts - i)
    return np.concatenate([[1], 1 + np.cumsum(np.ceil(np.diff(t)))]).astype(np.int64)


def _prosac_required(inlier_ranked: np.ndarray, confidence: float,
                     min_pool: int = 20) -> float:
    """PROSAC stop: samples needed if sampling had stayed in the best ``n`` (the pool
    size with the highest inlier ratio among pools of at least ``min_pool`` holding at
    least half inliers); ``inlier_ranked`` ``(N,)`` bool in quality order."""
    counts = np.cumsum(inlier_ranked)
    sizes = np.arange(1, len(counts) + 1)
    ratio = counts / sizes
    ok = (sizes >= min_pool) & (ratio >= 0.5)
    if not np.any(ok):
        return math.inf
    return _required_iterations(float(np.max(ratio[ok])), confidence)


def _draw_samples(rng: np.random.Generator, bsz: int, npts: int, first: int,
                  order: np.ndarray | None, schedule: np.ndarray | None) -> np.ndarray:
    """``(bsz, 5)`` indices of minimal samples ``first .. first + bsz - 1``: uniform, or
    PROSAC (the newest correspondence of the pool plus 4 from the better-ranked ones)."""
    idx = np.argpartition(rng.random((bsz, npts)), 4, axis=1)[:, :5]
    if order is None or schedule is None:
        return idx
    sizes = 4 + np.searchsorted(schedule, np.arange(first + 1, first + bsz + 1),
                                side="right")
    for b, size in enumerate(sizes):
        if size < npts:
            pick = np.argpartition(rng.random(size - 1), 3)[:4]
            idx[b, :4] = order[pick]
            idx[b, 4] = order[size - 1]
    return idx


def _estimate(m: np.ndarray, n: np.ndarray, thr: float, *, spherical: bool,
              options: RansacOptions, order: np.ndarray | None = None,
              gravity: GravityPrior | None = None) -> RelativePose:
    """Core LO-RANSAC on rays ``m``, ``n`` ``(N, 3)`` with threshold ``thr`` (normalised).

    order: correspondences best first (PROSAC sampling) or None (uniform); gravity: a
    prior check on every hypothesis's rotation."""
    npts = len(m)
    if not (_spread_ok(m) and _spread_ok(n)):
        return _failure(npts, "all points identical: no geometry")
    m = np.ascontiguousarray(m)
    n = np.ascontiguousarray(n)
    rng = np.random.default_rng(options.seed)
    th2 = thr * thr
    mu = m / np.linalg.norm(m, axis=1, keepdims=True)
    nu = n / np.linalg.norm(n, axis=1, keepdims=True)
    best_R: np.ndarray | None = None
    best_t = np.zeros(3)
    best_cost = math.inf
    best_e2 = np.full(npts, np.inf)
    iterations = 0
    needed: float = max(options.min_iterations, 1)
    schedule = _prosac_schedule(npts, options.prosac_growth) if order is not None else None
    while iterations < min(options.max_iterations, needed):
        bsz = min(options.batch_size, options.max_iterations - iterations)
        idx = _draw_samples(rng, bsz, npts, iterations, order, schedule)
        iterations += bsz
        ms_unit, ns_unit = mu[idx], nu[idx]
        Rs, ts, _ = quest.hypotheses(ms_unit, ns_unit, keep_complex=options.keep_complex,
                                     complex_ratio_max=options.complex_ratio_max,
                                     polish_iterations=options.polish_iterations,
                                     twisted_real=options.twisted_real)
        rot_R, rot_t = _rotation_hypotheses(ms_unit, ns_unit, 3.0 * thr)
        if len(rot_R):
            Rs = np.concatenate([Rs, rot_R])
            ts = np.concatenate([ts, rot_t])
        if gravity is not None and len(Rs):
            keep = gravity.accepts(Rs)
            Rs, ts = Rs[keep], ts[keep]
        if len(Rs) == 0:
            continue
        costs = kernels.msac_costs(Rs, ts, m, n, th2, spherical, best_cost, True)
        k = int(np.argmin(costs))
        if costs[k] < best_cost:
            R, t, cost, e2 = kernels.local_optimise(Rs[k], ts[k], m, n, th2, spherical,
                                                    options.lo_iterations,
                                                    options.lo_lm_iterations,
                                                    options.lo_inlier_factor,
                                                    -options.lo_truncation * thr)
            best_R, best_t, best_cost, best_e2 = R, t, cost, e2
            ratio = float(np.mean(e2 < th2))
            req = _required_iterations(ratio, options.confidence)
            if order is not None:
                req = min(req, _prosac_required(e2[order] < th2, options.confidence))
            needed = max(options.min_iterations, min(options.max_iterations, req))
    if best_R is None:
        return _failure(npts, "no hypothesis passed cheirality", iterations)
    R, t = best_R, best_t
    refined = False
    if options.refine:
        # A window wider than the threshold (recovers inliers the LO threshold cut) with
        # a Cauchy loss so stragglers pull little; optionally a second pass on a
        # narrower window.
        for factor in (options.refine_inlier_factor, options.refine_final_factor):
            if factor <= 0:
                continue
            mask = best_e2 < factor * th2
            if mask.sum() < 6:
                break
            # Cauchy scale: refine_loss * thr, shrunk to the robust spread of the inlier
            # residuals when the data are cleaner than the threshold assumes.
            sigma = 1.4826 * math.sqrt(float(np.median(best_e2[best_e2 < th2])))
            scale = min(options.refine_loss * thr, max(options.refine_sigma_k * sigma,
                                                       1e-6 * thr))
            R, t, _ = kernels.refine_pose(R, t, m, n, mask, spherical,
                                          options.refine_iterations, scale)
            refined = True
            best_cost, best_e2 = kernels.msac_cost_one(R, t, m, n, th2, spherical, True)
    z1, z2 = epipolar.triangulate_depths(R, t, m, n)
    inl = (best_e2 < th2) & (z1 > 0) & (z2 > 0)
    if inl.sum() < 5:
        return _failure(npts, f"only {int(inl.sum())} inliers", iterations)
    d1 = np.where(inl, z1, np.nan)
    d2 = np.where(inl, z2, np.nan)
    pure = _is_pure_rotation(R, m[inl], n[inl], thr)
    return RelativePose(ok=True, reason="", R=R, t=t, inliers=inl, num_inliers=int(inl.sum()),
                        iterations=iterations, depths1=d1, depths2=d2, score=float(best_cost),
                        pure_rotation=pure, refined=refined)


def _rotation_hypotheses(ms: np.ndarray, ns: np.ndarray, max_angle: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-only hypotheses for samples (unit rays ``(B, 5, 3)``) without parallax.

    The 5-point system loses rank there; a Kabsch rotation and its least-squares ``t``
    (unreliable by nature) are the fallback (compiled:
    :func:`agent.vision.ransac_kernels.rotation_hypotheses`; the numpy reference is
    ``bench.synthetic.rotation_hypotheses_reference``). Returns ``(K, 3, 3)``, ``(K, 3)``.
    """
    return kernels.rotation_hypotheses(np.ascontiguousarray(ms), np.ascontiguousarray(ns),
                                       max_angle)


def _is_pure_rotation(R: np.ndarray, m: np.ndarray, n: np.ndarray, thr: float) -> bool:
    """The inliers ``m``, ``n`` ``(P, 3)`` are explained by a rotation alone: the median
    angle under their Kabsch rotation is below ``thr`` (rad)."""
    if len(m) < 5:
        return False
    return bool(kernels.pure_rotation_median_angle(np.ascontiguousarray(m),
                                                   np.ascontiguousarray(n)) < thr)
