"""Ground-truth record of a simulation run (never offered to agents).

``truth.jsonl`` in the run folder, one JSON object per line:
- ``{"type": "meta", ...}`` first: mission name, vehicle count, world seed, spawn points;
- ``{"type": "state", "t": s, "pos_enu": [[x, y, z]...], "vel_enu": [...],
  "att": [[roll, pitch, yaw_ned]...], "agl": [...], "armed": [...], "alive": [...],
  "mode": [...]}`` at ``truth_rate_hz`` (ENU metres, m/s, radians; body FRD w.r.t. NED);
- ``{"type": "event", "t": s, "event": kind, ...}`` for collisions, arming, modes, faults.
:func:`read_truth` loads it back into arrays.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.records import JsonlWriter


class TruthRecorder:
    """Writes truth lines to ``path`` (a new file), each in one system call
    (``protocol.records.JsonlWriter``: a kill -9 leaves whole lines only).
    ``flush_every`` is kept for callers; nothing is buffered."""

    def __init__(self, path: str | Path, meta: dict[str, Any], flush_every: int = 50) -> None:
        self.path = Path(path)
        self._f = JsonlWriter(self.path, truncate=True)
        self._n = 0
        self._flush_every = flush_every
        self._write({"type": "meta", **meta})

    def _write(self, obj: dict[str, Any]) -> None:
        self._f.write(obj, separators=(",", ":"))
        self._n += 1

    def state(self, t: float, pos_enu: np.ndarray, vel_enu: np.ndarray, att: np.ndarray,
              agl: np.ndarray, armed: list[bool], alive: list[bool], mode: list[str]) -> None:
        """One state line at sim time ``t`` (s): ``(N, 3)`` ENU positions (m) and velocities
        (m/s), ``(N, 3)`` roll/pitch/yaw of body FRD w.r.t. NED (rad), ``(N,)`` heights above
        the terrain (m), per-vehicle armed/alive flags and PX4 mode names."""
        self._write({"type": "state", "t": round(float(t), 6),
                     "pos_enu": np.round(pos_enu, 4).tolist(),
                     "vel_enu": np.round(vel_enu, 4).tolist(),
                     "att": np.round(att, 5).tolist(), "agl": np.round(agl, 3).tolist(),
                     "armed": [bool(a) for a in armed], "alive": [bool(a) for a in alive],
                     "mode": list(mode)})

    def event(self, t: float, name: str, **data: Any) -> None:
        """One event line (``name`` plus JSON-ready ``data``) at sim time ``t`` (s)."""
        self._write({"type": "event", "t": round(float(t), 6), "event": name, **data})

    def flush(self) -> None:
        """Nothing to do: every line is written when recorded."""

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._f.close()


@dataclass
class Truth:
    """A loaded truth record. Arrays: ``t (T,)``, ``pos_enu/vel_enu/att (T, N, 3)``,
    ``agl (T, N)``, ``armed/alive (T, N)`` bool."""

    meta: dict[str, Any]
    t: np.ndarray
    pos_enu: np.ndarray
    vel_enu: np.ndarray
    att: np.ndarray
    agl: np.ndarray
    armed: np.ndarray
    alive: np.ndarray
    mode: list[list[str]]
    events: list[dict[str, Any]] = field(default_factory=list)

    def events_of(self, kind: str) -> list[dict[str, Any]]:
        """The events named ``kind``, in record order."""
        return [e for e in self.events if e.get("event") == kind]


def read_truth(path: str | Path) -> Truth:
    """Load ``truth.jsonl`` (a truncated last line, e.g. after a kill -9, is skipped)."""
    meta: dict[str, Any] = {}
    states: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    with Path(path).open(encoding="utf-8") as f:
        for line in f:
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue
            kind = obj.get("type")
            if kind == "meta":
                meta = obj
            elif kind == "state":
                states.append(obj)
            elif kind == "event":
                events.append(obj)
    n = int(meta.get("n", len(states[0]["pos_enu"]) if states else 0))

    def arr(key: str, shape: tuple[int, ...]) -> np.ndarray:
        if not states:
            return np.zeros((0, *shape))
        return np.array([s[key] for s in states], dtype=float)

    return Truth(meta=meta, t=np.array([s["t"] for s in states], float),
                 pos_enu=arr("pos_enu", (n, 3)), vel_enu=arr("vel_enu", (n, 3)),
                 att=arr("att", (n, 3)), agl=arr("agl", (n,)),
                 armed=arr("armed", (n,)).astype(bool), alive=arr("alive", (n,)).astype(bool),
                 mode=[s["mode"] for s in states], events=events)
