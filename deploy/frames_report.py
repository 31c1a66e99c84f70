"""The report's view of the vehicles' own frames and clocks (issue 19).

The simulator records each vehicle's local frame yaw, spawn heading and clock
(``sim_bridge.frames``, truth header ``vehicle_frames`` and ``clock_step`` events). The
agents stamp their records on their own clocks; :func:`to_sim_time` maps them back to
simulated time before the report joins them with the truth, and :func:`clock_fields`
compares the neighbour clock offsets the agents estimated (``agent.clock_sync``, status
records ``clock_ms``) with the true ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.frames import VehicleFrames, from_record
from sim_bridge.truth import read_truth

#: estimates this long (s) after a clock step are still converging: not scored
AFTER_STEP_S = 8.0


def load_frames(out_dir: Path) -> VehicleFrames | None:
    """The frames and clocks of the run in ``out_dir`` (None: not recorded)."""
    path = Path(out_dir) / "truth.jsonl"
    if not path.exists():
        return None
    rec = read_truth(path)
    return from_record(rec.meta, rec.events)


def to_sim_time(frames: VehicleFrames | None,
                records: dict[int, list[dict[str, Any]]]) -> dict[int, list[dict[str, Any]]]:
    """Agent records with their own-clock ``t`` (s) and ``stamp_us`` (µs) mapped to
    simulated time (copies; unchanged without frames or when every clock is exact)."""
    if frames is None or not (np.any(frames.clock_offset_s) or np.any(frames.clock_drift)
                              or frames.steps):
        return records
    out: dict[int, list[dict[str, Any]]] = {}
    for i, recs in records.items():
        conv = []
        for r in recs:
            r = dict(r)
            if isinstance(r.get("t"), (int, float)) and 0 <= i < frames.n:
                r["t"] = frames.sim_time_s(i, float(r["t"]))
            if isinstance(r.get("stamp_us"), (int, float)) and 0 <= i < frames.n:
                r["stamp_us"] = frames.sim_time_s(i, float(r["stamp_us"]) * 1e-6) * 1e6
            conv.append(r)
        out[i] = conv
    return out


def clock_fields(frames: VehicleFrames | None, status: dict[int, list[dict[str, Any]]],
                 t_from_s: float | None) -> dict[str, Any]:
    """``vehicle_frames`` (the values the run used) and ``clock_sync``: the agents'
    estimated neighbour offsets (``clock_ms`` of their status records, already on sim time,
    see :func:`to_sim_time`) against the true ones from ``t_from_s`` on (sim s), except
    within :data:`AFTER_STEP_S` of a clock step: error median/p95/max (ms), sample count,
    and each link's last estimate next to the truth."""
    if frames is None:
        return {}
    out: dict[str, Any] = {"vehicle_frames": frames.record()}
    errs: list[float] = []
    last: dict[tuple[int, int], dict[str, Any]] = {}
    steps = [at for _v, at, _s in frames.steps]
    for i, recs in status.items():
        for r in recs:
            est = r.get("clock_ms")
            t = r.get("t")
            if not isinstance(est, dict) or not isinstance(t, (int, float)):
                continue
            err = frames.clock_error_s(float(t)) * 1e3
            for key, ms in est.items():
                try:
                    j = int(key)
                except ValueError:
                    continue
                if not 0 <= j < frames.n or not isinstance(ms, (int, float)):
                    continue
                true = float(err[j] - err[i])
                last[(i, j)] = {"i": i, "j": j, "t_s": round(float(t), 2),
                                "estimated_ms": round(float(ms), 1), "true_ms": round(true, 1)}
                if (t_from_s is None or t >= t_from_s) and \
                        not any(0 <= t - at < AFTER_STEP_S for at in steps):
                    errs.append(abs(float(ms) - true))
    a = np.asarray(errs)
    out["clock_sync"] = {
        "samples": int(len(a)),
        "error_med_ms": round(float(np.median(a)), 2) if len(a) else None,
        "error_p95_ms": round(float(np.quantile(a, 0.95)), 2) if len(a) else None,
        "error_max_ms": round(float(a.max()), 2) if len(a) else None,
        "links": [last[k] for k in sorted(last)],
    }
    return out


def heading_fields(t_s: np.ndarray, yaw_ned: np.ndarray, t_alt_s: float | None,
                   t_land_s: float | None) -> dict[str, Any]:
    """``heading_spread_deg``: the largest true heading difference between two vehicles
    (deg) at the first truth sample, when every vehicle reached altitude and when the
    landing started (the heading consensus, ``agent.control.heading``, closes it);
    ``t_s`` ``(k,)`` sim s, ``yaw_ned`` ``(k, n)`` rad (truth, evaluation only)."""
    yaw = np.asarray(yaw_ned, float)
    if yaw.ndim != 2 or len(yaw) == 0 or yaw.shape[1] < 2:
        return {}

    def spread(t: float | None) -> float | None:
        if t is None:
            return None
        row = yaw[int(np.clip(np.searchsorted(t_s, t), 0, len(yaw) - 1))]
        d = np.angle(np.exp(1j * (row[:, None] - row[None, :])))
        return round(float(np.degrees(np.abs(d).max())), 2)

    return {"heading_spread_deg": {"start": spread(float(t_s[0])), "altitude": spread(t_alt_s),
                                   "landing": spread(t_land_s)}}
