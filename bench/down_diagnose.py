"""Downward-camera (down20) failure diagnosis on tuning worlds (not the benchmark's).

Collects the default link setting's matched pixels on rendered down20 pairs of tuning world
seeds (default 3001-3008, 400 pairs) once (cached in an ``.npz``, see
:mod:`bench.fwd_diagnose`), then runs the estimator with the given options and splits the
failures: ``no model`` / other estimator failures, accuracy failures (rotation >= 2 deg or
position >= 5 %) by chosen model, and what the E-only and H-only estimators would give on
the same matches (``success_e_only``, ``success_h_only``, ``success_best_of_e_h`` = a
perfect choice between the two), plus the estimator on only the true matches (Sampson error
under the true pose < 1.5 px).

    .venv/bin/python bench/down_diagnose.py [--pairs 400] [--cache /tmp/down_diag.npz]
        [--seeds 3001 ... 3008] [--json out] [--opt key=value ...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from agent.vision.epipolar import rays, sampson_px
from agent.vision.neighbour_pose import NeighbourPose, PoseOptions, estimate_neighbour
from bench.fwd_diagnose import Matched, collect, load, save, views

TUNING_WORLD_SEEDS = (3001, 3002, 3003, 3004, 3005, 3006, 3007, 3008)


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def score(pose: NeighbourPose, R: np.ndarray, pos: np.ndarray) -> tuple[bool, float, float]:
    """(success, rotation error deg, relative position error %) of one estimate."""
    if not pose.ok:
        return False, math.inf, math.inf
    re = _rot_err_deg(pose.R, R)
    pe = 100.0 * float(np.linalg.norm(pose.position_m - pos) / np.linalg.norm(pos))
    return bool(re < 2.0 and pe < 5.0), re, pe


def analyse(d: Matched, opts: PoseOptions, variants: bool = True) -> dict[str, Any]:
    """Per-pair results of ``opts`` and (``variants``) of E-only, H-only and true matches."""
    rows: list[dict[str, Any]] = []
    cpu = []
    e_only = replace(opts, use_homography=False)
    h_only = replace(opts, use_essential=False)
    for i in range(len(d["x_own"])):
        own, nbr = views(d, i)
        x1, x2 = d["x_own"][i], d["x_nbr"][i]
        R, t, pos = d["R"][i], d["t"][i], d["pos"][i]
        t0 = time.process_time()
        pose = estimate_neighbour(x1, x2, own, nbr, opts)
        cpu.append((time.process_time() - t0) * 1e3)
        ok, re, pe = score(pose, R, pos)
        r: dict[str, Any] = {"i": i, "n_match": len(x1), "ok": ok, "rot": re, "rel": pe,
             "model": pose.model if pose.ok else "fail:" + pose.reason,
             "n_inl": pose.num_inliers, "tilt": pose.tilt_residual_deg}
        if variants:
            m, n = rays(x1, own.K), rays(x2, nbr.K)
            true_inl = (sampson_px(R, t, m, n, float(own.K[0, 0])) < 1.5 if len(m)
                        else np.zeros(0, bool))
            r["n_true_inl"] = int(true_inl.sum())
            r["e_ok"] = score(estimate_neighbour(x1, x2, own, nbr, e_only), R, pos)[0]
            r["h_ok"] = score(estimate_neighbour(x1, x2, own, nbr, h_only), R, pos)[0]
            r["true_ok"] = False
            if true_inl.sum() >= opts.min_inliers:
                pt = estimate_neighbour(x1[true_inl], x2[true_inl], own, nbr, opts)
                r["true_ok"] = score(pt, R, pos)[0]
                r["true_reason"] = pt.reason
        rows.append(r)
    count = len(rows)
    models: dict[str, int] = {}
    failures: dict[str, int] = {}
    out: dict[str, Any] = {
        "pairs": count, "success": round(sum(r["ok"] for r in rows) / count, 4),
        "rot_med_deg": round(float(np.median([r["rot"] for r in rows])), 3),
        "relpos_med_pct": round(float(np.median([r["rel"] for r in rows])), 3),
        "cpu_ms_mean": round(float(np.mean(cpu)), 2),
        "models": models, "failures": failures,
    }
    for r in rows:
        models[r["model"]] = models.get(r["model"], 0) + 1
        if not r["ok"]:
            k = r["model"] if r["model"].startswith("fail:") else "inaccurate_" + r["model"]
            failures[k] = failures.get(k, 0) + 1
    if variants:
        out.update(
            success_e_only=round(sum(r["e_ok"] for r in rows) / count, 4),
            success_h_only=round(sum(r["h_ok"] for r in rows) / count, 4),
            success_best_of_e_h=round(sum(r["e_ok"] or r["h_ok"] for r in rows) / count, 4),
            success_true_matches=round(sum(r["true_ok"] for r in rows) / count, 4))
    out["failed_rows"] = [r for r in rows if not r["ok"]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=400)
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--seeds", type=int, nargs="*", default=list(TUNING_WORLD_SEEDS))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/down_diagnose.npz"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-variants", action="store_true")
    ap.add_argument("--opt", nargs="*", default=[], help="PoseOptions overrides key=value")
    args = ap.parse_args(argv)
    if 2001 in args.seeds or 2002 in args.seeds:
        ap.error("2001/2002 are the benchmark's world seeds: tune on others")
    if args.cache.exists():
        d = load(args.cache)
    else:
        d = collect("down20", args.pairs, args.seed, tuple(args.seeds))
        save(args.cache, d)
    opts = PoseOptions()
    for kv in args.opt:
        k, v = kv.split("=", 1)
        opts = replace(opts, **{k: type(getattr(opts, k))(eval(v))})  # noqa: S307
    res = analyse(d, opts, variants=not args.no_variants)
    print(json.dumps({k: v for k, v in res.items() if k != "failed_rows"}, indent=2))
    for r in res["failed_rows"]:
        print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()})
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
