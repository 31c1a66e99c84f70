"""Dead reckoning in the agent's own odometry frame (pure: time passed in).

The odometry frame is NED-aligned and integrated from the autopilot's velocity estimate
and IMU yaw. It only carries neighbour fixes from their capture time to now (a few hundred
ms); it never leaves the agent and is never a position reported by the autopilot.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from protocol.geometry import rot2, wrap_pi


class Odometry:
    """Dead reckoning from the velocity estimate and IMU yaw, kept for ``horizon_s``
    seconds to carry neighbour fixes (level frame) from capture time to now."""

    def __init__(self, horizon_s: float = 5.0) -> None:
        self._hist: deque[tuple[float, float, float, float]] = deque()
        self._horizon = horizon_s

    def update(self, t_s: float, v_north: float, v_east: float, yaw_rad: float) -> None:
        """Integrate to ``t_s`` with the NED velocity (m/s) and record the yaw (rad)."""
        if self._hist:
            t0, x0, y0, _ = self._hist[-1]
            dt = min(max(t_s - t0, 0.0), 1.0)
            x, y = x0 + v_north * dt, y0 + v_east * dt
        else:
            x = y = 0.0
        self._hist.append((t_s, x, y, yaw_rad))
        while len(self._hist) > 2 and self._hist[0][0] < t_s - self._horizon:
            self._hist.popleft()

    def at(self, t_s: float) -> tuple[float, float, float] | None:
        """(north m, east m, yaw rad) at ``t_s`` (linear interpolation; clamped to the kept
        history); None before the first update."""
        if not self._hist:
            return None
        h = self._hist
        if t_s <= h[0][0]:
            return h[0][1:]
        if t_s >= h[-1][0]:
            return h[-1][1:]
        for k in range(len(h) - 1, 0, -1):
            ta, tb = h[k - 1][0], h[k][0]
            if ta <= t_s <= tb:
                f = 0.0 if tb <= ta else (t_s - ta) / (tb - ta)
                xa, ya, wa = h[k - 1][1:]
                xb, yb, wb = h[k][1:]
                return (xa + f * (xb - xa), ya + f * (yb - ya), wa + f * wrap_pi(wb - wa))
        return h[-1][1:]

    def carry(self, position_m: np.ndarray, stamp_s: float, now_s: float) -> np.ndarray:
        """A level-frame position (2,) fixed at ``stamp_s`` expressed in the level frame at
        ``now_s`` (compensates own translation and yaw since capture)."""
        a, b = self.at(stamp_s), self.at(now_s)
        if a is None or b is None:
            return np.asarray(position_m, float)
        p_world = np.array(a[:2]) + rot2(a[2]) @ np.asarray(position_m, float)
        return rot2(b[2]).T @ (p_world - np.array(b[:2]))
