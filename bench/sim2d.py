"""Vectorised planar multi-agent simulation of the formation stack (pure numpy).

A batch of ``B`` independent teams of ``n`` agents (single integrators, optionally with a
first-order velocity lag) runs the real control path of every agent: measurements of the
other agents in the agent's **own** frame (random unknown heading, unknown positive scale
error, noise), the formation law (``agent.control.law`` in complex form), the avoidance
rule (``agent.control.avoidance.choose_rotation``, the same code the agent runs) and, for
the ``resolved`` controller, the slot-swap cost and mutual-best agreement of
``agent.control.gridlock``. Used by ``bench/formation.py`` and the tests.

Controllers: ``no_avoidance``; ``paper_rule`` (half-plane rule of the public UTD code: every
agent inside the safety radius blocks the half-plane towards it; rotate <= 90 deg, else
stop); ``resolved`` (keep-out sectors, a clockwise preference, and slot swaps agreed
between agents every ``swap_period_s``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.control.avoidance import avoid, choose_rotation
from agent.control.gridlock import (
    SwapCoordinator,
    mutual_best,
    non_interfering,
    pair_cost,
    slot_matrices,
)
from agent.control.law import formation_control
from protocol import coord
from protocol.formation import formation_errors
from protocol.gains_file import GainDesign

CONTROLLERS = ("no_avoidance", "paper_rule", "resolved")


@dataclass(frozen=True)
class SimParams:
    """Simulation and controller settings (SI units: m, s, m/s, rad)."""

    controller: str = "resolved"
    dt_s: float = 0.1
    t_max_s: float = 120.0
    v_max_mps: float = 1.0
    gain: float = 3.0  # multiplier on the designed gains
    scale_gain: float = 0.3  # fixed-scale term weight (0: scale-free law)
    formation_scale: float = 1.0  # metres per unit of the designed shape
    safety_radius_m: float = 1.5
    keep_out_m: float = 1.0
    body_radius_m: float = 0.25
    sense_radius_m: float = 4.0  # other agents are estimated within this range
    avoid_k: int = 8  # the avoidance rule looks at this many nearest estimated agents
    lag_tau_s: float = 0.0  # first-order velocity lag (0: none)
    noise_rel: float = 0.0  # measurement noise, std as a fraction of the distance
    noise_abs_m: float = 0.0
    scale_err: tuple[float, float] = (1.0, 1.0)  # per-agent scale error, log-uniform range
    rotation_max_rad: float = 0.0  # forced per-agent command rotation, uniform in +-this
    random_heading: bool = True
    swap_period_s: float = 1.0
    swap_margin: float = 0.002  # minimum V decrease (m^2 in normalised gain units) per swap
    prefer_right_rad: float = 0.15
    conv_error: float = 0.05
    conv_hold_s: float = 1.0
    gridlock_window_s: float = 3.0


@dataclass(frozen=True, eq=False)
class SimResult:
    """Per-run outcomes (arrays of length ``B``)."""

    success: np.ndarray
    converged: np.ndarray
    collision: np.ndarray
    gridlock: np.ndarray
    min_separation_m: np.ndarray
    t_conv_s: np.ndarray  # nan when not converged
    path_length_m: np.ndarray  # mean per agent
    swaps: np.ndarray
    final_error: np.ndarray
    extra: dict = field(default_factory=dict)


def random_starts(rng: np.random.Generator, batch: int, n: int, box_m: float,
                  min_sep_m: float = 1.0) -> np.ndarray:
    """``(batch, n, 2)`` uniform positions in a ``box_m`` square with pairwise separation
    >= ``min_sep_m`` (rejection per agent, vectorised over the batch)."""
    out = np.full((batch, n, 2), np.nan)
    for i in range(n):
        todo = np.ones(batch, dtype=bool)
        for _ in range(10000):
            idx = np.nonzero(todo)[0]
            if idx.size == 0:
                break
            cand = rng.uniform(0.0, box_m, (idx.size, 2))
            if i:
                dist = np.linalg.norm(out[idx, :i] - cand[:, None], axis=2)
                ok = np.all(dist >= min_sep_m, axis=1)
            else:
                ok = np.ones(idx.size, dtype=bool)
            out[idx[ok], i] = cand[ok]
            todo[idx[ok]] = False
        if np.any(todo):
            raise ValueError(f"cannot place {n} agents {min_sep_m} m apart in {box_m} m")
    return out


def simulate(design: GainDesign, starts: np.ndarray, params: SimParams,
             seed: int = 0) -> SimResult:
    """Run ``B`` teams from ``starts`` ``(B, n, 2)`` (metres, world frame). Agent ``i``
    starts in slot ``i``. Deterministic for a given ``seed``."""
    if params.controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {params.controller!r}")
    if design.dim != 2:
        raise ValueError("the planar simulator needs a 2-D design")
    starts = np.asarray(starts, dtype=float)
    B, n, _ = starts.shape
    if n != design.n:
        raise ValueError(f"starts have {n} agents, design has {design.n}")
    p = params
    rng = np.random.default_rng(seed)
    Ac, abar = slot_matrices(design)
    adj = design.adjacency
    shape = design.shape
    dstar = np.linalg.norm(shape[:, None] - shape[None], axis=2) * p.formation_scale
    heading = rng.uniform(-np.pi, np.pi, (B, n)) if p.random_heading else np.zeros((B, n))
    rot_w = np.exp(1j * heading)  # agent frame -> world
    lo, hi = p.scale_err
    scale = np.exp(rng.uniform(math.log(lo), math.log(hi), (B, n)))
    forced = np.exp(1j * rng.uniform(-p.rotation_max_rad, p.rotation_max_rad, (B, n)))
    z = starts[..., 0] + 1j * starts[..., 1]
    vel = np.zeros((B, n), dtype=complex)
    slot = np.tile(np.arange(n), (B, 1))
    steps = int(round(p.t_max_s / p.dt_s))
    hold_steps = int(round(p.conv_hold_s / p.dt_s))
    win_steps = int(round(p.gridlock_window_s / p.dt_s))
    swap_every = max(1, int(round(p.swap_period_s / p.dt_s)))
    eye = np.eye(n, dtype=bool)
    method = "halfplane" if p.controller == "paper_rule" else "sector"
    bias = p.prefer_right_rad if p.controller == "resolved" else 0.0
    # Outputs, indexed by run.
    out_min_sep = np.full(B, np.inf)
    out_t_conv = np.full(B, np.nan)
    out_path = np.zeros(B)
    out_swaps = np.zeros(B, dtype=int)
    out_grid = np.zeros(B, dtype=bool)
    out_err = np.ones(B)
    # Live state; finished runs are compacted away every few steps.
    gid = np.arange(B)
    min_sep = np.full(B, np.inf)
    hold = np.zeros(B, dtype=int)
    t_conv = np.full(B, np.nan)
    path = np.zeros(B)
    swaps = np.zeros(B, dtype=int)
    blocked_run = np.zeros((B, n), dtype=int)  # consecutive steps in avoidance/stopped
    still_run = np.zeros(B, dtype=int)
    gridlocked = np.zeros(B, dtype=bool)
    err = np.ones(B)
    done = np.zeros(B, dtype=bool)

    def flush(mask: np.ndarray) -> None:
        g = gid[mask]
        out_min_sep[g], out_t_conv[g], out_path[g] = min_sep[mask], t_conv[mask], path[mask]
        out_swaps[g], out_grid[g], out_err[g] = swaps[mask], gridlocked[mask], err[mask]

    for k in range(steps):
        if k % 10 == 0 and np.any(done):
            flush(done)
            keep = ~done
            kept: list = [a[keep] for a in (gid, z, vel, slot, rot_w, scale, forced, min_sep,
                                            hold, t_conv, path, swaps, blocked_run,
                                            still_run, gridlocked, err)]
            (gid, z, vel, slot, rot_w, scale, forced, min_sep, hold, t_conv, path, swaps,
             blocked_run, still_run, gridlocked, err) = kept
            done = np.zeros(gid.size, dtype=bool)
        if gid.size == 0:
            break
        Bl = gid.size
        live = ~done
        bidx = np.arange(Bl)[:, None]
        rel_w = z[:, None, :] - z[:, :, None]  # [b, i, j] = z_j - z_i, world
        dist = np.abs(rel_w)
        dist_o = np.where(eye, np.inf, dist)
        min_sep = np.where(live, np.minimum(min_sep, dist_o.min(axis=(1, 2))), min_sep)
        # Measurements in agent i's frame: scale_i * R_i^T (z_j - z_i) + noise.
        meas = scale[:, :, None] * rel_w * np.conj(rot_w)[:, :, None]
        if p.noise_rel > 0 or p.noise_abs_m > 0:
            sd = p.noise_rel * dist + p.noise_abs_m
            meas = meas + sd * (rng.standard_normal((Bl, n, n)) +
                                1j * rng.standard_normal((Bl, n, n))) / math.sqrt(2)
        meas = np.where(eye, 0.0, meas)
        # Formation term with slot-indexed gains.
        G = Ac[slot[:, :, None], slot[:, None, :]]  # [b, i, j]
        nb = adj[slot[:, :, None], slot[:, None, :]]
        u_form = np.sum(G * meas, axis=2)
        u = p.gain * u_form
        if p.scale_gain > 0:
            dm = np.abs(meas)
            want = dstar[slot[:, :, None], slot[:, None, :]]
            term = np.where(nb & (dm > 1e-9), (dm - want) / np.maximum(dm, 1e-9) * meas, 0.0)
            u = u + p.scale_gain * np.sum(term, axis=2)
        nrm = np.abs(u)
        u = u * np.minimum(1.0, p.v_max_mps / np.maximum(nrm, 1e-300))
        u = u * forced
        avoiding = np.zeros((Bl, n), dtype=bool)
        if p.controller != "no_avoidance":
            # Only the few nearest estimated agents can be inside the safety radius.
            dm = np.where(eye[None], np.inf, np.abs(meas))
            kk = min(n - 1, p.avoid_k)
            near = np.argpartition(dm, kk - 1, axis=2)[:, :, :kk] if kk < n - 1 else \
                np.argsort(dm, axis=2)[:, :, :kk]
            rel_k = np.take_along_axis(meas, near, axis=2)
            vis_k = np.take_along_axis(dm, near, axis=2) < p.sense_radius_m
            theta, stopped, active = choose_rotation(
                u, rel_k, vis_k, p.safety_radius_m, p.keep_out_m, method, math.pi / 2, bias)
            u = np.where(stopped, 0.0, u * np.exp(1j * theta))
            avoiding = active & ((theta != 0) | stopped)
        if p.controller == "resolved" and k % swap_every == 0:
            cand = (nb | (np.abs(meas) < p.sense_radius_m)) & ~eye[None]
            cand = cand & np.swapaxes(cand, 1, 2)
            h = -np.real(np.conj(u_form)[:, :, None] * meas)  # h_i(j) = -u_i . q_j^i
            d2 = np.abs(meas) ** 2
            dv = pair_cost(h, np.swapaxes(h, 1, 2), d2, np.swapaxes(d2, 1, 2),
                           slot[:, :, None], slot[:, None, :], Ac, abar)
            partner = mutual_best(dv, cand & live[:, None, None], p.swap_margin)
            partner = non_interfering(partner, dv, slot, adj)
            has = partner >= 0
            if np.any(has):
                new_slot = np.where(has, slot[bidx, np.maximum(partner, 0)], slot)
                swaps += has.sum(axis=1) // 2
                slot = new_slot
        v_cmd = rot_w * u
        if p.lag_tau_s > 0:
            vel = vel + (p.dt_s / p.lag_tau_s) * (v_cmd - vel)
        else:
            vel = v_cmd
        vel = np.where(live[:, None], vel, 0.0)
        z = z + vel * p.dt_s
        path += np.where(live, np.abs(vel).sum(axis=1) * p.dt_s / n, 0.0)
        # Formation error in slot order.
        order = np.argsort(slot, axis=1)
        zs = np.take_along_axis(z, order, axis=1)
        err = np.where(live, formation_errors(np.stack([zs.real, zs.imag], -1), shape), err)
        ok = err < p.conv_error
        hold = np.where(ok, hold + 1, 0)
        newly = live & (hold >= hold_steps) & np.isnan(t_conv)
        t_conv = np.where(newly, (k + 2 - hold) * p.dt_s, t_conv)
        blocked_run = np.where(avoiding, blocked_run + 1, 0)
        still = np.all(np.abs(vel) < 0.02, axis=1)
        still_run = np.where(still, still_run + 1, 0)
        gl = (blocked_run.max(axis=1) >= int(0.95 * win_steps)) | (still_run >= win_steps)
        gridlocked = np.where(live, gl & ~ok, gridlocked)
        done = done | newly
    flush(np.ones(gid.size, dtype=bool))
    collision = out_min_sep < 2 * p.body_radius_m
    converged = ~np.isnan(out_t_conv)
    success = converged & ~collision
    gridlock = ~converged & ~collision & out_grid
    return SimResult(success=success, converged=converged, collision=collision,
                     gridlock=gridlock, min_separation_m=out_min_sep, t_conv_s=out_t_conv,
                     path_length_m=out_path, swaps=out_swaps, final_error=out_err)


def with_controller(params: SimParams, controller: str) -> SimParams:
    """``params`` with another controller."""
    return replace(params, controller=controller)


def simulate_agents(design: GainDesign, start: np.ndarray, params: SimParams, seed: int = 0,
                    *, headings_rad: np.ndarray | None = None) -> dict:
    """One team, agent by agent, through the agent-facing API: ``law.formation_control``,
    ``avoidance.avoid`` and, for ``resolved``, a :class:`~agent.control.gridlock.
    SwapCoordinator` per agent whose messages go through the ``protocol.coord`` codec with
    a one-step delay (bids, then proposals, then claims: a swap takes three control steps).
    Slower than :func:`simulate` but exercises exactly what an agent process calls.

    Returns ``{"converged", "t_conv_s", "min_separation_m", "swaps", "final_error",
    "slots", "consistent"}``."""
    p = params
    rng = np.random.default_rng(seed)
    n = design.n
    q = np.asarray(start, dtype=float).copy()
    yaw = rng.uniform(-np.pi, np.pi, n) if headings_rad is None else np.asarray(headings_rad)
    coords = [SwapCoordinator(agent_id=i, slots=list(range(n)), design=design,
                              period_s=p.swap_period_s, margin=p.swap_margin,
                              range_m=p.sense_radius_m) for i in range(n)]
    inbox: list[bytes] = []
    steps = int(round(p.t_max_s / p.dt_s))
    hold = 0
    min_sep = np.inf
    t_conv = float("nan")
    err = 1.0
    bias = p.prefer_right_rad if p.controller == "resolved" else 0.0
    method = "halfplane" if p.controller == "paper_rule" else "sector"
    for k in range(steps):
        t = k * p.dt_s
        for raw in inbox:  # last step's messages, through the real codec
            msg = coord.decode(raw)
            for c in coords:
                c.on_message(msg)
        inbox = []
        diff = q[None, :, :] - q[:, None, :]  # [i, j] = q_j - q_i
        dist = np.linalg.norm(diff, axis=2) + np.diag(np.full(n, np.inf))
        min_sep = min(min_sep, float(dist.min()))
        v = np.zeros((n, 2))
        for i in range(n):
            cy, sy = math.cos(yaw[i]), math.sin(yaw[i])
            R_T = np.array([[cy, sy], [-sy, cy]])  # world -> agent i frame
            local = diff[i] @ R_T.T
            cd = coords[i]
            gains = design.agent_gains(cd.slot)
            q_local = {sl: local[cd.agent_in_slot(sl)] for sl in gains.neighbours}
            u_form = formation_control(q_local, gains)
            u = formation_control(q_local, gains, gain=p.gain, v_max=p.v_max_mps,
                                  scale_gain=p.scale_gain, formation_scale=p.formation_scale)
            others = [j for j in range(n) if j != i and dist[i, j] < p.sense_radius_m]
            if p.controller != "no_avoidance":
                res = avoid(u, local[others] if others else np.zeros((0, 2)),
                            p.safety_radius_m, keep_out_m=p.keep_out_m, method=method,
                            prefer_right_rad=bias,  # the paper's rule: rotation only
                            **({"brake_horizon_s": None} if p.controller == "paper_rule" else {}))
                u = res.u
            if p.controller == "resolved":
                out = cd.step(t, u_form, {j: local[j] for j in others}, phase_s=p.dt_s)
                inbox.extend(coord.encode(m) for m in out)
            v[i] = u @ R_T  # agent frame -> world (R u)
        q = q + v * p.dt_s
        slots = np.array(coords[0].slots)
        order = np.argsort(slots)
        err = float(formation_errors(q[order], design.shape))
        hold = hold + 1 if err < p.conv_error else 0
        if hold >= int(round(p.conv_hold_s / p.dt_s)):
            t_conv = (k + 2 - hold) * p.dt_s
            break
    consistent = all(c.slots == coords[0].slots for c in coords)
    return {"converged": not math.isnan(t_conv), "t_conv_s": t_conv,
            "min_separation_m": min_sep, "swaps": sum(c.swaps for c in coords) // 2,
            "final_error": err, "slots": list(coords[0].slots), "consistent": consistent}
