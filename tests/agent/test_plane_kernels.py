"""The compiled loops of the planar model (agent.vision.plane_kernels, through
agent.vision.homography) against their numpy references (bench.synthetic): the same
similarity prefilter and the same robust plane on downward views with outliers, relief,
too few points and no plausible sample."""

from __future__ import annotations

import numpy as np

from agent.vision.homography import fit_plane, planar_prefilter
from agent.vision.view import down_in_camera
from bench.synthetic import fit_plane_reference, planar_prefilter_reference
from tests.agent.test_neighbour_pose_down import _scene


def test_planar_prefilter_matches_the_numpy_reference() -> None:
    found = 0
    for seed in range(30):
        x1, x2, own, nbr = _scene(seed, n_true=10 + seed, n_out=20 + 3 * seed)[:4]
        for iterations in (200, 800, 3):
            a = planar_prefilter(x1, x2, own, nbr, iterations=iterations,
                                 rng=np.random.default_rng(seed))
            b = planar_prefilter_reference(x1, x2, own, nbr, iterations=iterations,
                                           rng=np.random.default_rng(seed))
            assert (a is None) == (b is None), (seed, iterations)
            if a is None or b is None:
                continue
            found += 1
            assert np.array_equal(a.inliers, b.inliers)
            assert abs(a.a - b.a) < 1e-12 and abs(a.b - b.b) < 1e-9
            fin = np.isfinite(b.residual)
            assert np.array_equal(fin, np.isfinite(a.residual))
            assert np.allclose(a.residual[fin], b.residual[fin], rtol=1e-12, atol=1e-12)
    assert found >= 40
    x1, x2, own, nbr = _scene(0)[:4]  # fewer than 6 ground rays
    assert planar_prefilter(x1[:5], x2[:5], own, nbr) is None
    assert planar_prefilter_reference(x1[:5], x2[:5], own, nbr) is None


def test_fit_plane_matches_the_numpy_reference() -> None:
    rng = np.random.default_rng(3)
    found = 0
    for case in range(40):
        _, _, own, _ = _scene(case)[:4]
        down = down_in_camera(own)
        n_pts = (5, 12, 80, 300)[case % 4]
        # ground 20 m below with relief, some points off the plane (trees), in cam i
        P = np.column_stack([rng.uniform(-15, 15, n_pts), rng.uniform(-15, 15, n_pts),
                             20.0 + rng.normal(0.0, 0.05 * (case % 3), n_pts)])
        P[: n_pts // 4, 2] -= rng.uniform(2.0, 8.0, n_pts // 4)
        P = P @ own.R_H_cam()  # level frame -> camera frame
        a = fit_plane(P, down, np.random.default_rng(case))
        b = fit_plane_reference(P, down, np.random.default_rng(case))
        assert (a is None) == (b is None), case
        if a is None or b is None:
            continue
        found += 1
        assert np.allclose(a[0], b[0], rtol=0, atol=1e-12)
        assert abs(a[1] - b[1]) < 1e-9
        assert np.array_equal(a[2], b[2])
    assert found >= 25
