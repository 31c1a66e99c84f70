"""Compiled (numba) kernels of the gravity-aware (upright) model (:mod:`agent.vision.upright`):
the refinement's residuals and its whole staged Levenberg-Marquardt loop.

The loop is the numpy reference (``bench.synthetic.upright_refine_reference``) step for
step: the same forward-difference Jacobian, the same damping schedule, the same stage
thresholds and stopping tests, so that results agree to rounding (dot products and the 5x5
solve may sum in another order). Compiled with ``cache=True`` like the other kernels.

Parameters ``x`` ``(5,)``: yaw (rad), tilt rotation vector (a, b, 0) (rad), azimuth and
elevation (rad) of the neighbour's direction in the own horizontal frame H_i (z down).
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

from agent.vision.ransac_kernels import _essential, _rodrigues

_NB: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}

#: forward-difference step of every parameter of the refinement (rad)
FD_STEP = 1e-6


@nb.njit(**_NB)
def upright_residuals(X: np.ndarray, T0: np.ndarray, Ai: np.ndarray, Aj: np.ndarray,
                      m: np.ndarray, n: np.ndarray, scale: float, sigma_tilt: float,
                      z0: float, sz: float) -> np.ndarray:
    """Residuals of the gravity-aware refinement (see
    :func:`agent.vision.upright.upright_refine`) for a batch of parameter vectors.

    ``X`` ``(H, 5)`` (module docstring). ``Q = Rz(yaw) exp([a, b, 0]x) T0`` maps H_i to
    H_j; ``Ai``/``Aj`` are the cameras' axes in H_i / H_j; rays ``m``, ``n`` ``(N, 3)``.
    Returns ``(H, N + 3)``: the signed Sampson errors (normalised units) times ``scale``,
    then ``Q[2, 0] / sigma_tilt``, ``Q[2, 1] / sigma_tilt`` and ``(p_z - z0) / sz``.
    """
    H = X.shape[0]
    N = m.shape[0]
    out = np.empty((H, N + 3))
    w = np.zeros(3)
    for h in range(H):
        c, s = math.cos(X[h, 0]), math.sin(X[h, 0])
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        w[0] = X[h, 1]
        w[1] = X[h, 2]
        Q = Rz @ _rodrigues(w) @ T0
        cb = math.cos(X[h, 4])
        p = np.array([cb * math.cos(X[h, 3]), cb * math.sin(X[h, 3]), math.sin(X[h, 4])])
        tau = -(Q @ p)
        E = Aj.T @ _essential(Q, tau) @ Ai
        for i in range(N):
            g0 = E[0, 0] * m[i, 0] + E[0, 1] * m[i, 1] + E[0, 2] * m[i, 2]
            g1 = E[1, 0] * m[i, 0] + E[1, 1] * m[i, 1] + E[1, 2] * m[i, 2]
            g2 = E[2, 0] * m[i, 0] + E[2, 1] * m[i, 1] + E[2, 2] * m[i, 2]
            k0 = E[0, 0] * n[i, 0] + E[1, 0] * n[i, 1] + E[2, 0] * n[i, 2]
            k1 = E[0, 1] * n[i, 0] + E[1, 1] * n[i, 1] + E[2, 1] * n[i, 2]
            num = n[i, 0] * g0 + n[i, 1] * g1 + n[i, 2] * g2
            den = g0 * g0 + g1 * g1 + k0 * k0 + k1 * k1
            out[h, i] = num / math.sqrt(max(den, 1e-30)) * scale
        out[h, N] = Q[2, 0] / sigma_tilt
        out[h, N + 1] = Q[2, 1] / sigma_tilt
        out[h, N + 2] = (p[2] - z0) / sz
    return out


@nb.njit(**_NB)
def _probe(x: np.ndarray) -> np.ndarray:
    """``(6, 5)``: ``x`` and ``x`` with each parameter moved by :data:`FD_STEP`."""
    X = np.empty((6, 5))
    for k in range(6):
        for j in range(5):
            X[k, j] = x[j]
    for j in range(5):
        X[j + 1, j] = x[j] + FD_STEP
    return X


@nb.njit(**_NB)
def _normal(rr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(J^T J (5, 5), J^T r (5,))`` of the forward-difference Jacobian of the residuals
    ``rr`` ``(6, M)`` (row 0 at ``x``, row ``k + 1`` with parameter ``k`` moved); the
    products through BLAS, as numpy's ``@`` does."""
    M = rr.shape[1]
    Jt = np.empty((5, M))
    for k in range(5):
        for i in range(M):
            Jt[k, i] = (rr[k + 1, i] - rr[0, i]) / FD_STEP
    return np.dot(Jt, Jt.T), np.dot(Jt, np.ascontiguousarray(rr[0]))


@nb.njit(**_NB)
def _sumsq(r: np.ndarray) -> float:
    """``r @ r`` (BLAS, as numpy's)."""
    return np.dot(r, r)


