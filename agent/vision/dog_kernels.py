"""Compiled (numba) inner loop of the native-resolution SIFT detector
(:mod:`agent.vision.dog`): scale-space extrema of one octave's difference-of-Gaussians,
sub-pixel refinement, contrast and edge tests, and orientation assignment.

The arithmetic follows Lowe (2004) as OpenCV's ``SIFT`` implements it (``sift.simd.hpp``:
``findScaleSpaceExtrema``, ``adjustLocalExtrema``, ``calcOrientationHist``), so that the
keypoints' ``size``/``angle``/``octave`` fields mean what OpenCV's descriptor expects.
Images: float32 ``(layers, rows, cols)`` with grey values 0..255. Compiled with
``cache=True`` (see :mod:`agent.vision.ransac_kernels`).
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

_NB: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}

#: pixels of every octave's border where no extremum is sought (OpenCV's SIFT_IMG_BORDER)
IMG_BORDER = 5
MAX_INTERP_STEPS = 5
ORI_HIST_BINS = 36
ORI_SIG_FCTR = 1.5
ORI_RADIUS = 3.0 * ORI_SIG_FCTR
ORI_PEAK_RATIO = 0.8
#: columns of the keypoint rows the kernel returns
KP_X, KP_Y, KP_SIZE, KP_ANGLE, KP_RESPONSE, KP_OCTAVE = range(6)


_A1 = 0.9997878412794807 * 180.0 / math.pi
_A3 = -0.3258083974640975 * 180.0 / math.pi
_A5 = 0.1555786518463281 * 180.0 / math.pi
_A7 = -0.04432655554792128 * 180.0 / math.pi


@nb.njit(**_NB)
def fast_atan2_deg(y: float, x: float) -> float:
    """OpenCV's ``fastAtan2``: atan2(y, x) in degrees, 0..360, within ~0.01 deg."""
    ax, ay = abs(x), abs(y)
    if ax >= ay:
        c = ay / (ax + 2.220446049250313e-16)
        c2 = c * c
        a = (((_A7 * c2 + _A5) * c2 + _A3) * c2 + _A1) * c
    else:
        c = ax / (ay + 2.220446049250313e-16)
        c2 = c * c
        a = 90.0 - (((_A7 * c2 + _A5) * c2 + _A3) * c2 + _A1) * c
    if x < 0:
        a = 180.0 - a
    if y < 0:
        a = 360.0 - a
    return a


@nb.njit(**_NB)
def gauss_row(radius: int, sigma: float) -> np.ndarray:
    """The orientation window's Gaussian weights ``exp(-j^2 / (2 sigma^2))`` for
    ``j = -radius..radius`` (pixels), shape ``(2 radius + 1,)``."""
    expf_scale = -1.0 / (2.0 * sigma * sigma)
    wrow = np.empty(2 * radius + 1)
    for j in range(-radius, radius + 1):
        wrow[j + radius] = math.exp(j * j * expf_scale)
    return wrow


@nb.njit(**_NB)
def smooth_hist(tmp: np.ndarray, hist: np.ndarray) -> float:
    """OpenCV's circular [1 4 6 4 1]/16 smoothing of a raw orientation histogram: ``tmp``
    (``(n + 4,)``, bins at ``2..n+1``; its wrap-around pads are filled here) into ``hist``
    (``(n,)``); returns the maximum."""
    n = hist.shape[0]
    tmp[0], tmp[1] = tmp[n], tmp[n + 1]
    tmp[n + 2], tmp[n + 3] = tmp[2], tmp[3]
    maxval = 0.0
    for i in range(n):
        h = ((tmp[i] + tmp[i + 4]) * (1.0 / 16.0) + (tmp[i + 1] + tmp[i + 3]) * (4.0 / 16.0)
             + tmp[i + 2] * (6.0 / 16.0))
        hist[i] = h
        if h > maxval:
            maxval = h
    return maxval


@nb.njit(**_NB)
def _orientation_hist(img: np.ndarray, r0: int, c0: int, radius: int, sigma: float,
                      hist: np.ndarray) -> float:
    """Smoothed 36-bin gradient-orientation histogram around (r0, c0) of Gaussian layer
    ``img`` (OpenCV's ``calcOrientationHist``); its maximum."""
    n = hist.shape[0]
    tmp = np.zeros(n + 4)
    rows, cols = img.shape
    wrow = gauss_row(radius, sigma)
    bins_per_deg = n / 360.0
    for i in range(-radius, radius + 1):
        y = r0 + i
        if y <= 0 or y >= rows - 1:
            continue
        wi = wrow[i + radius]
        for j in range(-radius, radius + 1):
            x = c0 + j
            if x <= 0 or x >= cols - 1:
                continue
            dx = float(img[y, x + 1]) - float(img[y, x - 1])
            dy = float(img[y - 1, x]) - float(img[y + 1, x])
            b = int(math.floor(bins_per_deg * fast_atan2_deg(dy, dx) + 0.5))
            if b >= n:
                b -= n
            tmp[b + 2] += wi * wrow[j + radius] * math.sqrt(dx * dx + dy * dy)
    return smooth_hist(tmp, hist)


