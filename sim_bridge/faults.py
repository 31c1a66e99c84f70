"""The simulator's fault schedule (``sim.faults`` in the mission, or the same objects on
``FleetKeys.sim_control``): validation. The simulator applies them
(``sim_bridge.simulator.Simulator.apply_fault``)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

FAULT_KINDS = ("kill", "freeze_camera", "drop_camera", "cut_link", "restore_camera",
               "restore_link", "clock_step")


def check_faults(faults: Sequence[Mapping[str, Any]], n: int) -> list[dict[str, Any]]:
    """Validated fault dicts ``{kind, at_s, vehicle, camera, duration_s}`` sorted by time
    (ValueError naming the bad ``sim.faults[k]`` field)."""
    out = []
    for k, f in enumerate(faults):
        where = f"sim.faults[{k}]"
        kind = f.get("kind")
        if kind not in FAULT_KINDS:
            raise ValueError(f"{where}.kind: must be one of {', '.join(FAULT_KINDS)}, "
                             f"got {kind!r}")
        at = f.get("at_s")
        if isinstance(at, bool) or not isinstance(at, (int, float)) or not at >= 0:
            raise ValueError(f"{where}.at_s: must be a time >= 0 s, got {at!r}")
        v = f.get("vehicle")
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n:
            raise ValueError(f"{where}.vehicle: must be an id in 0..{n - 1}, got {v!r}")
        dur = f.get("duration_s")
        if dur is not None and (not isinstance(dur, (int, float)) or dur <= 0):
            raise ValueError(f"{where}.duration_s: must be > 0, got {dur!r}")
        step = f.get("step_s")
        if (kind == "clock_step") != (step is not None) or step is not None and (
                isinstance(step, bool) or not isinstance(step, (int, float))
                or not math.isfinite(step) or abs(step) > 1e6):
            raise ValueError(f"{where}.step_s: a clock_step needs step_s (s, finite), other "
                             f"kinds none; got {step!r}")
        unknown = set(f) - {"kind", "at_s", "vehicle", "duration_s", "camera", "step_s"}
        if unknown:
            raise ValueError(f"{where}.{sorted(unknown)[0]}: unknown field")
        out.append({"kind": kind, "at_s": float(at), "vehicle": v,
                    "camera": int(f.get("camera", 0)), "duration_s": dur,
                    **({"step_s": float(step)} if step is not None else {})})
    return sorted(out, key=lambda f: f["at_s"])
