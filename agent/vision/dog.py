"""SIFT keypoints at the camera's native resolution (no upsampled octave).

OpenCV's ``SIFT`` doubles the image first (Lowe's ``first octave = -1``): at 320x240 that
octave holds ~80 % of the keypoints and, with the descriptors of those keypoints (sampled
on the doubled image), most of the cost. This detector covers nearly the same scales
(Gaussian sigma from 1.0 native px up, :data:`NATIVE_SIGMA`; OpenCV's from 0.8) on the
native pixel grid instead: a difference-of-Gaussians
pyramid of ``octaves`` octaves built with OpenCV's separable blur, extrema, refinement and
orientations in one compiled loop (:mod:`agent.vision.dog_kernels`); the descriptors then
come from OpenCV's SIFT descriptor on the provided keypoints with the same base sigma, so
OpenCV builds its own pyramid from the native image too (first octave 0).

Keypoint arrays: ``(N, 6)`` float64 rows (x, y, size, angle, response, octave code) as
:mod:`agent.vision.dog_kernels` documents; x right, y down, px, OpenCV's conventions.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np

from agent.vision import dog_kernels, sift_kernels

if TYPE_CHECKING:
    import cv2

#: Gaussian sigma (native px) of the first scale. OpenCV's 1.6 on the doubled image is 0.8
#: native px; on the native grid a scale that fine is undersampled (the blur kernels are
#: 3-5 taps, the quadratic sub-pixel fit is biased): 1.0 gave rotation errors nearer
#: OpenCV's on bench/featurelink.py's pairs (0.8: about 2x OpenCV's; 1.0 and 1.2: 1.1-1.4x)
NATIVE_SIGMA = 1.0
#: blur the camera image is assumed to carry already (px)
INIT_SIGMA = 0.5
#: 3x3 structuring element of the extremum scan
_K3 = np.ones((3, 3), np.uint8)
#: most keypoints one octave may yield before the cap (raw, before the best are kept)
MAX_RAW_KEYPOINTS = 20000


def _octave_stack(base: np.ndarray, sig: list[float], n_layers: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One octave from its base image ``(rows, cols)``: the Gaussian layers
    ``(n_layers + 3, rows, cols)`` float32, each blurred from the previous by ``sig[i]``
    (:func:`gaussian_sigmas`), and their differences ``(n_layers + 2, rows, cols)``."""
    import cv2  # noqa: PLC0415

    g = np.empty((n_layers + 3, *base.shape), np.float32)
    g[0] = base
    for i in range(1, n_layers + 3):
        cv2.GaussianBlur(g[i - 1], (0, 0), sig[i], dst=g[i])
    return g, g[1:] - g[:-1]


def octave_count(width: int, height: int, octaves: int | None) -> int:
    """Octaves used for a ``width`` x ``height`` image: ``octaves`` or, if None, down to
    an octave at least 20 px on its short side (5 at 320x240)."""
    if octaves is not None:
        return max(1, int(octaves))
    return max(1, int(math.floor(math.log2(min(width, height) / 20.0))) + 1)


def gaussian_sigmas(n_layers: int, sigma: float = NATIVE_SIGMA) -> list[float]:
    """Incremental blur (px of the octave) from one Gaussian layer to the next."""
    k = 2.0 ** (1.0 / n_layers)
    out = [sigma]
    for i in range(1, n_layers + 3):
        prev = sigma * k ** (i - 1)
        out.append(math.sqrt((prev * k) ** 2 - prev ** 2))
    return out


def detect(image: np.ndarray, n_layers: int = 3, contrast_threshold: float = 0.015,
           edge_threshold: float = 10.0, octaves: int | None = None,
           upright: bool = False, sigma: float = NATIVE_SIGMA) -> np.ndarray:
    """SIFT keypoints of an ``(H, W)`` uint8 image at native resolution: ``(N, 6)`` rows
    (module docstring), in no particular order; ``sigma`` the first scale (native px).
    ``upright``: angle 0 for all (no orientation assignment; only for views whose image
    rotation is known)."""
    import cv2  # noqa: PLC0415 - OpenCV loads where features are extracted

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"image must be (H, W) uint8, got {img.shape} {img.dtype}")
    h, w = img.shape
    sig = gaussian_sigmas(n_layers, sigma)
    base = cv2.GaussianBlur(img.astype(np.float32), (0, 0),
                            math.sqrt(max(sigma ** 2 - INIT_SIGMA ** 2, 0.01)))
    out = np.empty((MAX_RAW_KEYPOINTS, 6))
    count = 0
    for o in range(octave_count(w, h, octaves)):
        if min(base.shape) <= 2 * dog_kernels.IMG_BORDER + 2:
            break
        g, d = _octave_stack(base, sig, n_layers)
        count = dog_kernels.octave_keypoints(g, d, o, n_layers, contrast_threshold,
                                             edge_threshold, sigma, upright, out, count)
        base = np.ascontiguousarray(g[n_layers][::2, ::2])
    return out[:count].copy()


