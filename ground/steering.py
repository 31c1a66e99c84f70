"""The operator's steering of the leader (pure: time passed in).

A leader-follower mission (``formation.leader``) is steered by the operator: a velocity in
the leader's own level frame (forward, right, m/s) and a yaw rate (deg/s, clockwise +).
For tests the mission carries a script, ``formation.steer``: ``(t_s, forward, right,
yaw_rate)`` points, linear in between, played from the formation's first convergence
(:func:`steer_at`). From the dashboard or the keyboard the operator sends the same triple;
:class:`SteerSource` merges the two (a manual command wins while it is fresh) into what the
ground station sends to the leader (``protocol.messages.Steer``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: a manual command (dashboard, keyboard) is flown this long after it came (s, core clock)
MANUAL_HOLD_S = 0.6


def steer_at(script: Sequence[Sequence[float]], t_s: float
             ) -> tuple[float, float, float] | None:
    """The scripted command ``(forward_mps, right_mps, yaw_rate_dps)`` at ``t_s`` seconds
    into the script: linear between points, the first point's values before it, None after
    the last point (the script is over)."""
    if not script:
        return None
    pts = np.asarray(script, float).reshape(-1, 4)
    if t_s > pts[-1, 0]:
        return None
    return (float(np.interp(t_s, pts[:, 0], pts[:, 1])),
            float(np.interp(t_s, pts[:, 0], pts[:, 2])),
            float(np.interp(t_s, pts[:, 0], pts[:, 3])))


def script_duration_s(script: Sequence[Sequence[float]]) -> float:
    """Seconds from the script's start to its last point (0 for no script)."""
    return float(script[-1][0]) if script else 0.0


def script_path_length_m(script: Sequence[Sequence[float]], dt: float = 0.05) -> float:
    """Length (m) of the path the leader flies under the script (speed integrated)."""
    if not script:
        return 0.0
    ts = np.arange(0.0, script_duration_s(script) + dt, dt)
    v = np.array([steer_at(script, t) or (0.0, 0.0, 0.0) for t in ts])
    return float(np.sum(np.hypot(v[:, 0], v[:, 1])) * dt)


@dataclass
class SteerSource:
    """What the ground sends to the leader now: the manual command while fresh
    (:data:`MANUAL_HOLD_S`), else the script while it plays. Times: the core's clock (s);
    ``speed``: simulated seconds per core second (the script is in mission seconds)."""

    script: tuple[tuple[float, float, float, float], ...] = ()
    speed: float = 1.0
    _manual: tuple[float, float, float, float] | None = None
    _manual_hold_s: float = MANUAL_HOLD_S

    def manual(self, t_s: float, forward_mps: float, right_mps: float,
               yaw_rate_dps: float, hold_s: float = MANUAL_HOLD_S) -> None:
        """An operator command from the dashboard or keyboard at ``t_s``, flown for
        ``hold_s`` seconds unless renewed."""
        self._manual = (float(t_s), float(forward_mps), float(right_mps), float(yaw_rate_dps))
        self._manual_hold_s = float(hold_s)

    def command(self, t_s: float, script_since_s: float | None
                ) -> tuple[float, float, float] | None:
        """The command to send at ``t_s`` (None: nothing to send): the fresh manual one,
        else the script at ``(t_s - script_since_s) * speed`` seconds when it plays."""
        m = self._manual
        if m is not None and t_s - m[0] <= self._manual_hold_s:
            return m[1], m[2], m[3]
        if script_since_s is None:
            return None
        return steer_at(self.script, (t_s - script_since_s) * self.speed)
