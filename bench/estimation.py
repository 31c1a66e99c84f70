"""Estimation-only benchmark: the neighbour-pose estimator on cached matches of the
feature-link benchmark's rendered pairs.

``bench/featurelink.py`` renders, extracts, encodes and matches before every estimate; this
bench does that once (``--build``: the default link setting, the same pairs, seeds and
worlds as ``bench/featurelink.py``), keeps the matched pixels and both views in a pickle, and
then times :func:`agent.vision.neighbour_pose.estimate_neighbour` alone on them (CPU ms per
link: ``time.process_time``), with the accuracy and success of ``bench/featurelink.py``
(rotation < 2 deg and position < 5 %) so that a faster estimator can be checked to give the
same answers. ``--profile N`` prints the N costliest functions (cProfile, cumulative).

    .venv/bin/python bench/estimation.py --build runs/est_pairs.pkl [--pairs 100]
    .venv/bin/python bench/estimation.py --cache runs/est_pairs.pkl [--repeat 3] [--json out]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import math
import os
import pickle
import pstats
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from agent.vision.neighbour_pose import ViewInfo, estimate_neighbour


def build(path: Path, pairs_per_setup: int, setups: list[str], seed: int) -> None:
    """Render, extract, encode, decode and match the pairs as ``bench/featurelink.py``
    does for its default setting; pickle ``[{setup, x_own, x_nbr, own, nbr, R_true,
    t_true, pos_true}]``."""
    from agent.vision.features import load_basis  # noqa: PLC0415
    from agent.vision.match import match_frame  # noqa: PLC0415
    from bench import featurelink as fl  # noqa: PLC0415
    from protocol.feature_frame import FeatureFrame  # noqa: PLC0415

    setting = fl.SETTINGS[fl.DEFAULT]
    basis = load_basis()
    rows: list[dict[str, Any]] = []
    for setup in setups:
        pairs = fl.make_pairs(setup, pairs_per_setup, seed + 1000 * list(fl.SETUPS).index(setup))
        for p in pairs:
            fs_nbr, fs_own, _ = fl._features(p, "sift", 800)
            frame = FeatureFrame.decode(fl.encode_frame(fs_nbr, setting, p.nbr))
            x_own, x_nbr, _ = match_frame(frame, fs_own, basis,
                                          own_projected=basis.project(fs_own.descriptors))
            rows.append({"setup": setup, "x_own": x_own, "x_nbr": x_nbr, "own": p.own,
                         "nbr": ViewInfo.from_feature_frame(frame), "R_true": p.R_true,
                         "t_true": p.t_true, "pos_true": p.pos_true})
        fl._EXTRACT_CACHE.clear()
        print(f"{setup}: {len(pairs)} pairs", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(rows))


def _errors(pose: Any, row: dict[str, Any]) -> tuple[float, float, float]:
    """(rotation error deg, t-direction error deg, position error % of distance)."""
    if not pose.ok:
        return math.inf, math.inf, math.inf
    c = (np.trace(pose.R.T @ row["R_true"]) - 1.0) / 2.0
    re = math.degrees(math.acos(max(-1.0, min(1.0, float(c)))))
    ct = float(pose.t @ row["t_true"] / (np.linalg.norm(pose.t) * np.linalg.norm(row["t_true"])))
    te = math.degrees(math.acos(max(-1.0, min(1.0, ct))))
    pe = 100.0 * float(np.linalg.norm(pose.position_m - row["pos_true"])
                       / np.linalg.norm(row["pos_true"]))
    return re, te, pe


def run(rows: list[dict[str, Any]], repeat: int) -> dict[str, Any]:
    """Per setup: CPU ms per estimate (mean and median over pairs of the best of ``repeat``
    runs), accuracy medians and success rate; plus the poses' fingerprints (to compare two
    implementations: every pose's position, rounded)."""
    out: dict[str, Any] = {}
    by_setup: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_setup.setdefault(r["setup"], []).append(r)
    for setup, rs in by_setup.items():
        ms, rot, tdir, rel, ok, models = [], [], [], [], [], []
        positions = []
        for r in rs:
            best = math.inf
            pose = None
            for _ in range(repeat):
                t0 = time.process_time()
                pose = estimate_neighbour(r["x_own"], r["x_nbr"], r["own"], r["nbr"])
                best = min(best, (time.process_time() - t0) * 1e3)
            assert pose is not None
            ms.append(best)
            re, te, pe = _errors(pose, r)
            rot.append(re)
            tdir.append(te)
            rel.append(pe)
            ok.append(re < 2.0 and pe < 5.0)
            models.append(pose.model if pose.ok else "fail:" + pose.reason)
            positions.append([round(float(v), 6) for v in pose.position_m] if pose.ok else None)
        out[setup] = {
            "pairs": len(rs),
            "estimate_ms_mean": round(float(np.mean(ms)), 3),
            "estimate_ms_median": round(float(np.median(ms)), 3),
            "rot_err_med_deg": round(float(np.median(rot)), 3),
            "tdir_err_med_deg": round(float(np.median(tdir)), 3),
            "relpos_err_med_pct": round(float(np.median(rel)), 3),
            "success_rate": round(float(np.mean(ok)), 4),
            "models": {m: models.count(m) for m in sorted(set(models))},
            "positions": positions,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--build", type=Path, default=None, help="render and match, write cache")
    ap.add_argument("--pairs", type=int, default=100, help="pairs per camera setup (--build)")
    ap.add_argument("--setups", nargs="*", default=["down20", "fwd40", "fwd40p30"])
    ap.add_argument("--seed", type=int, default=7, help="as bench/featurelink.py's --seed")
    ap.add_argument("--cache", type=Path, default=None, help="time the estimator on a cache")
    ap.add_argument("--repeat", type=int, default=3, help="runs per pair (best one counts)")
    ap.add_argument("--profile", type=int, default=0, help="print the N costliest functions")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.build:
        build(args.build, args.pairs, args.setups, args.seed)
        return 0
    if args.cache is None:
        ap.error("--build or --cache is required")
    rows = pickle.loads(args.cache.read_bytes())
    rows = [r for r in rows if r["setup"] in args.setups]
    for r in rows[:3]:  # kernels loaded (or compiled) outside the timings
        estimate_neighbour(r["x_own"], r["x_nbr"], r["own"], r["nbr"])
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        res = run(rows, 1)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)
    else:
        res = run(rows, args.repeat)
    summary = {k: {kk: vv for kk, vv in v.items() if kk != "positions"} for k, v in res.items()}
    print(json.dumps(summary, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"load_avg": os.getloadavg(), "setups": res}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
