"""Robust relative pose: recovery with outliers, bearings form, depths, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.vision import quest, ransac_kernels, relpose
from agent.vision.relpose import RansacOptions, estimate_relative_pose
from bench import synthetic


def _problem(seed: int, **kw) -> synthetic.RelPoseProblem:
    gen = {"n_points": 200, "outlier_ratio": 0.3, "noise_px": 1.0}
    gen.update(kw)
    return synthetic.make_problem(np.random.default_rng(seed), **gen)


def test_recovers_pose_with_outliers() -> None:
    for seed in range(5):
        p = _problem(seed)
        r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, threshold_px=2.0)
        assert r.ok and r.reason == ""
        rot, tdir = synthetic.pose_errors(r.R, r.t, p)
        assert rot < 0.6 and tdir < 4.0, (seed, rot, tdir)
        assert np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-12)
        assert abs(np.linalg.det(r.R) - 1.0) < 1e-12
        assert abs(np.linalg.norm(r.t) - 1.0) < 1e-12
        assert r.inliers.shape == (200,) and r.num_inliers == int(r.inliers.sum())
        precision = np.mean(p.inlier[r.inliers])
        recall = np.mean(r.inliers[p.inlier])
        assert precision > 0.97 and recall > 0.9
        assert r.iterations >= RansacOptions().min_iterations
        assert r.refined and not r.pure_rotation


def _rays(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.c_[x, np.ones(len(x))] @ np.linalg.inv(K).T
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def test_exactly_five_points() -> None:
    """Five noise-free points can have several exact, cheiral solutions (here the true pose
    and one 3.6 deg away, both with zero residual): the estimate must be one of the exact
    solutions of the reference solver, and the true one as soon as a sixth point decides."""
    p = _problem(12, n_points=5, outlier_ratio=0.0, noise_px=0.0)
    r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2)
    assert r.ok and r.num_inliers == 5
    exact = quest.solve(_rays(p.x1, p.K1), _rays(p.x2, p.K2))
    assert any(np.allclose(r.R, R, atol=1e-7) and np.allclose(r.t, t / np.linalg.norm(t),
                                                              atol=1e-6) for R, t in exact)
    assert any(synthetic.pose_errors(R, t, p)[0] < 1e-6 for R, t in exact)
    for seed in (12, 13, 14):
        p6 = _problem(seed, n_points=6, outlier_ratio=0.0, noise_px=0.0)
        r6 = estimate_relative_pose(p6.x1, p6.x2, p6.K1, p6.K2)
        assert r6.ok and r6.num_inliers == 6
        rot, tdir = synthetic.pose_errors(r6.R, r6.t, p6)
        assert rot < 1e-6 and tdir < 1e-5, (seed, rot, tdir)


def test_depths_give_scale() -> None:
    p = _problem(11, outlier_ratio=0.2, noise_px=0.5)
    r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2)
    assert r.ok
    inl = r.inliers
    assert np.all(np.isnan(r.depths1[~inl])) and np.all(np.isfinite(r.depths1[inl]))
    assert np.all(r.depths1[inl] > 0) and np.all(r.depths2[inl] > 0)
    # Depths are in units of the baseline: true Z / baseline.
    true_z = p.points_cam1[inl, 2] / p.baseline
    ratio = np.median(r.depths1[inl] / true_z)
    assert abs(ratio - 1.0) < 0.03
    X2 = p.points_cam1 @ p.R.T + p.t * p.baseline
    assert abs(np.median(r.depths2[inl] / (X2[inl, 2] / p.baseline)) - 1.0) < 0.03
    np.testing.assert_array_equal(r.depths, r.depths1)


@pytest.mark.parametrize("scene", ["planar", "forward"])
def test_scenes(scene: str) -> None:
    errs = []
    for seed in range(4):
        p = _problem(20 + seed, scene=scene, outlier_ratio=0.2)
        r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2)
        assert r.ok
        errs.append(synthetic.pose_errors(r.R, r.t, p))
    errs = np.array(errs)
    assert np.median(errs[:, 0]) < 1.0 and np.median(errs[:, 1]) < 6.0


def test_near_pure_rotation_recovers_rotation() -> None:
    p = _problem(30, scene="rotation", outlier_ratio=0.2)
    r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2)
    assert r.ok
    assert synthetic.rotation_error_deg(r.R, p.R) < 0.5
    assert r.pure_rotation


def test_bearings_form_matches() -> None:
    p = _problem(40)
    b1 = synthetic.to_bearings(p.x1, p.K1)
    b2 = synthetic.to_bearings(p.x2, p.K2)
    r = relpose.estimate_relative_pose_bearings(b1 * 3.0, b2, threshold_rad=2.0 / 300.0)
    assert r.ok
    rot, tdir = synthetic.pose_errors(r.R, r.t, p)
    assert rot < 0.6 and tdir < 4.0
    assert np.mean(p.inlier[r.inliers]) > 0.97


def test_deterministic_for_a_seed() -> None:
    p = _problem(50)
    a = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, options=RansacOptions(seed=3))
    b = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, options=RansacOptions(seed=3))
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_options_validation_and_frozen() -> None:
    with pytest.raises(ValueError):
        RansacOptions(confidence=1.0)
    with pytest.raises(ValueError):
        RansacOptions(max_iterations=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        RansacOptions().seed = 1  # type: ignore[misc]


def test_compiled_refinement_matches_numpy_reference() -> None:
    p = _problem(60, outlier_ratio=0.0)
    m = synthetic.to_rays(p.x1, p.K1)
    n = synthetic.to_rays(p.x2, p.K2)
    R0 = synthetic.axis_angle(np.array([1.0, 2.0, 3.0]), 0.02) @ p.R
    t0 = p.t + np.array([0.05, -0.03, 0.02])
    t0 /= np.linalg.norm(t0)
    for spherical in (False, True):
        mm, nn = m, n
        if spherical:
            mm = m / np.linalg.norm(m, axis=1, keepdims=True)
            nn = n / np.linalg.norm(n, axis=1, keepdims=True)
        Ra, ta, ca = synthetic.refine_pose(R0, t0, mm, nn, spherical=spherical, iterations=30)
        Rb, tb, cb = ransac_kernels.refine_pose(R0, t0, mm, nn, np.ones(len(m), bool),
                                                spherical, 30)
        assert synthetic.rotation_error_deg(Ra, Rb) < 1e-6
        assert synthetic.tdir_error_deg(ta, tb) < 1e-5
        assert abs(ca - cb) <= 1e-9 * max(ca, 1e-30)
        assert synthetic.rotation_error_deg(Rb, p.R) < 0.3
        e_np = synthetic.sampson_sq(Rb[None], tb[None], mm, nn, spherical)[0]
        e_nb = ransac_kernels.sampson_sq(Rb, tb, mm, nn, spherical)
        np.testing.assert_allclose(e_nb, e_np, rtol=1e-10, atol=1e-30)


K = synthetic.intrinsics(300.0, 640, 480)


@pytest.mark.parametrize(
    ("x1", "x2", "K1", "match"),
    [
        (np.zeros((4, 2)), np.zeros((4, 2)), K, "at least 5"),
        (np.zeros((6, 2)), np.zeros((7, 2)), K, r"\(N, 2\)"),
        (np.zeros((6, 3)), np.zeros((6, 3)), K, r"\(N, 2\)"),
        (np.full((6, 2), np.nan), np.zeros((6, 2)), K, "NaN"),
        (np.zeros((6, 2)), np.full((6, 2), np.inf), K, "NaN or inf"),
        (np.zeros((6, 2)), np.zeros((6, 2)), np.zeros((3, 3)), "K1"),
        (np.zeros((6, 2)), np.zeros((6, 2)), np.eye(2), "K1"),
        (np.zeros((6, 2)), np.zeros((6, 2)), np.diag([300.0, 0.0, 1.0]), "K1"),
        (np.zeros((6, 2)), np.zeros((6, 2)), np.where(np.eye(3) > 0, np.nan, 0.0), "K1"),
    ],
)
def test_bad_input_raises(x1, x2, K1, match) -> None:
    with pytest.raises(ValueError, match=match):
        estimate_relative_pose(x1, x2, K1, K)


def test_bad_threshold_and_bearings() -> None:
    p = _problem(70)
    with pytest.raises(ValueError):
        estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, threshold_px=0.0)
    with pytest.raises(ValueError):
        relpose.estimate_relative_pose_bearings(np.zeros((6, 3)), np.ones((6, 3)))


def test_identical_points_say_no_pose() -> None:
    x = np.tile([[100.0, 200.0]], (20, 1))
    r = estimate_relative_pose(x, x + 5.0, K, K)
    assert not r.ok and "identical" in r.reason
    assert np.all(np.isnan(r.R)) and not r.inliers.any() and r.num_inliers == 0


def test_random_matches_do_not_give_a_confident_pose() -> None:
    rng = np.random.default_rng(80)
    x1 = rng.uniform([0, 0], [640, 480], size=(100, 2))
    x2 = rng.uniform([0, 0], [640, 480], size=(100, 2))
    r = estimate_relative_pose(x1, x2, K, K, threshold_px=1.0,
                               options=RansacOptions(max_iterations=200))
    # Pure noise: either no pose, or a pose supported by a small fraction only.
    assert (not r.ok) or r.num_inliers < 40


def test_quality_order_prosac_finds_the_pose_faster() -> None:
    p = _problem(90, outlier_ratio=0.6)
    # a matcher score that ranks the inliers mostly first
    rng = np.random.default_rng(0)
    quality = p.inlier + 0.8 * rng.random(len(p.inlier))
    r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, quality=quality)
    u = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2)
    assert r.ok and u.ok
    rot, tdir = synthetic.pose_errors(r.R, r.t, p)
    assert rot < 0.6 and tdir < 4.0
    assert r.iterations < u.iterations
    with pytest.raises(ValueError, match="quality"):
        estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, quality=np.ones(3))
    with pytest.raises(ValueError, match="quality"):
        estimate_relative_pose(p.x1, p.x2, p.K1, p.K2,
                               quality=np.full(len(p.x1), np.nan))


def test_gravity_prior_keeps_the_true_pose_and_rejects_a_wrong_one() -> None:
    p = _problem(91)
    g1 = np.array([0.1, 0.9, 0.3])
    good = relpose.GravityPrior(g1, p.R @ g1, np.radians(5.0))
    assert good.accepts(p.R[None])[0]
    r = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, gravity=good)
    assert r.ok
    rot, tdir = synthetic.pose_errors(r.R, r.t, p)
    assert rot < 0.6 and tdir < 4.0
    # a prior that excludes the true rotation: the true pose cannot be returned
    wrong = relpose.GravityPrior(g1, synthetic.axis_angle(np.array([1.0, 0, 0]), 0.5)
                                 @ p.R @ g1, np.radians(2.0))
    assert not wrong.accepts(p.R[None])[0]
    w = estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, gravity=wrong)
    assert (not w.ok) or synthetic.pose_errors(w.R, w.t, p)[0] > 1.0 or \
        w.num_inliers < r.num_inliers
    with pytest.raises(ValueError):
        relpose.GravityPrior(np.zeros(3), g1, 0.1)
    with pytest.raises(ValueError):
        relpose.GravityPrior(g1, g1, 0.0)


def test_compiled_rotation_hypotheses_match_numpy_reference() -> None:
    """The compiled rotation-only fallback (Kabsch + ray-angle gate + least-squares t) and
    the pure-rotation test against their numpy references: pure rotations, rotations with a
    tiny baseline, general motion (no candidates), and mixed batches."""
    rng = np.random.default_rng(11)
    K = synthetic.intrinsics(300.0, 640, 480)
    seen = 0
    for case in range(40):
        scene = ("rotation", "forward", "random")[case % 3]
        p = synthetic.make_problem(rng, 40, outlier_ratio=0.0, noise_px=0.3 * (case % 2),
                                   scene=scene)
        m = synthetic.to_bearings(p.x1, K)
        n = synthetic.to_bearings(p.x2, K)
        idx = np.array([rng.choice(len(m), 5, replace=False) for _ in range(8)])
        ms, ns = np.ascontiguousarray(m[idx]), np.ascontiguousarray(n[idx])
        for thr in (2.0 / 300, 6.0 / 300):
            R, t = relpose._rotation_hypotheses(ms, ns, thr)
            Rr, tr = synthetic.rotation_hypotheses_reference(ms, ns, thr)
            assert R.shape == Rr.shape and t.shape == tr.shape
            assert np.allclose(R, Rr, rtol=0, atol=1e-12)
            assert np.allclose(t, tr, rtol=0, atol=1e-9)
            seen += len(R)
        a = ransac_kernels.pure_rotation_median_angle(np.ascontiguousarray(m),
                                                      np.ascontiguousarray(n))
        assert abs(a - synthetic.pure_rotation_median_angle_reference(m, n)) < 1e-12
    assert seen > 50  # the rotation scenes gave candidates


def test_compiled_spread_check_matches_numpy() -> None:
    """ransac_kernels.spread_ok against its numpy form on spread, identical, nearly
    identical and zero rays; and a remembered valid K still gives the same K."""
    def ref(r: np.ndarray) -> bool:
        with np.errstate(all="ignore"):
            u = r / np.linalg.norm(r, axis=1, keepdims=True)
            c = u - u.mean(axis=0)
            return bool(float(np.max(np.linalg.norm(c, axis=1))) > 1e-9)

    rng = np.random.default_rng(2)
    one = np.array([[0.1, -0.2, 1.0]])
    cases = [rng.normal(size=(50, 3)), np.repeat(one, 20, axis=0),
             np.repeat(one, 20, axis=0) * rng.uniform(0.5, 2.0, (20, 1)),
             np.repeat(one, 20, axis=0) + rng.normal(0.0, 1e-12, (20, 3)),
             np.repeat(one, 20, axis=0) + rng.normal(0.0, 1e-6, (20, 3)),
             np.vstack([np.zeros((1, 3)), rng.normal(size=(5, 3))])]
    for r in cases:
        assert ransac_kernels.spread_ok(np.ascontiguousarray(r)) == ref(r)
    K = synthetic.intrinsics(300.0, 640, 480) * 2.0
    a = relpose._check_intrinsics(K, "K1")
    a[0, 0] = -1.0  # the caller's copy: the remembered one is untouched
    assert np.array_equal(relpose._check_intrinsics(K, "K1"), K / K[2, 2])
