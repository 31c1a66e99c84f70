"""Compiled (numba) fast path of the QuEst minimal solver (see :mod:`agent.vision.quest`).

Per 5-point sample of unit rays:
1. the 36x56 degree-5 system (:func:`system_one`);
2. the 20x20 action matrix of x/w by an elimination template (:func:`reduced_action`):
   forward elimination only, with the 10 eliminated monomials that the action needs
   ordered last, so that one 10x10 triangular back-substitution gives them;
3. the eigenvalues alone (:func:`agent.vision.eigen_kernels.eigenvalues`);
4. each wanted eigenvector by back-substitution on a 10x10 system
   (:func:`eigenvector_readoff`): half of the action's rows are shifts (a basis monomial
   times x/w is again a basis monomial), so the eigenvector is fixed by its 10 entries of
   x-degree 0 and these solve ``M(lambda) u = 0``, with M built from the 10 dense rows;
5. the quaternion read-off entries ``v^4 (w, x, y, z)`` of that solution, phase-aligned
   for complex eigenvalues exactly as the reference implementation does.

Index tables are built in :mod:`agent.vision.quest` and passed in (they are constants).
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from agent.vision import eigen_kernels as ek

_NB: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}


@nb.njit(**_NB)
def system_one(m: np.ndarray, n: np.ndarray, rk: np.ndarray, prod: np.ndarray,
               mul: np.ndarray, pairs: np.ndarray, tri: np.ndarray, a: np.ndarray) -> None:
    """Fill ``a`` (36, 56) with the degree-5 system of one sample of unit rays (5, 3).

    Loop bounds come from the array shapes on purpose: constant trip counts make LLVM
    unroll these nests completely and compilation then takes tens of seconds.
    """
    npair, nmono, dim = pairs.shape[0], rk.shape[0], m.shape[1]
    num = np.zeros((npair, nmono))
    den = np.zeros((npair, nmono))
    c = np.empty(dim)
    d = np.empty(dim)
    for p in range(npair):
        i, j = pairs[p, 0], pairs[p, 1]
        c[0] = m[i, 1] * m[j, 2] - m[i, 2] * m[j, 1]
        c[1] = m[i, 2] * m[j, 0] - m[i, 0] * m[j, 2]
        c[2] = m[i, 0] * m[j, 1] - m[i, 1] * m[j, 0]
        d[0] = n[j, 1] * n[i, 2] - n[j, 2] * n[i, 1]
        d[1] = n[j, 2] * n[i, 0] - n[j, 0] * n[i, 2]
        d[2] = n[j, 0] * n[i, 1] - n[j, 1] * n[i, 0]
        for k in range(nmono):
            sn = 0.0
            sd = 0.0
            for r in range(dim):
                for q in range(dim):
                    v = rk[k, r, q]
                    if v != 0.0:  # 3/4 of the entries: skipping adds nothing (finite rays)
                        sn += v * n[j, r] * c[q]
                        sd += v * d[r] * m[j, q]
            num[p, k] = sn
            den[p, k] = sd
    a[:, :] = 0.0
    nq4 = mul.shape[1]
    nvar = mul.shape[0]
    q4 = np.zeros(nq4)
    for r in range(a.shape[0] // nvar):
        pij, pik = tri[r, 0], tri[r, 1]
        q4[:] = 0.0
        for u in range(nmono):
            for v in range(nmono):
                q4[prod[u, v]] += num[pij, u] * den[pik, v] - den[pij, u] * num[pik, v]
        s = np.sqrt(np.sum(q4 * q4))
        if s > 0:
            q4 /= s
        for v in range(nvar):
            for c4 in range(nq4):
                a[nvar * r + v, mul[v, c4]] = q4[c4]


@nb.njit(**_NB)
def reduced_action(a: np.ndarray, cols: np.ndarray, n_elim: int, shift_to: np.ndarray,
                   dense_from: np.ndarray, w: np.ndarray, act: np.ndarray,
                   pivot_tol: float) -> bool:
    """Action matrix ``act`` (20, 20) of x/w from the system ``a`` (36, 56).

    ``cols`` (56,): the system's columns in elimination order: ``n_elim`` eliminated
    monomials (the 10 the action needs last, in the order of the dense rows), then the 20
    basis monomials. ``shift_to`` (20,): for a shift row the basis position of its
    target, else -1; ``dense_from`` (20,): for a dense row its index among the last 10
    eliminated columns, else -1. ``w`` (36, 56) scratch. Returns False when a pivot falls
    below ``pivot_tol`` times the largest eliminated entry (ill-conditioned template).
    """
    nr = a.shape[0]
    ncol = cols.shape[0]
    nb_ = ncol - n_elim
    for r in range(nr):
        for c in range(ncol):
            w[r, c] = a[r, cols[c]]
    scale = 0.0
    for r in range(nr):
        for c in range(n_elim):
            v = abs(w[r, c])
            if v > scale:
                scale = v
    if not scale > 0.0:
        return False
    for k in range(n_elim):
        p = k
        best = abs(w[k, k])
        for i in range(k + 1, nr):
            v = abs(w[i, k])
            if v > best:
                best = v
                p = i
        if best < pivot_tol * scale:
            return False
        if p != k:
            for j in range(k, ncol):
                tmp = w[k, j]
                w[k, j] = w[p, j]
                w[p, j] = tmp
        inv = 1.0 / w[k, k]
        for i in range(k + 1, nr):
            f = w[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, ncol):
                    w[i, j] -= f * w[k, j]
    # Back-substitute the last eliminated unknowns as x_k = -G_k v over the basis v:
    # G_k = (C_k - sum_{j>k} w_kj G_j) / w_kk, written over the basis part C_k of row k.
    nd = 0
    for i in range(dense_from.shape[0]):
        if dense_from[i] >= 0:
            nd += 1
    k0 = n_elim - nd
    for k in range(n_elim - 1, k0 - 1, -1):
        inv = 1.0 / w[k, k]
        for b in range(nb_):
            acc = w[k, n_elim + b]
            for j in range(k + 1, n_elim):
                acc -= w[k, j] * w[j, n_elim + b]
            w[k, n_elim + b] = acc * inv
    for i in range(act.shape[0]):
        for j in range(act.shape[1]):
            act[i, j] = 0.0
        if shift_to[i] >= 0:
            act[i, shift_to[i]] = 1.0
        else:
            k = k0 + dense_from[i]
            for j in range(nb_):
                act[i, j] = -w[k, n_elim + j]
    return True


@nb.njit(**_NB)
def eigenvector_readoff(act: np.ndarray, lam: complex, dense_rows: np.ndarray,
                        ax: np.ndarray, aw: np.ndarray, nu: np.ndarray, M: np.ndarray,
                        u: np.ndarray, perm: np.ndarray, pw: np.ndarray, q: np.ndarray
                        ) -> float:
    """Quaternion ``q`` (4,) (any scale) of the eigenvector of ``act`` for ``lam``.

    Real (float64 ``lam``, ``M``, ``u``, ``pw``, ``q``) or complex (complex128), one
    compiled version each.
    Basis monomial j is ``w^aw x^ax y^ay z^az`` with ``nu[j]`` the index of its
    (ay, az) part (0: 1, 1: y, 2: z). In the chart w = 1 (|lam| <= 1) the eigenvector is
    ``c_j = lam^ax_j u_nu_j``; in the chart x = 1 (|lam| > 1) ``c_j ~ mu^aw_j u'_nu_j``
    with mu = 1/lam, so every entry of ``M`` stays bounded. ``M`` (10, 10), ``u`` (10,),
    ``pw`` (6,), ``perm`` (10,) int: scratch. Returns the null-space indicator of
    :func:`agent.vision.eigen_kernels.null_vector`.
    """
    nd = dense_rows.shape[0]
    nbas = act.shape[1]
    chart_w = abs(lam) <= 1.0
    z = lam if chart_w else 1.0 / lam
    pw[0] = 1.0
    for k in range(1, 6):
        pw[k] = pw[k - 1] * z
    for r in range(nd):
        for c in range(nd):
            M[r, c] = 0.0
        i = dense_rows[r]
        for j in range(nbas):
            e = ax[j] if chart_w else aw[j] - 1
            M[r, nu[j]] += act[i, j] * pw[e]
        if chart_w:
            M[r, nu[i]] -= pw[ax[i] + 1]
        else:
            M[r, nu[i]] -= 1.0
    ind = ek.null_vector(M, u, perm)
    if chart_w:
        q[0] = u[0]
        q[1] = lam * u[0]
    else:
        q[0] = z * u[0]
        q[1] = u[0]
    q[2] = u[1]
    q[3] = u[2]
    return ind


@nb.njit(**_NB)
def fast_vectors(m: np.ndarray, n: np.ndarray, rk: np.ndarray, prod: np.ndarray,
                 mul: np.ndarray, pairs: np.ndarray, tri: np.ndarray, cols: np.ndarray,
                 n_rows: int, n_elim: int, shift_to: np.ndarray, dense_from: np.ndarray,
                 dense_rows: np.ndarray, ax: np.ndarray, aw: np.ndarray, nu: np.ndarray,
                 keep_complex: bool, ratio_max: float, pivot_tol: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read-off entries of every kept solution of ``B`` samples of unit rays (B, 5, 3).

    Returns ``xs`` (K, 16) phase-aligned real read-off entries ``v^4 (w, x, y, z)`` for
    v = w, x, y, z, ``sample`` (K,), ``real`` (K,) (real eigenvalue), ``ok`` (B,) (False:
    the template or the eigenvalue iteration failed; such samples need the reference
    route) and the systems (B, n_rows, 56) for that route (``n_rows`` = 36).
    """
    B = m.shape[0]
    nbas = shift_to.shape[0]
    nd = dense_rows.shape[0]
    systems = np.empty((B, n_rows, cols.shape[0]))
    act = np.empty((nbas, nbas))
    w = np.empty((systems.shape[1], systems.shape[2]))
    h = np.empty((nbas, nbas))
    wr = np.empty(nbas)
    wi = np.empty(nbas)
    sv = np.empty(nbas)
    M = np.empty((nd, nd), dtype=np.complex128)
    u = np.empty(nd, dtype=np.complex128)
    pw = np.empty(6, dtype=np.complex128)
    q = np.empty(4, dtype=np.complex128)
    Mr = np.empty((nd, nd))
    ur = np.empty(nd)
    pwr = np.empty(6)
    qr = np.empty(4)
    perm = np.empty(nd, dtype=np.int64)
    g = np.empty(16, dtype=np.complex128)
    xs = np.empty((B * nbas, 16))
    si = np.empty(B * nbas, dtype=np.int64)
    isreal = np.empty(B * nbas, dtype=np.bool_)
    ok = np.zeros(B, dtype=np.bool_)
    k = 0
    for b in range(B):
        system_one(m[b], n[b], rk, prod, mul, pairs, tri, systems[b])
        if not reduced_action(systems[b], cols, n_elim, shift_to, dense_from, w, act,
                              pivot_tol):
            continue
        finite = True
        for i in range(nbas):
            for j in range(nbas):
                if not np.isfinite(act[i, j]):
                    finite = False
        if not finite or not ek.eigenvalues(act, h, wr, wi, sv):
            continue
        ok[b] = True
        for e in range(nbas):
            lam = complex(wr[e], wi[e])
            rel = abs(wi[e]) / max(abs(lam), 1e-300)
            real = rel <= 1e-10
            if not real and not (keep_complex and wi[e] > 0 and rel <= ratio_max):
                continue
            if real:
                eigenvector_readoff(act, wr[e], dense_rows, ax, aw, nu, Mr, ur, perm, pwr,
                                    qr)
                for c in range(4):
                    q[c] = qr[c]
            else:
                eigenvector_readoff(act, lam, dense_rows, ax, aw, nu, M, u, perm, pw, q)
            # Read-off entries v^4 * (w, x, y, z), scaled to O(1) first.
            s = 0.0
            for c in range(4):
                s = max(s, abs(q[c]))
            if not s > 0.0 or not np.isfinite(s):
                continue
            for c in range(4):
                q[c] /= s
            aa = 0.0
            bb = 0.0
            ab = 0.0
            for v in range(4):
                q4 = q[v] * q[v]
                q4 = q4 * q4
                for c in range(4):
                    x = q4 * q[c]
                    g[4 * v + c] = x
                    aa += x.real * x.real
                    bb += x.imag * x.imag
                    ab += x.real * x.imag
            th = 0.5 * np.arctan2(2.0 * ab, aa - bb)
            ct, st = np.cos(th), np.sin(th)
            for r in range(16):
                xs[k, r] = ct * g[r].real + st * g[r].imag
            si[k] = b
            isreal[k] = real
            k += 1
    return xs[:k].copy(), si[:k].copy(), isreal[:k].copy(), ok, systems


