"""Rotation-based collision avoidance (pure), on the agent's own estimated relative positions.

From the seed paper: if moving along the control vector ``u`` would lead into a nearby
agent, rotate ``u`` by the smallest angle that clears every nearby agent; never rotate by
more than 90 degrees (which keeps the formation's convergence argument: the Lyapunov
function cannot increase), else stop. Every agent closer than ``safety_radius`` blocks a set
of headings around the direction towards it:

* ``method="halfplane"`` (the public UTD planar code): the whole half-plane towards it;
* ``method="sector"`` (aclswarm style): the sector of half-angle ``asin(keep_out / d)``
  whose edges are tangent to a keep-out disc of radius ``keep_out`` around it (the half-plane
  once inside the disc).

Positions are estimates in the agent's frame (noise, unknown positive scale): the result is
only as safe as they are, so ``keep_out`` should include a margin for the scale error.
3-D: the rule acts on the horizontal components (rotation about "up"); agents more than
``safety_radius`` above or below are ignored.

Latency (:func:`brake`): the rotation treats the others as standing still where they were
seen, but a vision fix is up to a second old when it arrives and two agents close at up to
twice the speed limit; head-on at 1 m/s each, the rotation alone let them pass through each
other with fixes 1 s late (0.04 m closest pass with 0.5 s, tests/agent/test_control.py).
So after the rotation the speed *towards* each other agent is capped at
``(d - keep_out) / brake_horizon_s``, all caps at once: an agent approaches no faster than
it could close the gap to the keep-out disc in that horizon, which covers the age of the
estimate and the other's own approach.

The core works on complex arrays with any leading batch shape (one agent, or a simulated
batch of teams), so the simulator and the agent run the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

METHODS = ("sector", "halfplane")


@dataclass(frozen=True, eq=False)
class AvoidanceResult:
    """``u``: the command to fly (``(d,)``, same frame as the input); ``angle_rad``: signed
    rotation applied about "up" (counter-clockwise positive; ``|angle| <= max_rotation``);
    ``stopped``: no admissible heading, so ``u`` is zero; ``active``: some agent was inside
    the safety radius and constrained the choice; ``blocking``: indices (into the input
    rows) of the agents inside the safety radius."""

    u: np.ndarray
    angle_rad: float
    stopped: bool
    active: bool
    blocking: tuple[int, ...]


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def choose_rotation(u: np.ndarray, rel: np.ndarray, valid: np.ndarray, safety_radius: float,
                    keep_out: float | np.ndarray, method: str = "sector",
                    max_rotation_rad: float = math.pi / 2, prefer_right_rad: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised core. ``u``: complex ``(...)`` commands; ``rel``: complex ``(..., k)``
    relative positions of other agents (same frame); ``valid``: bool ``(..., k)``;
    ``keep_out``: metres, one radius or one per agent (broadcast against ``rel``).

    Returns ``(theta, stopped, active)`` of shape ``(...)``: the signed rotation, whether
    the agent must stop, whether any agent was within ``safety_radius``. The chosen heading
    is the admissible one with the smallest ``|theta| + prefer_right_rad * [theta > 0]``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    dist = np.abs(rel)
    near = valid & (dist < safety_radius) & (dist > 0)
    active = np.any(near, axis=-1)
    phi = np.angle(rel)
    if method == "halfplane":
        alpha = np.full(dist.shape, np.pi / 2)
    else:
        alpha = np.arcsin(np.clip(keep_out / np.maximum(dist, 1e-12), 0.0, 1.0))
    alpha = np.where(near, alpha, -1.0)  # -1: blocks nothing
    psi_u = np.angle(u)
    # Candidate rotations: none, and just past each sector edge.
    eps = 1e-6
    edges = np.concatenate([phi + alpha + eps, phi - alpha - eps], axis=-1)
    cand = np.concatenate([np.zeros(u.shape + (1,)), _wrap(edges - psi_u[..., None])], axis=-1)
    cand_valid = np.concatenate([np.ones(u.shape + (1,), dtype=bool),
                                 np.concatenate([near, near], axis=-1)], axis=-1)
    heading = psi_u[..., None] + cand  # (..., c)
    off = np.abs(_wrap(heading[..., :, None] - phi[..., None, :]))  # (..., c, k)
    blocked = np.any(off < alpha[..., None, :], axis=-1)
    ok = cand_valid & ~blocked & (np.abs(cand) <= max_rotation_rad + 1e-9)
    cost = np.where(ok, np.abs(cand) + prefer_right_rad * (cand > 0), np.inf)
    best = np.argmin(cost, axis=-1)
    theta = np.take_along_axis(cand, best[..., None], axis=-1)[..., 0]
    stopped = ~np.any(ok, axis=-1)
    moving = np.abs(u) > 0
    theta = np.where(stopped | ~moving, 0.0, theta)
    return theta, stopped & moving, active


#: keep-out margin (m) of an agent placed second hand (a neighbour's report of its own
#: estimate, ``agent.status.second_hand_fixes``): two estimates composed, up to ~1.5 s
#: old, while it moves. In bench/gridlock_search.py's model of the process swarm their
#: error when used was 0.3-0.4 m median, 0.6-1.0 m p90; with the neighbours' keep-out
#: (0.75 m at a 1.5 m safety radius) against a 0.5 m collision distance, non-neighbours
#: came to 0.39-0.48 m. A 1.0 m margin was no better there (40 % of the fixes lost, swaps
#: off, 3 seeds: closest 0.19 / 0.43 / 0.67 m against 0.74 / 0.24 / 0.47 m): its close
#: passes were all vehicles 2 and 6 of grid9, which share no neighbour (nobody places them).
SECOND_HAND_MARGIN_M = 0.5

#: default horizon of :func:`brake` (s). Head-on at 1 m/s each, positions seen 0.5 s late
#: (the agent's fused tracks predict the others' motion, so their error is less than the
#: fix age of ~1 s under load): 2 s let them come to 0.59 m, 4 s to 0.96 m (keep-out 0.75 m)
BRAKE_HORIZON_S = 4.0


def brake(u: complex, rel: np.ndarray, valid: np.ndarray, keep_out: float | np.ndarray,
          horizon_s: float) -> complex:
    """Cap the speed of the horizontal command ``u`` (complex) towards each valid agent of
    ``rel`` (complex ``(k,)``, metres, same frame) at ``(d - keep_out) / horizon_s`` (m/s),
    d its distance (``keep_out``: metres, one radius or one per agent): negative inside the
    keep-out disc, where the gap must open. First the
    excess towards each agent is removed, the farthest
    first (the command slides along the nearest instead of stopping in front of it); that
    can push the command towards another agent (a pure-core gridlock run closed to 0.01 m
    that way), so the result is then scaled down until every cap holds at once. Returns
    the capped command (complex)."""
    out = complex(u)
    d = np.abs(rel)
    idx = [k for k in np.argsort(-d, kind="stable") if valid[k] and d[k] > 0]
    dirs = {k: complex(rel[k]) / float(d[k]) for k in idx}
    # inside the keep-out disc the cap is negative: the command must open the gap (a zero
    # cap let estimation lag creep two agents together, 1 mm per fix, down to contact)
    keep = np.broadcast_to(np.asarray(keep_out, float), d.shape)
    caps = {k: (float(d[k]) - float(keep[k])) / horizon_s for k in idx}
    for k in idx:
        approach = (out * dirs[k].conjugate()).real  # speed towards agent k
        if approach > caps[k]:
            out -= (approach - caps[k]) * dirs[k]
    scale = 1.0
    for k in idx:
        approach = (out * dirs[k].conjugate()).real
        if approach > max(caps[k], 0.0):
            scale = min(scale, max(caps[k], 0.0) / approach)
    return out * scale


def avoid(u: np.ndarray, neighbours_rel_positions_est: np.ndarray, safety_radius: float, *,
          keep_out_m: float | None = None, method: str = "sector",
          max_rotation_rad: float = math.pi / 2, prefer_right_rad: float = 0.0,
          brake_horizon_s: float | None = BRAKE_HORIZON_S,
          extra_keep_out_m: np.ndarray | None = None) -> AvoidanceResult:
    """Rotate the command ``u`` (``(d,)``, d = 2 or 3, agent frame) clear of nearby agents.

    ``neighbours_rel_positions_est``: ``(k, d)`` estimated positions of the other agents in
    this agent's frame (metres, any agents the agent can see, not only graph neighbours;
    rows with non-finite values are dropped). ``safety_radius``: agents closer than this
    (metres) block headings. ``keep_out_m``: radius of the disc the sector rule keeps clear
    (default ``safety_radius / 2``). ``max_rotation_rad``: at most pi/2 (the convergence
    argument's limit). ``prefer_right_rad``: bias towards clockwise rotations, a traffic
    rule that breaks symmetric head-on standoffs. ``brake_horizon_s``: after the rotation,
    :func:`brake` caps the speed towards every agent at ``(d - keep_out) / horizon`` (None:
    off); a braked command that would turn against ``u`` (negative inner product, beyond
    the convergence argument) stops instead. ``extra_keep_out_m``: ``(k,)`` metres added to
    the keep-out radius of each row (>= 0; None: none), for positions known less well
    (second hand: :data:`SECOND_HAND_MARGIN_M`).
    """
    u = np.asarray(u, dtype=float)
    rel = np.asarray(neighbours_rel_positions_est, dtype=float)
    if u.ndim != 1 or u.shape[0] not in (2, 3):
        raise ValueError(f"u must have shape (2,) or (3,), got {u.shape}")
    d = u.shape[0]
    if rel.size == 0:
        rel = rel.reshape(0, d)
    if rel.ndim != 2 or rel.shape[1] != d:
        raise ValueError(f"neighbour positions must be (k, {d}), got {rel.shape}")
    if not (safety_radius > 0 and math.isfinite(safety_radius)):
        raise ValueError(f"safety_radius must be a positive number, got {safety_radius}")
    if not 0 <= max_rotation_rad <= math.pi / 2 + 1e-12:
        raise ValueError(f"max_rotation_rad must be in [0, pi/2], got {max_rotation_rad}")
    if not np.all(np.isfinite(u)):
        raise ValueError("u must be finite")
    keep0 = safety_radius / 2 if keep_out_m is None else float(keep_out_m)
    keep = np.full(rel.shape[0], keep0)
    if extra_keep_out_m is not None:
        extra = np.asarray(extra_keep_out_m, float)
        if extra.shape != keep.shape or not np.all(np.isfinite(extra) & (extra >= 0)):
            raise ValueError(f"extra_keep_out_m must be ({rel.shape[0]},) finite >= 0, got "
                             f"{extra.shape}")
        keep = keep + extra
    valid = np.all(np.isfinite(rel), axis=1)
    rel = np.where(valid[:, None], rel, 0.0)
    if d == 3:
        valid &= np.abs(rel[:, 2]) < safety_radius
    rc = rel[:, 0] + 1j * rel[:, 1]
    uc = complex(u[0], u[1])
    dist = np.abs(rc)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    th, stopped, active = 0.0, False, False  # nobody near: choose_rotation's answer
    if np.any(valid & (dist < safety_radius) & (dist > 0)):
        theta, stop_a, active_a = choose_rotation(np.array(uc), rc, valid, safety_radius,
                                                  keep, method, max_rotation_rad,
                                                  prefer_right_rad)
        th, stopped, active = float(theta), bool(stop_a), bool(active_a)
    blocking = tuple(int(k) for k in np.nonzero(valid & (dist < safety_radius))[0])
    if stopped:
        return AvoidanceResult(u=np.zeros(d), angle_rad=0.0, stopped=True, active=True,
                               blocking=blocking)
    out = u.copy()
    c, s = math.cos(th), math.sin(th)
    out[0], out[1] = c * u[0] - s * u[1], s * u[0] + c * u[1]
    if brake_horizon_s is not None:
        if not brake_horizon_s > 0:
            raise ValueError(f"brake_horizon_s must be positive, got {brake_horizon_s}")
        b = brake(complex(out[0], out[1]), rc, valid, keep, float(brake_horizon_s))
        if b.real * u[0] + b.imag * u[1] < 0:
            return AvoidanceResult(u=np.zeros(d), angle_rad=0.0, stopped=True, active=True,
                                   blocking=blocking)
        out[0], out[1] = b.real, b.imag
    return AvoidanceResult(u=out, angle_rad=th, stopped=False, active=active,
                           blocking=blocking)
