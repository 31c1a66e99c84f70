"""Search for starts that gridlock the agents' own flight code without slot swaps and
converge with them (issue 15: a gridlock mission).

    python bench/gridlock_search.py [--mission grid9] [--tries 12] [--box 10]
        [--noise-seeds 3] [--json OUT.json]

A team of the agents' pure cores (``agent.core.AgentCore`` with
``agent.controller.GainsController``: the law, the sector avoidance the agents fly, and
with ``flight.gridlock`` the slot swaps) on a kinematic plane. The agents see what the
process swarm gives them (:class:`Sensing`): noisy fixes of the sensing neighbours at
1 Hz arriving late, and everybody else second hand from the neighbours' status every
0.5 s, composed as the shell composes them (``agent.status.second_hand_fixes``);
``--noise-seeds 0``: the old exact model (fixes at 2 Hz, exact second-hand positions),
which gridlocks starts that the process swarm creeps out of. Candidate starts: the
mission's shape with vehicles permuted (rows rotated, neighbours exchanged), at the
mission's spacing, jittered, or (``--box``) random in a square. Prints, per candidate and
noise seed, the final formation error, the convergence time and the closest pass, swaps
off and on; a candidate is kept when it does not converge with swaps off under every
noise seed, converges with them on under every seed, and no pair comes within 0.5 m.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.controller import GainsController
from agent.core import AgentCore, CoreConfig
from agent.status import build_report, second_hand_fixes
from agent.types import AgentInputs, Command, Mode, NeighbourFix, Telemetry
from bench.sim2d import random_starts
from ground.gains import design_gains
from protocol import coord
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.messages import AgentReport
from protocol.mission import FlightConfig, load_mission


@dataclass(frozen=True)
class Sensing:
    """What the process swarm's estimates are like (the default ``fly`` is exact instead):
    each agent's camera captures every ``fix_period_s`` (own phase), a fix arrives
    ``latency_s`` later (the far end of a link, which reads it from the estimating end's
    status, up to ``status_period_s`` later still), with Gaussian position noise of
    ``noise_m + noise_frac * distance`` (m, per axis) and relative-yaw noise
    ``yaw_noise_rad``, a capture giving no fix of a link with probability ``fix_loss``
    (no pose found); the neighbours' velocities, their estimates of us (close calls) and
    the second-hand positions of everybody else come from their status every
    ``status_period_s`` (own phase), composed as the shell does
    (``agent.status.second_hand_fixes``). ``seed`` draws the noise and the phases."""

    fix_period_s: float = 1.0
    latency_s: float = 0.4
    status_period_s: float = 0.5
    noise_m: float = 0.05
    noise_frac: float = 0.02
    yaw_noise_rad: float = 0.02
    fix_loss: float = 0.0
    seed: int = 0


def fly(shape: np.ndarray, gains: bytes, start: np.ndarray, flight: FlightConfig,
        gridlock: bool, t_end: float, dt: float = 0.1, sensing: Sensing | None = None
        ) -> dict[str, Any]:
    """One team from ``start`` (ENU x-y, all headings north) for ``t_end`` s. ``sensing``
    None: exact fixes of the sensing neighbours every 0.5 s and exact second-hand positions
    of everybody else; else as :class:`Sensing` describes. Returns the final formation
    error, the convergence time (s, None if never below 0.05), how long the team was stalled
    at the end (s), the smallest separation (m) and the pair that came closest
    (``closest``, with the time), and the swaps."""
    n = len(shape)
    fl = FlightConfig(**{**flight.__dict__, "gridlock": gridlock})
    active = tuple(range(n))
    def factory(i: int) -> Callable[[bytes], GainsController]:
        return lambda g: GainsController(g, active, i, fl, gridlock=gridlock)

    cores: list[AgentCore[bytes]] = [AgentCore(i, shape, CoreConfig(flight=fl),
                                               controller_factory=factory(i)) for i in range(n)]
    for c in cores:
        assert c.set_gains(gains, 1) is None
    p = np.array(start, float)
    v = np.zeros_like(p)
    sn = sensing
    rng = np.random.default_rng(None if sn is None else sn.seed)
    cam_phase = rng.uniform(0.0, 1.0, n)
    st_phase = rng.uniform(0.0, 1.0, n)
    pending: list[tuple[float, int, NeighbourFix]] = []  # (arrival s, receiver, fix)

    def tel(i: int, air: bool = True) -> Telemetry:
        return Telemetry(connected=True, healthy=True, armed=air, in_air=air,
                         altitude_m=fl.altitude_m if air else 0.0,
                         velocity_ned_mps=(float(v[i, 1]), float(v[i, 0]), 0.0))

    def level(d: np.ndarray) -> tuple[float, float]:  # ENU offset -> (forward, right)
        return (float(d[1]), float(d[0]))

    def neighbours(i: int) -> tuple[int, ...]:
        ctrl = cores[i].controller
        return tuple(ctrl.neighbours) if ctrl is not None else ()

    def ticks(t: float, period: float, phase: float) -> bool:  # a period boundary in (t-dt, t]
        return math.floor(t / period - phase) != math.floor((t - dt) / period - phase)

    for i, c in enumerate(cores):
        c.step(AgentInputs(t_s=0.0, telemetry=tel(i, False), ground_alive=True))
        c.step(AgentInputs(t_s=0.05, telemetry=tel(i, False), ground_alive=True,
                           commands=(Command(1, 1, "takeoff"), Command(1, 2, "start"))))
    t, k = 0.1, 0
    bus: list[bytes] = []
    reports: dict[int, AgentReport] = {}  # vehicle -> its status last published
    read: dict[tuple[int, int], int] = {}  # (reader, vehicle) -> sequence read
    min_sep, closest = math.inf, (0, 0, 0.0)
    still = 0.0
    t_conv = None
    while t < t_end:
        inbox = [coord.decode(b) for b in bus]
        bus = []
        u = np.zeros_like(p)
        if sn is not None:  # captures now, arriving later
            for i in range(n):
                if not ticks(t, sn.fix_period_s, cam_phase[i]):
                    continue
                for j in neighbours(i):
                    if j > i and i in neighbours(j):
                        continue  # the lower id estimates the link, the other reads it
                    if sn.fix_loss and rng.uniform() < sn.fix_loss:
                        continue
                    d = p[j] - p[i]
                    sig = sn.noise_m + sn.noise_frac * float(np.hypot(*d))
                    e = d + rng.normal(0.0, sig, 2)
                    yaw = float(rng.normal(0.0, sn.yaw_noise_rad))
                    pending.append((t + sn.latency_s, i, NeighbourFix(j, level(e), t, 0.9, yaw)))
                    if i in neighbours(j):
                        late = sn.latency_s + float(rng.uniform(0.0, sn.status_period_s))
                        pending.append((t + late, j, NeighbourFix(i, level(-e), t, 0.9, -yaw)))
        for i, c in enumerate(cores):
            fixes, vel, second, close = [], [], [], []
            if sn is None:
                if k % 5 == 0:
                    nbs = neighbours(i)
                    for j in range(n):
                        fx = NeighbourFix(j, level(p[j] - p[i]), t, 0.9, 0.0)
                        if j in nbs:
                            fixes.append(fx)
                            vel.append((j, float(v[j, 1]), float(v[j, 0]), t))
                        elif j != i:  # the others, as the neighbours' status reports place them
                            second.append(fx)
            else:
                fixes = [fx for (ta, r, fx) in pending if r == i and ta <= t + 1e-9]
                nbs = neighbours(i)
                for j in nbs:
                    if j not in reports or read.get((i, j)) == reports[j].sequence:
                        continue
                    rep = reports[j]
                    read[(i, j)] = rep.sequence
                    vel.append((j, rep.velocity_cmps[0] * 0.01, rep.velocity_cmps[1] * 0.01,
                                t - 0.25))
                    for kk, age_ms, _q, x_cm, y_cm, _yaw in rep.neighbours:
                        if kk == i:
                            close.append((j, math.hypot(x_cm, y_cm) * 0.01, t - age_ms * 1e-3))
                    second += second_hand_fixes(c, j, rep.neighbours, t, {i},
                                                fl.estimate_max_age_s)
            out = c.step(AgentInputs(t_s=t, telemetry=tel(i), fixes=tuple(fixes),
                                     second_hop=tuple(second), close_calls=tuple(close),
                                     alive=frozenset(active), ground_alive=True,
                                     neighbour_velocities=tuple(vel),
                                     coord=tuple(m for m in inbox if m.sender != i)))
            bus += [coord.encode(m) for m in out.coord]
            if out.setpoint.mode == Mode.VELOCITY:
                u[i] = (out.setpoint.right_mps, out.setpoint.forward_mps)
        if sn is not None:
            pending = [e for e in pending if e[0] > t + 1e-9]
            for i, c in enumerate(cores):
                if ticks(t, sn.status_period_s, st_phase[i]):
                    seq = reports[i].sequence + 1 if i in reports else 1
                    reports[i] = build_report(c.snapshot(), seq, 0)
        v = u
        p = p + dt * u
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        iu = np.triu_indices(n, 1)
        m = int(np.argmin(d[iu]))
        if float(d[iu][m]) < min_sep:
            min_sep, closest = float(d[iu][m]), (int(iu[0][m]), int(iu[1][m]), round(t, 1))
        ctrl = cores[0].controller
        slots = ctrl.slots if ctrl is not None and hasattr(ctrl, "slots") else list(range(n))
        err = formation_error(p, shape[list(slots)])
        if t_conv is None and err < 0.05:
            t_conv = t
        still = still + dt if float(np.max(np.hypot(*u.T))) < 0.05 and err > 0.05 else 0.0
        t += dt
        k += 1
    return {"final_error": round(float(err), 4), "t_conv_s": t_conv,
            "stalled_s": round(still, 1), "min_sep_m": round(min_sep, 3),
            "closest": list(closest),
            "swaps": sum(sw.swaps for c in cores
                         if (sw := getattr(c.controller, "swaps", None)) is not None) // 2}


def candidates(n_side: int, rng: np.random.Generator, tries: int) -> list[list[int]]:
    """Vehicle -> slot permutations of a ``n_side`` x ``n_side`` grid: each row rotated
    one way or the other, some neighbour pairs exchanged."""
    n = n_side * n_side
    out: list[list[int]] = []
    rows = [list(range(r * n_side, (r + 1) * n_side)) for r in range(n_side)]
    for shifts in itertools.product((0, 1, -1), repeat=n_side):
        if len(out) >= tries:
            break
        if not any(shifts):
            continue
        perm = list(range(n))
        for row, s in zip(rows, shifts, strict=True):
            rot = row[s:] + row[:s]
            for a, b in zip(row, rot, strict=True):
                perm[a] = b
        out.append(perm)
    while len(out) < tries:
        perm = list(range(n))
        for _ in range(3):
            a = int(rng.integers(n))
            b = a + (1 if (a % n_side) < n_side - 1 else -1)
            perm[a], perm[b] = perm[b], perm[a]
        out.append(perm)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", default="grid9")
    ap.add_argument("--tries", type=int, default=12)
    ap.add_argument("--t-end", type=float, default=170.0,
                    help="flight time (s; the gridlock missions' 200 s timeout less the climb)")
    ap.add_argument("--spacing", type=float, default=None,
                    help="start spacing in metres (default: the shape's)")
    ap.add_argument("--jitter", type=float, default=0.3)
    ap.add_argument("--box", type=float, default=None,
                    help="random starts in a square of this side (m, >= 1 m apart; "
                         "bench/formation.py's grid9 case: 10) instead of permuted grids")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise-seeds", type=int, default=3,
                    help="fly each start under the process swarm's sensing (Sensing) with "
                         "noise seeds 1..N (0: exact fixes at 2 Hz, the old model)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    m = load_mission(args.mission)
    shape = np.asarray(m.formation.shape, float)
    n = len(shape)
    side = int(round(math.sqrt(n)))
    design = design_gains(shape, m.formation.adjacency())
    gains = dumps_gains(design).encode()
    rng = np.random.default_rng(args.seed)
    scale = 1.0 if args.spacing is None else args.spacing / float(
        np.min(np.linalg.norm(shape[1:] - shape[0], axis=1)))
    results = []
    perms = candidates(side, rng, args.tries) if args.box is None else \
        [list(range(n))] * args.tries
    seeds = list(range(1, args.noise_seeds + 1))
    models = [Sensing(seed=k) for k in seeds] if seeds else [None]
    for perm in perms:
        if args.box is None:
            start = shape[perm] * scale + rng.normal(0, args.jitter, shape.shape)
        else:
            start = random_starts(rng, 1, n, args.box)[0] + 2.0
        off, on = [], []
        for sn in models:  # swaps off first: most starts converge without them
            off.append(fly(shape, gains, start, m.flight, False, args.t_end, sensing=sn))
            if off[-1]["t_conv_s"] is not None:
                break
        stuck = len(off) == len(models) and all(
            r["t_conv_s"] is None and r["final_error"] > 0.05 for r in off)
        if stuck:
            on = [fly(shape, gains, start, m.flight, True, args.t_end, sensing=sn)
                  for sn in models]
        keep = stuck and all(r["t_conv_s"] is not None and r["min_sep_m"] > 0.5 for r in on) \
            and all(r["min_sep_m"] > 0.5 for r in off)
        row = {"perm": perm, "start": np.round(start, 2).tolist(), "noise_seeds": seeds,
               "off": off, "on": on, "gridlock_case": bool(keep)}
        results.append(row)
        print(json.dumps({k: row[k] for k in ("perm", "off", "on", "gridlock_case")}),
              flush=True)
    doc = {"mission": args.mission, "results": results}
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
