"""Formation benchmark: gain design time and multi-agent success with/without avoidance.

    python bench/formation.py --json OUT.json [--quick] [--seeds N]

Planar single-integrator teams (``bench.sim2d``), each agent controlling from its
own frame (random unknown heading), v_max 1 m/s at 10 Hz, safety radius 1.5 m, body radius
0.25 m (collision: separation < 0.5 m). Success: similarity-aligned formation error < 5% of
the formation size held 1 s, no collision, within the time limit. Gridlock: not converged,
no collision, and some agent avoiding/stopped for >= 95% of the last 3 s (or all still 3 s).

Scenarios: ``triangle3`` (the paper's three UAVs from a 4 m-spaced line, jittered per
seed), ``grid9`` (3x3 grid, 6 m spacing, 16-edge graph) and ``grid9_complete``, random
starts in a 10 m box with >= 1 m separation; ``random16`` / ``random25`` (a random shape,
points >= 2.5 m apart, 6-nearest-neighbour graph; starts in a box of 10 m x sqrt(n / 9));
``grid9_noisy`` (velocity lag tau 0.3 s, measurement noise 2% + 2 cm, per-agent scale
error log-uniform in [0.8, 1.25]). ``robustness``: no avoidance, scale-free law, forced
per-agent rotations up to 85 (and 120) degrees and scale errors in [0.5, 2]. ``gain_time``:
design time for n = 10, 25, 50, 100 (random shapes, 6-NN graphs) with this project's
eigenvalue solver, and cvxpy/SCS on the sizes it handles, in the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.sim2d import CONTROLLERS, SimParams, SimResult, random_starts, simulate
from ground.gains import complete_graph, design_gains, knn_graph
from protocol.gains_file import GainDesign
from protocol.mission import load_mission

Log = Callable[[str], None]


def _stats(res: SimResult, seeds: int) -> dict[str, Any]:
    """The benchmark's figures of one batch of runs."""
    t = res.t_conv_s[res.success]
    return {
        "seeds": int(seeds),
        "success_rate": float(res.success.mean()),
        "gridlock_rate": float(res.gridlock.mean()),
        "collision_rate": float(res.collision.mean()),
        "min_separation_m": float(res.min_separation_m.min()),
        "min_separation_median_m": float(np.median(res.min_separation_m)),
        "t_conv_med_s": float(np.median(t)) if t.size else None,
        "t_conv_p90_s": float(np.percentile(t, 90)) if t.size else None,
        "path_length_med_m": float(np.median(res.path_length_m)),
        "swaps_mean": float(res.swaps.mean()),
    }


def _line_starts(rng: np.random.Generator, batch: int, n: int, spacing: float) -> np.ndarray:
    base = np.stack([np.arange(n) * spacing, np.zeros(n)], axis=1)
    return base[None] + rng.uniform(-0.3, 0.3, (batch, n, 2))


