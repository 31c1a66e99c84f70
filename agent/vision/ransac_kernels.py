"""Compiled (numba) inner loops of the relative-pose LO-RANSAC.

Pure functions on float64 arrays, compiled with ``cache=True`` so a process loads the
machine code from the cache instead of compiling (numba keeps the cache next to this file
or, if that is not writable, in the user cache directory; ``NUMBA_CACHE_DIR`` overrides).

Rays: ``(N, 3)``; ``spherical`` selects unit-bearing (tangent-plane) Sampson errors instead
of the normalised-image-plane ones (rays ``[x, y, 1]``). Pose: ``X2 = R X1 + t``, t unit.
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

_NB: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}


@nb.njit(**_NB)
def _essential(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    E = np.empty((3, 3))
    for j in range(3):
        E[0, j] = t[1] * R[2, j] - t[2] * R[1, j]
        E[1, j] = t[2] * R[0, j] - t[0] * R[2, j]
        E[2, j] = t[0] * R[1, j] - t[1] * R[0, j]
    return E


@nb.njit(**_NB)
def _sampson_sq_point(E: np.ndarray, m: np.ndarray, n: np.ndarray, i: int,
                      spherical: bool) -> float:
    m0, m1, m2 = m[i, 0], m[i, 1], m[i, 2]
    n0, n1, n2 = n[i, 0], n[i, 1], n[i, 2]
    g0 = E[0, 0] * m0 + E[0, 1] * m1 + E[0, 2] * m2
    g1 = E[1, 0] * m0 + E[1, 1] * m1 + E[1, 2] * m2
    g2 = E[2, 0] * m0 + E[2, 1] * m1 + E[2, 2] * m2
    h0 = E[0, 0] * n0 + E[1, 0] * n1 + E[2, 0] * n2
    h1 = E[0, 1] * n0 + E[1, 1] * n1 + E[2, 1] * n2
    h2 = E[0, 2] * n0 + E[1, 2] * n1 + E[2, 2] * n2
    f = n0 * g0 + n1 * g1 + n2 * g2
    if spherical:
        d = g0 * g0 + g1 * g1 + g2 * g2 + h0 * h0 + h1 * h1 + h2 * h2 - 2.0 * f * f
    else:
        d = g0 * g0 + g1 * g1 + h0 * h0 + h1 * h1
    if d < 1e-300:
        d = 1e-300
    return f * f / d


@nb.njit(**_NB)
def sampson_sq(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray,
               spherical: bool) -> np.ndarray:
    """Squared Sampson errors ``(N,)`` of one pose on rays ``m``, ``n`` ``(N, 3)``."""
    E = _essential(R, t)
    out = np.empty(m.shape[0])
    for i in range(m.shape[0]):
        out[i] = _sampson_sq_point(E, m, n, i, spherical)
    return out


@nb.njit(**_NB)
def msac_costs(Rs: np.ndarray, ts: np.ndarray, m: np.ndarray, n: np.ndarray, th2: float,
               spherical: bool, bailout: float, cheirality: bool) -> np.ndarray:
    """MSAC costs ``(M,)`` = sum_i min(e_i^2, th2) of poses ``(M,3,3)``, ``(M,3)``.

    Scoring of a pose stops (cost set to inf) as soon as its partial cost exceeds
    ``bailout`` (the best cost so far), which cannot change the winner. With
    ``cheirality`` a point within the threshold that triangulates behind a camera counts
    as an outlier.
    """
    M = Rs.shape[0]
    out = np.empty(M)
    for k in range(M):
        R = Rs[k]
        t = ts[k]
        E = _essential(R, t)
        c = 0.0
        for i in range(m.shape[0]):
            e2 = _sampson_sq_point(E, m, n, i, spherical)
            if e2 < th2 and cheirality and not _in_front(R, t, m, n, i):
                e2 = th2
            c += e2 if e2 < th2 else th2
            if c > bailout:
                c = np.inf
                break
        out[k] = c
    return out


@nb.njit(**_NB)
def _depth_terms(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray,
                 i: int) -> tuple[float, float, float]:
    """Least-squares depths of point ``i`` from ``z1 R m_i + t = z2 n_i`` as
    ``(num1, num2, det)``: ``z1 = num1 / det``, ``z2 = num2 / det`` (``det >= 0``)."""
    m0, m1, m2 = m[i, 0], m[i, 1], m[i, 2]
    u0 = R[0, 0] * m0 + R[0, 1] * m1 + R[0, 2] * m2
    u1 = R[1, 0] * m0 + R[1, 1] * m1 + R[1, 2] * m2
    u2 = R[2, 0] * m0 + R[2, 1] * m1 + R[2, 2] * m2
    n0, n1, n2 = n[i, 0], n[i, 1], n[i, 2]
    a11 = u0 * u0 + u1 * u1 + u2 * u2
    a22 = n0 * n0 + n1 * n1 + n2 * n2
    a12 = -(u0 * n0 + u1 * n1 + u2 * n2)
    b1 = -(u0 * t[0] + u1 * t[1] + u2 * t[2])
    b2 = n0 * t[0] + n1 * t[1] + n2 * t[2]
    return a22 * b1 - a12 * b2, a11 * b2 - a12 * b1, a11 * a22 - a12 * a12


@nb.njit(**_NB)
def _in_front(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, i: int) -> bool:
    """True if point ``i`` triangulates (least squares) in front of both cameras."""
    num1, num2, det = _depth_terms(R, t, m, n, i)
    return num1 * det > 0.0 and num2 * det > 0.0


@nb.njit(**_NB)
def msac_cost_one(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, th2: float,
                  spherical: bool, cheirality: bool) -> tuple[float, np.ndarray]:
    """MSAC cost of one pose and its ``(N,)`` effective squared errors (th2 if behind)."""
    E = _essential(R, t)
    e = np.empty(m.shape[0])
    c = 0.0
    for i in range(m.shape[0]):
        e2 = _sampson_sq_point(E, m, n, i, spherical)
        if e2 < th2 and cheirality and not _in_front(R, t, m, n, i):
            e2 = th2
        e[i] = e2
        c += e2 if e2 < th2 else th2
    return c, e


@nb.njit(**_NB)
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


@nb.njit(**_NB)
def _tangent_basis(t: np.ndarray) -> np.ndarray:
    if abs(t[0]) < 0.9:
        a = np.array([1.0, 0.0, 0.0])
    else:
        a = np.array([0.0, 1.0, 0.0])
    b1 = _cross(t, a)
    b1 /= math.sqrt(b1[0] ** 2 + b1[1] ** 2 + b1[2] ** 2)
    b2 = _cross(t, b1)
    out = np.empty((2, 3))
    out[0] = b1
    out[1] = b2
    return out


@nb.njit(**_NB)
def _matmul3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """3x3 product in plain loops (numba's ``@`` calls BLAS, slow at this size)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@nb.njit(**_NB)
def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = math.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + K
    return (np.eye(3) + (math.sin(th) / th) * K
            + ((1.0 - math.cos(th)) / (th * th)) * _matmul3(K, K))


@nb.njit(**_NB)
def _normal_equations(R: np.ndarray, t: np.ndarray, Bt: np.ndarray, m: np.ndarray,
                      n: np.ndarray, mask: np.ndarray, spherical: bool, loss_scale: float
                      ) -> tuple[np.ndarray, np.ndarray, float]:
    """Weighted ``J^T W J`` (5x5), ``J^T W r`` (5,) and the cost on ``mask`` points.

    ``loss_scale == 0``: least squares (cost ``sum r^2``); ``> 0``: Cauchy loss
    ``c^2 log(1 + r^2 / c^2)`` with IRLS weights ``1 / (1 + r^2 / c^2)``; ``< 0``: loss
    truncated at ``|loss_scale|`` (``min(r^2, c^2)``, zero weight beyond).
    """
    H = np.zeros((5, 5))
    g = np.zeros(5)
    cost = 0.0
    dg = np.empty((3, 5))
    dh = np.empty((3, 5))
    df = np.empty(5)
    dd = np.empty(5)
    u = np.empty(3)
    av = np.empty(3)
    gv = np.empty(3)
    hv = np.empty(3)
    sk = np.empty((3, 3))
    t0, t1, t2 = t[0], t[1], t[2]
    for i in range(m.shape[0]):
        if not mask[i]:
            continue
        ni = n[i]
        n0, n1, n2 = ni[0], ni[1], ni[2]
        for r in range(3):
            u[r] = R[r, 0] * m[i, 0] + R[r, 1] * m[i, 1] + R[r, 2] * m[i, 2]
        av[0] = n1 * t2 - n2 * t1
        av[1] = n2 * t0 - n0 * t2
        av[2] = n0 * t1 - n1 * t0
        gv[0] = t1 * u[2] - t2 * u[1]
        gv[1] = t2 * u[0] - t0 * u[2]
        gv[2] = t0 * u[1] - t1 * u[0]
        for r in range(3):
            hv[r] = R[0, r] * av[0] + R[1, r] * av[1] + R[2, r] * av[2]
        f = n0 * gv[0] + n1 * gv[1] + n2 * gv[2]
        # dg/dw = (t.u) I - u t^T
        tu = t0 * u[0] + t1 * u[1] + t2 * u[2]
        for r in range(3):
            for k in range(3):
                dg[r, k] = (tu if r == k else 0.0) - u[r] * t[k]
        # dh/dw = R^T [a]_x
        sk[0, 0], sk[0, 1], sk[0, 2] = 0.0, -av[2], av[1]
        sk[1, 0], sk[1, 1], sk[1, 2] = av[2], 0.0, -av[0]
        sk[2, 0], sk[2, 1], sk[2, 2] = -av[1], av[0], 0.0
        for r in range(3):
            for k in range(3):
                dh[r, k] = R[0, r] * sk[0, k] + R[1, r] * sk[1, k] + R[2, r] * sk[2, k]
        for j in range(2):
            b0, b1, b2 = Bt[j, 0], Bt[j, 1], Bt[j, 2]
            # dg/ddt_j = b_j x u ; dh/ddt_j = R^T (n x b_j)
            dg[0, 3 + j] = b1 * u[2] - b2 * u[1]
            dg[1, 3 + j] = b2 * u[0] - b0 * u[2]
            dg[2, 3 + j] = b0 * u[1] - b1 * u[0]
            c0 = n1 * b2 - n2 * b1
            c1 = n2 * b0 - n0 * b2
            c2 = n0 * b1 - n1 * b0
            for r in range(3):
                dh[r, 3 + j] = R[0, r] * c0 + R[1, r] * c1 + R[2, r] * c2
        for k in range(5):
            df[k] = ni[0] * dg[0, k] + ni[1] * dg[1, k] + ni[2] * dg[2, k]
        if spherical:
            d = (gv[0] ** 2 + gv[1] ** 2 + gv[2] ** 2 + hv[0] ** 2 + hv[1] ** 2 + hv[2] ** 2
                 - 2.0 * f * f)
            for k in range(5):
                dd[k] = 2.0 * (gv[0] * dg[0, k] + gv[1] * dg[1, k] + gv[2] * dg[2, k]
                               + hv[0] * dh[0, k] + hv[1] * dh[1, k] + hv[2] * dh[2, k]
                               ) - 4.0 * f * df[k]
        else:
            d = gv[0] ** 2 + gv[1] ** 2 + hv[0] ** 2 + hv[1] ** 2
            for k in range(5):
                dd[k] = 2.0 * (gv[0] * dg[0, k] + gv[1] * dg[1, k]
                               + hv[0] * dh[0, k] + hv[1] * dh[1, k])
        if d < 1e-300:
            d = 1e-300
        sd = math.sqrt(d)
        r = f / sd
        c2 = 0.5 * f / (d * sd)
        if loss_scale > 0.0:
            s2 = loss_scale * loss_scale
            cost += s2 * math.log1p(r * r / s2)
            wgt = 1.0 / (1.0 + r * r / s2)
        elif loss_scale < 0.0:
            s2 = loss_scale * loss_scale
            if r * r < s2:
                cost += r * r
                wgt = 1.0
            else:
                cost += s2
                wgt = 0.0
        else:
            cost += r * r
            wgt = 1.0
        for k in range(5):
            jk = df[k] / sd - c2 * dd[k]
            g[k] += wgt * jk * r
            dd[k] = jk  # reuse as the Jacobian row
        for k in range(5):
            for j in range(5):
                H[k, j] += wgt * dd[k] * dd[j]
    return H, g, cost


@nb.njit(**_NB)
def _solve_small(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a small dense system by Gaussian elimination with partial pivoting.

    Returns zeros if the matrix is singular (the LM loop then rejects the step).
    """
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if M[p, k] == 0.0:
            return np.zeros(n)
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            x[k], x[p] = x[p], x[k]
        for i in range(k + 1, n):
            f = M[i, k] / M[k, k]
            for j in range(k, n):
                M[i, j] -= f * M[k, j]
            x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for j in range(k + 1, n):
            acc -= M[k, j] * x[j]
        x[k] = acc / M[k, k]
    return x


@nb.njit(**_NB)
def refine_pose(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray,
                mask: np.ndarray, spherical: bool, iterations: int, loss_scale: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt on the Sampson error of the ``mask`` points, 5-DOF manifold.

    Left rotation increments ``R <- exp([w]_x) R`` and tangent steps of unit ``t``.
    ``loss_scale > 0`` selects a Cauchy loss of that scale (error units), ``< 0`` a loss
    truncated at ``|loss_scale|``.
    Returns ``(R, t, cost)``, cost = (robust) sum of squared Sampson errors on the mask.
    """
    R = R.copy()
    t = t / math.sqrt(t[0] ** 2 + t[1] ** 2 + t[2] ** 2)
    Bt = _tangent_basis(t)
    H, g, cost = _normal_equations(R, t, Bt, m, n, mask, spherical, loss_scale)
    lam = 1e-4
    for _ in range(iterations):
        improved = False
        rel = 0.0
        for _ in range(8):
            A = H.copy()
            for k in range(5):
                A[k, k] += lam * (H[k, k] + 1e-12)
            step = _solve_small(A, g)
            for k in range(5):
                step[k] = -step[k]
            R_new = _matmul3(_rodrigues(step[:3]), R)
            t_new = t + step[3] * Bt[0] + step[4] * Bt[1]
            t_new /= math.sqrt(t_new[0] ** 2 + t_new[1] ** 2 + t_new[2] ** 2)
            Bt_new = _tangent_basis(t_new)
            H_new, g_new, cost_new = _normal_equations(R_new, t_new, Bt_new, m, n, mask,
                                                       spherical, loss_scale)
            if cost_new < cost:
                rel = (cost - cost_new) / max(cost, 1e-300)
                R, t, Bt, H, g, cost = R_new, t_new, Bt_new, H_new, g_new, cost_new
                lam = max(lam * 0.1, 1e-10)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < 1e-10:
            break
    # Rodrigues increments keep R orthonormal to rounding; no re-projection needed.
    return R, t, cost


@nb.njit(**_NB)
def local_optimise(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, th2: float,
                   spherical: bool, rounds: int, lm_iterations: int,
                   inlier_factor: float = 1.0, loss_scale: float = 0.0,
                   cheirality: bool = True
                   ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """LO step: refine on the inliers, re-threshold, repeat while the MSAC cost drops.

    Each round refines on the points with ``e2 < inlier_factor * th2`` (Cauchy loss of
    scale ``loss_scale`` if > 0), then re-scores. Returns ``(R, t, msac_cost, e2)`` with
    ``e2`` the ``(N,)`` squared errors of the result.
    """
    cost, e2 = msac_cost_one(R, t, m, n, th2, spherical, cheirality)
    for _ in range(rounds):
        mask = e2 < inlier_factor * th2
        if mask.sum() < 6:
            break
        R2, t2, _ = refine_pose(R, t, m, n, mask, spherical, lm_iterations, loss_scale)
        c2, e2n = msac_cost_one(R2, t2, m, n, th2, spherical, cheirality)
        if not c2 < cost:
            break
        R, t, cost, e2 = R2, t2, c2, e2n
    return R, t, cost, e2


@nb.njit(**_NB)
def _pose_from_quaternion(q: np.ndarray, ms: np.ndarray, ns: np.ndarray, R: np.ndarray,
                          t: np.ndarray) -> bool:
    """Fill R, t from quaternion q for a 5-ray sample; returns the cheirality verdict."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = w * w + x * x - y * y - z * z
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = w * w - x * x + y * y - z * z
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = w * w - x * x - y * y + z * z
    return translation_cheirality(R, ms, ns, t)


@nb.njit(**_NB)
def smallest_eigvec_sym3(C: np.ndarray, out: np.ndarray) -> None:
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 ``C`` into ``out``.

    Closed-form eigenvalue (trigonometric method), eigenvector as the largest cross
    product of two rows of ``C - lambda I``.
    """
    c00, c01, c02, c11, c12, c22 = C[0, 0], C[0, 1], C[0, 2], C[1, 1], C[1, 2], C[2, 2]
    p1 = c01 * c01 + c02 * c02 + c12 * c12
    q = (c00 + c11 + c22) / 3.0
    p2 = (c00 - q) ** 2 + (c11 - q) ** 2 + (c22 - q) ** 2 + 2.0 * p1
    lam = q
    if p2 > 0.0:
        p = math.sqrt(p2 / 6.0)
        b00, b11, b22 = (c00 - q) / p, (c11 - q) / p, (c22 - q) / p
        b01, b02, b12 = c01 / p, c02 / p, c12 / p
        r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
                   + b02 * (b01 * b12 - b11 * b02))
        r = min(1.0, max(-1.0, r))
        phi = math.acos(r) / 3.0
        lam = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    a00, a11, a22 = c00 - lam, c11 - lam, c22 - lam
    # Cross products of the rows (a00 c01 c02), (c01 a11 c12), (c02 c12 a22).
    x0 = c01 * c12 - c02 * a11
    x1 = c02 * c01 - a00 * c12
    x2 = a00 * a11 - c01 * c01
    y0 = c01 * a22 - c02 * c12
    y1 = c02 * c02 - a00 * a22
    y2 = a00 * c12 - c01 * c02
    z0 = a11 * a22 - c12 * c12
    z1 = c12 * c02 - c01 * a22
    z2 = c01 * c12 - a11 * c02
    nx = x0 * x0 + x1 * x1 + x2 * x2
    ny = y0 * y0 + y1 * y1 + y2 * y2
    nz = z0 * z0 + z1 * z1 + z2 * z2
    if nx >= ny and nx >= nz and nx > 0.0:
        s = 1.0 / math.sqrt(nx)
        out[0], out[1], out[2] = x0 * s, x1 * s, x2 * s
    elif ny >= nz and ny > 0.0:
        s = 1.0 / math.sqrt(ny)
        out[0], out[1], out[2] = y0 * s, y1 * s, y2 * s
    elif nz > 0.0:
        s = 1.0 / math.sqrt(nz)
        out[0], out[1], out[2] = z0 * s, z1 * s, z2 * s
    else:
        # C is a multiple of the identity: every direction is as good.
        out[0], out[1], out[2] = 0.0, 0.0, 1.0


@nb.njit(**_NB)
def translation_cheirality(R: np.ndarray, ms: np.ndarray, ns: np.ndarray,
                           t: np.ndarray) -> bool:
    """Closed-form unit ``t`` (written into ``t``) for rotation R on rays ``(P, 3)``.

    t spans the least-squares null space of ``c_i = R m_i x n_i``; its sign makes most
    depths positive. Returns True if every depth in both views is positive.
    """
    P = ms.shape[0]
    C = np.zeros((3, 3))
    for i in range(P):
        m0, m1, m2 = ms[i, 0], ms[i, 1], ms[i, 2]
        u0 = R[0, 0] * m0 + R[0, 1] * m1 + R[0, 2] * m2
        u1 = R[1, 0] * m0 + R[1, 1] * m1 + R[1, 2] * m2
        u2 = R[2, 0] * m0 + R[2, 1] * m1 + R[2, 2] * m2
        n0, n1, n2 = ns[i, 0], ns[i, 1], ns[i, 2]
        c0 = u1 * n2 - u2 * n1
        c1 = u2 * n0 - u0 * n2
        c2 = u0 * n1 - u1 * n0
        C[0, 0] += c0 * c0
        C[0, 1] += c0 * c1
        C[0, 2] += c0 * c2
        C[1, 1] += c1 * c1
        C[1, 2] += c1 * c2
        C[2, 2] += c2 * c2
    C[1, 0], C[2, 0], C[2, 1] = C[0, 1], C[0, 2], C[1, 2]
    smallest_eigvec_sym3(C, t)
    npos = 0
    nneg = 0
    for i in range(P):
        num1, num2, det = _depth_terms(R, t, ms, ns, i)
        z1 = num1 / det
        z2 = num2 / det
        npos += (z1 > 0) + (z2 > 0)
        nneg += (z1 < 0) + (z2 < 0)
    if npos < nneg:
        t *= -1.0
        npos, nneg = nneg, npos
    return nneg == 0 and npos == 2 * P


@nb.njit(**_NB)
def _emit(Rs: np.ndarray, ts: np.ndarray, si: np.ndarray, k: int, R: np.ndarray,
          t: np.ndarray, cheiral: bool, b: int, twisted: bool, ms: np.ndarray,
          ns: np.ndarray) -> int:
    """Append (R, t) if cheiral and, with ``twisted``, its cheiral twisted pair."""
    if cheiral:
        Rs[k] = R
        ts[k] = t
        si[k] = b
        k += 1
    if twisted:
        T = np.empty((3, 3))
        for r in range(3):
            for c in range(3):
                T[r, c] = 2.0 * t[r] * t[c] - (1.0 if r == c else 0.0)
        R2 = _matmul3(T, R)
        t2 = np.empty(3)
        if translation_cheirality(R2, ms, ns, t2):
            Rs[k] = R2
            ts[k] = t2
            si[k] = b
            k += 1
    return k


@nb.njit(**_NB)
def _read_quaternion(x: np.ndarray, j: int, read: np.ndarray, q: np.ndarray) -> bool:
    """Unit quaternion of vector ``x[j]`` from its read-off group of largest norm."""
    best = -1.0
    for v in range(read.shape[0]):
        s = 0.0
        for c in range(read.shape[1]):
            s += x[j, read[v, c]] ** 2
        if s > best:
            best = s
            for c in range(read.shape[1]):
                q[c] = x[j, read[v, c]]
    if not best > 0.0:
        return False
    q /= math.sqrt(best)
    return True


@nb.njit(**_NB)
def candidates_from_vectors(x: np.ndarray, sample: np.ndarray, ms: np.ndarray, ns: np.ndarray,
                            read: np.ndarray, twisted: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cheiral poses from real solution vectors ``x`` ``(M, D)`` (degree-5 monomials, or
    just the read-off entries).

    The quaternion is read off the group ``v^4 (w, x, y, z)`` of largest norm (``read``
    ``(4, 4)`` column indices into ``x``), then R, t and cheirality on sample
    ``sample[k]`` of unit rays ``ms``, ``ns`` ``(B, 5, 3)``. Where ``twisted`` ``(M,)``
    bool is set the twisted pair ``(2tt^T - I) R`` is tried too. Returns ``(K, 3, 3)`` R,
    ``(K, 3)`` t, ``(K,)`` sample index (cheiral only).
    """
    M = x.shape[0]
    Rs = np.empty((2 * M, 3, 3))
    ts = np.empty((2 * M, 3))
    si = np.empty(2 * M, dtype=np.int64)
    q = np.empty(4)
    R = np.empty((3, 3))
    t = np.empty(3)
    k = 0
    for j in range(M):
        if not _read_quaternion(x, j, read, q):
            continue
        b = sample[j]
        ok = _pose_from_quaternion(q, ms[b], ns[b], R, t)
        k = _emit(Rs, ts, si, k, R, t, ok, b, twisted[j], ms[b], ns[b])
    return Rs[:k].copy(), ts[:k].copy(), si[:k].copy()


@nb.njit(**_NB)
def polished_candidates(x: np.ndarray, sample: np.ndarray, real: np.ndarray,
                        ms: np.ndarray, ns: np.ndarray, read: np.ndarray, twisted: bool,
                        iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polished poses for the complex-eigenvalue vectors (``real[k]`` False) of ``x``.

    The real part of a complex solution is no exact solution; ``iterations`` LM steps on
    the sample's own 5 Sampson errors (unit rays, tangent-plane error) move it to the
    nearest real near-solution. Same outputs as :func:`candidates_from_vectors`.
    """
    M = x.shape[0]
    Rs = np.empty((2 * M, 3, 3))
    ts = np.empty((2 * M, 3))
    si = np.empty(2 * M, dtype=np.int64)
    q = np.empty(4)
    R = np.empty((3, 3))
    t = np.empty(3)
    tp = np.empty(3)
    mask = np.ones(ms.shape[1], dtype=np.bool_)
    k = 0
    for j in range(M):
        if real[j] or not _read_quaternion(x, j, read, q):
            continue
        b = sample[j]
        _pose_from_quaternion(q, ms[b], ns[b], R, t)
        Rp, _, _ = refine_pose(R, t, ms[b], ns[b], mask, True, iterations, 0.0)
        okp = translation_cheirality(Rp, ms[b], ns[b], tp)
        k = _emit(Rs, ts, si, k, Rp, tp, okp, b, twisted, ms[b], ns[b])
    return Rs[:k].copy(), ts[:k].copy(), si[:k].copy()


@nb.njit(**_NB)
def rotation_consistent(ms: np.ndarray, ns: np.ndarray, max_angle: float) -> np.ndarray:
    """``(B,)`` bool: samples of unit rays ``(B, P, 3)`` whose pairwise ray angles agree
    between the views within ``2 max_angle`` (necessary for a rotation-only explanation)."""
    B, P = ms.shape[0], ms.shape[1]
    out = np.zeros(B, dtype=np.bool_)
    for b in range(B):
        m = ms[b]
        n = ns[b]
        ok = True
        for i in range(P):
            for j in range(i + 1, P):
                am = math.acos(min(1.0, max(-1.0, m[i, 0] * m[j, 0] + m[i, 1] * m[j, 1]
                                            + m[i, 2] * m[j, 2])))
                an = math.acos(min(1.0, max(-1.0, n[i, 0] * n[j, 0] + n[i, 1] * n[j, 1]
                                            + n[i, 2] * n[j, 2])))
                if abs(am - an) > 2.0 * max_angle:
                    ok = False
                    break
            if not ok:
                break
        out[b] = ok
    return out


@nb.njit(**_NB)
def _kabsch(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Least-squares rotation ``(3, 3)`` with ``n ~ R m`` for rays ``(P, 3)`` of any scale
    (normalised here), as :func:`agent.vision.quest.rotation_only_batch` computes it."""
    P = m.shape[0]
    h = np.zeros((3, 3))
    for p in range(P):
        mn = math.sqrt(m[p, 0] * m[p, 0] + m[p, 1] * m[p, 1] + m[p, 2] * m[p, 2])
        nn = math.sqrt(n[p, 0] * n[p, 0] + n[p, 1] * n[p, 1] + n[p, 2] * n[p, 2])
        for a in range(3):
            for c in range(3):
                h[a, c] += (n[p, a] / nn) * (m[p, c] / mn)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(_matmul3(u, vt)))
    for a in range(3):
        u[a, 2] *= d
    return _matmul3(u, vt)


@nb.njit(**_NB)
def _ray_angle(R: np.ndarray, m: np.ndarray, n: np.ndarray, p: int) -> float:
    """Angle (rad) between ``R m_p`` and ``n_p``."""
    r0 = R[0, 0] * m[p, 0] + R[0, 1] * m[p, 1] + R[0, 2] * m[p, 2]
    r1 = R[1, 0] * m[p, 0] + R[1, 1] * m[p, 1] + R[1, 2] * m[p, 2]
    r2 = R[2, 0] * m[p, 0] + R[2, 1] * m[p, 1] + R[2, 2] * m[p, 2]
    rn = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    r0, r1, r2 = r0 / rn, r1 / rn, r2 / rn
    nn = math.sqrt(n[p, 0] * n[p, 0] + n[p, 1] * n[p, 1] + n[p, 2] * n[p, 2])
    n0, n1, n2 = n[p, 0] / nn, n[p, 1] / nn, n[p, 2] / nn
    c0 = r1 * n2 - r2 * n1
    c1 = r2 * n0 - r0 * n2
    c2 = r0 * n1 - r1 * n0
    return math.atan2(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), r0 * n0 + r1 * n1 + r2 * n2)


@nb.njit(**_NB)
def rotation_hypotheses(ms: np.ndarray, ns: np.ndarray, max_angle: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-only hypotheses ``(K, 3, 3)``, ``(K, 3)`` of the samples (rays
    ``(B, P, 3)``) that look like a pure rotation (:func:`rotation_consistent`): the Kabsch
    rotation when every ray maps within ``max_angle`` (rad), with the least-squares unit
    ``t`` (smallest eigenvector of ``sum c c^T``, sign by the majority of positive depths)
    of :func:`agent.vision.quest.translation_and_depths`."""
    B, P = ms.shape[0], ms.shape[1]
    cand = rotation_consistent(ms, ns, max_angle)
    Rs = np.empty((B, 3, 3))
    ts = np.empty((B, 3))
    k = 0
    for b in range(B):
        if not cand[b]:
            continue
        m, n = ms[b], ns[b]
        R = _kabsch(m, n)
        worst = 0.0
        for p in range(P):
            worst = max(worst, _ray_angle(R, m, n, p))
        if not worst < max_angle:
            continue
        C = np.zeros((3, 3))
        rm = np.empty((P, 3))
        for p in range(P):
            for a in range(3):
                rm[p, a] = R[a, 0] * m[p, 0] + R[a, 1] * m[p, 1] + R[a, 2] * m[p, 2]
            c = _cross(rm[p], n[p])
            for a in range(3):
                for e in range(3):
                    C[a, e] += c[a] * c[e]
        _, vec = np.linalg.eigh(C)
        t = vec[:, 0].copy()
        npos = 0
        for p in range(P):
            a11 = rm[p, 0] ** 2 + rm[p, 1] ** 2 + rm[p, 2] ** 2
            a22 = n[p, 0] ** 2 + n[p, 1] ** 2 + n[p, 2] ** 2
            a12 = -(rm[p, 0] * n[p, 0] + rm[p, 1] * n[p, 1] + rm[p, 2] * n[p, 2])
            b1 = -(rm[p, 0] * t[0] + rm[p, 1] * t[1] + rm[p, 2] * t[2])
            b2 = n[p, 0] * t[0] + n[p, 1] * t[1] + n[p, 2] * t[2]
            det = a11 * a22 - a12 * a12
            if abs(det) < 1e-300:
                det = 1e-300
            npos += ((a22 * b1 - a12 * b2) / det > 0) + ((a11 * b2 - a12 * b1) / det > 0)
        if npos < P:
            t = -t
        Rs[k] = R
        ts[k] = t
        k += 1
    return Rs[:k].copy(), ts[:k].copy()


@nb.njit(**_NB)
def pure_rotation_median_angle(m: np.ndarray, n: np.ndarray) -> float:
    """Median angle (rad) between ``R m`` and ``n`` under the Kabsch rotation of rays
    ``(P, 3)`` (the pure-rotation test of :mod:`agent.vision.relpose`)."""
    R = _kabsch(m, n)
    a = np.empty(m.shape[0])
    for p in range(m.shape[0]):
        a[p] = _ray_angle(R, m, n, p)
    return np.median(a)


@nb.njit(**_NB)
def spread_ok(r: np.ndarray) -> bool:
    """Some unit ray of ``r`` ``(N, 3)`` (any scale, normalised here) lies more than 1e-9
    from their mean: the rays are not all one direction (the numpy reference:
    ``u = r / |r|``, ``max |u - mean(u)| > 1e-9``)."""
    N = r.shape[0]
    u = np.empty((N, 3))
    mean = np.zeros(3)
    for i in range(N):
        nr = math.sqrt(r[i, 0] * r[i, 0] + r[i, 1] * r[i, 1] + r[i, 2] * r[i, 2])
        for a in range(3):
            u[i, a] = r[i, a] / nr
            mean[a] += u[i, a]
    for a in range(3):
        mean[a] /= N
    worst = 0.0
    for i in range(N):
        d0, d1, d2 = u[i, 0] - mean[0], u[i, 1] - mean[1], u[i, 2] - mean[2]
        d = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if d != d:
            return False  # a zero or non-finite ray: numpy's max is NaN, not > 1e-9
        worst = max(worst, d)
    return worst > 1e-9
