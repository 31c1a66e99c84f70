"""Compiled (numba) stages of the fast SIFT front end (:func:`agent.vision.dog.sift`):
sub-pixel refinement of scale-space extrema found by a vectorised scan, orientation
assignment and the 128-d descriptor, both from per-layer gradients computed once.

The arithmetic is OpenCV's ``SIFT`` (``sift.simd.hpp``: ``adjustLocalExtrema``,
``calcOrientationHist``, ``calcSIFTDescriptor``; Lowe 2004): the same window radii, Gaussian
weights, tri-linear histogram interpolation, 0.2 clipping and 512 scaling rounded to whole
numbers, so that a descriptor equals OpenCV's on the same keypoint and pyramid within float
rounding (``tests/agent/test_vision_dog.py`` checks it against OpenCV's ``compute``).
What differs is only where the work goes: gradient magnitude and angle are computed once per
pyramid layer (``cv2.cartToPolar``, the same fast arctangent as OpenCV's) instead of once per
keypoint window, and orientations and descriptors only for the keypoints kept.

Images: float32 ``(layers, rows, cols)`` with grey values 0..255. Compiled with
``cache=True`` (see :mod:`agent.vision.ransac_kernels`).
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np

from agent.vision.dog_kernels import gauss_row, refine_extremum, smooth_hist

_NB: dict[str, Any] = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}

ORI_HIST_BINS = 36
ORI_SIG_FCTR = 1.5
ORI_RADIUS = 3.0 * ORI_SIG_FCTR
ORI_PEAK_RATIO = 0.8
DESCR_WIDTH = 4
DESCR_BINS = 8
DESCR_SCL_FCTR = 3.0
DESCR_MAG_THR = 0.2
INT_DESCR_FCTR = 512.0
#: columns of the refined keypoint rows (:func:`refine`): x, y (px of the pyramid's base
#: grid), size (diameter, base px), angle (deg), response, OpenCV octave code, then the
#: integer position in its octave: row, column, layer, octave
R_X, R_Y, R_SIZE, R_ANGLE, R_RESPONSE, R_CODE, R_ROW, R_COL, R_LAYER, R_OCTAVE = range(10)
ROW_WIDTH = 10


@nb.njit(**_NB)
def refine(dog: np.ndarray, cands: np.ndarray, octave: int, n_layers: int,
           contrast_threshold: float, edge_threshold: float, sigma: float,
           out: np.ndarray, count: int) -> int:
    """Refine the extrema ``cands`` (``(M, 3)`` int: layer, row, column of octave
    ``octave``'s DoG ``dog`` ``(n_layers + 2, rows, cols)``) and append the keypoints that
    pass the contrast and edge tests to ``out`` (``(cap, ROW_WIDTH)`` float64) from row
    ``count``; the new count (stops when ``out`` is full). Angle 0 (see :func:`orient`)."""
    cap = out.shape[0]
    for k in range(cands.shape[0]):
        ok, layer, r, c, xi, xr, xc, contr = refine_extremum(
            dog, int(cands[k, 0]), int(cands[k, 1]), int(cands[k, 2]), n_layers,
            contrast_threshold, edge_threshold)
        if not ok:
            continue
        if count >= cap:
            return count
        scale = float(1 << octave)
        out[count, R_X] = (c + xc) * scale
        out[count, R_Y] = (r + xr) * scale
        out[count, R_SIZE] = sigma * 2.0 ** ((layer + xi) / n_layers) * scale * 2.0
        out[count, R_ANGLE] = 0.0
        out[count, R_RESPONSE] = abs(contr)
        out[count, R_CODE] = float(octave + (layer << 8) + (int(round((xi + 0.5) * 255)) << 16))
        out[count, R_ROW] = r
        out[count, R_COL] = c
        out[count, R_LAYER] = layer
        out[count, R_OCTAVE] = octave
        count += 1
    return count


@nb.njit(**_NB)
def _orientation_hist(mag: np.ndarray, ang: np.ndarray, r0: int, c0: int, radius: int,
                      sigma: float, hist: np.ndarray) -> float:
    """OpenCV's ``calcOrientationHist`` on precomputed gradients of one Gaussian layer
    (``mag``, ``ang`` deg ``(rows, cols)``; border pixels excluded as OpenCV's): the
    smoothed 36-bin histogram in ``hist`` and its maximum."""
    n = hist.shape[0]
    tmp = np.zeros(n + 4)
    rows, cols = mag.shape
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
            b = int(math.floor(bins_per_deg * ang[y, x] + 0.5))
            if b >= n:
                b -= n
            tmp[b + 2] += wi * wrow[j + radius] * mag[y, x]
    return smooth_hist(tmp, hist)


@nb.njit(**_NB)
def orient(mag: np.ndarray, ang: np.ndarray, rows_in: np.ndarray, out: np.ndarray,
           count: int) -> int:
    """Orientations of the keypoint rows ``rows_in`` (``(M, ROW_WIDTH)``, one octave;
    ``mag``/``ang`` ``(layers, rows, cols)`` that octave's Gaussian-layer gradients): each
    row is appended to ``out`` once per histogram peak within 0.8 of the highest (OpenCV's
    rule), in ``rows_in`` order, with its angle set; the new count."""
    n = ORI_HIST_BINS
    hist = np.zeros(n)
    cap = out.shape[0]
    for k in range(rows_in.shape[0]):
        scale = float(1 << int(rows_in[k, R_OCTAVE]))
        scl_octv = rows_in[k, R_SIZE] * 0.5 / scale
        layer = int(rows_in[k, R_LAYER])
        omax = _orientation_hist(mag[layer], ang[layer], int(rows_in[k, R_ROW]),
                                 int(rows_in[k, R_COL]), int(round(ORI_RADIUS * scl_octv)),
                                 ORI_SIG_FCTR * scl_octv, hist)
        mag_thr = omax * ORI_PEAK_RATIO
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
                out[count] = rows_in[k]
                out[count, R_ANGLE] = angle
                count += 1
    return count


@nb.njit(**_NB)
def _clip_range(jlo: int, jhi: int, a: float, b: float, d: int) -> tuple[int, int]:
    """The integers j in [jlo, jhi] where -1 < a j + b < d could hold (one extra on each
    side: the exact test stays in the caller)."""
    if abs(a) < 1e-12:
        return (jlo, jhi) if -1 < b < d else (1, 0)
    j1 = (-1 - b) / a
    j2 = (d - b) / a
    if j1 > j2:
        j1, j2 = j2, j1
    return max(jlo, int(math.floor(j1)) - 1), min(jhi, int(math.ceil(j2)) + 1)


@nb.njit(**_NB)
def describe(mag: np.ndarray, ang: np.ndarray, rows_in: np.ndarray, out: np.ndarray) -> None:
    """OpenCV's ``calcSIFTDescriptor`` for each keypoint row of ``rows_in`` (one octave;
    gradients as :func:`orient`'s) into ``out[k]`` (``(M, 128)`` float32): 4x4 cells of 8
    orientation bins, tri-linear interpolation, Gaussian weight of half the window, clipped
    at 0.2 of the norm, scaled to 512 and rounded to whole numbers (0..255)."""
    d = DESCR_WIDTH
    n = DESCR_BINS
    bins_per_deg = n / 360.0
    exp_scale = -1.0 / (d * d * 0.5)
    hist = np.zeros((d + 2) * (d + 2) * (n + 2))
    dst = np.zeros(d * d * n)
    for k in range(rows_in.shape[0]):
        octave = int(rows_in[k, R_OCTAVE])
        scale = 1.0 / float(1 << octave)
        layer = int(rows_in[k, R_LAYER])
        mg = mag[layer]
        an = ang[layer]
        nrows, ncols = mg.shape
        px = rows_in[k, R_X] * scale
        py = rows_in[k, R_Y] * scale
        ptx = int(round(px))
        pty = int(round(py))
        ori = 360.0 - rows_in[k, R_ANGLE]
        if abs(ori - 360.0) < 1.2e-7:
            ori = 0.0
        scl = rows_in[k, R_SIZE] * scale * 0.5
        hist_width = DESCR_SCL_FCTR * scl
        radius = int(round(hist_width * 1.4142135623730951 * (d + 1) * 0.5))
        radius = min(radius, int(math.sqrt(float(ncols * ncols + nrows * nrows))))
        t = ori * (math.pi / 180.0)
        cos_t = math.cos(t) / hist_width
        sin_t = math.sin(t) / hist_width
        hist[:] = 0.0
        # the Gaussian weight depends only on |(i, j)| (a rotation keeps it): separable
        ex = np.empty(2 * radius + 1)
        for i in range(-radius, radius + 1):
            ex[i + radius] = math.exp(i * i * exp_scale / (hist_width * hist_width))
        half = d / 2 - 0.5
        for i in range(-radius, radius + 1):
            r = pty + i
            if r <= 0 or r >= nrows - 1:
                continue
            wi = ex[i + radius]
            mrow = mg[r]
            arow = an[r]
            # the columns whose (rbin, cbin) fall inside (-1, d)^2: both are linear in j
            jlo = max(-radius, 1 - ptx)
            jhi = min(radius, ncols - 2 - ptx)
            jlo, jhi = _clip_range(jlo, jhi, sin_t, i * cos_t + half, d)
            jlo, jhi = _clip_range(jlo, jhi, cos_t, -i * sin_t + half, d)
            for j in range(jlo, jhi + 1):
                c = ptx + j
                rbin = j * sin_t + i * cos_t + half
                cbin = j * cos_t - i * sin_t + half
                if not (rbin > -1 and rbin < d and cbin > -1 and cbin < d):
                    continue
                obin = (arow[c] - ori) * bins_per_deg
                m = mrow[c] * (wi * ex[j + radius])
                r0 = int(math.floor(rbin))
                c0 = int(math.floor(cbin))
                o0 = int(math.floor(obin))
                rbin -= r0
                cbin -= c0
                obin -= o0
                if o0 < 0:
                    o0 += n
                if o0 >= n:
                    o0 -= n
                v_r1 = m * rbin
                v_r0 = m - v_r1
                v_rc11 = v_r1 * cbin
                v_rc10 = v_r1 - v_rc11
                v_rc01 = v_r0 * cbin
                v_rc00 = v_r0 - v_rc01
                v_rco111 = v_rc11 * obin
                v_rco110 = v_rc11 - v_rco111
                v_rco101 = v_rc10 * obin
                v_rco100 = v_rc10 - v_rco101
                v_rco011 = v_rc01 * obin
                v_rco010 = v_rc01 - v_rco011
                v_rco001 = v_rc00 * obin
                v_rco000 = v_rc00 - v_rco001
                idx = ((r0 + 1) * (d + 2) + c0 + 1) * (n + 2) + o0
                hist[idx] += v_rco000
                hist[idx + 1] += v_rco001
                hist[idx + (n + 2)] += v_rco010
                hist[idx + (n + 3)] += v_rco011
                hist[idx + (d + 2) * (n + 2)] += v_rco100
                hist[idx + (d + 2) * (n + 2) + 1] += v_rco101
                hist[idx + (d + 3) * (n + 2)] += v_rco110
                hist[idx + (d + 3) * (n + 2) + 1] += v_rco111
        for i in range(d):
            for j in range(d):
                idx = ((i + 1) * (d + 2) + (j + 1)) * (n + 2)
                hist[idx] += hist[idx + n]
                hist[idx + 1] += hist[idx + n + 1]
                for b in range(n):
                    dst[(i * d + j) * n + b] = hist[idx + b]
        nrm2 = 0.0
        for b in range(d * d * n):
            nrm2 += dst[b] * dst[b]
        thr = math.sqrt(nrm2) * DESCR_MAG_THR
        nrm2 = 0.0
        for b in range(d * d * n):
            v = min(dst[b], thr)
            dst[b] = v
            nrm2 += v * v
        f = INT_DESCR_FCTR / max(math.sqrt(nrm2), 1.1920929e-07)
        for b in range(d * d * n):
            out[k, b] = min(max(round(dst[b] * f), 0.0), 255.0)
