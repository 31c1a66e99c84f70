"""Compiled (numba) loops of the planar model (:mod:`agent.vision.homography`): the scoring
of the ground-similarity prefilter's hypotheses and the robust plane fit.

The random draws stay in :mod:`agent.vision.homography` (numpy's generator), so the
compiled and the numpy reference versions (``bench.synthetic``) see the same samples and
give the same answers (to rounding of the sums). ``cache=True`` like the other kernels.
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

_NB: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}


@nb.njit(**_NB)
def similarity_best(zi: np.ndarray, zj: np.ndarray, tol: np.ndarray, s: np.ndarray
                    ) -> tuple[int, complex, complex]:
    """Best 2-point similarity ``z_i = a z_j + b`` (complex ``(k,)`` ground points of the
    two views, metres) over the index pairs ``s`` ``(S, 2)`` (distinct indices): pairs
    with ``|z_j0 - z_j1| <= 1e-6`` or an implausible scale (``|a|`` outside 0.7-1.4) are
    skipped; the score is the number of points with ``|z_i - (a z_j + b)| < tol``.
    Returns ``(score, a, b)`` of the first best pair, score -1 when no pair qualifies."""
    best = -1
    ba = 0j
    bb = 0j
    k = zi.shape[0]
    tol2 = tol * tol
    for h in range(s.shape[0]):
        p, q = s[h, 0], s[h, 1]
        dz = zj[p] - zj[q]
        if not abs(dz) > 1e-6:
            continue
        a = (zi[p] - zi[q]) / dz
        if not (abs(a) > 0.7 and abs(a) < 1.4):
            continue
        b = zi[p] - a * zj[p]
        c = 0
        for i in range(k):  # |r| < tol as r.re^2 + r.im^2 < tol^2 (no hypot per point)
            r = zi[i] - (a * zj[i] + b)
            if r.real * r.real + r.imag * r.imag < tol2[i]:
                c += 1
        if c > best:
            best, ba, bb = c, a, b
    return best, ba, bb


@nb.njit(**_NB)
def plane_best(P: np.ndarray, nrm: np.ndarray, dd: np.ndarray, thr: float
               ) -> tuple[int, int]:
    """Of the planes ``nrm[h] . X = dd[h]`` (``(H, 3)``, ``(H,)``), the first with the most
    of the points ``P`` ``(N, 3)`` within ``thr``: ``(index, count)``."""
    best, kbest = -1, 0
    for h in range(nrm.shape[0]):
        c = 0
        n0, n1, n2, d = nrm[h, 0], nrm[h, 1], nrm[h, 2], dd[h]
        for i in range(P.shape[0]):
            if abs(P[i, 0] * n0 + P[i, 1] * n1 + P[i, 2] * n2 - d) < thr:
                c += 1
        if c > best:
            best, kbest = c, h
    return kbest, best


@nb.njit(**_NB)
def plane_refit(P: np.ndarray, n: np.ndarray, d: float, down: np.ndarray, thr: float,
                rounds: int) -> tuple[np.ndarray, float]:
    """Least-squares refits of the plane ``n . X = d`` on the points of ``P`` ``(N, 3)``
    within ``thr`` (``rounds`` times, fewer when under 3 points remain): the normal is the
    least singular direction of the centred inliers, turned towards ``down``."""
    n = n.copy()
    for _ in range(rounds):
        N = P.shape[0]
        inl = np.empty(N, dtype=np.bool_)
        cnt = 0
        for i in range(N):
            inl[i] = abs(P[i, 0] * n[0] + P[i, 1] * n[1] + P[i, 2] * n[2] - d) < thr
            cnt += inl[i]
        if cnt < 3:
            break
        Q = P[inl]
        c = np.empty(3)
        for a in range(3):
            c[a] = np.mean(Q[:, a])
        _, _, vt = np.linalg.svd(Q - c, full_matrices=False)
        v = vt[2].copy()
        if not v[0] * down[0] + v[1] * down[1] + v[2] * down[2] > 0:
            v = -v
        n = v
        d = n[0] * c[0] + n[1] * c[1] + n[2] * c[2]
    return n, d
