"""Gravity-aware refinement of forward-camera (oblique) relative poses: upright_refine."""

from __future__ import annotations

import math

import numpy as np

from agent.vision.epipolar import rays, sampson_px
from agent.vision.neighbour_pose import PoseOptions, ViewInfo, estimate_neighbour
from agent.vision.upright import upright_refine
from protocol.geometry import euler_to_rotation

K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])


def _scene(seed: int, noise_px: float = 0.0, npts: int = 80):
    """Forward cameras 40 m above flat ground; neighbour 3 m ahead, 7.4 m right, 0.5 m lower
    (so its altitude is 39.5 m), heading 7 deg clockwise; ground points 50-200 m ahead.
    Returns pixels x1, x2 (N, 2), views, true R, unit t, neighbour position in H_i."""
    rng = np.random.default_rng(seed)
    own = ViewInfo(K, 0.01, -0.02, 0.0, 40.0)
    nbr = ViewInfo(K, -0.015, 0.01, 0.0, 39.5)
    Rz = euler_to_rotation(0.0, 0.0, math.radians(7.0))  # H_j axes in H_i
    C_j = np.array([3.0, 7.4, 0.5])  # neighbour camera in H_i (m), z down
    X = np.column_stack([rng.uniform(50, 200, npts), rng.uniform(-50, 50, npts),
                         np.full(npts, 40.0)])
    A_i, A_j = own.R_H_cam(), nbr.R_H_cam()
    Xc_i = X @ A_i
    Xc_j = ((X - C_j) @ Rz) @ A_j
    R = A_j.T @ Rz.T @ A_i
    t = Xc_j[0] - R @ Xc_i[0]
    x1 = (Xc_i @ K.T)[:, :2] / Xc_i[:, 2:3]
    x2 = (Xc_j @ K.T)[:, :2] / Xc_j[:, 2:3]
    x1 = x1 + rng.normal(0.0, noise_px, x1.shape)
    x2 = x2 + rng.normal(0.0, noise_px, x2.shape)
    return x1, x2, own, nbr, R, t / np.linalg.norm(t), C_j


def _rot_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def _ang_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                                -1, 1))))


def _perturbed(R: np.ndarray, t: np.ndarray, own: ViewInfo) -> tuple[np.ndarray, np.ndarray]:
    """A start 0.3 deg off in yaw (about gravity) and 3 deg off in translation direction."""
    A_i = own.R_H_cam()
    dyaw = A_i.T @ euler_to_rotation(0.0, 0.0, math.radians(0.3)) @ A_i
    k = np.cross(t, [0.3, -0.2, 1.0])
    k /= np.linalg.norm(k)
    a = math.radians(3.0)  # Rodrigues: t about an axis perpendicular to it
    t0 = t * math.cos(a) + np.cross(k, t) * math.sin(a)
    return R @ dyaw, t0


def test_recovers_the_exact_pose_from_a_perturbed_start() -> None:
    x1, x2, own, nbr, R, t, C_j = _scene(1)
    m, n = rays(x1, own.K), rays(x2, nbr.K)
    R0, t0 = _perturbed(R, t, own)
    assert _rot_deg(R0, R) > 0.25 and _ang_deg(t0, t) > 2.5
    # the start is too far off for the tightest threshold: stages begin wide
    ref = upright_refine(m, n, own, nbr, R0, t0, scale_m=float(np.linalg.norm(C_j)),
                         thresholds_px=(20.0, 5.0, 1.0, 0.5))
    assert ref is not None
    assert _rot_deg(ref.R, R) < 0.01
    assert _ang_deg(ref.t, t) < 0.05
    assert ref.inliers.all()
    assert np.max(sampson_px(ref.R, ref.t, m, n, 160.0)) < 0.01
    # the estimator's convention: X_cam_j = R X_cam_i + t, neighbour centre -R^T t in cam i
    C_est = own.R_H_cam() @ (-ref.R.T @ ref.t)
    assert _ang_deg(C_est, C_j) < 0.05


def test_noisy_matches_and_near_epipolar_outliers() -> None:
    x1, x2, own, nbr, R, t, C_j = _scene(2, noise_px=0.15)
    m = rays(x1, own.K)
    # 8 wrong matches: 1.8 px off their epipolar lines in view j (Sampson error 0.6-1.5 px:
    # inside the estimator's 1.5 px RANSAC threshold)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    lines = m[:8] @ (tx @ R).T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    x2 = x2.copy()
    x2[:8] += 1.8 * normal
    n = rays(x2, nbr.K)
    e_wrong = sampson_px(R, t, m[:8], n[:8], 160.0)
    assert np.all((e_wrong > 0.6) & (e_wrong < 1.5)), e_wrong
    ref = upright_refine(m, n, own, nbr, R, t, scale_m=float(np.linalg.norm(C_j)))
    assert ref is not None
    assert not ref.inliers[:8].any()  # the wrong ones are out after the tight stages
    assert ref.inliers[8:].mean() > 0.9
    assert ref.sigma_px < 0.3
    # the same answer as on the clean matches alone (the weak far-field geometry leaves
    # ~0.2 deg / ~2 deg from the truth at this noise: only loosely checked)
    clean = upright_refine(m[8:], n[8:], own, nbr, R, t, scale_m=float(np.linalg.norm(C_j)))
    assert clean is not None
    assert _rot_deg(ref.R, clean.R) < 0.01 and _ang_deg(ref.t, clean.t) < 0.05
    assert _rot_deg(ref.R, R) < 0.5 and _ang_deg(ref.t, t) < 4.0


