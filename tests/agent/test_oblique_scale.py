"""Metric scale of oblique (forward camera) views from per-point depth ratios."""

from __future__ import annotations

import math

import numpy as np

from agent.vision.epipolar import triangulate_depths
from agent.vision.features import default_roi
from agent.vision.scale import nadir_quantile_scale
from agent.vision.view import ViewInfo
from protocol.geometry import euler_to_rotation

K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])


def _scene(rng: np.random.Generator, tree_fraction: float):
    """Forward cameras 40 m above flat ground, 8 m apart; ground points 50-200 m ahead and a
    fraction raised 5-13 m (tree crowns). Returns rays, R, unit t, views, baseline."""
    own = ViewInfo(K, 0.01, -0.02, 0.0, 40.0)
    nbr = ViewInfo(K, -0.015, 0.01, 0.0, 40.0)
    yaw = math.radians(7.0)
    Rz = euler_to_rotation(0.0, 0.0, yaw)  # H_j axes in H_i
    C_j = np.array([3.0, 7.4, 0.0])  # neighbour camera in H_i (m), same altitude
    npts = 60
    X = np.column_stack([rng.uniform(50, 200, npts), rng.uniform(-60, 60, npts),
                         np.full(npts, 40.0)])  # H_i, z down: ground 40 m below
    trees = rng.random(npts) < tree_fraction
    X[trees, 2] -= rng.uniform(5.0, 13.0, trees.sum())
    A_i, A_j = own.R_H_cam(), nbr.R_H_cam()
    Xc_i = X @ A_i  # camera i coordinates (A_i^T X)
    Xc_j = ((X - C_j) @ Rz) @ A_j
    R = A_j.T @ Rz.T @ A_i
    t = Xc_j[0] - R @ Xc_i[0]
    m = Xc_i / Xc_i[:, 2:3]
    n = Xc_j / Xc_j[:, 2:3]
    return m, n, R, t, own, nbr, float(np.linalg.norm(C_j))


def test_triangulation_recovers_depths() -> None:
    rng = np.random.default_rng(3)
    m, n, R, t, *_ = _scene(rng, 0.0)
    lam, mu = triangulate_depths(R, t, m, n)
    np.testing.assert_allclose((lam[:, None] * m) @ R.T + t, mu[:, None] * n, atol=1e-6)


def test_scale_exact_on_flat_ground_and_robust_to_trees() -> None:
    rng = np.random.default_rng(4)
    m, n, R, t, own, nbr, base = _scene(rng, 0.0)
    tn = float(np.linalg.norm(t))
    s = nadir_quantile_scale(m, n, R, t / tn, own, nbr, 0.2)
    assert abs(s - base) < 1e-6 * base
    m, n, R, t, own, nbr, base = _scene(np.random.default_rng(5), 0.5)
    tn = float(np.linalg.norm(t))
    s_q = nadir_quantile_scale(m, n, R, t / tn, own, nbr, 0.2)
    s_med = nadir_quantile_scale(m, n, R, t / tn, own, nbr, 0.75)
    assert abs(s_q - base) < 0.01 * base  # low quantile: ground points
    assert s_med > 1.1 * base  # higher quantiles are pulled up by the tree points


def test_too_few_points_is_nan() -> None:
    m, n, R, t, own, nbr, _ = _scene(np.random.default_rng(6), 0.0)
    assert math.isnan(nadir_quantile_scale(m[:1], n[:1], R, t / np.linalg.norm(t), own, nbr,
                                           0.2))


def test_default_roi_puts_the_ground_first_for_forward_cameras() -> None:
    assert default_roi(K, (320, 240), 90.0, 0.0) == (0.0, 0.0, 1.0, 1.0)
    level = default_roi(K, (320, 240), 0.0, 0.0)
    assert level == (0.0, 0.5, 1.0, 1.0)  # horizon through the principal point
    # nose up 5 deg: the horizon moves down in the image
    up = default_roi(K, (320, 240), 0.0, math.radians(5.0))
    assert abs(up[1] * 240 - (120 + 160 * math.tan(math.radians(5.0)))) < 1e-9
    # camera 20 deg down: the horizon above the centre
    assert default_roi(K, (320, 240), 20.0, 0.0)[1] < 0.5


def test_low_parallax_points_are_left_out() -> None:
    """Distant ground (1.5-3 km: parallax under 1 px) has noise-level depths that spread
    the ratios into the low quantile; a parallax floor keeps them out."""
    m, n, R, t, own, nbr, base = _scene(np.random.default_rng(7), 0.0)
    tn = float(np.linalg.norm(t))
    rng = np.random.default_rng(8)
    k = 300  # as many as 5x the near ground points: a distant-horizon view
    X = np.column_stack([rng.uniform(1500, 3000, k), rng.uniform(-800, 800, k),
                         np.full(k, 40.0)])  # H_i, flat ground 40 m below
    Xc = X @ own.R_H_cam()
    far = Xc / Xc[:, 2:3]
    Xj = Xc @ R.T + t
    far_n = Xj / Xj[:, 2:3] + np.column_stack([rng.normal(0, 0.3 / 160, (k, 2)),
                                               np.zeros(k)])
    mm, nn = np.vstack([m, far]), np.vstack([n, far_n])
    par = 3.0 / 160.0  # 3 px
    s_all = nadir_quantile_scale(mm, nn, R, t / tn, own, nbr, 0.1)
    s_wide = nadir_quantile_scale(mm, nn, R, t / tn, own, nbr, 0.1, min_parallax_rad=par)
    assert abs(s_wide - base) < 1e-6 * base
    assert abs(s_all - base) > 0.05 * base
    # fewer than 4 points pass: all points are used (no NaN)
    assert math.isfinite(nadir_quantile_scale(mm, nn, R, t / tn, own, nbr, 0.2,
                                              min_parallax_rad=1.0))
