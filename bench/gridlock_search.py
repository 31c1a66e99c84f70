"""Search for starts that gridlock the agents' own flight code without slot swaps and
converge with them (issue 15: a gridlock mission).

    python bench/gridlock_search.py [--mission grid9] [--tries 12] [--json OUT.json]

A team of the agents' pure cores (``agent.core.AgentCore`` with
``agent.controller.GainsController``: the law, the sector avoidance the agents fly, and
with ``flight.gridlock`` the slot swaps) on a kinematic plane, exact level-frame fixes of
the sensing neighbours at 2 Hz and of everybody else as second-hand positions (what the
neighbours' status reports give the agents, for avoidance). Candidate starts: the
mission's shape with vehicles permuted (rows rotated, neighbours exchanged), at the
mission's spacing, jittered, or (``--box``) random in a square. Prints,
per candidate, the final formation error and how long the team was stalled, swaps off and
on; a candidate is kept when it stalls off and converges on.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

from agent.controller import GainsController
from agent.core import AgentCore, CoreConfig
from agent.types import AgentInputs, Command, Mode, NeighbourFix, Telemetry
from bench.sim2d import random_starts
from ground.gains import design_gains
from protocol import coord
from protocol.formation import formation_error
from protocol.gains_file import dumps_gains
from protocol.mission import FlightConfig, load_mission


def fly(shape: np.ndarray, gains: bytes, start: np.ndarray, flight: FlightConfig,
        gridlock: bool, t_end: float, dt: float = 0.1) -> dict[str, float]:
    """One team from ``start`` (ENU x-y, all headings north) for ``t_end`` s."""
    n = len(shape)
    fl = FlightConfig(**{**flight.__dict__, "gridlock": gridlock})
    active = tuple(range(n))
    cores = [AgentCore(i, shape, CoreConfig(flight=fl),
                       controller_factory=lambda g, i=i: GainsController(
                           g, active, i, fl, gridlock=gridlock)) for i in range(n)]
    for c in cores:
        assert c.set_gains(gains, 1) is None
    p = np.array(start, float)
    v = np.zeros_like(p)

    def tel(i: int, air: bool = True) -> Telemetry:
        return Telemetry(connected=True, healthy=True, armed=air, in_air=air,
                         altitude_m=fl.altitude_m if air else 0.0,
                         velocity_ned_mps=(float(v[i, 1]), float(v[i, 0]), 0.0))

    for i, c in enumerate(cores):
        c.step(AgentInputs(t_s=0.0, telemetry=tel(i, False), ground_alive=True))
        c.step(AgentInputs(t_s=0.05, telemetry=tel(i, False), ground_alive=True,
                           commands=(Command(1, 1, "takeoff"), Command(1, 2, "start"))))
    t, k = 0.1, 0
    bus: list[bytes] = []
    min_sep = math.inf
    still = 0.0
    t_conv = None
    while t < t_end:
        inbox = [coord.decode(b) for b in bus]
        bus = []
        u = np.zeros_like(p)
        for i, c in enumerate(cores):
            fixes, vel, second = [], [], []
            if k % 5 == 0:
                assert c.controller is not None
                nbs = c.controller.neighbours
                for j in range(n):
                    d = p[j] - p[i]
                    fx = NeighbourFix(j, (float(d[1]), float(d[0])), t, 0.9, 0.0)
                    if j in nbs:
                        fixes.append(fx)
                        vel.append((j, float(v[j, 1]), float(v[j, 0]), t))
                    elif j != i:  # the others, as the neighbours' status reports place them
                        second.append(fx)
            out = c.step(AgentInputs(t_s=t, telemetry=tel(i), fixes=tuple(fixes),
                                     second_hop=tuple(second),
                                     alive=frozenset(active), ground_alive=True,
                                     neighbour_velocities=tuple(vel),
                                     coord=tuple(m for m in inbox if m.sender != i)))
            bus += [coord.encode(m) for m in out.coord]
            if out.setpoint.mode == Mode.VELOCITY:
                u[i] = (out.setpoint.right_mps, out.setpoint.forward_mps)
        v = u
        p = p + dt * u
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        min_sep = min(min_sep, float(np.min(d[np.triu_indices(n, 1)])))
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
            "swaps": sum(c.controller.swaps.swaps for c in cores
                         if c.controller is not None and getattr(c.controller, "swaps", None))
            // 2}


def candidates(n_side: int, rng: np.random.Generator, tries: int) -> list[list[int]]:
    """Vehicle -> slot permutations of a ``n_side`` x ``n_side`` grid: each row rotated
    one way or the other, some neighbour pairs exchanged."""
    n = n_side * n_side
    out = []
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
    ap.add_argument("--t-end", type=float, default=150.0)
    ap.add_argument("--spacing", type=float, default=None,
                    help="start spacing in metres (default: the shape's)")
    ap.add_argument("--jitter", type=float, default=0.3)
    ap.add_argument("--box", type=float, default=None,
                    help="random starts in a square of this side (m, >= 1 m apart; "
                         "bench/formation.py's grid9 case: 10) instead of permuted grids")
    ap.add_argument("--seed", type=int, default=1)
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
    for perm in perms:
        if args.box is None:
            start = shape[perm] * scale + rng.normal(0, args.jitter, shape.shape)
        else:
            start = random_starts(rng, 1, n, args.box)[0] + 2.0
        off = fly(shape, gains, start, m.flight, False, args.t_end)
        on = fly(shape, gains, start, m.flight, True, args.t_end)
        keep = off["final_error"] > 0.05 and off["stalled_s"] > 10 and on["t_conv_s"] is not None
        row = {"perm": perm, "start": np.round(start, 2).tolist(), "off": off, "on": on,
               "gridlock_case": bool(keep)}
        results.append(row)
        print(json.dumps({k: row[k] for k in ("perm", "off", "on", "gridlock_case")}),
              flush=True)
    doc = {"mission": args.mission, "results": results}
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
