"""Forward cameras at differing headings: relative-position error against relative yaw.

Rendered fwd40 pairs (``bench.featurelink``: the default link setting, the agent's
estimator) at the same positions, the neighbour's heading turned by each relative yaw in
``--yaws``: what the overlap of two 90 deg forward views costs the estimate as the
headings part (issue 19: ``--arbitrary-frames`` spreads grid9's spawn headings). Baselines
``--baseline`` m (grid9's neighbour distances), in a random direction; own heading random.

    .venv/bin/python bench/fwd_yaw.py [--positions 24] [--yaws 0 20 40 60] [--json out]
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from agent.vision.neighbour_pose import PoseOptions, ViewInfo
from bench.featurelink import (
    ALT_NOISE_M,
    BENCH_WORLD_SEEDS,
    DEFAULT,
    IMU_NOISE_DEG,
    K_DEFAULT,
    SETTINGS,
    H,
    Pair,
    W,
    run_pair,
)
from bench.synthetic import true_relative
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World


def pairs_at_yaws(positions: int, yaws_deg: list[float], seed: int, baseline: tuple[float, float],
                  world_seed: int, altitude_m: float = 40.0, mount_pitch_deg: float = 0.0
                  ) -> dict[float, list[Pair]]:
    """``{relative yaw deg: pairs}``: the same ``positions`` own/neighbour placements for
    every relative yaw (the neighbour's heading = own + that yaw)."""
    rng = np.random.default_rng(seed)
    world = World(world_seed)
    renderer = create_renderer(world, "auto")
    out: dict[float, list[Pair]] = {y: [] for y in yaws_deg}
    try:
        for _ in range(positions):
            xy = rng.uniform(0, world.tile_m, 2)
            base = rng.uniform(*baseline)
            ang = rng.uniform(-math.pi, math.pi)
            xy2 = xy + base * np.array([math.cos(ang), math.sin(ang)])
            alt1 = altitude_m + rng.uniform(-1.0, 1.0)
            alt2 = altitude_m + rng.uniform(-1.0, 1.0)
            p1 = np.array([*xy, float(world.ground_height(*xy)) + alt1])
            p2 = np.array([*xy2, float(world.ground_height(*xy2)) + alt2])
            yaw1 = rng.uniform(-math.pi, math.pi)
            sign = 1.0 if rng.uniform() < 0.5 else -1.0
            att = rng.normal(0.0, math.radians(3.0), 4)
            nz = rng.normal(0.0, math.radians(IMU_NOISE_DEG), 4)
            an = rng.normal(0.0, ALT_NOISE_M, 2)
            c1, Rw1 = camera_pose_from_vehicle(p1, att[0], att[1], yaw1, mount_pitch_deg)
            img1 = renderer.render(c1, Rw1, K_DEFAULT, W, H)
            for y in yaws_deg:
                yaw2 = yaw1 + sign * math.radians(y)
                c2, Rw2 = camera_pose_from_vehicle(p2, att[2], att[3], yaw2, mount_pitch_deg)
                img2 = renderer.render(c2, Rw2, K_DEFAULT, W, H)
                R = Rw2.T @ Rw1
                t = Rw2.T @ (c1 - c2)
                pos, yaw_rel = true_relative(p1, yaw1, p2, yaw2)
                own = ViewInfo(K_DEFAULT, att[0] + nz[0], att[1] + nz[1], mount_pitch_deg,
                               alt1 + an[0], 1_000_000)
                nbr = ViewInfo(K_DEFAULT, att[2] + nz[2], att[3] + nz[3], mount_pitch_deg,
                               alt2 + an[1], 1_000_500)
                out[y].append(Pair("fwd40", img1, img2, own, nbr, R, t / np.linalg.norm(t),
                                   pos, yaw_rel))
    finally:
        renderer.close()
    return out


def _finite(x: float) -> float | None:
    """``x`` rounded to 0.01, None when not finite (a failed pair counts as worst: a median
    over more than half failures has no value)."""
    return round(float(x), 2) if math.isfinite(float(x)) else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--positions", type=int, default=24)
    ap.add_argument("--yaws", type=float, nargs="*", default=[0.0, 20.0, 40.0, 60.0])
    ap.add_argument("--baseline", type=float, nargs=2, default=[5.0, 13.0])
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--world-seed", type=int, default=BENCH_WORLD_SEEDS[0])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    by_yaw = pairs_at_yaws(args.positions, args.yaws, args.seed, tuple(args.baseline),
                           args.world_seed)
    setting = SETTINGS[DEFAULT]
    rows = []
    for y, pairs in by_yaw.items():
        errs, yaw_errs = [], []
        for p in pairs:
            pose, _, _ = run_pair(p, setting, PoseOptions())
            if pose.ok:
                errs.append(100.0 * float(np.linalg.norm(pose.position_m[:2] - p.pos_true[:2])
                                          / np.linalg.norm(p.pos_true[:2])))
                yaw_errs.append(abs(math.degrees(math.remainder(
                    pose.relative_yaw_rad - p.yaw_true, 2 * math.pi))))
            else:
                errs.append(math.inf)
        a = np.asarray(errs)
        rows.append({"rel_yaw_deg": y, "pairs": len(a), "ok_rate": round(float(np.mean(
            np.isfinite(a))), 3), "relpos_err_med_pct": _finite(np.median(a)),
            "relpos_err_p75_pct": _finite(np.percentile(a, 75)),
            "within_5pct": round(float(np.mean(a < 5.0)), 3),
            "yaw_err_med_deg": round(float(np.median(yaw_errs)), 3) if yaw_errs else None})
        print(json.dumps(rows[-1]), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "args": vars(args) | {
            "json": str(args.json)}}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
