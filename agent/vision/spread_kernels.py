"""Compiled kernel of the feature spreading (``agent.vision.features.close_pairs``): the
pairs of keypoints closer than a separation, by a sweep along x. Loaded only where features
are extracted (the vision worker), never by the agent process that only pumps frames."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def sweep_pairs(x: np.ndarray, y: np.ndarray, sep: float) -> np.ndarray:
    """Position pairs ``(M, 2)`` int64 ``(i, j)``, ``i < j``, of the points whose
    coordinates ``x`` (ascending) and ``y`` (``(N,)`` float64, px) lie closer than ``sep``
    px: for each point, its successors until the x gap reaches ``sep``."""
    n = len(x)
    s2 = sep * sep
    cap = 4 * n + 16
    out = np.empty((cap, 2), np.int64)
    m = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[j] - x[i]
            if dx >= sep:
                break
            dy = y[j] - y[i]
            if dx * dx + dy * dy < s2:
                if m == cap:
                    grown = np.empty((2 * cap, 2), np.int64)
                    grown[:m] = out[:m]
                    out, cap = grown, 2 * cap
                out[m, 0] = i
                out[m, 1] = j
                m += 1
    return out[:m]
