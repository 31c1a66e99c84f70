"""Downward views with few right matches: the gravity-constrained model U."""

from __future__ import annotations

import math

import numpy as np

from agent.vision.epipolar import rays, triangulate_depths
from agent.vision.neighbour_pose import PoseOptions, ViewInfo, estimate_neighbour
from agent.vision.upright import upright_ransac_model
from protocol.geometry import euler_to_rotation

K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])


def _scene(seed: int, n_true: int = 25, n_out: int = 60, noise_px: float = 0.3):
    """Downward cameras 20 m over flat ground; neighbour 6 m ahead, 8 m right, 0.4 m lower,
    heading 120 deg clockwise. ``n_true`` right matches then ``n_out`` random ones."""
    rng = np.random.default_rng(seed)
    own = ViewInfo(K, 0.02, -0.03, 90.0, 20.0)
    nbr = ViewInfo(K, -0.01, 0.025, 90.0, 19.6)
    Rz = euler_to_rotation(0.0, 0.0, math.radians(120.0))  # H_j axes in H_i
    C_j = np.array([6.0, 8.0, 0.4])  # neighbour camera in H_i (m), z down
    A_i, A_j = own.R_H_cam(), nbr.R_H_cam()
    # ground points under both cameras' overlap (H_i coordinates, z = 20 m down)
    X = np.column_stack([rng.uniform(-4, 10, n_true), rng.uniform(-3, 12, n_true),
                         np.full(n_true, 20.0)])
    Xc_i = X @ A_i
    Xc_j = ((X - C_j) @ Rz) @ A_j
    R = A_j.T @ Rz.T @ A_i
    t = Xc_j[0] - R @ Xc_i[0]
    x1 = (Xc_i @ K.T)[:, :2] / Xc_i[:, 2:3] + rng.normal(0, noise_px, (n_true, 2))
    x2 = (Xc_j @ K.T)[:, :2] / Xc_j[:, 2:3] + rng.normal(0, noise_px, (n_true, 2))
    o1 = np.column_stack([rng.uniform(0, 320, n_out), rng.uniform(0, 240, n_out)])
    o2 = np.column_stack([rng.uniform(0, 320, n_out), rng.uniform(0, 240, n_out)])
    return (np.vstack([x1, o1]), np.vstack([x2, o2]), own, nbr, R, t / np.linalg.norm(t),
            C_j)


def _rot_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def test_upright_ransac_model_finds_pose_with_points_in_front() -> None:
    x1, x2, own, nbr, R, t, _ = _scene(1)
    m, n = rays(x1, own.K), rays(x2, nbr.K)
    res = upright_ransac_model(m, n, own, nbr, 3.0, iterations=600,
                               rng=np.random.default_rng(0))
    assert res is not None
    mask, R_est, t_est = res
    assert mask[:25].sum() >= 21 and mask[25:].sum() <= 3
    assert _rot_deg(R_est, R) < 2.0
    assert float(t_est @ t) > 0.97
    lam, mu = triangulate_depths(R_est, t_est, m[mask], n[mask])
    assert np.mean((lam > 0) & (mu > 0)) > 0.9


def test_upright_model_gives_metric_position_from_few_matches() -> None:
    for seed in (2, 3, 4):
        x1, x2, own, nbr, R, _, C_j = _scene(seed)
        opts = PoseOptions(use_essential=False, use_homography=False)
        pose = estimate_neighbour(x1, x2, own, nbr, opts, seed=seed)
        assert pose.ok, pose.reason
        assert pose.model == "U"
        assert _rot_deg(pose.R, R) < 2.0  # the benchmark's success bound
        # horizontal position: the vertical part of a downward view's direction is weakly
        # observed from 25 matches (it leans on the altitudes' prior; ~1 m off here)
        assert np.linalg.norm(pose.position_m[:2] - C_j[:2]) / np.linalg.norm(C_j) < 0.05
        assert abs(pose.position_m[2] - C_j[2]) < 1.5
        assert abs(math.degrees(pose.relative_yaw_rad) - 120.0) < 2.0


def test_default_pipeline_uses_few_matches_on_downward_view() -> None:
    x1, x2, own, nbr, _, _, C_j = _scene(5)
    pose = estimate_neighbour(x1, x2, own, nbr, PoseOptions(), seed=0)
    assert pose.ok, pose.reason
    assert np.linalg.norm(pose.position_m - C_j) / np.linalg.norm(C_j) < 0.05


def test_compiled_upright_scoring_matches_the_numpy_reference() -> None:
    """The upright 3-point RANSAC's hypothesis scoring (compiled:
    upright_kernels.upright_score) against the numpy reference chunk
    (bench.synthetic.upright_chunk_reference): same best count, inliers and pose."""
    import agent.vision.upright as up
    from bench.synthetic import upright_chunk_reference

    compared = 0
    for seed in range(16):
        x1, x2, own, nbr = _scene(seed, n_true=8 + 2 * seed, n_out=30 + 5 * seed)[:4]
        m, n = rays(x1, own.K), rays(x2, nbr.K)
        seen: list[tuple] = []
        orig = up._upright_chunk

        def spy(*args, _orig=orig, _seen=seen):  # record each chunk's inputs and answer
            res = _orig(*args)
            _seen.append((args, res))
            return res

        up._upright_chunk = spy
        try:
            up.upright_ransac_model(m, n, own, nbr, 3.0, rng=np.random.default_rng(seed))
        finally:
            up._upright_chunk = orig
        for args, res in seen:
            ref = upright_chunk_reference(*args)
            assert (res is None) == (ref is None)
            if res is None or ref is None:
                continue
            compared += 1
            assert res[0] == ref[0]
            assert np.array_equal(res[1], ref[1])
            assert np.allclose(res[2], ref[2], rtol=0, atol=1e-12)
            assert np.allclose(res[3], ref[3], rtol=0, atol=1e-12)
    assert compared >= 16
