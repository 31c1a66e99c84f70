"""Two-view epipolar geometry shared by the estimators: rays, Sampson error, depths.

Pose convention ``X2 = R X1 + t`` (camera frames: OpenCV, x right, y down, z forward),
essential matrix ``E = [t]_x R``, constraint ``n^T E m = 0`` for a ray ``m`` of view 1 and
``n`` of view 2. Rays are ``(N, 3)`` homogeneous normalised image points ``K^-1 [u, v, 1]``
unless a function says otherwise.

The numpy reference versions of the compiled scoring and refinement kernels
(:mod:`agent.vision.ransac_kernels`), used only to check them, live in ``bench.synthetic``.
"""

from __future__ import annotations

import numpy as np


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis of ``(..., 3)`` arrays (broadcast), the same
    arithmetic as ``np.cross`` (bit for bit) without its per-call overhead (~10x on the
    small arrays of one link's estimation, where it was called about ten times per link)."""
    a = np.asarray(a)
    b = np.asarray(b)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def rays(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(N, 2)`` pixels (x right, y down) -> ``(N, 3)`` homogeneous normalised rays
    ``K^-1 [u, v, 1]`` (third component 1) for the ``(3, 3)`` intrinsics ``K`` (px)."""
    h = np.column_stack([x, np.ones(len(x))])
    return h @ np.linalg.inv(K).T


def sampson_px(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray, f: float
               ) -> np.ndarray:
    """``(N,)`` absolute Sampson epipolar errors (px, first order) of rays ``m`` (view 1)
    and ``n`` (view 2), ``(N, 3)`` each, under the pose ``(R, t)``; ``f`` (px) converts
    the normalised-image-plane error to pixels. Any scale of ``t`` (the error is
    normalised)."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    Em = m @ E.T
    Etn = n @ E
    num = np.einsum("ij,ij->i", n, Em)
    den = Em[:, 0] ** 2 + Em[:, 1] ** 2 + Etn[:, 0] ** 2 + Etn[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-30)) * f


def triangulate_depths(R: np.ndarray, t: np.ndarray, m: np.ndarray, n: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint triangulation: depths ``(z1, z2)``, ``(N,)`` each, along rays ``m`` (view 1)
    and ``n`` (view 2), ``(N, 3)``, minimising ``|z1 R m + t - z2 n|`` per point.

    Depths are in units of ``|t|`` and of each ray's own scale (for ``[x, y, 1]`` rays: the
    camera-frame Z). Negative depths put the point behind that camera; NaN where the two
    rays are parallel (no depth information)."""
    rm = m @ R.T
    a11 = np.sum(rm * rm, axis=1)
    a22 = np.sum(n * n, axis=1)
    a12 = -np.sum(rm * n, axis=1)
    b1 = -rm @ t
    b2 = n @ t
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) > 1e-15 * a11 * a22, det, np.nan)
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