def best(kps: np.ndarray, n: int) -> np.ndarray:
    """Rows of the ``n`` strongest keypoints, strongest first (duplicates, i.e. equal
    position, size and angle, removed)."""
    if len(kps) == 0:
        return kps
    order = np.argsort(-kps[:, dog_kernels.KP_RESPONSE], kind="stable")
    k = kps[order]
    _, first = np.unique(np.round(k[:, :4], 4), axis=0, return_index=True)
    k = k[np.sort(first)]
    return k[:n]


@functools.lru_cache(maxsize=4)
def _descriptor(n_layers: int, sigma: float) -> cv2.SIFT:
    import cv2  # noqa: PLC0415

    return cv2.SIFT_create(nOctaveLayers=n_layers, sigma=sigma)  # type: ignore[attr-defined]


def describe(image: np.ndarray, kps: np.ndarray, n_layers: int = 3,
             sigma: float = NATIVE_SIGMA) -> np.ndarray:
    """OpenCV SIFT descriptors ``(N, 128)`` float32 of keypoint rows ``kps`` (``(N, 6)``,
    from :func:`detect` with the same ``sigma``) on ``image``; one row per keypoint, in
    order."""
    import cv2  # noqa: PLC0415

    if len(kps) == 0:
        return np.zeros((0, 128), np.float32)
    cvk = [cv2.KeyPoint(float(r[0]), float(r[1]), float(r[2]), float(r[3]), float(r[4]),
                        int(r[5])) for r in kps]
    out_k, desc = _descriptor(n_layers, sigma).compute(image, cvk)
    if desc is None or len(out_k) != len(kps):
        raise RuntimeError("OpenCV dropped provided keypoints")
    return np.asarray(desc, np.float32)


def _extrema(d: np.ndarray, n_layers: int, threshold: float) -> np.ndarray:
    """Scale-space extrema of one octave's DoG ``d`` ``(n_layers + 2, rows, cols)``:
    ``(M, 3)`` int32 (layer, row, column) of the points whose |value| exceeds ``threshold``
    and that are >= (positive) / <= (negative) their 26 neighbours, outside the border;
    layer by layer, then row-major (the order of :func:`dog_kernels.octave_keypoints`'s
    scan, with the same points). Vectorised: 3x3 maxima/minima per layer (``cv2.dilate`` /
    ``cv2.erode``), then a comparison with the layers above and below."""
    import cv2  # noqa: PLC0415

    b = dog_kernels.IMG_BORDER
    mx = [cv2.dilate(x, _K3) for x in d]
    mn = [cv2.erode(x, _K3) for x in d]
    out = []
    for layer in range(1, n_layers + 1):
        cur = d[layer]
        hi = cv2.max(cv2.max(mx[layer - 1], mx[layer]), mx[layer + 1])
        lo = cv2.min(cv2.min(mn[layer - 1], mn[layer]), mn[layer + 1])
        pos = cv2.compare(cur, hi, cv2.CMP_GE) & (cur > threshold).view(np.uint8)
        neg = cv2.compare(cur, lo, cv2.CMP_LE) & (cur < -threshold).view(np.uint8)
        m = cv2.bitwise_or(pos, neg)
        m[:b] = 0
        m[-b:] = 0
        m[:, :b] = 0
        m[:, -b:] = 0
        xy = cv2.findNonZero(m)  # (M, 1, 2) x, y in row-major order, or None
        if xy is not None:
            xy = xy.reshape(-1, 2)
            out.append(np.stack([np.full(len(xy), layer, np.int32), xy[:, 1], xy[:, 0]],
                                axis=1))
    return np.concatenate(out).astype(np.int32) if out else np.zeros((0, 3), np.int32)


