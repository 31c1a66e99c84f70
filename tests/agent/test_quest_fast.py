"""Fast QuEst path (eigenvalues only + back-substitution) against the reference solver."""

from __future__ import annotations

import numpy as np
import pytest

from agent.vision import eigen_kernels, quest
from bench import synthetic


def _rays(seed: int, count: int, **gen) -> tuple[np.ndarray, np.ndarray, list]:
    rng = np.random.default_rng(seed)
    probs = [synthetic.make_problem(rng, 5, **gen) for _ in range(count)]
    m = np.array([synthetic.to_rays(p.x1, p.K1) for p in probs])
    n = np.array([synthetic.to_rays(p.x2, p.K2) for p in probs])
    return m, n, probs


@pytest.mark.parametrize("gauss", [True, False])
def test_compiled_eigenvalues_match_lapack(gauss: bool) -> None:
    rng = np.random.default_rng(0)
    h = np.empty((20, 20))
    wr, wi, v = np.empty(20), np.empty(20), np.empty(20)
    for _ in range(100):
        # badly scaled rows, as action matrices are
        a = rng.normal(size=(20, 20)) * np.exp(2.0 * rng.normal(size=(20, 1)))
        assert eigen_kernels.eigenvalues(a, h, wr, wi, v, gauss)
        ours = wr + 1j * wi
        ref = np.linalg.eigvals(a)
        for e in ours:
            assert np.min(np.abs(ref - e)) <= 1e-10 * max(1.0, abs(e))
        # conjugate pairs: as many positive as negative imaginary parts
        assert np.sum(wi > 0) == np.sum(wi < 0)


def test_null_vector_real_and_complex() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(10, 10))
    perm = np.empty(10, dtype=np.int64)
    for lam in np.linalg.eigvals(a):
        real = abs(lam.imag) == 0.0
        M = (a - (lam.real if real else lam) * np.eye(10)).astype(
            np.float64 if real else np.complex128)
        x = np.empty(10, dtype=M.dtype)
        ind = eigen_kernels.null_vector(M.copy(), x, perm)
        assert ind < 1e-10
        r = (a - lam * np.eye(10)) @ x
        assert np.linalg.norm(r) <= 1e-10 * np.linalg.norm(x) * np.linalg.norm(a)


def _match(R_fast: np.ndarray, s_fast: np.ndarray, R_ref: np.ndarray, s_ref: np.ndarray,
           count: int) -> tuple[np.ndarray, int]:
    """Distance of every fast rotation to the nearest reference one of its sample, and
    how many reference rotations have no fast one within 1e-4."""
    d, missing = [], 0
    for b in range(count):
        ref, fast = R_ref[s_ref == b], R_fast[s_fast == b]
        for Rf in fast:
            d.append(min(np.linalg.norm(Rf - Rr) for Rr in ref) if len(ref) else np.inf)
        for Rr in ref:
            if not len(fast) or min(np.linalg.norm(Rf - Rr) for Rf in fast) > 1e-4:
                missing += 1
    return np.array(d), missing


@pytest.mark.parametrize(("scene", "gen"), [
    ("random", {}), ("random_1px", {"noise_px": 1.0}), ("planar", {"scene": "planar"}),
    ("forward", {"scene": "forward"}), ("large_rotation", {"max_rot_deg": 60.0}),
])
def test_same_real_solutions_as_reference(scene: str, gen: dict) -> None:
    m, n, probs = _rays(11, 120, **gen)
    c = quest.solve_batch(m, n, keep_complex=False, twisted=False, polish_iterations=0)
    ok = c.cheiral
    R, _, s = quest.hypotheses(m, n, keep_complex=False, twisted=False, polish_iterations=0)
    d, missing = _match(R, s, c.R[ok], c.sample[ok], len(m))
    # Every real solution of one is a real solution of the other (near-double roots,
    # seen in planar scenes, are ill-conditioned in both: ~1e-5) ...
    assert missing == 0 and len(d) == int(ok.sum())
    assert np.max(d) < 1e-3, scene
    assert np.median(d) < 1e-9, scene
    if "noise_px" in gen:
        return
    # ... and the true solution, wherever the reference has it to 1e-10, is the same to
    # 1e-9 in the fast path (elsewhere the reference is the less exact of the two).
    for b, p in enumerate(probs):
        ref = c.R[ok & (c.sample == b)]
        k = int(np.argmin([np.linalg.norm(Rr - p.R) for Rr in ref]))
        if np.linalg.norm(ref[k] - p.R) < 1e-10:
            assert min(np.linalg.norm(Rf - ref[k]) for Rf in R[s == b]) < 1e-9, (scene, b)


def test_fast_solutions_at_least_as_exact_as_reference() -> None:
    m, n, probs = _rays(12, 200)
    c = quest.solve_batch(m, n, keep_complex=False, twisted=False, polish_iterations=0)
    R, _, s = quest.hypotheses(m, n, keep_complex=False, twisted=False, polish_iterations=0)
    ef, er = [], []
    for b, p in enumerate(probs):
        ef.append(min(np.linalg.norm(Rf - p.R) for Rf in R[s == b]))
        er.append(min(np.linalg.norm(Rr - p.R) for Rr in c.R[(c.sample == b) & c.cheiral]))
    ef_a, er_a = np.array(ef), np.array(er)
    assert np.median(ef_a) <= np.median(er_a) and np.median(ef_a) < 1e-11
    assert np.quantile(ef_a, 0.95) < 1e-9 and np.mean(ef_a <= er_a) > 0.7


def test_complex_candidates_match_reference() -> None:
    m, n, probs = _rays(13, 60, noise_px=1.0)
    c = quest.solve_batch(m, n, polish_iterations=0)
    ok = c.cheiral
    R, _, s = quest.hypotheses(m, n, polish_iterations=0)
    d, _ = _match(R, s, c.R[ok], c.sample[ok], len(m))
    assert len(R) == int(ok.sum())
    assert np.median(d) < 1e-9 and np.quantile(d, 0.95) < 1e-6


def test_twisted_real_off_only_drops_duplicates() -> None:
    m, n, _ = _rays(14, 60, noise_px=0.5)
    Ra, _, sa = quest.hypotheses(m, n, keep_complex=False, polish_iterations=0)
    Rb, _, sb = quest.hypotheses(m, n, keep_complex=False, polish_iterations=0,
                                 twisted_real=False)
    assert len(Rb) < len(Ra)
    d, missing = _match(Ra, sa, Rb, sb, len(m))
    assert missing == 0 and np.max(d) < 1e-3
