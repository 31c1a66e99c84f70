"""Compiled (numba) small dense eigenvalue kernels for the QuEst fast path.

For the 20x20 action matrices of :mod:`agent.vision.quest` the eigenvalues alone are
computed in compiled code (balancing, Householder reduction to Hessenberg form, Francis
double-shift QR: the EISPACK ``balanc``/``orthes``/``hqr`` algorithms) and each wanted
eigenvector is found afterwards from a small null space (:func:`null_vector`).
LAPACK's ``dgeev`` at this size is dominated by per-call BLAS overhead, and computing all
20 eigenvectors costs more than back-substituting the few that are used.

All functions work in place on float64 / complex128 arrays and allocate nothing large.
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

_NB: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False,
                       "error_model": "numpy"}


@nb.njit(**_NB)
def balance(a: np.ndarray) -> None:
    """Balance the square matrix ``a`` in place by diagonal similarity (powers of 2).

    Row and column norms are equalised so that the eigenvalues of a badly scaled matrix
    are computed to the accuracy its conditioning allows; the eigenvalues are unchanged.
    """
    n = a.shape[0]
    radix = 2.0
    sqrdx = radix * radix
    done = False
    while not done:
        done = True
        for i in range(n):
            r = 0.0
            c = 0.0
            for j in range(n):
                if j != i:
                    c += abs(a[j, i])
                    r += abs(a[i, j])
            if c > 0.0 and r > 0.0:
                g = r / radix
                f = 1.0
                s = c + r
                while c < g:
                    f *= radix
                    c *= sqrdx
                g = r * radix
                while c > g:
                    f /= radix
                    c /= sqrdx
                if (c + r) / f < 0.95 * s:
                    done = False
                    g = 1.0 / f
                    for j in range(n):
                        a[i, j] *= g
                    for j in range(n):
                        a[j, i] *= f


@nb.njit(**_NB)
def hessenberg(a: np.ndarray, v: np.ndarray) -> None:
    """Reduce the square ``a`` (n, n) in place to upper Hessenberg form by Householder
    similarity transforms (entries below the subdiagonal are set to 0). ``v``: (n,)
    scratch."""
    n = a.shape[0]
    for k in range(n - 2):
        alpha = 0.0
        for i in range(k + 1, n):
            alpha += a[i, k] * a[i, k]
        alpha = math.sqrt(alpha)
        if alpha == 0.0:
            continue
        if a[k + 1, k] > 0.0:
            alpha = -alpha
        # v = x - alpha e1, H = I - 2 v v^T / (v^T v)
        vv = 0.0
        for i in range(k + 1, n):
            v[i] = a[i, k]
        v[k + 1] -= alpha
        for i in range(k + 1, n):
            vv += v[i] * v[i]
        if vv == 0.0:
            continue
        beta = 2.0 / vv
        # Left: rows k+1.. of columns k..
        for j in range(k, n):
            s = 0.0
            for i in range(k + 1, n):
                s += v[i] * a[i, j]
            s *= beta
            for i in range(k + 1, n):
                a[i, j] -= s * v[i]
        # Right: columns k+1.. of every row.
        for i in range(n):
            s = 0.0
            for j in range(k + 1, n):
                s += a[i, j] * v[j]
            s *= beta
            for j in range(k + 1, n):
                a[i, j] -= s * v[j]
        for i in range(k + 2, n):
            a[i, k] = 0.0


@nb.njit(**_NB)
def hessenberg_gauss(a: np.ndarray) -> None:
    """Reduce the square ``a`` (n, n) in place to upper Hessenberg form by stabilised
    elementary similarity transforms (Gaussian elimination with pivoting, EISPACK
    ``elmhes``): half the work of :func:`hessenberg`, the same eigenvalues."""
    n = a.shape[0]
    for m in range(1, n - 1):
        x = 0.0
        i = m
        for j in range(m, n):
            if abs(a[j, m - 1]) > abs(x):
                x = a[j, m - 1]
                i = j
        if i != m:
            for j in range(m - 1, n):
                tmp = a[i, j]
                a[i, j] = a[m, j]
                a[m, j] = tmp
            for j in range(n):
                tmp = a[j, i]
                a[j, i] = a[j, m]
                a[j, m] = tmp
        if x != 0.0:
            for i in range(m + 1, n):
                y = a[i, m - 1]
                if y != 0.0:
                    y /= x
                    a[i, m - 1] = 0.0
                    for j in range(m, n):
                        a[i, j] -= y * a[m, j]
                    for j in range(n):
                        a[j, m] += y * a[j, i]


@nb.njit(**_NB)
def hqr(h: np.ndarray, wr: np.ndarray, wi: np.ndarray, max_its: int = 60) -> bool:
    """Eigenvalues ``wr + i wi`` (n,) of the upper Hessenberg ``h`` (n, n) (destroyed).

    Francis double-shift QR with exceptional shifts (EISPACK ``hqr``). Complex pairs come
    out as conjugates (``wi`` of opposite signs), real eigenvalues with ``wi == 0``
    exactly. Returns False when an eigenvalue needs more than ``max_its`` iterations.
    """
    n = h.shape[0]
    anorm = 0.0
    for i in range(n):
        for j in range(max(i - 1, 0), n):
            anorm += abs(h[i, j])
    nn = n - 1
    t = 0.0
    x = y = z = w = p = q = r = s = 0.0
    while nn >= 0:
        its = 0
        while True:
            ll = 0
            for lq in range(nn, 0, -1):
                s = abs(h[lq - 1, lq - 1]) + abs(h[lq, lq])
                if s == 0.0:
                    s = anorm
                if abs(h[lq, lq - 1]) + s == s:
                    h[lq, lq - 1] = 0.0
                    ll = lq
                    break
            x = h[nn, nn]
            if ll == nn:
                wr[nn] = x + t
                wi[nn] = 0.0
                nn -= 1
            else:
                y = h[nn - 1, nn - 1]
                w = h[nn, nn - 1] * h[nn - 1, nn]
                if ll == nn - 1:
                    p = 0.5 * (y - x)
                    q = p * p + w
                    z = math.sqrt(abs(q))
                    x += t
                    if q >= 0.0:
                        z = p + (z if p >= 0.0 else -z)
                        wr[nn - 1] = x + z
                        wr[nn] = x + z
                        if z != 0.0:
                            wr[nn] = x - w / z
                        wi[nn - 1] = 0.0
                        wi[nn] = 0.0
                    else:
                        wr[nn - 1] = x + p
                        wr[nn] = x + p
                        wi[nn - 1] = -z
                        wi[nn] = z
                    nn -= 2
                else:
                    if its >= max_its:
                        return False
                    if its == 10 or its == 20:
                        # Exceptional shift.
                        t += x
                        for i in range(nn + 1):
                            h[i, i] -= x
                        s = abs(h[nn, nn - 1]) + abs(h[nn - 1, nn - 2])
                        x = 0.75 * s
                        y = x
                        w = -0.4375 * s * s
                    its += 1
                    m = nn - 2
                    while m >= ll:
                        z = h[m, m]
                        r = x - z
                        s = y - z
                        p = (r * s - w) / h[m + 1, m] + h[m, m + 1]
                        q = h[m + 1, m + 1] - z - r - s
                        r = h[m + 2, m + 1]
                        s = abs(p) + abs(q) + abs(r)
                        p /= s
                        q /= s
                        r /= s
                        if m == ll:
                            break
                        u = abs(h[m, m - 1]) * (abs(q) + abs(r))
                        v = abs(p) * (abs(h[m - 1, m - 1]) + abs(z) + abs(h[m + 1, m + 1]))
                        if u + v == v:
                            break
                        m -= 1
                    for i in range(m + 2, nn + 1):
                        h[i, i - 2] = 0.0
                        if i != m + 2:
                            h[i, i - 3] = 0.0
                    for k in range(m, nn):
                        if k != m:
                            p = h[k, k - 1]
                            q = h[k + 1, k - 1]
                            r = 0.0
                            if k != nn - 1:
                                r = h[k + 2, k - 1]
                            x = abs(p) + abs(q) + abs(r)
                            if x != 0.0:
                                p /= x
                                q /= x
                                r /= x
                        s = math.sqrt(p * p + q * q + r * r)
                        if p < 0.0:
                            s = -s
                        if s != 0.0:
                            if k == m:
                                if ll != m:
                                    h[k, k - 1] = -h[k, k - 1]
                            else:
                                h[k, k - 1] = -s * x
                            p += s
                            x = p / s
                            y = q / s
                            z = r / s
                            q /= p
                            r /= p
                            for j in range(k, nn + 1):
                                p = h[k, j] + q * h[k + 1, j]
                                if k != nn - 1:
                                    p += r * h[k + 2, j]
                                    h[k + 2, j] -= p * z
                                h[k + 1, j] -= p * y
                                h[k, j] -= p * x
                            mmin = nn if nn < k + 3 else k + 3
                            for i in range(ll, mmin + 1):
                                p = x * h[i, k] + y * h[i, k + 1]
                                if k != nn - 1:
                                    p += z * h[i, k + 2]
                                    h[i, k + 2] -= p * r
                                h[i, k + 1] -= p * q
                                h[i, k] -= p
            if not (nn >= 0 and ll < nn - 1):
                break
    return True


@nb.njit(**_NB)
def eigenvalues(a: np.ndarray, h: np.ndarray, wr: np.ndarray, wi: np.ndarray,
                v: np.ndarray, gauss: bool = True) -> bool:
    """Eigenvalues ``wr + i wi`` of the square ``a`` (unchanged); ``h`` (n, n) and ``v``
    (n,) are scratch. ``gauss``: Hessenberg form by :func:`hessenberg_gauss` (else
    Householder, :func:`hessenberg`). Returns False if the QR iteration did not
    converge."""
    h[:, :] = a
    balance(h)
    if gauss:
        hessenberg_gauss(h)
    else:
        hessenberg(h, v)
    return hqr(h, wr, wi)


@nb.njit(**_NB)
def null_vector(M: np.ndarray, x: np.ndarray, perm: np.ndarray) -> float:
    """Null vector ``x`` (n,) of the (numerically) singular ``M`` (n, n) (destroyed).

    Real or complex (``x`` of the same dtype as ``M``; numba compiles each).
    Gaussian elimination with complete pivoting; the last pivot is taken as zero and the
    free unknown set to 1. ``perm`` (n,) int scratch. Returns ``|last pivot| / |first
    pivot|`` (small: ``M`` is close to rank n - 1 and ``x`` is well defined).
    """
    n = M.shape[0]
    for j in range(n):
        perm[j] = j
    first = 0.0
    last = 0.0
    for k in range(n):
        best = -1.0
        bi = k
        bj = k
        for i in range(k, n):
            for j in range(k, n):
                c = M[i, j]
                mag = c.real * c.real + c.imag * c.imag
                if mag > best:
                    best = mag
                    bi = i
                    bj = j
        if k == 0:
            first = math.sqrt(best)
        if bi != k:
            for j in range(n):
                tmp = M[k, j]
                M[k, j] = M[bi, j]
                M[bi, j] = tmp
        if bj != k:
            for i in range(n):
                tmp = M[i, k]
                M[i, k] = M[i, bj]
                M[i, bj] = tmp
            pj = perm[k]
            perm[k] = perm[bj]
            perm[bj] = pj
        if k == n - 1:
            last = math.sqrt(best)
            break
        piv = M[k, k]
        if best == 0.0:
            # Rank < k + 1: the remaining block is zero.
            last = 0.0
            for j in range(k, n):
                M[k, j] = 0.0
            M[k, k] = 1.0
            piv = M[k, k]
        inv = 1.0 / piv
        for i in range(k + 1, n):
            f = M[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, n):
                    M[i, j] -= f * M[k, j]
            M[i, k] = 0.0
    # Back substitution with the last unknown free.
    y = np.empty_like(x)
    y[n - 1] = 1.0
    for k in range(n - 2, -1, -1):
        acc = M[k, k] * 0.0
        for j in range(k + 1, n):
            acc += M[k, j] * y[j]
        y[k] = -acc / M[k, k]
    for j in range(n):
        x[perm[j]] = y[j]
    return last / max(first, 1e-300)
