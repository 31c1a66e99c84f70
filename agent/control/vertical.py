"""3-D formations (pure): vertical offsets of the neighbours and 3-D collision avoidance.

Agents share "up" (gravity) but no heading, so a 3-D formation's gains have the blocks
``[[a, -b, 0], [b, a, 0], [0, 0, c]]`` (``ground.gains``, ``dim: 3``) and the law needs each
neighbour's position as ``(x, y, dz)``: the horizontal part from the camera (the agent's
level frame), ``dz`` = how much higher the neighbour is, metres.

**Vertical offsets** (:class:`VerticalOffsets`). Each agent knows its own altitude above
the ground beneath it and its neighbours report theirs (status, 2 Hz): their difference is
the vertical offset only over flat ground. Over terrain it is off by the height of the
ground under the neighbour above the ground under the agent, ``g_j``. The downward-camera
pose gives the metric 3-D baseline (unit direction from the images, length from both
altitudes to the common ground plane), whose vertical part is the true offset at the
capture: ``g_j = up_vision - (alt_j - alt_i)|capture``, filtered per neighbour (it drifts
only with the terrain slope times the distance flown). Now: ``dz_j = alt_j - alt_i + g_j``
with the newest reported and own altitudes. Without a vision measurement yet ``g_j = 0``.

**3-D avoidance** (:func:`avoid_3d`): the sector rule of ``agent.control.avoidance``
generalised to cones. Every agent within ``safety_radius`` (3-D distance) blocks the cone
of directions of half-angle ``asin(keep_out / d)`` around the direction towards it (the
half-space once inside the keep-out ball). The command keeps its speed and turns to the
admissible direction nearest to it, among the command itself, the directions just past
each cone's edge in the plane of the command and that agent, and a fixed set of directions
on the sphere; never by more than 90 degrees (``V = -1/2 q^T A q`` cannot increase: for any
rotation ``R`` by less than 90 degrees, ``v^T R v > 0``), else stop. Then the speed towards
each agent is capped at ``(d - keep_out) / horizon`` (:func:`brake_3d`, as the planar
:func:`agent.control.avoidance.brake`). Frame: any right-handed frame with z up (the
controller uses (forward, left, up)).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from agent.control.avoidance import BRAKE_HORIZON_S, AvoidanceResult


def _sphere(n: int) -> np.ndarray:
    """``(n, 3)`` unit vectors spread evenly on the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


#: the fixed candidate directions of :func:`avoid_3d`
SPHERE_DIRECTIONS = _sphere(96)


def brake_3d(u: np.ndarray, rel: np.ndarray, keep_out: float, horizon_s: float) -> np.ndarray:
    """Cap the speed of ``u`` ``(3,)`` towards each agent of ``rel`` ``(k, 3)`` (metres,
    same frame) at ``(d - keep_out) / horizon_s`` (m/s; negative inside the keep-out ball,
    where the gap must open): excess removed farthest first, then the whole command scaled
    until every cap holds at once. Returns the capped ``(3,)`` command."""
    out = np.asarray(u, float).copy()
    d = np.linalg.norm(rel, axis=1)
    idx = [k for k in np.argsort(-d, kind="stable") if d[k] > 0]
    caps = {k: (float(d[k]) - keep_out) / horizon_s for k in idx}
    for k in idx:
        e = rel[k] / d[k]
        approach = float(out @ e)
        if approach > caps[k]:
            out -= (approach - caps[k]) * e
    scale = 1.0
    for k in idx:
        approach = float(out @ (rel[k] / d[k]))
        if approach > max(caps[k], 0.0):
            scale = min(scale, max(caps[k], 0.0) / approach)
    return out * scale


