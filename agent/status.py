"""The agent's status message: its :class:`agent.types.AgentSnapshot` in the wire form
``protocol.messages.AgentReport`` (quantised to integers where the wire carries them)."""

from __future__ import annotations

import math

from agent.types import AgentSnapshot
from protocol.messages import YAW_UNKNOWN_MRAD, AgentReport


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
