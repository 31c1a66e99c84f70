"""QuEst minimal solver: known answers, agreement with PoseLib's 5-point, edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from agent.vision import quest
from bench import synthetic


def _samples(seed: int, count: int, **gen) -> tuple[np.ndarray, np.ndarray, list]:
    rng = np.random.default_rng(seed)
    probs = [synthetic.make_problem(rng, 5, **gen) for _ in range(count)]
    m = np.array([synthetic.to_rays(p.x1, p.K1) for p in probs])
    n = np.array([synthetic.to_rays(p.x2, p.K2) for p in probs])
    return m, n, probs


def _best_errors(R: np.ndarray, t: np.ndarray, sample: np.ndarray, probs: list
                 ) -> tuple[np.ndarray, np.ndarray]:
    rot, tdir = [], []
    for b, p in enumerate(probs):
        idx = np.nonzero(sample == b)[0]
        if len(idx) == 0:
            rot.append(180.0)
            tdir.append(180.0)
            continue
        e = [synthetic.rotation_error_deg(R[i], p.R) for i in idx]
        k = idx[int(np.argmin(e))]
        rot.append(min(e))
        tdir.append(synthetic.tdir_error_deg(t[k], p.t))
    return np.array(rot), np.array(tdir)


@pytest.mark.parametrize("scene", ["random", "planar", "forward"])
def test_noise_free_known_answer(scene: str) -> None:
    m, n, probs = _samples(1, 60, scene=scene, max_rot_deg=60.0)
    c = quest.solve_batch(m, n)
    ok = c.cheiral
    rot, tdir = _best_errors(c.R[ok], c.t[ok], c.sample[ok], probs)
    assert np.quantile(rot, 0.99) < 1e-5
    assert np.quantile(tdir, 0.99) < 1e-4
    assert not np.any(c.degenerate)


def test_compiled_path_matches_reference() -> None:
    m, n, probs = _samples(2, 40, noise_px=0.5)
    R, t, s = quest.hypotheses(m, n)
    c = quest.solve_batch(m, n)
    ok = c.cheiral
    assert len(R) == int(ok.sum())
    diffs = []
    for b in range(len(probs)):
        ref = c.R[ok & (c.sample == b)]
        for Rf in R[s == b]:
            diffs.append(min(synthetic.rotation_error_deg(Rf, Rr) for Rr in ref))
    # Different null bases: identical up to the conditioning of near-double eigenvalues.
    assert np.median(diffs) < 1e-8 and np.max(diffs) < 1e-2
    m0, n0, probs0 = _samples(3, 40)
    R, t, s = quest.hypotheses(m0, n0)
    rot, tdir = _best_errors(R, t, s, probs0)
    assert np.max(rot) < 1e-5 and np.max(tdir) < 1e-4


def test_bearings_any_scale() -> None:
    m, n, probs = _samples(4, 20)
    scale = np.random.default_rng(0).uniform(0.1, 10.0, size=m.shape[:2])[:, :, None]
    c = quest.solve_batch(m * scale, n / scale)
    rot, _ = _best_errors(c.R[c.cheiral], c.t[c.cheiral], c.sample[c.cheiral], probs)
    assert np.max(rot) < 1e-5


def _essential(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    return E / np.linalg.norm(E)


def test_real_solutions_equal_poselib_5pt() -> None:
    poselib = pytest.importorskip("poselib")
    m, n, _ = _samples(5, 40, noise_px=1.0)
    c = quest.solve_batch(m, n, keep_complex=False)
    for b in range(len(m)):
        b1 = m[b] / np.linalg.norm(m[b], axis=1, keepdims=True)
        b2 = n[b] / np.linalg.norm(n[b], axis=1, keepdims=True)
        Es = [E / np.linalg.norm(E) for E in poselib.essential_matrix_5pt(b1, b2)]
        ours = [_essential(c.R[i], c.t[i]) for i in np.nonzero(c.sample == b)[0]]
        for E in Es:
            d = min(min(np.linalg.norm(E - Q), np.linalg.norm(E + Q)) for Q in ours)
            assert d < 1e-5, (b, d)
        # Every real QuEst solution is one of the 5-point solutions as well.
        for Q in ours:
            d = min(min(np.linalg.norm(E - Q), np.linalg.norm(E + Q)) for E in Es)
            assert d < 1e-5, (b, d)


def test_complex_real_parts_reduce_failures_under_noise() -> None:
    rng = np.random.default_rng(6)
    probs = [synthetic.make_problem(rng, 10, noise_px=1.0) for _ in range(300)]
    m = np.array([synthetic.to_rays(p.x1, p.K1) for p in probs])
    n = np.array([synthetic.to_rays(p.x2, p.K2) for p in probs])
    fails = {}
    for keep, polish in ((False, 0), (True, 0), (True, quest.POLISH_ITERATIONS)):
        c = quest.solve_batch(m[:, :5], n[:, :5], keep_complex=keep, polish_iterations=polish)
        bad = 0
        for b, p in enumerate(probs):
            idx = np.nonzero((c.sample == b) & c.cheiral)[0]
            if len(idx) == 0:
                bad += 1
                continue
            e2 = synthetic.sampson_sq(c.R[idx], c.t[idx], m[b, 5:], n[b, 5:], False).sum(1)
            k = idx[int(np.argmin(e2))]
            bad += synthetic.is_failure(*synthetic.pose_errors(c.R[k], c.t[k], p))
        fails[(keep, polish)] = bad
    assert fails[(True, 0)] < 0.8 * fails[(False, 0)]
    assert fails[(True, quest.POLISH_ITERATIONS)] < fails[(True, 0)]


def test_rotation_near_180_degrees() -> None:
    rng = np.random.default_rng(7)
    for _ in range(10):
        axis = rng.normal(size=3)
        R = synthetic.axis_angle(axis, np.radians(rng.uniform(178.0, 180.0)))
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        X = rng.normal(size=(5, 3)) + np.array([0, 0, 0.0])
        X2 = X @ R.T + t
        # Rays of any sign convention: cheirality for a generic scene needs positive
        # depths, so build rays from the points themselves.
        X = X[(X[:, 2] != 0)]
        m = X / np.linalg.norm(X, axis=1, keepdims=True)
        n = X2 / np.linalg.norm(X2, axis=1, keepdims=True)
        c = quest.solve_batch(m[None], n[None])
        e = min(synthetic.rotation_error_deg(Rc, R) for Rc in c.R[c.cheiral])
        assert e < 1e-4
        Rf, _, _ = quest.hypotheses(m[None], n[None])
        assert min(synthetic.rotation_error_deg(Rc, R) for Rc in Rf) < 1e-4


def test_pure_rotation_is_flagged_degenerate() -> None:
    rng = np.random.default_rng(8)
    R = synthetic.random_rotation(rng, 20.0)
    m = np.column_stack([rng.uniform(-0.5, 0.5, size=(5, 2)), np.ones(5)])
    n = m @ R.T
    c = quest.solve_batch(m[None], n[None])
    assert c.degenerate[0]
    Rr = quest.rotation_only_batch(m[None], n[None])[0]
    assert synthetic.rotation_error_deg(Rr, R) < 1e-8


def test_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError):
        quest.solve_batch(np.zeros((2, 4, 3)), np.zeros((2, 4, 3)))
    with pytest.raises(ValueError):
        quest.solve_batch(np.zeros((2, 5, 3)), np.zeros((3, 5, 3)))


def test_least_squares_fallback_matches_template() -> None:
    # template_pivot_tol=1 rejects every template: all samples take the QR/least-squares
    # route, which must give the same solutions.
    m, n, probs = _samples(9, 30)
    Ra, ta, sa = quest.hypotheses(m, n)
    Rb, tb, sb = quest.hypotheses(m, n, template_pivot_tol=1.0)
    rot_a, _ = _best_errors(Ra, ta, sa, probs)
    rot_b, _ = _best_errors(Rb, tb, sb, probs)
    assert np.max(rot_a) < 1e-5 and np.max(rot_b) < 1e-5
    assert abs(len(Ra) - len(Rb)) <= 2
