"""The agent's status message: its :class:`agent.types.AgentSnapshot` in the wire form
``protocol.messages.AgentReport`` (quantised to integers where the wire carries them)."""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable
from typing import Protocol

import numpy as np

from agent.types import AgentSnapshot, NeighbourFix
from protocol.geometry import rot2
from protocol.messages import YAW_UNKNOWN_MRAD, AgentReport


class _Placing(Protocol):
    """What :func:`second_hand_fixes` needs of the agent's core (``agent.core.AgentCore``)."""

    def fix(self, vehicle_id: int) -> NeighbourFix | None: ...

    def carry(self, position_m: np.ndarray, stamp_s: float, now_s: float) -> np.ndarray: ...

    def filtered_relative_yaw(self, vehicle_id: int, at_s: float | None = None) -> float: ...


def _clip(x: float, lo: int, hi: int) -> int:
    """``round(x)`` clipped to [lo, hi]; ``hi`` for a non-finite ``x``."""
    return int(max(lo, min(hi, round(x)))) if math.isfinite(x) else hi


def build_report(snap: AgentSnapshot, sequence: int, stamp_us: int, tx_bps: float = 0.0,
                 rx_bps: float = 0.0, rejects: int = 0) -> AgentReport:
    """The report of ``snap`` with sequence number ``sequence``, wall-clock ``stamp_us``
    (µs), link usage ``tx_bps``/``rx_bps`` (wire bytes/s on the inter-agent streams) and
    the decoder reject count. Neighbour entries: age ms, quality ‰, position cm, relative
    yaw mrad (:data:`protocol.messages.YAW_UNKNOWN_MRAD` when unknown); own velocity cm/s;
    an unknown altitude is sent as -1."""
    nb = tuple((v.vehicle_id, _clip(v.age_s * 1000, 0, 10**7),
                _clip(v.quality * 1000, 0, 1000),
                _clip(v.position_m[0] * 100, -10**7, 10**7),
                _clip(v.position_m[1] * 100, -10**7, 10**7),
                _clip(v.relative_yaw_rad * 1000, -3142, YAW_UNKNOWN_MRAD))
               for v in snap.neighbours)
    return AgentReport(
        snap.vehicle_id, sequence, stamp_us, snap.phase, snap.failsafes,
        snap.altitude_m if math.isfinite(snap.altitude_m) else -1.0,
        snap.gains_version, snap.local_error, snap.avoidance_rad, snap.stopped,
        snap.gridlock, snap.speed_mps, nb, tx_bps, rx_bps, rejects,
        (_clip(snap.velocity_level_mps[0] * 100, -10**5, 10**5),
         _clip(snap.velocity_level_mps[1] * 100, -10**5, 10**5)), int(snap.slot))


def second_hand_fixes(core: _Placing, j: int, entries: Iterable[tuple[int, int, int, int, int,
                                                                     int]],
                      now_s: float, skip: Collection[int], max_age_s: float
                      ) -> list[NeighbourFix]:
    """Agents placed second hand from neighbour ``j``'s status: ``entries`` are its report's
    neighbour entries ``(k, age_ms, quality_pm, x_cm, y_cm, yaw_mrad)`` (``j``'s estimates of
    ``k`` in ``j``'s level frame), read at ``now_s`` (s, this agent's clock). Each ``k`` not
    in ``skip`` (this agent; ``j`` itself never) is placed through our newest
    estimate of ``j`` (carried to the entry's stamp) and ``j``'s relative yaw then; none
    when our estimate of ``j`` is older than ``max_age_s`` or has no relative yaw. Returns
    fixes in this agent's level frame at the entries' stamps (quality 0.5)."""
    fj = core.fix(j)
    if fj is None or not math.isfinite(fj.relative_yaw_rad) or now_s - fj.stamp_s > max_age_s:
        return []
    out = []
    for k, age_ms, _q, x_cm, y_cm, _yaw in entries:
        if k in skip or k == j:
            continue
        stamp = now_s - age_ms * 1e-3
        p_j = core.carry(np.asarray(fj.position_m, float), fj.stamp_s, stamp)
        psi = core.filtered_relative_yaw(j, stamp)  # j's heading then
        psi = psi if math.isfinite(psi) else fj.relative_yaw_rad
        p_k = p_j + rot2(psi) @ np.array([x_cm, y_cm]) * 0.01
        out.append(NeighbourFix(k, (float(p_k[0]), float(p_k[1])), stamp, 0.5))
    return out
