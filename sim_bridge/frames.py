"""Per-vehicle local frames and clocks of the simulated vehicles (pure).

A PX4 vehicle flying on visual-inertial odometry without a magnetometer has a local frame
whose x axis points wherever the estimator started, not north: each simulated vehicle's
local NED frame is the true NED frame turned by its **frame yaw** ``psi`` (rad, clockwise
seen from above) about the vertical. Everything the vehicle reports is in that frame
(heading ``yaw_true - psi``, horizontal positions and velocities rotated by ``-psi``) and
every setpoint it receives is read in it (rotated back by ``+psi``, yaw ``+ psi``).

Each vehicle's computer also has its own **clock**: ``t_vehicle = t + offset + drift * t +
steps`` (seconds; ``t`` simulated seconds; ``steps`` the sum of the clock steps injected up
to ``t``). It stamps camera frames and is the agent's clock.

:func:`resolve` turns a mission's ``sim`` settings (``frame_yaw``, ``spawn_yaw``,
``clock_offset_s``, ``clock_drift_ppm``, ``heading_bias_deg``) into per-vehicle arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.geometry import wrap_pi

#: ``clock_offset_s: random`` draws uniformly in +-this (s)
RANDOM_CLOCK_OFFSET_S = 0.3
#: ``clock_drift_ppm: random`` draws uniformly in +-this (ppm)
RANDOM_CLOCK_DRIFT_PPM = 20.0

PerVehicle = str | float | Sequence[float]


def per_vehicle(value: PerVehicle, n: int, rng: np.random.Generator, lo: float, hi: float,
                name: str) -> np.ndarray:
    """``(n,)`` values of a per-vehicle setting: ``random`` draws uniformly in
    ``[lo, hi)``, one number applies to all, a list gives one per vehicle (ValueError if
    its length is not ``n``)."""
    if isinstance(value, str):
        if value != "random":
            raise ValueError(f"sim.{name}: must be random, a number or a list")
        return rng.uniform(lo, hi, n)
    if isinstance(value, (int, float)):
        return np.full(n, float(value))
    arr = np.asarray(value, float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"sim.{name}: needs {n} finite values (one per vehicle), got "
                         f"{len(arr)}")
    return arr


@dataclass
class VehicleFrames:
    """Frames and clocks of ``n`` vehicles.

    frame_yaw: ``(n,)`` rad, local frame yaw against true north (heading bias included).
    spawn_yaw: ``(n,)`` rad, true initial headings (NED yaw).
    clock_offset_s: ``(n,)`` s; clock_drift: ``(n,)`` dimensionless rate error (ppm * 1e-6).
    steps: ``[(vehicle, at_s, step_s)]`` clock steps applied so far (by :meth:`step_clock`).
    """

    frame_yaw: np.ndarray
    spawn_yaw: np.ndarray
    clock_offset_s: np.ndarray
    clock_drift: np.ndarray
    steps: list[tuple[int, float, float]] = field(default_factory=list)

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(len(self.frame_yaw))

    def step_clock(self, vehicle: int, at_s: float, step_s: float) -> None:
        """Fault: vehicle ``vehicle``'s clock jumps by ``step_s`` (s) at sim time ``at_s``."""
        self.steps.append((int(vehicle), float(at_s), float(step_s)))

    def clock_error_s(self, t: float) -> np.ndarray:
        """``(n,)`` vehicle clock minus simulated time (s) at sim time ``t``."""
        err = self.clock_offset_s + self.clock_drift * t
        for v, at, step in self.steps:
            if t >= at:
                err[v] += step
        return err

    def vehicle_time_s(self, vehicle: int, t: float) -> float:
        """Vehicle ``vehicle``'s clock reading (s) at sim time ``t``."""
        return t + float(self.clock_error_s(t)[vehicle])

    def sim_time_s(self, vehicle: int, t_vehicle: float) -> float:
        """The sim time (s) at which vehicle ``vehicle``'s clock read ``t_vehicle`` (the
        inverse of :meth:`vehicle_time_s`; around a step, the later solution)."""
        t = (t_vehicle - self.clock_offset_s[vehicle]) / (1.0 + self.clock_drift[vehicle])
        for _ in range(3):  # steps: fixed-point iteration converges in one or two passes
            t = t_vehicle - float(self.clock_error_s(t)[vehicle])
        return float(t)

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """``(n, k)`` arrays whose first two columns are true-NED horizontal vectors ->
        the same in each vehicle's local frame (rotated by ``-frame_yaw``)."""
        return _rotate(xy, -self.frame_yaw)

    def to_true(self, xy: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_local` (local horizontal vectors -> true NED)."""
        return _rotate(xy, self.frame_yaw)

    def record(self) -> dict[str, object]:
        """JSON-ready values (degrees, seconds, ppm) for the truth header and the report."""
        return {"frame_yaw_deg": np.degrees(self.frame_yaw).round(3).tolist(),
                "spawn_yaw_deg": np.degrees(self.spawn_yaw).round(3).tolist(),
                "clock_offset_s": self.clock_offset_s.round(6).tolist(),
                "clock_drift_ppm": (self.clock_drift * 1e6).round(3).tolist()}


def _rotate(a: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Rotate the first two columns of ``(n, k)`` ``a`` by ``ang`` ``(n,)`` (rad, NED: x
    north, y east, positive clockwise seen from above)."""
    out = np.array(a, float, copy=True)
    c, s = np.cos(ang), np.sin(ang)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0] = c * x - s * y
    out[:, 1] = s * x + c * y
    return out


def resolve(sim: object, n: int, rng: np.random.Generator) -> VehicleFrames:
    """Per-vehicle frames and clocks from a mission's ``sim`` settings (``protocol.mission.
    SimConfig``). Random values come from ``rng``, always drawn in the same order."""
    g = getattr
    bias = math.radians(float(g(sim, "heading_bias_deg", 0.0))) * rng.standard_normal(n)
    frame = np.radians(per_vehicle(g(sim, "frame_yaw", 0.0), n, rng, -180.0, 180.0,
                                   "frame_yaw"))
    spawn = np.radians(per_vehicle(g(sim, "spawn_yaw", 0.0), n, rng, -180.0, 180.0,
                                   "spawn_yaw"))
    off = per_vehicle(g(sim, "clock_offset_s", 0.0), n, rng, -RANDOM_CLOCK_OFFSET_S,
                      RANDOM_CLOCK_OFFSET_S, "clock_offset_s")
    drift = per_vehicle(g(sim, "clock_drift_ppm", 0.0), n, rng, -RANDOM_CLOCK_DRIFT_PPM,
                        RANDOM_CLOCK_DRIFT_PPM, "clock_drift_ppm") * 1e-6
    return VehicleFrames(frame_yaw=wrap_pi(frame + bias), spawn_yaw=wrap_pi(spawn),
                         clock_offset_s=off, clock_drift=drift)


def from_record(meta: dict[str, Any], events: Sequence[dict[str, Any]] = ()
                ) -> VehicleFrames | None:
    """The frames and clocks a truth record's header (``vehicle_frames``, from
    :meth:`VehicleFrames.record`) and its ``clock_step`` events describe; None for a
    record without them (older runs: every frame north-aligned, clocks exact)."""
    rec = meta.get("vehicle_frames")
    if not isinstance(rec, dict):
        return None
    try:
        fr = VehicleFrames(frame_yaw=np.radians(np.asarray(rec["frame_yaw_deg"], float)),
                           spawn_yaw=np.radians(np.asarray(rec["spawn_yaw_deg"], float)),
                           clock_offset_s=np.asarray(rec["clock_offset_s"], float),
                           clock_drift=np.asarray(rec["clock_drift_ppm"], float) * 1e-6)
        for e in events:
            if e.get("event") == "clock_step":
                fr.step_clock(int(e["vehicle"]), float(e["t"]), float(e["step_s"]))
    except (KeyError, TypeError, ValueError):
        return None
    return fr


def arbitrary_settings(n: int, seed: int, spawn_spread_deg: float = 180.0
                       ) -> dict[str, list[float]]:
    """``sim`` settings for ``n`` vehicles with arbitrary frames, spawn headings and clocks
    drawn from ``seed`` (``swarmsight launch --arbitrary-frames``): frame yaws uniform over
    the circle (deg); spawn headings uniform over the circle, or with ``spawn_spread_deg`` <
    180 uniform within +-that around a random common heading (forward cameras must share
    a view to see each other); clock offsets uniform in +-:data:`RANDOM_CLOCK_OFFSET_S`,
    drifts in +-:data:`RANDOM_CLOCK_DRIFT_PPM`."""
    rng = np.random.default_rng([19, int(seed)])
    frame = rng.uniform(-180, 180, n).round(3).tolist()
    spawn = rng.uniform(-180, 180, n)
    if spawn_spread_deg < 180.0:
        spawn = np.degrees(wrap_pi(np.radians(spawn[0] + spawn_spread_deg / 180.0 * spawn)))
    return {"frame_yaw": frame,
            "spawn_yaw": spawn.round(3).tolist(),
            "clock_offset_s": rng.uniform(-RANDOM_CLOCK_OFFSET_S, RANDOM_CLOCK_OFFSET_S,
                                          n).round(6).tolist(),
            "clock_drift_ppm": rng.uniform(-RANDOM_CLOCK_DRIFT_PPM, RANDOM_CLOCK_DRIFT_PPM,
                                           n).round(3).tolist()}


def parse_clock_step(text: str) -> dict[str, object]:
    """``ID:AT_S:STEP_S`` (``swarmsight launch --clock-step``) -> a ``clock_step`` fault
    for ``sim.faults`` (ValueError with the expected form)."""
    parts = text.split(":")
    try:
        if len(parts) != 3:
            raise ValueError
        vid, at, step = int(parts[0]), float(parts[1]), float(parts[2])
        if vid < 0 or not (math.isfinite(at) and at >= 0 and math.isfinite(step)):
            raise ValueError
    except ValueError:
        raise ValueError(f"--clock-step wants ID:AT_S:STEP_S (vehicle id, sim seconds >= 0, "
                         f"step seconds), got {text!r}") from None
    return {"kind": "clock_step", "at_s": at, "vehicle": vid, "step_s": step}