@nb.njit(**_NB)
def vectors_from_eig(nulls: np.ndarray, lam: np.ndarray, vec: np.ndarray, ok: np.ndarray,
                     keep_complex: bool, ratio_max: float, rows: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Phase-aligned real read-off entries ``(M, 16)`` (rows ``rows`` of ``N c``), the
    sample index ``(M,)`` and a real-eigenvalue flag ``(M,)`` of every kept eigenvector
    (the reference route: null bases ``nulls`` (B, 56, 20), LAPACK eigenpairs)."""
    B, ne = lam.shape
    nr = rows.shape[0]
    cap = B * ne
    xs = np.empty((cap, nr))
    si = np.empty(cap, dtype=np.int64)
    isreal = np.empty(cap, dtype=np.bool_)
    k = 0
    xc = np.empty(nr, dtype=np.complex128)
    for b in range(B):
        if not ok[b]:
            continue
        for e in range(ne):
            lv = lam[b, e]
            rel = abs(lv.imag) / max(abs(lv), 1e-300)
            real = rel <= 1e-10
            if not real and not (keep_complex and lv.imag > 0 and rel <= ratio_max):
                continue
            aa = 0.0
            bb = 0.0
            ab = 0.0
            for r in range(nr):
                s = 0.0j
                row = rows[r]
                for c in range(ne):
                    s += nulls[b, row, c] * vec[b, c, e]
                xc[r] = s
                aa += s.real * s.real
                bb += s.imag * s.imag
                ab += s.real * s.imag
            th = 0.5 * np.arctan2(2.0 * ab, aa - bb)
            ct, st = np.cos(th), np.sin(th)
            for r in range(nr):
                xs[k, r] = ct * xc[r].real + st * xc[r].imag
            si[k] = b
            isreal[k] = real
            k += 1
    return xs[:k].copy(), si[:k].copy(), isreal[:k].copy()
