"""Forward-camera (fwd40) relative-position diagnosis on tuning worlds (not the benchmark's).

Collects matched pixels of the default link setting on rendered fwd40 pairs of tuning world
seeds (default 3001, 3002) once (cached in an ``.npz``), then runs the estimator on them and
splits each pair's relative-position error into a direction part and a scale part using the
truth: ``err_dir`` = error with the estimated direction and the true distance, ``err_scale``
= error with the true direction and the estimated distance. Also reports where the matches
lie (rows below / near the horizon), how many are true inliers (Sampson error under the true
pose), what scale a perfect-direction estimator would reach on the same inliers (the
terrain's share: ``perfect_dir_scale_abs_err_med_pct``), and what the estimator reaches when
given only the true matches (``true_matches_only_*``: what the matches themselves allow).

With the world poses cached (``terrain_*``): the true inliers triangulated at the true pose
and scale, classified against the world's terrain (on the ground: within 1.5 m of it; else
on trees), and the scale error an altitude-based method would have *with perfect point
selection*: the ground points' median terrain height against the height under the vehicle
(``terrain_level_scale_err_med_pct``: the level-ground assumption), and a plane fitted to
their exact terrain heights extrapolated back under the vehicle
(``terrain_tilted_plane_scale_err_med_pct``).

    .venv/bin/python bench/fwd_diagnose.py [--pairs 60] [--cache /tmp/fwd.npz] [--json out]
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

from agent.vision.epipolar import rays, sampson_px, triangulate_depths
from agent.vision.features import load_basis
from agent.vision.match import match_frame
from agent.vision.neighbour_pose import PoseOptions, ViewInfo, estimate_neighbour
from agent.vision.scale import nadir_quantile_scale
from bench.featurelink import DEFAULT, K_DEFAULT, SETTINGS, _features, encode_frame, make_pairs
from protocol.feature_frame import FeatureFrame
from sim_bridge.world import World

TUNING_WORLD_SEEDS = (3001, 3002)

#: matched pixels and truth of the collected pairs: lists (one entry per pair) keyed
#: ``x_own``, ``x_nbr`` (``(N, 2)`` px), ``own``, ``nbr`` ([roll, pitch, mount, altitude]),
#: ``R``, ``t``, ``pos``, ``yaw`` (truth; arrays once loaded from the cache)
Matched = dict[str, Any]


def collect(setup: str, count: int, seed: int, world_seeds: tuple[int, ...],
            roi: tuple[float, float, float, float] | None = None) -> Matched:
    """Rendered pairs -> default-setting matches (optionally another selection ``roi``, see
    :func:`agent.vision.features.grid_select`); arrays keyed by pair index."""
    pairs = make_pairs(setup, count, seed, world_seeds=world_seeds)
    setting = replace(SETTINGS[DEFAULT], roi=roi)
    basis = load_basis()
    out: Matched = {k: [] for k in ("x_own", "x_nbr", "own", "nbr", "R", "t", "pos",
                                    "yaw", "cam", "Rw", "ws")}
    for p in pairs:
        fs_nbr, fs_own, _ = _features(p, "sift", 800)
        frame = FeatureFrame.decode(encode_frame(fs_nbr, setting, p.nbr))
        x_own, x_nbr, _ = match_frame(frame, fs_own, basis,
                                      own_projected=basis.project(fs_own.descriptors))
        out["x_own"].append(x_own)
        out["x_nbr"].append(x_nbr)
        for key, v in (("own", p.own), ("nbr", ViewInfo.from_feature_frame(frame))):
            out[key].append([v.roll_rad, v.pitch_rad, v.mount_pitch_deg, v.altitude_m])
        out["R"].append(p.R_true)
        out["t"].append(p.t_true)
        out["pos"].append(p.pos_true)
        out["yaw"].append(p.yaw_true)
        out["cam"].append(p.own_cam_enu)
        out["Rw"].append(p.R_world_own)
        out["ws"].append(p.world_seed)
    return out


def save(path: Path, d: Matched) -> None:
    """Cache ``d`` in an ``.npz`` file."""
    arrays = {}
    for i, (a, b) in enumerate(zip(d["x_own"], d["x_nbr"], strict=True)):
        arrays[f"xo{i}"] = a
        arrays[f"xn{i}"] = b
    for k in ("own", "nbr", "R", "t", "pos", "yaw", "cam", "Rw", "ws"):
        arrays[k] = np.asarray(d[k])
    np.savez(path, n=len(d["x_own"]), **arrays)


def load(path: Path) -> Matched:
    """Read a cache written by :func:`save`."""
    z = np.load(path)
    n = int(z["n"])
    d = {k: z[k] for k in ("own", "nbr", "R", "t", "pos", "yaw", "cam", "Rw", "ws")
         if k in z}
    d["x_own"] = [z[f"xo{i}"] for i in range(n)]
    d["x_nbr"] = [z[f"xn{i}"] for i in range(n)]
    return d


def views(d: Matched, i: int) -> tuple[ViewInfo, ViewInfo]:
    """The own and neighbour views of pair ``i`` (K_DEFAULT, cached attitude/altitude)."""
    o, n = d["own"][i], d["nbr"][i]
    return (ViewInfo(K_DEFAULT, o[0], o[1], o[2], o[3], 1_000_000),
            ViewInfo(K_DEFAULT, n[0], n[1], n[2], n[3], 1_000_500))


def terrain(d: Matched) -> dict[str, Any]:
    """The terrain figures of the module docstring (empty without cached world poses)."""
    if "cam" not in d:
        return {}
    worlds: dict[int, World] = {}
    on_tree, level, tilted = [], [], []
    for i in range(len(d["x_own"])):
        own, nbr = views(d, i)
        R, t, pos = d["R"][i], d["t"][i], d["pos"][i]
        c1, Rw1, ws = d["cam"][i], d["Rw"][i], int(d["ws"][i])
        world = worlds.setdefault(ws, World(ws))
        m, n = rays(d["x_own"][i], own.K), rays(d["x_nbr"][i], nbr.K)
        inl = sampson_px(R, t, m, n, 160.0) < 1.5 if len(m) else np.zeros(0, bool)
        lam, _ = triangulate_depths(R, t, m[inl], n[inl])
        ok = np.isfinite(lam) & (lam > 0)
        P = c1 + (m[inl][ok] * (lam[ok] * float(np.linalg.norm(pos)))[:, None]) @ Rw1.T
        g = np.asarray(world.ground_height(P[:, 0], P[:, 1]), float)
        ground = np.abs(P[:, 2] - g) < 1.5
        if len(P):
            on_tree.append(float(np.mean(P[:, 2] - g >= 1.5)))
        if ground.sum() < 5:
            continue
        g_nadir = float(world.ground_height(c1[0], c1[1]))
        alt = float(c1[2]) - g_nadir
        level.append(100 * (float(np.median(g[ground])) - g_nadir) / alt)
        A = np.column_stack([np.ones(int(ground.sum())), P[ground, :2] - c1[:2]])
        coef = np.linalg.lstsq(A, g[ground], rcond=None)[0]
        tilted.append(100 * (float(coef[0]) - g_nadir) / alt)
    if not level:
        return {}
    return {"terrain_true_inl_on_trees_med": round(float(np.median(on_tree)), 3),
            "terrain_level_scale_err_med_pct": round(float(np.median(np.abs(level))), 3),
            "terrain_tilted_plane_scale_err_med_pct": round(float(np.median(np.abs(tilted))),
                                                            3),
            "terrain_pairs": len(level)}


def analyse(d: Matched, opts: PoseOptions) -> dict[str, Any]:
    """The estimator on every cached pair, its error split into direction and scale."""
    rows: list[dict[str, Any]] = []
    cpu = []
    for i in range(len(d["x_own"])):
        own, nbr = views(d, i)
        x1, x2 = d["x_own"][i], d["x_nbr"][i]
        R, t, pos = d["R"][i], d["t"][i], d["pos"][i]
        m, n = rays(x1, own.K), rays(x2, nbr.K)
        true_err = sampson_px(R, t, m, n, 160.0) if len(m) else np.zeros(0)
        true_inl = true_err < 1.5
        # horizon row of the own camera: rays level in H
        v_h = own.K[1, 2] - own.K[1, 1] * math.tan(math.radians(own.mount_pitch_deg)
                                                    - own.pitch_rad)
        below = x1[:, 1] - v_h if len(x1) else np.zeros(0)
        dist = float(np.linalg.norm(pos))
        s_true = float(np.linalg.norm(pos))  # camera-centre distance = baseline (m)
        s_perfect = math.nan
        if true_inl.sum() >= 4:
            s_perfect = nadir_quantile_scale(m[true_inl], n[true_inl], R, t, own, nbr,
                                             opts.oblique_scale_quantile)
        t0 = time.process_time()
        pose = estimate_neighbour(x1, x2, own, nbr, opts)
        cpu.append((time.process_time() - t0) * 1e3)
        # the same estimator given only the true matches: what the matches themselves allow
        oracle = math.inf
        if true_inl.sum() >= opts.min_inliers:
            po = estimate_neighbour(x1[true_inl], x2[true_inl], own, nbr, opts)
            if po.ok:
                oracle = 100 * float(np.linalg.norm(po.position_m - pos)) / dist
        r: dict[str, Any] = {"i": i, "n_match": len(x1), "n_true_inl": int(true_inl.sum()),
             "true_inl_below_30px": int((true_inl & (below > 30)).sum()),
             "true_inl_near_horizon": int((true_inl & (below <= 30)).sum()),
             "dist_m": dist, "perfect_dir_scale_err_pct": 100 * (s_perfect / s_true - 1),
             "true_matches_only_relpos_pct": oracle, "ok": bool(pose.ok)}
        if pose.ok:
            p = pose.position_m
            err = 100 * float(np.linalg.norm(p - pos)) / dist
            p_dir = p / np.linalg.norm(p) * dist  # estimated direction, true distance
            p_sc = pos / dist * float(np.linalg.norm(p))  # true direction, estimated distance
            r.update(relpos_pct=err,
                     dir_part_pct=100 * float(np.linalg.norm(p_dir - pos)) / dist,
                     scale_part_pct=100 * float(np.linalg.norm(p_sc - pos)) / dist,
                     scale_err_pct=100 * (float(np.linalg.norm(p)) / dist - 1),
                     n_inl=pose.num_inliers, model=pose.model)
        rows.append(r)
    okr = [r for r in rows if r["ok"]]

    def med(k: str, rr: list[dict[str, Any]] = okr) -> float:
        v = [r[k] for r in rr if k in r and math.isfinite(r[k])]
        return round(float(np.median(v)), 3) if v else math.nan

    rel = [r.get("relpos_pct", math.inf) for r in rows]
    return {
        "pairs": len(rows), "ok_rate": round(len(okr) / len(rows), 3),
        "relpos_med_pct": round(float(np.median(rel)), 3),
        "success_lt5pct": round(float(np.mean([e < 5 for e in rel])), 3),
        "dir_part_med_pct": med("dir_part_pct"), "scale_part_med_pct": med("scale_part_pct"),
        "scale_err_med_pct": med("scale_err_pct"),
        "perfect_dir_scale_abs_err_med_pct": round(float(np.nanmedian(
            [abs(r["perfect_dir_scale_err_pct"]) for r in rows])), 3),
        "true_matches_only_relpos_med_pct": round(float(np.median(
            [r["true_matches_only_relpos_pct"] for r in rows])), 3),
        "true_matches_only_success_lt5pct": round(float(np.mean(
            [r["true_matches_only_relpos_pct"] < 5 for r in rows])), 3),
        "n_match_med": med("n_match", rows), "n_true_inl_med": med("n_true_inl", rows),
        "true_inl_below_med": med("true_inl_below_30px", rows),
        "true_inl_near_horizon_med": med("true_inl_near_horizon", rows),
        "cpu_ms_mean": round(float(np.mean(cpu)), 2),
        **terrain(d),
        "rows": rows,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--setup", default="fwd40")
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/fwd_diagnose.npz"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--roi", type=float, nargs=4, default=None,
                    help="sender's selection region x0 y0 x1 y1 (fractions; default per camera)")
    args = ap.parse_args(argv)
    if args.cache.exists():
        d = load(args.cache)
    else:
        d = collect(args.setup, args.pairs, args.seed, TUNING_WORLD_SEEDS,
                    tuple(args.roi) if args.roi else None)
        save(args.cache, d)
    res = analyse(d, PoseOptions())
    summary = {k: v for k, v in res.items() if k != "rows"}
    print(json.dumps(summary, indent=2))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