def avoid_3d(u: np.ndarray, rel: np.ndarray, safety_radius: float, *,
             keep_out_m: float | None = None, max_rotation_rad: float = math.pi / 2,
             brake_horizon_s: float | None = BRAKE_HORIZON_S) -> AvoidanceResult:
    """Turn the 3-D command ``u`` ``(3,)`` (m/s) clear of nearby agents (module docstring).

    ``rel``: ``(k, 3)`` other agents' positions relative to this one (metres, the frame of
    ``u``; non-finite rows dropped). ``keep_out_m``: radius of the ball each cone keeps
    clear (default ``safety_radius / 2``). Returns an ``AvoidanceResult`` whose
    ``angle_rad`` is the (unsigned) angle turned and ``blocking`` the rows within
    ``safety_radius``."""
    u = np.asarray(u, float).reshape(-1)
    rel = np.asarray(rel, float)
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise ValueError(f"u must be a finite (3,) vector, got {u}")
    if rel.size == 0:
        rel = rel.reshape(0, 3)
    if rel.ndim != 2 or rel.shape[1] != 3:
        raise ValueError(f"positions must be (k, 3), got {rel.shape}")
    if not (safety_radius > 0 and math.isfinite(safety_radius)):
        raise ValueError(f"safety_radius must be a positive number, got {safety_radius}")
    keep = safety_radius / 2 if keep_out_m is None else float(keep_out_m)
    valid = np.all(np.isfinite(rel), axis=1)
    rel = rel[valid]
    rows = np.flatnonzero(valid)
    d = np.linalg.norm(rel, axis=1)
    near = (d < safety_radius) & (d > 0)
    blocking = tuple(int(rows[k]) for k in np.flatnonzero(near))
    speed = float(np.linalg.norm(u))
    out, angle, active = u.copy(), 0.0, bool(np.any(near))
    if active and speed > 0:
        uh = u / speed
        dirs = rel[near] / d[near, None]
        alpha = np.arcsin(np.clip(keep / d[near], 0.0, 1.0))
        alpha = np.where(d[near] <= keep, math.pi / 2, alpha)
        cands = [uh[None, :], SPHERE_DIRECTIONS]
        for e, a in zip(dirs, alpha, strict=True):
            w = uh - (uh @ e) * e  # away from e in the plane of (u, e)
            nw = float(np.linalg.norm(w))
            w = w / nw if nw > 1e-9 else _any_perpendicular(e)
            b = a + 1e-4
            cands.append((math.cos(b) * e + math.sin(b) * w)[None, :])
        c = np.concatenate(cands)
        c = c / np.linalg.norm(c, axis=1, keepdims=True)
        cos_off = c @ dirs.T  # (c, k): cos of the angle to each agent
        free = np.all(cos_off < np.cos(alpha)[None, :] - 1e-12, axis=1)
        cos_u = c @ uh
        ok = free & (cos_u >= math.cos(max_rotation_rad) - 1e-9)
        if not np.any(ok):
            return AvoidanceResult(u=np.zeros(3), angle_rad=0.0, stopped=True, active=True,
                                   blocking=blocking)
        best = int(np.argmax(np.where(ok, cos_u, -np.inf)))
        out = speed * c[best]
        angle = float(math.acos(max(-1.0, min(1.0, float(cos_u[best])))))
    if brake_horizon_s is not None and rel.shape[0]:
        if not brake_horizon_s > 0:
            raise ValueError(f"brake_horizon_s must be positive, got {brake_horizon_s}")
        b = brake_3d(out, rel, keep, float(brake_horizon_s))
        if float(b @ u) < 0:
            return AvoidanceResult(u=np.zeros(3), angle_rad=0.0, stopped=True, active=True,
                                   blocking=blocking)
        out = b
    return AvoidanceResult(u=out, angle_rad=angle, stopped=False, active=active,
                           blocking=blocking)


