"""The formation-error metric: the one figure the agents report, the ground judges
convergence by, and the evaluation computes from the simulator's truth.

Normalisation: the similarity-aligned RMS residual divided by the RMS size of the
*measured* formation about its centroid. Fit ``z = a w + b`` (complex ``a``: rotation and
scale, ``b``: translation) between the desired points ``w`` and the measured ones ``z`` by
least squares; the error is ``rms(z - a w - b) / rms(z - mean z)``, in [0, 1] (1 when the
measured points coincide). Scale-free and independent of any frame: positions in any
right-handed horizontal frame of consistent handedness with the shape.
"""

from __future__ import annotations

import math

import numpy as np


def formation_error(xy: np.ndarray, shape: np.ndarray) -> float:
    """Formation error (module docstring) of ``(k, 2)`` measured horizontal positions
    against ``(k, 2)`` desired ones (metres, or any common unit). NaN when a position is not
    finite, fewer than 2 points are given, or the desired points coincide."""
    xy = np.asarray(xy, float)[:, :2]
    shape = np.asarray(shape, float)[:, :2]
    if len(xy) < 2 or len(xy) != len(shape) or not np.all(np.isfinite(xy)):
        return float("nan")
    z = xy[:, 0] + 1j * xy[:, 1]
    w = shape[:, 0] + 1j * shape[:, 1]
    zc, wc = z - z.mean(), w - w.mean()
    ww = float(np.vdot(wc, wc).real)
    if ww <= 0.0:
        return float("nan")
    zs = math.sqrt(float(np.mean(np.abs(zc) ** 2)))
    if zs < 1e-9:
        return 1.0
    a = np.vdot(wc, zc) / ww
    return float(math.sqrt(float(np.mean(np.abs(zc - a * wc) ** 2))) / zs)
