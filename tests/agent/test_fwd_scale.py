"""The own-motion scale of a forward view (:func:`agent.vision.scale.motion_scale`): the
neighbour pair's depths (baseline units) against the same points' depths triangulated
over the agent's own motion (metres); and on a rendered sequence with known truth."""

from __future__ import annotations

import math

import numpy as np

from agent.vision.epipolar import triangulate_depths
from agent.vision.scale import motion_scale, parallax_rad
from bench import featurelink as fl


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _scene(seed: int, n: int = 80) -> np.ndarray:
    """Points 50-200 m ahead of a forward camera (cam frame: z forward, y down), on
    uneven ground 40 m below and on trees: no ground model holds."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(50.0, 200.0, n)
    x = rng.uniform(-0.8, 0.8, n) * z
    y = 40.0 + rng.normal(0.0, 3.0, n) - rng.uniform(0.0, 15.0, n) * (rng.random(n) < 0.5)
    return np.column_stack([x, y, z])


def _views(X: np.ndarray, R: np.ndarray, t: np.ndarray, noise: float, rng) -> tuple:
    m = X / X[:, 2:3]
    Y = X @ R.T + t
    n = Y / Y[:, 2:3]
    return m + np.r_[rng.normal(0, noise, (len(m), 2)).T, np.zeros((1, len(m)))].T, \
        n + np.r_[rng.normal(0, noise, (len(n), 2)).T, np.zeros((1, len(n)))].T


def test_motion_scale_recovers_the_baseline_without_a_ground_model() -> None:
    rng = np.random.default_rng(0)
    X_now = _scene(1)  # in the agent's current camera frame
    # neighbour 9 m to the right, 1 m up, yawed 10 deg: X_nbr = R X_now + t, |t| = baseline
    R = _rot_y(math.radians(10.0))
    c_nbr = np.array([9.0, -1.0, 0.5])
    t = -R @ c_nbr
    base = float(np.linalg.norm(t))
    m, n = _views(X_now, R, t, 0.0, rng)
    lam, _ = triangulate_depths(R, t / base, m, n)  # baseline units
    # own motion: 3 m forward and 0.5 m left since the earlier frame (X_now = Rm X_prev + tm)
    Rm = _rot_y(math.radians(-2.0))
    c_prev = np.array([0.5, 0.0, -3.0])  # the earlier camera centre in the current frame
    X_prev = (X_now - c_prev) @ Rm  # = Rm^T (X_now - c_prev)
    tm = X_now[0] - Rm @ X_prev[0]
    mp, mn = _views(X_prev, Rm, tm, 0.0, rng)
    _, mu = triangulate_depths(Rm, tm, mp, mn)  # metres along the current view's rays
    s = motion_scale(lam, mu, parallax_rad(R, m, n), parallax_rad(Rm, mp, mn), 0.0)
    assert abs(s / base - 1) < 1e-9
    # with 0.3 px noise (f = 160) and the distance 2 % off, the scale stays within ~3 %
    m, n = _views(X_now, R, t, 0.3 / 160, rng)
    lam, _ = triangulate_depths(R, t / base, m, n)
    mp, mn = _views(X_prev, Rm, tm, 0.3 / 160, rng)
    _, mu = triangulate_depths(Rm, tm * 1.02, mp, mn)
    s = motion_scale(lam, mu, parallax_rad(R, m, n), parallax_rad(Rm, mp, mn), 2.0 / 160)
    assert abs(s / base - 1) < 0.05


def test_motion_scale_needs_own_motion() -> None:
    # hovering: no parallax over the own motion, no scale (the altitude one stays)
    d = np.full(10, 30.0)
    assert math.isnan(motion_scale(d, d * 3.0, np.full(10, 0.1), np.full(10, 1e-4), 0.01))
    assert math.isnan(motion_scale(d[:3], d[:3], np.ones(3), np.ones(3), 0.0))


def test_rendered_advance_sequence_has_a_motion_scale_near_the_truth() -> None:
    r = fl.run_sequence("advance", "fwd40", fl.MOTION_GAP_FRAMES + 2, 100,
                        fl.BENCH_WORLD_SEEDS[0], [fl.SETTINGS[fl.DEFAULT]])[0]
    mot = r["motion_fix_err_pct"][fl.MOTION_GAP_FRAMES:]
    assert all(math.isinf(e) for e in r["motion_fix_err_pct"][:fl.MOTION_GAP_FRAMES])
    assert any(math.isfinite(e) for e in mot)
    assert min(mot) < 15.0  # % of the distance (the direction error stays in it)
    h = fl.run_sequence("hover", "fwd40", fl.MOTION_GAP_FRAMES + 1, 100,
                        fl.BENCH_WORLD_SEEDS[0], [fl.SETTINGS[fl.DEFAULT]])[0]
    assert all(math.isinf(e) for e in h["motion_fix_err_pct"])  # no own motion: none