@nb.njit(**_NB)
def upright_lm(x0: np.ndarray, T0: np.ndarray, Ai: np.ndarray, Aj: np.ndarray,
               m: np.ndarray, n: np.ndarray, f: float, thresholds: np.ndarray,
               sigma_tilt: float, z0: float, sz: float, iterations: int
               ) -> tuple[bool, np.ndarray, np.ndarray, float, float, np.ndarray]:
    """The staged refinement of :func:`agent.vision.upright.upright_refine` from ``x0``.

    For each threshold (px) of ``thresholds``: the matches within ``max(thr, 2.5 spread)``
    of the current model (``spread`` = 1.4826 x the median error of the previous stage's
    inliers), then up to ``iterations`` Levenberg-Marquardt steps (4 damping tries each) on
    their Sampson errors in units of ``sig = max(spread, 0.3 thr, 1e-3)`` px plus the
    priors. Rays ``m``, ``n`` ``(N, 3)``, focal ``f`` (px).

    Returns ``(ok, x (5,), inliers (N,) bool, sig, spread, J^T J (5, 5))``, the last at the
    final ``x`` on the last inliers with residuals in units of ``max(spread, 1e-3)`` px
    (the Gauss-Newton information); ``ok`` False when a stage keeps fewer than 6 matches.
    """
    N = m.shape[0]
    x = x0.copy()
    inl = np.zeros(N, dtype=np.bool_)
    sig = 0.0
    spread = 0.0
    xx = np.empty((1, 5))
    for thr in thresholds:
        xx[0] = x
        err = np.abs(upright_residuals(xx, T0, Ai, Aj, m, n, f / 1.0, sigma_tilt, z0,
                                       sz)[0, :N])
        lim = max(thr, 2.5 * spread)
        inl = err < lim
        if inl.sum() < 6:
            return False, x, inl, sig, spread, np.zeros((5, 5))
        mm = m[inl]
        nn = n[inl]
        spread = 1.4826 * np.median(err[inl])
        sig = max(spread, 0.3 * thr, 1e-3)
        lam = 1e-3
        xx[0] = x
        cost = _sumsq(upright_residuals(xx, T0, Ai, Aj, mm, nn, f / sig, sigma_tilt, z0,
                                        sz)[0])
        for _ in range(iterations):
            rr = upright_residuals(_probe(x), T0, Ai, Aj, mm, nn, f / sig, sigma_tilt, z0, sz)
            A, g = _normal(rr)
            improved = False
            gain = 0.0
            dx = np.zeros(5)
            for _try in range(4):
                D = A.copy()
                for k in range(5):
                    D[k, k] += lam * (A[k, k] + 1e-12)
                dx = np.linalg.solve(D, -g)
                xx[0] = x + dx
                c_new = _sumsq(upright_residuals(xx, T0, Ai, Aj, mm, nn, f / sig, sigma_tilt,
                                                 z0, sz)[0])
                if c_new < cost:
                    gain = cost - c_new
                    x = x + dx
                    cost = c_new
                    lam *= 0.3
                    improved = True
                    break
                lam *= 10.0
            if not improved or gain < 1e-6 * cost or np.max(np.abs(dx)) < 1e-9:
                break
    rr = upright_residuals(_probe(x), T0, Ai, Aj, m[inl], n[inl], f / max(spread, 1e-3),
                           sigma_tilt, z0, sz)
    A, _ = _normal(rr)
    return True, x, inl, sig, spread, A