def _any_perpendicular(e: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit ``e`` (3,), preferring the horizontal."""
    w = np.cross(e, np.array([0.0, 0.0, 1.0]))
    if float(np.linalg.norm(w)) < 1e-6:
        w = np.cross(e, np.array([1.0, 0.0, 0.0]))
    return w / float(np.linalg.norm(w))


@dataclass
class VerticalOffsets:
    """Per-neighbour vertical offsets ``dz`` (m, neighbour above this agent) from the
    altitudes and the camera (module docstring). Time on the agent's clock (s).

    ``tau_s``: time constant of the terrain-offset filter; ``gate_m``: a vision offset
    farther than this from the filtered one is an outlier (``gate_resets`` in a row are
    taken); ``max_age_s``: a neighbour altitude older than this is not used."""

    tau_s: float = 3.0
    gate_m: float = 1.5
    gate_resets: int = 3
    max_age_s: float = 2.0
    _alt: dict[int, tuple[float, float]] = field(default_factory=dict)
    _ground: dict[int, tuple[float, float]] = field(default_factory=dict)
    _out: dict[int, int] = field(default_factory=dict)

    def on_altitude(self, j: int, altitude_m: float, stamp_s: float) -> None:
        """Neighbour ``j`` reported its altitude above the ground beneath it (m) as of
        ``stamp_s``; non-finite or non-positive values are ignored."""
        if math.isfinite(altitude_m) and altitude_m > 0 and math.isfinite(stamp_s):
            old = self._alt.get(j)
            if old is None or stamp_s >= old[1]:
                self._alt[j] = (float(altitude_m), float(stamp_s))

    def on_vision(self, j: int, up_m: float, alt_diff_m: float, stamp_s: float) -> bool:
        """A camera measurement of neighbour ``j``: its height above this agent ``up_m``
        and the altitude difference (its minus own, both above their own ground) at the
        same capture. Returns whether it was used (False: not finite or gated out)."""
        if not (math.isfinite(up_m) and math.isfinite(alt_diff_m) and math.isfinite(stamp_s)):
            return False
        g = float(up_m - alt_diff_m)
        old = self._ground.get(j)
        if old is None:
            self._ground[j] = (g, float(stamp_s))
            return True
        if abs(g - old[0]) > self.gate_m:
            self._out[j] = self._out.get(j, 0) + 1
            if self._out[j] < self.gate_resets:
                return False
            self._ground[j] = (g, float(stamp_s))
            self._out[j] = 0
            return True
        self._out[j] = 0
        dt = max(0.0, float(stamp_s) - old[1])
        a = 1.0 - math.exp(-dt / self.tau_s) if dt > 0 else 0.2
        self._ground[j] = (old[0] + max(a, 0.05) * (g - old[0]), max(old[1], float(stamp_s)))
        return True

    def ground_offset_m(self, j: int) -> float:
        """The filtered height of the ground under ``j`` above that under this agent (m;
        0 without a camera measurement)."""
        g = self._ground.get(j)
        return 0.0 if g is None else g[0]

    def offsets(self, t_s: float, own_altitude_m: float, ids: tuple[int, ...]
                ) -> dict[int, float]:
        """``{j: dz_m}`` for the neighbours in ``ids`` with a fresh altitude (reported at
        most ``max_age_s`` before ``t_s``); empty when the own altitude is unknown."""
        if not (math.isfinite(own_altitude_m) and own_altitude_m > 0):
            return {}
        out = {}
        for j in ids:
            a = self._alt.get(j)
            if a is not None and t_s - a[1] <= self.max_age_s:
                out[j] = a[0] - own_altitude_m + self.ground_offset_m(j)
        return out


def layer_term(dz_m: np.ndarray, desired_dz_m: np.ndarray, gain: float) -> float:
    """Vertical velocity (m/s, up +) that sets the layers' metric gap and its sign:
    ``gain * sum_j (dz_j - dz*_j)``, the gradient flow of ``1/2 sum_edges (dz_ij -
    dz*_ij)^2``. ``dz_m``: ``(k,)`` measured heights of the neighbours above this agent,
    ``desired_dz_m``: the shape's ``(k,)`` (metres, the shape at scale 1).

    Why it is needed: the 3-D blocks decouple the vertical axis, so the law's kernel holds
    the vertical scale on its own, *including its sign*: from a level start the layers
    may part upside down (an equilibrium of the law and of the fixed-scale term, which
    fixes only distances). This term's only kernel is a common vertical translation; it
    is a gradient like the fixed-scale term, so the +-90 degree avoidance argument holds."""
    dz = np.asarray(dz_m, float)
    want = np.asarray(desired_dz_m, float)
    ok = np.isfinite(dz) & np.isfinite(want)
    return float(gain * np.sum(dz[ok] - want[ok]))


def stack_3d(q_xy: Mapping[int, np.ndarray], dz: Mapping[int, float]) -> dict[int, np.ndarray]:
    """``{j: (x, y, dz)}`` for the neighbours that have both a horizontal position
    ``q_xy[j]`` (2,) and a vertical offset ``dz[j]`` (m)."""
    return {j: np.array([float(q[0]), float(q[1]), float(dz[j])])
            for j, q in q_xy.items() if j in dz}