def _random_shape(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return random_starts(rng, 1, n, 4.0 * math.sqrt(n), 2.5)[0]


def _run(design: GainDesign, starts: np.ndarray, params: SimParams, controllers: Iterable[str],
         seed: int, log: Log) -> dict[str, dict[str, Any]]:
    """Each controller on the same starts; figures by controller."""
    out = {}
    for c in controllers:
        t0 = time.perf_counter()
        res = simulate(design, starts, replace(params, controller=c), seed=seed)
        out[c] = _stats(res, starts.shape[0])
        out[c]["wall_s"] = round(time.perf_counter() - t0, 2)
        log(f"    {c:<13} success {out[c]['success_rate']:.3f} gridlock "
            f"{out[c]['gridlock_rate']:.3f} collision {out[c]['collision_rate']:.3f} "
            f"min sep {out[c]['min_separation_m']:.2f} m  ({out[c]['wall_s']} s)")
    return out


def gain_times(sizes: Iterable[int], log: Log
               ) -> tuple[dict[str, float], dict[str, dict[str, Any]]]:
    """Gain design time (s) for random shapes of each size (6-NN graphs), eig and SCS."""
    times: dict[str, float] = {}
    detail: dict[str, dict[str, Any]] = {}
    for n in sizes:
        shape = _random_shape(n, 1000 + n)
        adj = knn_graph(shape, 6)
        dsg = design_gains(shape, adj, solver="eig")
        row = {"eig_s": dsg.solve_time_s, "eig_lambda_star": dsg.lambda_star,
               "eig_ok": dsg.eig_ok, "edges": len(dsg.edges)}
        if n <= 25:
            ref = design_gains(shape, adj, solver="scs")
            row.update(scs_s=ref.solve_time_s, scs_lambda_star=ref.lambda_star)
        times[str(n)] = dsg.solve_time_s
        detail[str(n)] = row
        log(f"  gain design n={n}: {row}")
    return times, detail


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output JSON path")
    ap.add_argument("--quick", action="store_true", help="few seeds (under a minute)")
    ap.add_argument("--seeds", type=int, default=None, help="grid9 seeds (default 1000)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    quick = args.quick
    n_grid = args.seeds or (60 if quick else 1000)
    n_other = max(10, n_grid // 5) if quick else 300

    def log(msg: str) -> None:
        print(msg, flush=True)

    base = SimParams()
    result: dict[str, Any] = {"scenarios": {}, "params": asdict(base), "quick": quick}
    grid = load_mission("grid9").formation
    tri = load_mission("triangle3").formation
    d_tri = design_gains(np.array(tri.shape), tri.adjacency())
    d_grid = design_gains(np.array(grid.shape), grid.adjacency())
    d_gridk = design_gains(np.array(grid.shape), complete_graph(grid.n))
    result["lambda_star"] = {"triangle3": d_tri.lambda_star, "grid9": d_grid.lambda_star,
                             "grid9_complete": d_gridk.lambda_star}

    scen = result["scenarios"]
    log(f"triangle3 ({n_other} seeds)")
    st = _line_starts(np.random.default_rng(11), n_other, 3, 4.0)
    scen["triangle3"] = _run(d_tri, st, base, CONTROLLERS, 1, log)
    for name, dsg in (("grid9", d_grid), ("grid9_complete", d_gridk)):
        log(f"{name} ({n_grid} seeds)")
        st = random_starts(np.random.default_rng(12), n_grid, 9, 10.0, 1.0)
        scen[name] = _run(dsg, st, base, CONTROLLERS, 2, log)
    for n in (16, 25):
        shape = _random_shape(n, 100 + n)
        dsg = design_gains(shape, knn_graph(shape, 6))
        result["lambda_star"][f"random{n}"] = dsg.lambda_star
        log(f"random{n} ({n_other} seeds, lambda* {dsg.lambda_star:.3f})")
        st = random_starts(np.random.default_rng(13 + n), n_other, n, 10.0 * math.sqrt(n / 9),
                           1.0)
        scen[f"random{n}"] = _run(dsg, st, replace(base, t_max_s=150.0), CONTROLLERS, 3, log)
    noisy = replace(base, lag_tau_s=0.3, noise_rel=0.02, noise_abs_m=0.02,
                    scale_err=(0.8, 1.25))
    log(f"grid9_noisy ({n_other} seeds)")
    st = random_starts(np.random.default_rng(14), n_other, 9, 10.0, 1.0)
    scen["grid9_noisy"] = _run(d_grid, st, noisy, CONTROLLERS, 4, log)

    # Ablation of the resolution on grid9: which part does the work.
    log(f"grid9 ablation ({n_other} seeds)")
    st = random_starts(np.random.default_rng(12), n_other, 9, 10.0, 1.0)
    abl = {}
    for key, p in (("sectors_only_no_swaps", replace(base, swap_margin=math.inf)),
                   ("swaps_no_right_bias", replace(base, prefer_right_rad=0.0))):
        abl[key] = _run(d_grid, st, p, ("resolved",), 2, log)["resolved"]
    result["ablation_grid9"] = abl

    # Robustness: scale-free law, no avoidance, forced rotations and scale errors.
    rob = {}
    for name, dsg, n in (("triangle3", d_tri, 3), ("grid9", d_grid, 9)):
        st = random_starts(np.random.default_rng(15), n_other, n, 10.0, 1.0)
        for deg in (85, 120):
            p = replace(base, controller="no_avoidance", scale_gain=0.0, gain=0.5, dt_s=0.05,
                        rotation_max_rad=math.radians(deg), scale_err=(0.5, 2.0),
                        t_max_s=300.0)
            res = simulate(dsg, st, p, seed=5)
            key = f"{name}_rot{deg}_scale0.5-2"
            rob[key] = {"seeds": n_other, "converged_rate": float(res.converged.mean()),
                        "t_conv_med_s": float(np.nanmedian(res.t_conv_s))
                        if res.converged.any() else None}
            log(f"  robustness {key}: {rob[key]}")
    result["robustness"] = rob

    sizes = (10, 25, 50, 100)
    result["gain_time_s"], result["gain_time_detail"] = gain_times(sizes, log)
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    log(f"wrote {args.json} in {result['wall_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