@nb.njit(**_NB)
def upright_score(th: np.ndarray, owner: np.ndarray, samples: np.ndarray, u: np.ndarray,
                  v: np.ndarray, m: np.ndarray, n: np.ndarray, Ai: np.ndarray,
                  Aj: np.ndarray, f: float, threshold_px: float
                  ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The upright hypotheses scored on all matches (the scoring of
    ``agent.vision.upright._upright_chunk``; the numpy reference is
    ``bench.synthetic.upright_chunk_reference``).

    Hypothesis ``h``: yaw ``th[h]`` (rad) between the horizontal frames from sample
    ``owner[h]`` of ``samples`` ``(S, 3)``, ``t`` from that sample's first two matches.
    ``u``, ``v`` ``(N, 3)``: the rays in the horizontal frames, ``m``, ``n`` in the
    cameras (``Ai``, ``Aj``: camera axes in H_i, H_j). Sampson errors (px, focal ``f``)
    below ``threshold_px`` count when the point is in front of both cameras for ``t`` (or
    for ``-t``, whichever holds more). Returns ``(count, inlier mask (N,), R (3, 3),
    t (3,))`` of the first hypothesis with the most (camera frames, ``X_cj = R X_ci +
    t``); count -1 when no hypothesis has a usable ``t``."""
    N = u.shape[0]
    nh = th.shape[0]
    th_list = th
    ow_list = owner
    best = -1
    best_mask = np.zeros(N, dtype=np.bool_)
    best_R = np.zeros((3, 3))
    best_t = np.zeros(3)
    vv = np.empty(N)
    for i in range(N):
        vv[i] = v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2]
    Q = np.zeros((3, 3))
    Q[2, 2] = 1.0
    pos = np.empty(N, dtype=np.bool_)
    neg = np.empty(N, dtype=np.bool_)
    for h in range(nh):
        c, s_ = math.cos(th_list[h]), math.sin(th_list[h])
        Q[0, 0], Q[0, 1], Q[1, 0], Q[1, 1] = c, -s_, s_, c
        k0, k1 = samples[ow_list[h], 0], samples[ow_list[h], 1]
        a0 = np.array([c * u[k0, 0] - s_ * u[k0, 1], s_ * u[k0, 0] + c * u[k0, 1], u[k0, 2]])
        a1 = np.array([c * u[k1, 0] - s_ * u[k1, 1], s_ * u[k1, 0] + c * u[k1, 1], u[k1, 2]])
        ck0 = np.array([a0[1] * v[k0, 2] - a0[2] * v[k0, 1], a0[2] * v[k0, 0] - a0[0] * v[k0, 2],
                        a0[0] * v[k0, 1] - a0[1] * v[k0, 0]])
        ck1 = np.array([a1[1] * v[k1, 2] - a1[2] * v[k1, 1], a1[2] * v[k1, 0] - a1[0] * v[k1, 2],
                        a1[0] * v[k1, 1] - a1[1] * v[k1, 0]])
        t = np.array([ck0[1] * ck1[2] - ck0[2] * ck1[1], ck0[2] * ck1[0] - ck0[0] * ck1[2],
                      ck0[0] * ck1[1] - ck0[1] * ck1[0]])
        tn = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
        if not tn > 1e-12:
            continue
        t = t / tn
        tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        E = _mm3(_mm3(Aj.T.copy(), _mm3(tx, Q)), Ai)
        cp = 0
        cn = 0
        for i in range(N):
            g0 = E[0, 0] * m[i, 0] + E[0, 1] * m[i, 1] + E[0, 2] * m[i, 2]
            g1 = E[1, 0] * m[i, 0] + E[1, 1] * m[i, 1] + E[1, 2] * m[i, 2]
            g2 = E[2, 0] * m[i, 0] + E[2, 1] * m[i, 1] + E[2, 2] * m[i, 2]
            e0 = n[i, 0] * E[0, 0] + n[i, 1] * E[1, 0] + n[i, 2] * E[2, 0]
            e1 = n[i, 0] * E[0, 1] + n[i, 1] * E[1, 1] + n[i, 2] * E[2, 1]
            num = g0 * n[i, 0] + g1 * n[i, 1] + g2 * n[i, 2]
            den = g0 ** 2 + g1 ** 2 + e0 ** 2 + e1 ** 2
            err = abs(num) / math.sqrt(max(den, 1e-30)) * f
            pos[i] = False
            neg[i] = False
            if not err < threshold_px:
                continue
            ah0 = u[i, 0] * Q[0, 0] + u[i, 1] * Q[0, 1] + u[i, 2] * Q[0, 2]
            ah1 = u[i, 0] * Q[1, 0] + u[i, 1] * Q[1, 1] + u[i, 2] * Q[1, 2]
            ah2 = u[i, 0] * Q[2, 0] + u[i, 1] * Q[2, 1] + u[i, 2] * Q[2, 2]
            aa = ah0 * ah0 + ah1 * ah1 + ah2 * ah2
            av = ah0 * v[i, 0] + ah1 * v[i, 1] + ah2 * v[i, 2]
            at = ah0 * t[0] + ah1 * t[1] + ah2 * t[2]
            vt = v[i, 0] * t[0] + v[i, 1] * t[1] + v[i, 2] * t[2]
            det = aa * vv[i] - av * av
            if not abs(det) > 1e-15:
                continue
            lam = (av * vt - at * vv[i]) / det
            mu = (aa * vt - av * at) / det
            if lam > 0 and mu > 0:
                pos[i] = True
                cp += 1
            elif lam < 0 and mu < 0:
                neg[i] = True
                cn += 1
        cnt = max(cp, cn)
        if cnt > best:
            best = cnt
            flip = cn > cp
            best_mask[:] = neg if flip else pos
            best_R = _mm3(_mm3(Aj.T.copy(), Q), Ai)
            tt = -t if flip else t
            best_t = np.array([Aj[0, 0] * tt[0] + Aj[1, 0] * tt[1] + Aj[2, 0] * tt[2],
                               Aj[0, 1] * tt[0] + Aj[1, 1] * tt[1] + Aj[2, 1] * tt[2],
                               Aj[0, 2] * tt[0] + Aj[1, 2] * tt[1] + Aj[2, 2] * tt[2]])
    return best, best_mask, best_R, best_t


@nb.njit(**_NB)
def _mm3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """3x3 product in plain loops."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C
