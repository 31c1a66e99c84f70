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

from agent.vision import dog_kernels

if TYPE_CHECKING:
    import cv2

#: Gaussian sigma (native px) of the first scale. OpenCV's 1.6 on the doubled image is 0.8
#: native px; on the native grid a scale that fine is undersampled (the blur kernels are
#: 3-5 taps, the quadratic sub-pixel fit is biased): 1.0 gave rotation errors nearer
#: OpenCV's on bench/featurelink.py's pairs (0.8: about 2x OpenCV's; 1.0 and 1.2: 1.1-1.4x)
NATIVE_SIGMA = 1.0
#: blur the camera image is assumed to carry already (px)
INIT_SIGMA = 0.5
#: most keypoints one octave may yield before the cap (raw, before the best are kept)
MAX_RAW_KEYPOINTS = 20000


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
        g = np.empty((n_layers + 3, *base.shape), np.float32)
        g[0] = base
        for i in range(1, n_layers + 3):
            cv2.GaussianBlur(g[i - 1], (0, 0), sig[i], dst=g[i])
        d = g[1:] - g[:-1]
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
