"""Epipolar error, Sampson scoring and 5-DOF nonlinear refinement (helpers of relpose).

Rays come in two flavours, chosen by ``spherical``:
- ``False``: homogeneous normalised image points ``[x, y, 1]`` (pinhole cameras); the
  Sampson error is then measured in the normalised image plane (pixels / focal);
- ``True``: unit bearing vectors; the Sampson error is taken in the tangent planes of
  the unit sphere (radians, to first order).

Pose convention ``X2 = R X1 + t``, essential matrix ``E = [t]_x R``, constraint
``n^T E m = 0``. ``t`` is kept unit; the 5 degrees of freedom are a left rotation
increment ``R <- exp([w]_x) R`` and a tangent step of ``t`` on the unit sphere.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` -> ``(..., 3, 3)`` cross-product matrices."""
    s = np.zeros(v.shape[:-1] + (3, 3))
    s[..., 0, 1], s[..., 0, 2] = -v[..., 2], v[..., 1]
    s[..., 1, 0], s[..., 1, 2] = v[..., 2], -v[..., 0]
    s[..., 2, 0], s[..., 2, 1] = -v[..., 1], v[..., 0]
    return s


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3x3) of the rotation vector ``w`` (radians)."""
    th = float(np.linalg.norm(w))
    k = skew(w)
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + (np.sin(th) / th) * k + ((1.0 - np.cos(th)) / th**2) * (k @ k)


def tangent_basis(t: np.ndarray) -> np.ndarray:
    """``(3, 2)`` orthonormal basis of the plane orthogonal to unit ``t``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(t[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(t, b1)])


def sampson_sq(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray,
               spherical: bool) -> np.ndarray:
    """Squared Sampson errors ``(M, N)`` of ``M`` poses ``(M,3,3)``, ``(M,3)`` on ``N`` rays."""
    E = skew(t) @ R
    em = np.einsum("mab,nb->mna", E, m)  # E m
    etn = np.einsum("mba,nb->mna", E, n)  # E^T n
    f = np.einsum("mna,na->mn", em, n)
    if spherical:
        d = np.sum(em * em, axis=2) + np.sum(etn * etn, axis=2) - 2.0 * f * f
    else:
        d = em[..., 0] ** 2 + em[..., 1] ** 2 + etn[..., 0] ** 2 + etn[..., 1] ** 2
    return f * f / np.maximum(d, 1e-300)


def _residuals_jacobian(R: np.ndarray, t: np.ndarray, B: np.ndarray, m: np.ndarray,
                        n: np.ndarray, spherical: bool) -> tuple[np.ndarray, np.ndarray]:
    """Signed Sampson residuals ``(N,)`` and their Jacobian ``(N, 5)`` w.r.t. (w, dt)."""
    u = m @ R.T  # R m
    a = np.cross(n, t)  # n x t, so f = a . u
    g = np.cross(t, u)  # E m
    h = a @ R  # E^T n = R^T (n x t)
    f = np.sum(n * g, axis=1)
    # df/dw = u x (n x t); df/ddt = B^T (u x n).
    df = np.concatenate([np.cross(u, a), np.cross(u, n) @ B], axis=1)
    # dg/dw = -[t]x [u]x ; dg/ddt = -[u]x B ; dh/dw = R^T [a]x ; dh/ddt = R^T [n]x B.
    st = skew(t)
    su = skew(u)
    dg = np.concatenate([-st[None] @ su, -su @ B], axis=2)  # (N, 3, 5)
    rt = R.T
    dh = np.concatenate([rt[None] @ skew(a), rt[None] @ skew(n) @ B], axis=2)
    if spherical:
        d = np.sum(g * g, axis=1) + np.sum(h * h, axis=1) - 2.0 * f * f
        dd = (2.0 * np.einsum("na,nak->nk", g, dg) + 2.0 * np.einsum("na,nak->nk", h, dh)
              - 4.0 * f[:, None] * df)
    else:
        d = g[:, 0] ** 2 + g[:, 1] ** 2 + h[:, 0] ** 2 + h[:, 1] ** 2
        dd = 2.0 * (np.einsum("na,nak->nk", g[:, :2], dg[:, :2])
                    + np.einsum("na,nak->nk", h[:, :2], dh[:, :2]))
    d = np.maximum(d, 1e-300)
    sd = np.sqrt(d)
    r = f / sd
    J = df / sd[:, None] - 0.5 * (f / (d * sd))[:, None] * dd
    return r, J


def refine_pose(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, *,
                spherical: bool, iterations: int = 10, weights_threshold: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt on the Sampson error over the 5-DOF (R, unit t) manifold.

    m, n: ``(N, 3)`` rays (N >= 5). ``weights_threshold``: if given, Cauchy weights with
    that scale (same units as the error) make the fit robust; otherwise plain least
    squares. Returns the refined ``(R, t, cost)`` (cost: sum of squared residuals, or the
    robust cost).
    """
    R = R.copy()
    t = t / np.linalg.norm(t)
    lam = 1e-4
    c2 = None if weights_threshold is None else weights_threshold**2

    def cost_of(r: np.ndarray) -> float:
        if c2 is None:
            return float(r @ r)
        return float(np.sum(c2 * np.log1p(r * r / c2)))

    B = tangent_basis(t)
    r, J = _residuals_jacobian(R, t, B, m, n, spherical)
    cost = cost_of(r)
    for _ in range(iterations):
        w = np.ones_like(r) if c2 is None else 1.0 / (1.0 + r * r / c2)
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        improved = False
        for _ in range(6):
            Hd = H + lam * np.diag(np.diag(H) + 1e-12)
            try:
                step = -np.linalg.solve(Hd, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            R_new = rodrigues(step[:3]) @ R
            t_new = t + B @ step[3:]
            t_new /= np.linalg.norm(t_new)
            B_new = tangent_basis(t_new)
            r_new, J_new = _residuals_jacobian(R_new, t_new, B_new, m, n, spherical)
            cost_new = cost_of(r_new)
            if cost_new < cost:
                rel = (cost - cost_new) / max(cost, 1e-300)
                R, t, B, r, J, cost = R_new, t_new, B_new, r_new, J_new, cost_new
                lam = max(lam * 0.1, 1e-10)
                improved = True
                break
            lam *= 10.0
        if not improved or rel < 1e-10:
            break
    # Re-orthonormalise against drift.
    u, _, vt = np.linalg.svd(R)
    return u @ vt, t, cost


def triangulate_depths(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares depths ``(N,)`` along rays ``m`` (view 1) and ``n`` (view 2).

    Solves ``z1 R m + t = z2 n`` per point; depths are in units of ``|t| = 1`` and of the
    ray's own scale (for ``[x, y, 1]`` rays: the camera-frame Z).
    """
    rm = m @ R.T
    a11 = np.sum(rm * rm, axis=1)
    a22 = np.sum(n * n, axis=1)
    a12 = -np.sum(rm * n, axis=1)
    b1 = -rm @ t
    b2 = n @ t
    det = a11 * a22 - a12 * a12
    with np.errstate(divide="ignore", invalid="ignore"):
        z1 = (a22 * b1 - a12 * b2) / det
        z2 = (a11 * b2 - a12 * b1) / det
    return z1, z2
