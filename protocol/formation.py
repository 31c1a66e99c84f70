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
from collections.abc import Mapping

import numpy as np


def formation_errors(xy: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """Formation error (module docstring) of measured horizontal positions ``(..., k, 2)``
    against the desired ``(k, 2)``, vectorised over the leading axes: returns ``(...)``.
    NaN where a position is not finite or the desired points coincide; 1.0 where the
    measured points coincide."""
    xy = np.asarray(xy, float)[..., :2]
    shape = np.asarray(shape, float)[:, :2]
    if xy.shape[-2] != len(shape):
        raise ValueError(f"{xy.shape[-2]} measured points for {len(shape)} desired ones")
    z = xy[..., 0] + 1j * xy[..., 1]
    w = shape[:, 0] + 1j * shape[:, 1]
    wc = w - w.mean()
    ww = float(np.sum(np.abs(wc) ** 2))
    if len(shape) < 2 or ww <= 0.0:
        return np.full(z.shape[:-1], np.nan)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        zc = z - z.mean(axis=-1, keepdims=True)
        a = np.sum(np.conj(wc) * zc, axis=-1, keepdims=True) / ww
        zs = np.sqrt(np.mean(np.abs(zc) ** 2, axis=-1))
        resid = np.sqrt(np.mean(np.abs(zc - a * wc) ** 2, axis=-1))
        err = np.where(zs < 1e-9, 1.0, resid / np.where(zs < 1e-9, 1.0, zs))
    return np.where(np.all(np.isfinite(z), axis=-1), err, np.nan)


def formation_error(xy: np.ndarray, shape: np.ndarray) -> float:
    """Formation error (module docstring) of ``(k, 2)`` measured horizontal positions
    against ``(k, 2)`` desired ones (metres, or any common unit). NaN when a position is not
    finite, fewer than 2 points are given, or the desired points coincide."""
    xy = np.asarray(xy, float)
    if xy.ndim != 2 or len(xy) < 2 or len(xy) != len(shape):
        return float("nan")
    return float(formation_errors(xy, shape))


def placed_formation(xy: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """The desired ``(k, 2)`` shape placed on measured ``(k, 2)`` horizontal positions ``xy``
    by the metric's least-squares similarity (module docstring: ``a w + b``), in the frame
    and unit of ``xy``: where each vehicle should be for a zero error. NaN when a position
    is not finite or the desired points coincide."""
    xy = np.asarray(xy, float)[:, :2]
    shape = np.asarray(shape, float)[:, :2]
    if len(xy) != len(shape):
        raise ValueError(f"{len(xy)} measured points for {len(shape)} desired ones")
    z = xy[:, 0] + 1j * xy[:, 1]
    w = shape[:, 0] + 1j * shape[:, 1]
    wc = w - w.mean()
    ww = float(np.sum(np.abs(wc) ** 2))
    if len(shape) < 2 or ww <= 0.0 or not np.all(np.isfinite(z)):
        return np.full((len(shape), 2), np.nan)
    a = np.sum(np.conj(wc) * (z - z.mean())) / ww
    p = a * wc + z.mean()
    return np.column_stack([p.real, p.imag])


def formation_error_3d(p: np.ndarray, shape: np.ndarray) -> float:
    """3-D formation error of measured positions ``(k, 3)`` (x, y horizontal in a frame of
    the shape's handedness, z up; metres) against the desired ``(k, 3)``: the same figure
    as :func:`formation_error` with the similarity restricted to what agents sharing
    "up" but no heading leave free — rotation about the vertical, one scale for all
    three axes, translation. ``p = s (R_z w) + b`` is fitted by least squares (closed
    form: the rotation as in 2-D, then the scale over both parts); the error is
    ``rms(p - fit) / rms(p - mean p)``. NaN when a position is not finite or the desired
    points coincide, 1.0 when the measured points coincide."""
    p = np.asarray(p, float)
    w = np.asarray(shape, float)
    if p.ndim != 2 or p.shape[1] != 3 or w.shape != p.shape or len(p) < 2:
        return float("nan")
    if not np.all(np.isfinite(p)):
        return float("nan")
    pc = p - p.mean(axis=0)
    wc = w - w.mean(axis=0)
    zc = pc[:, 0] + 1j * pc[:, 1]
    vc = wc[:, 0] + 1j * wc[:, 1]
    ww = float(np.sum(np.abs(vc) ** 2) + np.sum(wc[:, 2] ** 2))
    if ww <= 0.0:
        return float("nan")
    cross = complex(np.sum(np.conj(vc) * zc))
    rot = cross / abs(cross) if abs(cross) > 1e-300 else 1.0
    s = max(0.0, (abs(cross) + float(np.sum(wc[:, 2] * pc[:, 2]))) / ww)
    size = math.sqrt(float(np.mean(np.sum(pc ** 2, axis=1))))
    if size < 1e-9:
        return 1.0
    rh = zc - s * rot * vc
    rz = pc[:, 2] - s * wc[:, 2]
    return math.sqrt(float(np.mean(np.abs(rh) ** 2 + rz ** 2))) / size


def local_formation_error(
    positions_m: Mapping[int, np.ndarray], shape: np.ndarray, self_id: int
) -> float:
    """Formation error (:func:`formation_error`, 3-D: :func:`formation_error_3d`) of an agent's
    neighbourhood, as the agent sees it.

    ``positions_m`` maps neighbour id -> (2,) position in a frame of the same handedness as
    ``shape`` (the agent itself at the origin; level-frame positions times
    :data:`protocol.geometry.LEVEL_TO_SHAPE`); ``shape`` is the desired ``(n, 2)`` formation
    indexed by vehicle id. NaN with fewer than 2 neighbours (nothing to compare).
    """
    ids = [self_id, *sorted(positions_m)]
    if len(ids) < 3:
        return float("nan")
    if shape.shape[1] == 3:  # 3-D formations: positions (x, y, dz)
        p3 = np.array([[0.0, 0.0, 0.0]] + [np.asarray(positions_m[j], float)[:3]
                                           for j in ids[1:]])
        return formation_error_3d(p3, np.asarray([shape[j] for j in ids], float))
    xy = np.array([[0.0, 0.0]] + [np.asarray(positions_m[j], float)[:2] for j in ids[1:]])
    return formation_error(xy, np.asarray([shape[j][:2] for j in ids], float))