@nb.njit(**_NB)
def _is_extremum(prv: np.ndarray, cur: np.ndarray, nxt: np.ndarray, r0: int,
                 c0: int) -> bool:
    """``cur[r0, c0]`` is >= (if positive) / <= (if negative) its 26 neighbours."""
    val = cur[r0, c0]
    if val > 0:
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                if (cur[r0 + dr, c0 + dc] > val or prv[r0 + dr, c0 + dc] > val
                        or nxt[r0 + dr, c0 + dc] > val):
                    return False
        return True
    for dr in range(-1, 2):
        for dc in range(-1, 2):
            if (cur[r0 + dr, c0 + dc] < val or prv[r0 + dr, c0 + dc] < val
                    or nxt[r0 + dr, c0 + dc] < val):
                return False
    return True


@nb.njit(**_NB)
def _solve3(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float,
            b0: float, b1: float, b2: float) -> tuple[float, float, float, bool]:
    """Solve the symmetric 3x3 system ``A x = b`` (Cramer); (x0, x1, x2, ok)."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        return 0.0, 0.0, 0.0, False
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv = 1.0 / det
    return ((c00 * b0 + c01 * b1 + c02 * b2) * inv, (c01 * b0 + c11 * b1 + c12 * b2) * inv,
            (c02 * b0 + c12 * b1 + c22 * b2) * inv, True)


@nb.njit(**_NB)
def refine_extremum(dog: np.ndarray, layer: int, r: int, c: int, n_layers: int,
                    contrast_threshold: float, edge_threshold: float
                    ) -> tuple[bool, int, int, int, float, float, float, float]:
    """Sub-pixel / sub-scale refinement of the DoG extremum at ``(layer, r, c)`` of one
    octave's ``dog`` ``(n_layers + 2, rows, cols)`` (Brown & Lowe's quadratic fit, OpenCV's
    ``adjustLocalExtrema``), then its contrast and edge tests. Returns (passed, layer, row,
    column it moved to, the offsets xi, xr, xc in layers / px, its contrast)."""
    _, rows, cols = dog.shape
    img_scale = 1.0 / 255.0
    deriv_scale = img_scale * 0.5
    second_scale = img_scale
    cross_scale = img_scale * 0.25
    border = IMG_BORDER
    xi = xr = xc = 0.0
    ok = False
    dD0 = dD1 = dD2 = 0.0
    for _it in range(MAX_INTERP_STEPS):
        d0 = dog[layer - 1]
        d1 = dog[layer]
        d2 = dog[layer + 1]
        dD0 = (float(d1[r, c + 1]) - float(d1[r, c - 1])) * deriv_scale
        dD1 = (float(d1[r + 1, c]) - float(d1[r - 1, c])) * deriv_scale
        dD2 = (float(d2[r, c]) - float(d0[r, c])) * deriv_scale
        v2 = float(d1[r, c]) * 2.0
        dxx = (float(d1[r, c + 1]) + float(d1[r, c - 1]) - v2) * second_scale
        dyy = (float(d1[r + 1, c]) + float(d1[r - 1, c]) - v2) * second_scale
        dss = (float(d2[r, c]) + float(d0[r, c]) - v2) * second_scale
        dxy = (float(d1[r + 1, c + 1]) - float(d1[r + 1, c - 1])
               - float(d1[r - 1, c + 1]) + float(d1[r - 1, c - 1])) * cross_scale
        dxs = (float(d2[r, c + 1]) - float(d2[r, c - 1])
               - float(d0[r, c + 1]) + float(d0[r, c - 1])) * cross_scale
        dys = (float(d2[r + 1, c]) - float(d2[r - 1, c])
               - float(d0[r + 1, c]) + float(d0[r - 1, c])) * cross_scale
        x0, x1, x2, solved = _solve3(dxx, dxy, dxs, dyy, dys, dss, dD0, dD1, dD2)
        if not solved:
            break
        xc, xr, xi = -x0, -x1, -x2
        if abs(xi) < 0.5 and abs(xr) < 0.5 and abs(xc) < 0.5:
            ok = True
            break
        if abs(xi) > 1e6 or abs(xr) > 1e6 or abs(xc) > 1e6:
            break
        c += int(round(xc))
        r += int(round(xr))
        layer += int(round(xi))
        if (layer < 1 or layer > n_layers or c < border or c >= cols - border
                or r < border or r >= rows - border):
            break
    if not ok:
        return False, layer, r, c, xi, xr, xc, 0.0
    d1 = dog[layer]
    t = dD0 * xc + dD1 * xr + dD2 * xi
    contr = float(d1[r, c]) * img_scale + t * 0.5
    if abs(contr) * n_layers < contrast_threshold:
        return False, layer, r, c, xi, xr, xc, contr
    v2 = float(d1[r, c]) * 2.0
    dxx = (float(d1[r, c + 1]) + float(d1[r, c - 1]) - v2) * second_scale
    dyy = (float(d1[r + 1, c]) + float(d1[r - 1, c]) - v2) * second_scale
    dxy = (float(d1[r + 1, c + 1]) - float(d1[r + 1, c - 1])
           - float(d1[r - 1, c + 1]) + float(d1[r - 1, c - 1])) * cross_scale
    tr = dxx + dyy
    det = dxx * dyy - dxy * dxy
    passed = not (det <= 0 or tr * tr * edge_threshold >= (edge_threshold + 1) ** 2 * det)
    return passed, layer, r, c, xi, xr, xc, contr


@nb.njit(**_NB)
def octave_keypoints(gauss: np.ndarray, dog: np.ndarray, octave: int, n_layers: int,
                     contrast_threshold: float, edge_threshold: float, sigma: float,
                     upright: bool, out: np.ndarray, count: int) -> int:
    """Keypoints of one octave appended to ``out`` from row ``count``; the new count.

    gauss ``(n_layers + 3, rows, cols)``, dog ``(n_layers + 2, rows, cols)`` float32 of
    octave ``octave`` (0 = native resolution). Rows of ``out`` (``(M, 6)`` float64): x, y
    (native px), size (diameter, native px: ``2 sigma 2^(octave + layer / n_layers)``),
    angle (deg, OpenCV's convention; 0 when ``upright``), response (|DoG| at the extremum),
    octave code (``octave + (layer << 8) + (round((xi + 0.5) 255) << 16)``, OpenCV's
    packing). Stops when ``out`` is full.
    """
    _, rows, cols = dog.shape
    threshold = 0.5 * contrast_threshold / n_layers * 255.0
    hist = np.zeros(ORI_HIST_BINS)
    cap = out.shape[0]
    border = IMG_BORDER
    for layer0 in range(1, n_layers + 1):
        cur = dog[layer0]
        prv = dog[layer0 - 1]
        nxt = dog[layer0 + 1]
        for r0 in range(border, rows - border):
            for c0 in range(border, cols - border):
                if abs(cur[r0, c0]) <= threshold or not _is_extremum(prv, cur, nxt, r0, c0):
                    continue
                ok, layer, r, c, xi, xr, xc, contr = refine_extremum(
                    dog, layer0, r0, c0, n_layers, contrast_threshold, edge_threshold)
                if not ok:
                    continue
                scale = float(1 << octave)
                kx = (c + xc) * scale
                ky = (r + xr) * scale
                size = sigma * 2.0 ** ((layer + xi) / n_layers) * scale * 2.0
                code = float(octave + (layer << 8) + (int(round((xi + 0.5) * 255)) << 16))
                resp = abs(contr)
                if upright:
                    if count >= cap:
                        return count
                    out[count, 0], out[count, 1], out[count, 2] = kx, ky, size
                    out[count, 3], out[count, 4], out[count, 5] = 0.0, resp, code
                    count += 1
                    continue
                scl_octv = size * 0.5 / scale
                omax = _orientation_hist(gauss[layer], r, c, int(round(ORI_RADIUS * scl_octv)),
                                         ORI_SIG_FCTR * scl_octv, hist)
                mag_thr = omax * ORI_PEAK_RATIO
                n = ORI_HIST_BINS
                for j in range(n):
                    left = hist[j - 1] if j > 0 else hist[n - 1]
                    right = hist[j + 1] if j < n - 1 else hist[0]
                    if hist[j] > left and hist[j] > right and hist[j] >= mag_thr:
                        b = j + 0.5 * (left - right) / (left - 2.0 * hist[j] + right)
                        if b < 0:
                            b += n
                        elif b >= n:
                            b -= n
                        angle = 360.0 - (360.0 / n) * b
                        if abs(angle - 360.0) < 1.2e-7:
                            angle = 0.0
                        if count >= cap:
                            return count
                        out[count, 0], out[count, 1], out[count, 2] = kx, ky, size
                        out[count, 3], out[count, 4], out[count, 5] = angle, resp, code
                        count += 1
    return count