def test_too_few_matches_gives_none() -> None:
    x1, x2, own, nbr, R, t, _ = _scene(3, npts=5)
    assert upright_refine(rays(x1, K), rays(x2, K), own, nbr, R, t, scale_m=8.0) is None


def test_estimate_neighbour_forward_views_with_and_without_refinement() -> None:
    """Forward views of flat ground 50-200 m ahead are weakly conditioned even with 0.15 px
    noise (3-4 % median position error here): check the median over fixed scenes."""
    for refine in (True, False):
        errs, ratios = [], []
        for seed in range(8):
            x1, x2, own, nbr, R, t, C_j = _scene(seed, noise_px=0.15, npts=200)
            est = estimate_neighbour(x1, x2, own, nbr, PoseOptions(upright_refine=refine))
            assert est.ok, est.reason
            assert abs(est.relative_yaw_rad - math.radians(7.0)) < math.radians(0.5)
            assert est.tilt_residual_deg <= PoseOptions().max_tilt_deg
            err_m = float(np.linalg.norm(est.position_m - C_j))
            errs.append(err_m / float(np.linalg.norm(C_j)))
            ratios.append(err_m / est.sigma_m)
        assert np.median(errs) < 0.05, (refine, errs)
        assert max(errs) < 0.15, (refine, errs)
        # sigma_m of oblique views carries the direction and terrain terms: same order as
        # the actual error (it was ~8x too small before on rendered forward pairs)
        assert 0.2 < np.median(ratios) < 2.0, (refine, ratios)


def test_direction_sigma_follows_the_noise() -> None:
    sig = []
    for noise in (0.1, 0.4):
        x1, x2, own, nbr, R, t, C_j = _scene(9, noise_px=noise, npts=150)
        ref = upright_refine(rays(x1, K), rays(x2, K), own, nbr, R, t,
                             scale_m=float(np.linalg.norm(C_j)),
                             thresholds_px=(3.0, 2.0, 1.5))
        assert ref is not None and math.isfinite(ref.direction_sigma_rad)
        sig.append(ref.direction_sigma_rad)
    assert 2.0 < sig[1] / sig[0] < 6.0  # ~4x the pixel noise, ~4x the direction sigma


def _compare(a, b) -> None:
    """Two refinement results the same to rounding (both None, or the same inliers, and
    poses within 1e-8). Not 1e-9: the Jacobian is a forward difference (step 1e-6), so the
    last-bit differences of J^T J (numpy takes BLAS syrk, the kernel gemm) grow 1e6-fold in
    each step, and the LM stops where its tolerance says (seen: 2.4e-9 in t, 1.1e-8
    relative in the direction sigma, which inverts J^T J)."""
    assert (a is None) == (b is None)
    if a is None:
        return
    assert np.array_equal(a.inliers, b.inliers)
    assert np.allclose(a.R, b.R, rtol=0, atol=1e-8)
    assert np.allclose(a.t, b.t, rtol=0, atol=1e-8)
    assert abs(a.sigma_px - b.sigma_px) < 1e-8
    assert abs(a.direction_sigma_rad - b.direction_sigma_rad) <= 5e-8 * b.direction_sigma_rad


def test_compiled_refinement_matches_the_numpy_reference() -> None:
    """The compiled staged LM loop (upright_kernels.upright_lm) against the numpy reference
    (bench.synthetic.upright_refine_reference) on noisy scenes with outliers, perturbed
    starts, tight and loose stages, and a scene that runs out of inliers."""
    from bench.synthetic import upright_refine_reference

    rng = np.random.default_rng(5)
    n_cases = 0
    for seed in range(12):
        noise = (0.0, 0.15, 0.5)[seed % 3]
        x1, x2, own, nbr, R, t, C_j = _scene(100 + seed, noise_px=noise, npts=60 + 10 * seed)
        x2 = x2.copy()
        bad = rng.choice(len(x2), size=len(x2) // 5, replace=False)
        x2[bad] += rng.normal(0.0, 6.0, (len(bad), 2))  # 20 % outliers
        m, n = rays(x1, own.K), rays(x2, nbr.K)
        R0, t0 = _perturbed(R, t, own) if seed % 2 else (R, t)
        for thr in ((1.0, 0.7, 0.5, 0.4), (20.0, 5.0, 1.0, 0.5), (0.05,)):
            for scale in (float(np.linalg.norm(C_j)), math.nan):
                kw = {"scale_m": scale, "thresholds_px": thr}
                _compare(upright_refine(m, n, own, nbr, R0, t0, **kw),
                         upright_refine_reference(m, n, own, nbr, R0, t0, **kw))
                n_cases += 1
    assert n_cases == 72
    # degenerate: too few matches for any stage
    x1, x2, own, nbr, R, t, _ = _scene(3, npts=5)
    _compare(upright_refine(rays(x1, K), rays(x2, K), own, nbr, R, t, scale_m=8.0),
             upright_refine_reference(rays(x1, K), rays(x2, K), own, nbr, R, t, scale_m=8.0))
