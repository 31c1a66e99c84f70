"""A neighbour's metric position in the agent's own horizontal frame, from matched features.

The entry point :func:`estimate_neighbour` runs the relative-pose models on the matches of
one own / neighbour image pair, keeps the candidates the IMUs allow, picks one and gives it
a metric scale. Frames as in :mod:`agent.vision.view`: view 1 is always the agent's own
(i), view 2 the neighbour's (j); the relative pose is ``X_cam_j = R @ X_cam_i + t``.

Outputs (:class:`NeighbourPose`): ``position_m`` = neighbour's camera position in H_i
(x forward, y right, z down; metres), ``bearing_rad = atan2(y, x)`` (clockwise from own
heading seen from above), ``relative_yaw_rad`` = neighbour heading minus own heading
(clockwise positive, wrapped to [-pi, pi)).

Models (candidates ``(R, unit t, inliers, ground plane)``):
- ``"E"``: QuEst LO-RANSAC (:func:`agent.vision.relpose.estimate_relative_pose`) for
  general 3-D scenes; when it fails or fails the tilt gate, the upright 3-point RANSAC
  (:func:`agent.vision.upright.upright_ransac`) finds the right matches and the 5-point
  LO-RANSAC refines on them;
- ``"H"``: a plane-induced homography (``cv2.findHomography``) decomposed by
  :func:`agent.vision.homography.decompose_homography`, the plane normal chosen by gravity
  (both IMUs' roll/pitch);
- ``"U"``: the gravity-constrained model (:mod:`agent.vision.upright`): the 3-point upright
  RANSAC (inliers counted only in front of both cameras) refined with the IMU tilt prior.
  It is tried when no 5-point model passes the tilt gate and, on downward views, when the
  best one is weak (``PoseOptions.down_upright_min_inliers``,
  ``down_upright_tilt_deg``); it must explain ``upright_min_inlier_ratio`` of the 5-point
  models' inliers, so a wrong IMU attitude still gives ``"impossible_rotation"``.

Selection: candidates whose relative rotation is not a pure yaw to within the IMUs' tilt
accuracy (``max_tilt_deg``) are rejected. Downward views pick by truncated epipolar cost /
(``down_select_sigma_px``)^2 + (tilt / (sqrt 2 ``imu_tilt_sigma_deg``))^2, i.e. with the
IMUs' prior on the relative tilt; oblique views by the truncated cost alone. Why the
upright model and the tilt prior (``bench/down_diagnose.py``, tuning worlds): with 8-20
right matches on near-planar ground the free 5-point rotation is off by degrees even on the
true matches (``"impossible_rotation"``), or passes the gate with a few tenths of a degree
of false tilt that the translation absorbs; the IMUs' roll/pitch is better than that.

Metric scale (:mod:`agent.vision.scale`): downward views fix the baseline with the ground
plane (from the homography, or fitted to the triangulated inliers) and both altitudes;
oblique (forward) views take a low quantile of per-point ratios altitude / depth below the
camera, because the ground they see is far away and partly under trees.

Oblique views, direction: the chosen model is refined by
:func:`agent.vision.upright.upright_refine` (yaw, tilt with the IMU prior, neighbour
direction with a vertical prior from both altitudes) on inlier sets of tightening
thresholds. ``sigma_m`` there combines the refinement's direction covariance with a terrain
term (see :class:`PoseOptions`). What limits forward views (``bench/fwd_diagnose.py``): the
scale is off by the terrain height between the vehicle's nadir and the ground far ahead,
and the direction of a short baseline seen against distant ground is weakly conditioned;
a camera pitched down sees nearer ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from agent.vision.epipolar import rays, sampson_px, triangulate_depths
from agent.vision.homography import decompose_homography, fit_plane, planar_prefilter
from agent.vision.match import Matches
from agent.vision.relpose import GravityPrior, RansacOptions, estimate_relative_pose
from agent.vision.scale import nadir_quantile_scale, plane_scale
from agent.vision.upright import upright_ransac, upright_ransac_model, upright_refine
from agent.vision.view import ViewInfo, axis_depression_deg, down_in_camera, tilt_and_yaw
from protocol.geometry import wrap_pi

__all__ = ["NeighbourPose", "PoseOptions", "ViewInfo", "estimate_neighbour"]


@dataclass(frozen=True)
class PoseOptions:
    """Options of :func:`estimate_neighbour` (thresholds in px at the focal length).

    General: ``threshold_px`` inlier threshold of every model; ``max_tilt_deg`` largest
    allowed non-yaw part of the relative rotation between the two horizontal frames (IMU
    accuracy plus margin); ``min_inliers`` fewer -> no estimate; ``prefilter`` the
    gravity-aware planar prefilter (:func:`agent.vision.homography.planar_prefilter`);
    ``ransac`` options of the E estimator; ``use_homography`` / ``use_essential`` the
    ``"H"`` / ``"E"`` models; ``upright`` the gravity-aware 3-point search for the E
    model's inliers when the 5-point RANSAC fails; ``ransac_tilt_prior_deg`` (0: off) the
    IMU prior inside that RANSAC: hypotheses whose relative tilt exceeds it are dropped
    before scoring (wider than ``max_tilt_deg``: a noisy minimal sample's rotation is
    refined by the local optimisation afterwards).

    Oblique views (both optical axes less than ``oblique_axis_deg`` below the horizon): the
    metric scale is the ``oblique_scale_quantile`` quantile of per-point scale ratios
    (altitude / triangulated depth below the camera, both cameras) over the points with at
    least ``oblique_min_parallax_px`` of parallax, instead of a plane fit; with
    ``upright_refine`` the pose is refined ``upright_refine_rounds`` times by
    :func:`agent.vision.upright.upright_refine` (yaw + tilt with an IMU prior of
    ``imu_tilt_sigma_deg`` per vehicle + direction with a vertical prior from both
    altitudes) on inliers of the decreasing ``upright_thresholds_px``.

    Model ``"U"`` (``upright_fallback``): tried when no 5-point model passes the tilt gate,
    refined on inliers of ``down_upright_thresholds_px``; it needs
    ``upright_min_inlier_ratio`` of the 5-point models' largest inlier count. On downward
    (non-oblique) views it is also tried when ``down_upright_always`` or when the best
    plausible 5-point model is weak (under ``down_upright_min_inliers`` inliers or more
    than ``down_upright_tilt_deg`` of relative tilt); trying it always costs several times
    the estimate CPU. Downward views compare the candidates on cost /
    ``down_select_sigma_px``^2 + (tilt / (sqrt(2) ``imu_tilt_sigma_deg``))^2, i.e. the
    truncated epipolar cost plus both IMUs' prior on the relative tilt (0 = plain cost, as
    oblique views always use).

    Oblique views' ``sigma_m``: ``|p| hypot(k sigma_dir, terrain_m / altitude)`` with
    ``sigma_dir`` from the refinement's Gauss-Newton covariance, ``k`` =
    ``oblique_direction_sigma_k`` for the scale error the direction error brings along and
    ``terrain_m`` = ``oblique_terrain_m`` the typical height difference between the ground
    under a vehicle and the ground its forward camera sees; calibrated on tuning worlds (not
    the benchmark's) so that the median error / ``sigma_m`` is about 1, as for the downward
    camera.
    """

    threshold_px: float = 1.5
    max_tilt_deg: float = 1.5
    min_inliers: int = 8
    prefilter: bool = True
    ransac: RansacOptions = field(default_factory=lambda: RansacOptions(max_iterations=400))
    ransac_tilt_prior_deg: float = 8.0
    use_homography: bool = True
    use_essential: bool = True
    upright: bool = True
    oblique_axis_deg: float = 45.0
    oblique_scale_quantile: float = 0.2
    oblique_min_parallax_px: float = 4.0
    upright_refine: bool = True
    upright_refine_rounds: int = 1
    upright_thresholds_px: tuple[float, ...] = (1.0, 0.7, 0.5, 0.4)
    imu_tilt_sigma_deg: float = 0.3
    upright_fallback: bool = True
    down_upright_thresholds_px: tuple[float, ...] = (1.0, 0.7, 0.5, 0.4)
    down_upright_always: bool = False
    upright_min_inlier_ratio: float = 0.8
    down_upright_min_inliers: int = 40
    down_upright_tilt_deg: float = 0.7
    down_select_sigma_px: float = 1.0
    oblique_direction_sigma_k: float = 2.0
    oblique_terrain_m: float = 1.2


@dataclass(frozen=True)
class NeighbourPose:
    """Result of :func:`estimate_neighbour`; frames in the module docstring.

    ``ok`` False: no estimate, ``reason`` says why (``too_few_matches``, ``non_finite``,
    ``no_altitude``, ``no_model``, ``impossible_rotation``, ``no_scale``); only ``reason``,
    the counts, ``model`` and the stamps are meaningful (arrays and angles are NaN).
    ``position_m`` ``(3,)`` neighbour camera in H_i (m); ``bearing_rad``,
    ``relative_yaw_rad`` (rad, clockwise); ``distance_m`` horizontal distance (m);
    ``sigma_m`` 1-sigma position uncertainty (m); ``quality`` in (0, 1] (inlier share
    discounted by the tilt residual); ``num_matches`` (distinct neighbour features),
    ``num_inliers``; ``model`` ``"E"``, ``"H"`` or ``"U"``; ``R`` ``(3, 3)`` and unit ``t``
    ``(3,)`` the relative camera pose; ``baseline_m`` the metric scale of ``t``;
    ``tilt_residual_deg`` the non-yaw part of the relative rotation; ``stamp_own_us``,
    ``stamp_neighbour_us`` the two capture stamps (µs, each vehicle's clock).
    """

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
    stamp_neighbour_us: int


def _fail(reason: str, n: int, own: ViewInfo, nbr: ViewInfo, n_inl: int = 0,
          model: str = "") -> NeighbourPose:
    """A failed estimate (``reason``) over ``n`` matches, ``n_inl`` inliers of ``model``."""
    nan3 = np.full(3, np.nan)
    return NeighbourPose(False, reason, nan3, math.nan, math.nan, math.nan, math.inf, 0.0, n,
                         n_inl, model, np.full((3, 3), np.nan), nan3, math.nan, math.nan,
                         int(own.stamp_us), int(nbr.stamp_us))


@dataclass(frozen=True)
class _Candidate:
    """One model's answer: ``model`` name, ``R``, unit ``t``, ``inliers`` ``(N,)`` bool,
    ``plane`` (ground-plane normal in cam i, distance in baseline units), truncated epipolar
    ``cost`` (px^2), ``tilt_deg`` / ``yaw_rad`` (:func:`agent.vision.view.tilt_and_yaw`)."""

    model: str
    R: np.ndarray
    t: np.ndarray  # unit
    inliers: np.ndarray
    plane: tuple[np.ndarray, float]
    cost: float
    tilt_deg: float
    yaw_rad: float


def _homography_candidate(x1: np.ndarray, x2: np.ndarray, m: np.ndarray, n: np.ndarray,
                          own: ViewInfo, nbr: ViewInfo, opts: PoseOptions
                          ) -> _Candidate | None:
    """Model ``"H"``: OpenCV's RANSAC homography of the pixel matches ``x1 -> x2``
    decomposed into ``(R, T, N)``; of the solutions with the inliers in front of camera i
    and a plane normal within 35 deg of gravity, the one with the least tilt."""
    H, mask = cv2.findHomography(x1, x2, cv2.RANSAC, opts.threshold_px, maxIters=500,
                                 confidence=0.999)
    if H is None or mask is None:
        return None
    inl = mask.ravel().astype(bool)
    if inl.sum() < opts.min_inliers:
        return None
    G = np.linalg.inv(nbr.K) @ H @ own.K
    g_i = down_in_camera(own)
    best: _Candidate | None = None
    for R, T, N in decompose_homography(G, m[inl], n[inl]):
        if np.linalg.norm(T) < 1e-9:
            continue
        # cheirality: inlier rays in front of camera 1 (N^T m > 0 since d > 0)
        if np.mean(m[inl] @ N > 0) < 0.9 or N @ g_i < math.cos(math.radians(35)):
            continue
        tilt, yaw = tilt_and_yaw(R, own, nbr)
        tn = float(np.linalg.norm(T))
        t_unit = T / tn
        err = sampson_px(R, t_unit, m, n, float(own.K[0, 0]))
        cost = float(np.sum(np.minimum(err, 2 * opts.threshold_px) ** 2))
        c = _Candidate("H", R, t_unit, inl, (N, 1.0 / tn), cost, tilt, yaw)
        if best is None or abs(tilt) < abs(best.tilt_deg):
            best = c
    return best


def _essential_candidate(x1: np.ndarray, x2: np.ndarray, m: np.ndarray, n: np.ndarray,
                         own: ViewInfo, nbr: ViewInfo, opts: PoseOptions,
                         rng: np.random.Generator) -> _Candidate | None:
    """Model ``"E"``: the 5-point LO-RANSAC on the pixel matches (restarted on the upright
    3-point RANSAC's inliers when it fails or fails the tilt gate), with the ground plane
    fitted to its triangulated inliers; None for a pure rotation or no plane."""
    prior = None
    if opts.ransac_tilt_prior_deg > 0:
        # down (H-frame z) in each camera's axes: R g_own = g_nbr for a pure yaw
        prior = GravityPrior(own.R_H_cam()[2].copy(), nbr.R_H_cam()[2].copy(),
                             math.radians(opts.ransac_tilt_prior_deg))
    rp = estimate_relative_pose(x1, x2, own.K, nbr.K, threshold_px=opts.threshold_px,
                                options=opts.ransac, gravity=prior)
    tilt_ok = rp.ok and tilt_and_yaw(rp.R, own, nbr)[0] <= opts.max_tilt_deg
    if (not rp.ok or rp.num_inliers < opts.min_inliers or not tilt_ok) and opts.upright:
        # few right matches: find them with the gravity-aware 3-point solver, then let the
        # 5-point LO-RANSAC refine on that set
        mask = upright_ransac(m, n, own, nbr, 2.0 * opts.threshold_px, rng=rng)
        if mask is not None and mask.sum() >= opts.min_inliers:
            idx = np.flatnonzero(mask)
            rp2 = estimate_relative_pose(x1[idx], x2[idx], own.K, nbr.K,
                                         threshold_px=opts.threshold_px, options=opts.ransac,
                                         gravity=prior)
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
    g_i = down_in_camera(own)
    plane = fit_plane(P, g_i, rng)
    if plane is None:
        return None
    err = sampson_px(rp.R, rp.t, m, n, float(own.K[0, 0]))
    cost = float(np.sum(np.minimum(err, 2 * opts.threshold_px) ** 2))
    tilt, yaw = tilt_and_yaw(rp.R, own, nbr)
    return _Candidate("E", rp.R, rp.t / np.linalg.norm(rp.t), inl, (plane[0], plane[1]),
                      cost, tilt, yaw)


def _upright_candidate(m: np.ndarray, n: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                       opts: PoseOptions, rng: np.random.Generator) -> _Candidate | None:
    """Gravity-constrained model ``"U"``: the 3-point upright RANSAC's inliers and model,
    refined by :func:`upright_refine` (yaw + tilt with the IMU prior + direction), twice:
    the second time with the vertical prior at the plane-fit scale of the first. Used when
    the 5-point models are missing or fail the tilt gate: with few right matches on
    near-planar ground their free rotation is off by degrees, the IMU's roll/pitch is not."""
    res = upright_ransac_model(m, n, own, nbr, 2.0 * opts.threshold_px, rng=rng)
    if res is None:
        return None
    _, R, t = res
    f = float(own.K[0, 0])
    g_i = down_in_camera(own)
    s = math.nan
    plane = None
    inl = np.zeros(len(m), dtype=bool)
    for _ in range(2):
        ref = upright_refine(m, n, own, nbr, R, t, scale_m=s,
                             thresholds_px=opts.down_upright_thresholds_px,
                             sigma_tilt_rad=math.radians(opts.imu_tilt_sigma_deg))
        if ref is None:
            break
        inl_new = sampson_px(ref.R, ref.t, m, n, f) < opts.threshold_px
        t_ref = ref.t
        lam, mu = triangulate_depths(ref.R, t_ref, m[inl_new], n[inl_new])
        if np.sum((lam > 0) & (mu > 0)) < np.sum((lam < 0) & (mu < 0)):
            # the epipolar cost does not see the sign of t: keep the points in front
            t_ref, lam, mu = -t_ref, -lam, -mu
        front = np.isfinite(lam) & (lam > 0) & (mu > 0)
        pl = fit_plane(m[inl_new][front] * lam[front, None], g_i, rng)
        if pl is None:
            break
        R, t, inl, plane = ref.R, t_ref, inl_new, (pl[0], pl[1])
        s = plane_scale(pl[0], pl[1], R, t, own, nbr)
        if not (math.isfinite(s) and s > 0):
            break
    if plane is None or inl.sum() < opts.min_inliers:
        return None
    err = sampson_px(R, t, m, n, f)
    cost = float(np.sum(np.minimum(err, 2 * opts.threshold_px) ** 2))
    tilt, yaw = tilt_and_yaw(R, own, nbr)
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
        inl = sampson_px(ref.R, ref.t, m, n, float(own.K[0, 0])) < opts.threshold_px
        s_new = nadir_quantile_scale(m[inl], n[inl], ref.R, ref.t, own, nbr, q,
                                     min_parallax_rad=par)
        tilt, yaw = tilt_and_yaw(ref.R, own, nbr)
        if not (math.isfinite(s_new) and s_new > 0) or tilt > opts.max_tilt_deg:
            break
        cand = replace(cand, R=ref.R, t=ref.t, inliers=inl, tilt_deg=tilt, yaw_rad=yaw)
        s, dir_sigma = s_new, ref.direction_sigma_rad
    return cand, s, dir_sigma


def estimate_neighbour(x_own: np.ndarray, x_nbr: np.ndarray, own: ViewInfo, nbr: ViewInfo,
                       options: PoseOptions | None = None, *, seed: int = 0,
                       matches: Matches | None = None) -> NeighbourPose:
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
    if matches is not None and matches.rank is not None:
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
    m = rays(x1, own.K)
    n = rays(x2, nbr.K)
    cands: list[_Candidate] = []
    if opts.use_essential:
        c = _essential_candidate(x1, x2, m, n, own, nbr, opts, rng)
        if c is not None:
            cands.append(c)
    if opts.use_homography:
        c = _homography_candidate(x1, x2, m, n, own, nbr, opts)
        if c is not None:
            cands.append(c)
    oblique = max(axis_depression_deg(own), axis_depression_deg(nbr)) < opts.oblique_axis_deg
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
    s = plane_scale(best.plane[0], best.plane[1], best.R, best.t, own, nbr)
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
    err = sampson_px(best.R, best.t, m[best.inliers], n[best.inliers], float(own.K[0, 0]))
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
    yaw = wrap_pi(best.yaw_rad)
    return NeighbourPose(True, "", p, math.atan2(p[1], p[0]), yaw, dist, sigma_m, quality,
                         nm, n_inl, best.model, best.R, best.t, s, best.tilt_deg,
                         int(own.stamp_us), int(nbr.stamp_us))