def _gradients(g: np.ndarray, layers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradient magnitude and angle (deg, 0..360, OpenCV's fast arctangent) of the Gaussian
    layers ``layers`` of one octave ``g`` ``(L, rows, cols)``: central differences
    (dx right, dy up), zero on the one-pixel border (which OpenCV's windows skip). Returns
    two ``(L, rows, cols)`` float32 arrays (layers not asked for stay zero)."""
    import cv2  # noqa: PLC0415

    mag = np.zeros_like(g)
    ang = np.zeros_like(g)
    dx = np.zeros(g.shape[1:], np.float32)
    dy = np.zeros(g.shape[1:], np.float32)
    for layer in layers.tolist():
        x = g[layer]
        np.subtract(x[1:-1, 2:], x[1:-1, :-2], out=dx[1:-1, 1:-1])
        np.subtract(x[:-2, 1:-1], x[2:, 1:-1], out=dy[1:-1, 1:-1])
        cv2.cartToPolar(dx, dy, magnitude=mag[layer], angle=ang[layer], angleInDegrees=True)
    return mag, ang


def sift(image: np.ndarray, max_features: int, n_layers: int = 3,
         contrast_threshold: float = 0.015, edge_threshold: float = 10.0,
         octaves: int | None = None, upright: bool = False, sigma: float = NATIVE_SIGMA,
         upsample: bool = False, top_row: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors of an ``(H, W)`` uint8 image, computed only for the
    ``max_features`` strongest: ``(N, 6)`` rows (module docstring; native px) strongest
    first, and ``(N, 128)`` float32 descriptors (OpenCV's, :mod:`agent.vision.sift_kernels`).

    The pyramid and extrema are :func:`detect`'s (the same keypoints); orientations are
    assigned only to the ``max_features`` strongest distinct extrema (each gives at least one
    row, so the strongest rows are the same) and descriptors only to the rows kept.
    ``upsample``: the image doubled first (bilinear, OpenCV's octave -1: the first scale
    ``sigma`` native px is 2 ``sigma`` on the doubled grid). ``upright``: angle 0 (views whose
    image rotation is known, e.g. a forward camera levelled by gravity). ``top_row``: rows
    above it (native px) are not searched (e.g. the sky above a forward camera's horizon)."""
    import cv2  # noqa: PLC0415

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"image must be (H, W) uint8, got {img.shape} {img.dtype}")
    top = int(min(max(top_row, 0), img.shape[0]))
    src = img[top:].astype(np.float32)
    h, w = src.shape
    empty = (np.zeros((0, 6)), np.zeros((0, 128), np.float32))
    if min(h, w) <= 2 * dog_kernels.IMG_BORDER + 2:
        return empty
    f = 2.0 if upsample else 1.0
    grid = cv2.resize(src, (2 * w, 2 * h), interpolation=cv2.INTER_LINEAR) if upsample \
        else src
    sig0 = sigma * f
    sig = gaussian_sigmas(n_layers, sig0)
    base = cv2.GaussianBlur(grid, (0, 0), math.sqrt(max(sig0 ** 2 - (INIT_SIGMA * f) ** 2,
                                                        0.01)))
    threshold = 0.5 * contrast_threshold / n_layers * 255.0
    gauss: list[np.ndarray] = []
    found = np.empty((MAX_RAW_KEYPOINTS, sift_kernels.ROW_WIDTH))
    count = 0
    for o in range(octave_count(grid.shape[1], grid.shape[0], octaves)):
        if min(base.shape) <= 2 * dog_kernels.IMG_BORDER + 2:
            break
        g, d = _octave_stack(base, sig, n_layers)
        count = sift_kernels.refine(d, _extrema(d, n_layers, threshold), o, n_layers,
                                    contrast_threshold, edge_threshold, sig0, found, count)
        gauss.append(g)
        base = np.ascontiguousarray(g[n_layers][::2, ::2])
    rows = found[:count]
    order = np.argsort(-rows[:, sift_kernels.R_RESPONSE], kind="stable")
    rows = rows[order]
    _, first = np.unique(np.round(rows[:, :3], 4), axis=0, return_index=True)
    rows = rows[np.sort(first)][:max_features]
    if len(rows) == 0:
        return empty
    grads = {}
    for o in np.unique(rows[:, sift_kernels.R_OCTAVE]).astype(int).tolist():
        sel = rows[:, sift_kernels.R_OCTAVE] == o
        grads[o] = _gradients(gauss[o], np.unique(rows[sel, sift_kernels.R_LAYER]).astype(int))
    if not upright:
        oriented = np.empty((4 * len(rows), sift_kernels.ROW_WIDTH))
        n = 0
        for o, (mag, ang) in grads.items():
            n = sift_kernels.orient(mag, ang, np.ascontiguousarray(
                rows[rows[:, sift_kernels.R_OCTAVE] == o]), oriented, n)
        rows = oriented[:n]
        order = np.argsort(-rows[:, sift_kernels.R_RESPONSE], kind="stable")
        rows = rows[order][:max_features]
    desc = np.empty((len(rows), 128), np.float32)
    for o, (mag, ang) in grads.items():
        sel = np.flatnonzero(rows[:, sift_kernels.R_OCTAVE] == o)
        if len(sel) == 0:
            continue
        part = np.empty((len(sel), 128), np.float32)
        sift_kernels.describe(mag, ang, np.ascontiguousarray(rows[sel]), part)
        desc[sel] = part
    kp = rows[:, :6].copy()
    kp[:, dog_kernels.KP_X] /= f
    kp[:, dog_kernels.KP_Y] = kp[:, dog_kernels.KP_Y] / f + top
    kp[:, dog_kernels.KP_SIZE] /= f
    return kp, desc
