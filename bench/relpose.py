"""Relative-pose benchmark: QuEst LO-RANSAC vs OpenCV, PoseLib and pycolmap, same problems.

Usage: ``python bench/relpose.py --json OUT.json [--quick] [--problems N]``

Every method sees the same generated problems (``bench.synthetic``), interleaved
per problem so machine load hits all of them alike; all run single-threaded. Times are
reported as wall clock (``time_med_ms``) and thread CPU time (``cpu_med_ms``, which a
loaded machine does not inflate for long-running methods more than for short ones). Output:
``{"scenarios": {SCENARIO: {METHOD: {"rot_err_med_deg", "tdir_err_med_deg", "fail_rate",
"time_med_ms", ...}}}, "startup": {...}, "targets": {...}}``; failure = rotation error
> 5 deg or translation-direction error > 20 deg.

``samples_med``: minimal samples drawn per problem (QuEst, PoseLib; OpenCV does not
report it). ``solver``: per-sample minimal-solver time (``minimal_1px``) of QuEst, PoseLib's
and OpenCV's 5-point solvers next to the samples per problem on the reference problem.

Minimal scenarios (``minimal_0px``, ``minimal_1px``) solve 5-point samples and select
one candidate with 5 extra points by Sampson error (no ground truth); ``best`` fields
report the candidate closest to the ground truth. QuEst runs its compiled path
(:func:`agent.vision.quest.hypotheses`, cheiral candidates, batches of 64); its time is
the batch time per sample, PoseLib's the per-call time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# one BLAS thread (set before numpy loads), as every peer runs single-threaded: on shared
# cores OpenBLAS' thread pool spins on small matrices
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from agent.vision import quest, relpose
from bench import synthetic

try:
    import poselib
except ImportError:  # pragma: no cover - optional peer (pip install '.[bench]')
    poselib = None  # type: ignore[assignment]
try:
    import pycolmap
except ImportError:  # pragma: no cover - optional peer (pip install '.[bench]')
    pycolmap = None  # type: ignore[assignment]

FAIL = (synthetic.FAIL_ROT_DEG, synthetic.FAIL_TDIR_DEG)

#: a method's answer: (R (3, 3), t (3,)), or None when it gives no pose
Pose = tuple[np.ndarray, np.ndarray]
Method = Callable[[synthetic.RelPoseProblem, float], "Pose | None"]
#: summary figures of one method in one scenario (see the module docstring)
Summary = dict[str, float]


def _summary(rows: Sequence[tuple[float, ...]]) -> Summary:
    """Medians, failure rate and means of per-problem rows (rot deg, tdir deg, ms[, cpu ms])."""
    a = np.array(rows, dtype=np.float64)
    rot, tdir, t_ms = a[:, 0], a[:, 1], a[:, 2]
    cpu_ms = a[:, 3] if a.shape[1] > 3 else t_ms
    fails = np.array([synthetic.is_failure(r, d) for r, d in zip(rot, tdir, strict=True)])
    return {
        "rot_err_med_deg": float(np.median(rot)),
        "tdir_err_med_deg": float(np.median(tdir)),
        "fail_rate": float(np.mean(fails)),
        "time_med_ms": float(np.median(t_ms)),
        "cpu_med_ms": float(np.median(cpu_ms)),
        "rot_err_mean_deg": float(np.mean(np.minimum(rot, 180.0))),
        "n": len(rows),
    }


# --- robust estimators ------------------------------------------------------------------

#: minimal samples the last call of a robust method drew (for methods that say)
_SAMPLES: dict[str, float] = {}


def _run_quest(p: synthetic.RelPoseProblem, thr: float) -> Pose | None:
    r = relpose.estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, threshold_px=thr)
    _SAMPLES["quest"] = r.iterations
    if not r.ok:
        return None
    return r.R, r.t


def _run_opencv(p: synthetic.RelPoseProblem, thr: float, method: int) -> Pose | None:
    E, mask = cv2.findEssentialMat(p.x1, p.x2, p.K1, method=method, prob=0.999,
                                   threshold=thr, maxIters=1000)
    if E is None or E.shape[0] < 3:
        return None
    _, R, t, _ = cv2.recoverPose(E[:3], p.x1, p.x2, p.K1, mask=mask)
    return R, t.ravel()


def _cam_dict(K: np.ndarray, w: int, h: int) -> dict[str, object]:
    return {"model": "PINHOLE", "width": w, "height": h,
            "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}


def _run_poselib(p: synthetic.RelPoseProblem, thr: float) -> Pose | None:
    c1 = _cam_dict(p.K1, 640, 480)
    c2 = _cam_dict(p.K2, 640, 480)
    pose, info = poselib.estimate_relative_pose(p.x1, p.x2, c1, c2,
                                                {"max_epipolar_error": thr})
    _SAMPLES["poselib"] = float(info["iterations"])
    return pose.R, pose.t


def _run_pycolmap(p: synthetic.RelPoseProblem, thr: float) -> Pose | None:
    K1, K2 = p.K1, p.K2
    c1 = pycolmap.Camera(model="PINHOLE", width=640, height=480,
                         params=[K1[0, 0], K1[1, 1], K1[0, 2], K1[1, 2]])
    c2 = pycolmap.Camera(model="PINHOLE", width=640, height=480,
                         params=[K2[0, 0], K2[1, 1], K2[0, 2], K2[1, 2]])
    opt = pycolmap.RANSACOptions()
    opt.max_error = thr
    opt.num_threads = 1
    opt.random_seed = 0
    r = pycolmap.estimate_relative_pose(c1, p.x1, c2, p.x2, opt)
    if r is None:
        return None
    pose = r["cam2_from_cam1"]
    return pose.rotation.matrix(), np.asarray(pose.translation)


def _run_quest_conf99(p: synthetic.RelPoseProblem, thr: float) -> Pose | None:
    r = relpose.estimate_relative_pose(p.x1, p.x2, p.K1, p.K2, threshold_px=thr,
                                       options=relpose.RansacOptions(confidence=0.99))
    if not r.ok:
        return None
    return r.R, r.t


def robust_methods(extra: bool = False) -> dict[str, Method]:
    """The robust estimators compared, by name (the optional peers when installed)."""
    out: dict[str, Method] = {"quest": _run_quest}
    if extra:
        out["quest_conf99"] = _run_quest_conf99
    out["opencv_usac"] = lambda p, thr: _run_opencv(p, thr, cv2.USAC_DEFAULT)
    out["opencv_ransac"] = lambda p, thr: _run_opencv(p, thr, cv2.RANSAC)
    if poselib is not None:
        out["poselib"] = _run_poselib
    if pycolmap is not None:
        out["pycolmap"] = _run_pycolmap
    return out


def run_robust(name: str, n_problems: int, seed: int, thr: float, extra: bool = False,
               **gen: Any) -> dict[str, Summary]:
    """Every robust method on ``n_problems`` problems of :func:`bench.synthetic.make_problem`
    (``gen``), threshold ``thr`` px; prints one line and returns the summaries."""
    rng = np.random.default_rng(seed)
    methods = robust_methods(extra)
    rows: dict[str, list[tuple[float, ...]]] = {k: [] for k in methods}
    samples: dict[str, list[float]] = {k: [] for k in methods}
    for _ in range(n_problems):
        p = synthetic.make_problem(rng, **gen)
        for key, fn in methods.items():
            _SAMPLES.pop(key, None)
            c0 = time.thread_time()
            t0 = time.perf_counter()
            res = fn(p, thr)
            dt = (time.perf_counter() - t0) * 1e3
            dc = (time.thread_time() - c0) * 1e3
            if key in _SAMPLES:
                samples[key].append(_SAMPLES[key])
            if res is None:
                rows[key].append((180.0, 180.0, dt, dc))
            else:
                rows[key].append(synthetic.pose_errors(res[0], res[1], p) + (dt, dc))
    result = {k: _summary(v) for k, v in rows.items()}
    for k, v in samples.items():
        if v:  # minimal samples drawn per problem (methods that report it)
            result[k]["samples_med"] = float(np.median(v))
    print(f"{name:14s} " + "  ".join(
        f"{k}: {v['rot_err_med_deg']:.3f}/{v['tdir_err_med_deg']:.2f}deg "
        f"f{v['fail_rate']:.2f} {v['time_med_ms']:.1f}ms/cpu {v['cpu_med_ms']:.1f}ms"
        for k, v in result.items()),
        flush=True)
    return result


# --- minimal samples --------------------------------------------------------------------

def _select(cands: list[Pose], m: np.ndarray, n: np.ndarray) -> Pose | None:
    """Candidate with the least Sampson error on the extra rays (no ground truth)."""
    if not cands:
        return None
    R = np.array([c[0] for c in cands])
    t = np.array([c[1] for c in cands])
    e2 = synthetic.sampson_sq(R, t, m, n, spherical=False).sum(axis=1)
    k = int(np.argmin(e2))
    return R[k], t[k]


def run_minimal(name: str, n_samples: int, seed: int, noise_px: float) -> dict[str, Summary]:
    """Minimal 5-point solvers on ``n_samples`` samples (5 + 5 extra points each)."""
    rng = np.random.default_rng(seed)
    probs = [synthetic.make_problem(rng, 10, noise_px=noise_px) for _ in range(n_samples)]
    rays1 = np.array([synthetic.to_rays(p.x1, p.K1) for p in probs])
    rays2 = np.array([synthetic.to_rays(p.x2, p.K2) for p in probs])
    bear1 = rays1 / np.linalg.norm(rays1, axis=2, keepdims=True)
    bear2 = rays2 / np.linalg.norm(rays2, axis=2, keepdims=True)
    result: dict[str, Summary] = {}
    # quest: real + phase-aligned complex solutions, complex ones polished on the sample;
    # quest_no_polish: without the polish; quest_real_only: real eigenvalues only.
    variants = {"quest": (True, quest.POLISH_ITERATIONS), "quest_no_polish": (True, 0),
                "quest_real_only": (False, 0)}
    for key, (keep_complex, polish) in variants.items():
        # The production (compiled) path, batched as RANSAC batches it; warmed up first
        # so that loading the compiled code is not timed.
        quest.hypotheses(rays1[:8, :5], rays2[:8, :5], keep_complex=keep_complex,
                         polish_iterations=polish)
        t0 = time.perf_counter()
        c0 = time.thread_time()
        Rs, ts, ss = [], [], []
        for s0 in range(0, n_samples, 64):
            R_, t_, s_ = quest.hypotheses(rays1[s0:s0 + 64, :5], rays2[s0:s0 + 64, :5],
                                          keep_complex=keep_complex, polish_iterations=polish)
            Rs.append(R_)
            ts.append(t_)
            ss.append(s_ + s0)
        dt_ms = (time.perf_counter() - t0) * 1e3 / n_samples
        dc_ms = (time.thread_time() - c0) * 1e3 / n_samples
        R_all, t_all, s_all = np.concatenate(Rs), np.concatenate(ts), np.concatenate(ss)
        rows, best_rot = [], []
        for b, p in enumerate(probs):
            sel = np.nonzero(s_all == b)[0]
            cands = [(R_all[i], t_all[i]) for i in sel]
            pick = _select(cands, rays1[b, 5:], rays2[b, 5:])
            errs = [synthetic.rotation_error_deg(R, p.R) for R, _ in cands]
            best_rot.append(min(errs) if errs else 180.0)
            rows.append((synthetic.pose_errors(*pick, p) if pick else (180.0, 180.0))
                        + (dt_ms, dc_ms))
        result[key] = _summary(rows)
        result[key]["best_rot_err_med_deg"] = float(np.median(best_rot))
        result[key]["best_frac_rot_below_1e-5deg"] = float(np.mean(np.array(best_rot) < 1e-5))
    if poselib is not None:
        rows, best_rot = [], []
        for b, p in enumerate(probs):
            t0 = time.perf_counter()
            c0 = time.thread_time()
            poses = poselib.relpose_5pt(bear1[b, :5], bear2[b, :5])
            dc = (time.thread_time() - c0) * 1e3
            dt = (time.perf_counter() - t0) * 1e3
            cands = [(q.R, np.asarray(q.t) / max(np.linalg.norm(q.t), 1e-300)) for q in poses]
            pick = _select(cands, rays1[b, 5:], rays2[b, 5:])
            errs = [synthetic.rotation_error_deg(R, p.R) for R, _ in cands]
            best_rot.append(min(errs) if errs else 180.0)
            rows.append((synthetic.pose_errors(*pick, p) if pick else (180.0, 180.0))
                        + (dt, dc))
        result["poselib_5pt"] = _summary(rows)
        result["poselib_5pt"]["best_rot_err_med_deg"] = float(np.median(best_rot))
        result["poselib_5pt"]["best_frac_rot_below_1e-5deg"] = float(
            np.mean(np.array(best_rot) < 1e-5))
    result["opencv_5pt"] = _opencv_minimal(probs)
    print(f"{name:14s} " + "  ".join(
        f"{k}: sel {v['rot_err_med_deg']:.3g}deg fail {v['fail_rate']:.3f} "
        f"best<1e-5: {v.get('best_frac_rot_below_1e-5deg', math.nan):.3f} "
        f"{v['time_med_ms']:.3f}ms"
        f"/cpu {v['cpu_med_ms']:.3f}ms"
        for k, v in result.items()), flush=True)
    return result


def _opencv_minimal(probs: Sequence[synthetic.RelPoseProblem]) -> Summary:
    """OpenCV's 5-point solver on the first 5 points of each problem: one
    ``findEssentialMat`` call (RANSAC on exactly 5 points: one sample, one solve, the
    candidates selected by OpenCV on those 5 points). Its time is an upper bound of the
    per-sample solver time (call overhead included); accuracy figures are not comparable
    with the other minimal rows (no selection on the 5 extra points)."""
    rows = []
    for p in probs:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        E, _ = cv2.findEssentialMat(p.x1[:5], p.x2[:5], p.K1, method=cv2.RANSAC, prob=0.999,
                                    threshold=1.0, maxIters=1)
        dc = (time.thread_time() - c0) * 1e3
        dt = (time.perf_counter() - t0) * 1e3
        if E is None or E.shape[0] < 3:
            rows.append((180.0, 180.0, dt, dc))
            continue
        _, R, t, _ = cv2.recoverPose(E[:3], p.x1[:5], p.x2[:5], p.K1)
        rows.append(synthetic.pose_errors(R, t.ravel(), p) + (dt, dc))
    out = _summary(rows)
    out["note_time_includes_call_overhead"] = 1.0
    return out


def startup_cost() -> dict[str, float]:
    """First-call cost of the estimator in a fresh process (numba cache load included)."""
    code = (
        "import time; t0 = time.perf_counter();"
        "import numpy as np; from agent.vision import relpose; from bench import synthetic;"
        "t1 = time.perf_counter();"
        "p = synthetic.make_problem(np.random.default_rng(0), 100, outlier_ratio=0.2);"
        "t2 = time.perf_counter();"
        "relpose.estimate_relative_pose(p.x1, p.x2, p.K1, p.K2);"
        "t3 = time.perf_counter();"
        "relpose.estimate_relative_pose(p.x1, p.x2, p.K1, p.K2);"
        "t4 = time.perf_counter();"
        "print(t1 - t0, t3 - t2, t4 - t3)"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True,
                         text=True, check=True).stdout.split()
    imp, first, second = (float(x) for x in out[-3:])
    return {"import_s": imp, "first_call_s": first, "second_call_s": second}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output JSON path")
    ap.add_argument("--quick", action="store_true", help="fewer problems (< 1 minute)")
    ap.add_argument("--problems", type=int, default=None, help="problems per sweep scenario")
    ap.add_argument("--seed", type=int, default=12345)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    n_sweep = args.problems or (10 if args.quick else 100)
    n_ref = 100 if args.quick else max(300, args.problems or 0)
    n_min = 500 if args.quick else 5000
    base: dict[str, Any] = {"n_points": 200, "outlier_ratio": 0.3, "noise_px": 1.0,
                            "f_px": 300.0, "width": 640, "height": 480}
    startup = startup_cost()
    print("startup", startup, flush=True)
    sc: dict[str, dict[str, Summary]] = {}
    sc["reference"] = run_robust("reference", n_ref, args.seed, 2.0, extra=True, **base)
    sc["minimal_0px"] = run_minimal("minimal_0px", n_min, args.seed + 1, 0.0)
    sc["minimal_1px"] = run_minimal("minimal_1px", n_min, args.seed + 2, 1.0)
    for i, noise in enumerate((0.0, 0.5, 1.0, 2.0)):
        sc[f"noise_{noise:g}px"] = run_robust(
            f"noise_{noise:g}px", n_sweep, args.seed + 10 + i, max(2.0, 2.0 * noise),
            **{**base, "noise_px": noise})
    for i, ratio in enumerate((0.0, 0.15, 0.3, 0.45, 0.6)):
        sc[f"outliers_{int(ratio * 100)}"] = run_robust(
            f"outliers_{int(ratio * 100)}", n_sweep, args.seed + 20 + i, 2.0,
            **{**base, "outlier_ratio": ratio})
    for i, scene in enumerate(("planar", "forward", "rotation")):
        key = "near_pure_rotation" if scene == "rotation" else scene
        sc[key] = run_robust(key, n_sweep, args.seed + 30 + i, 2.0, **{**base, "scene": scene})

    ref, mn, m0 = sc["reference"], sc["minimal_1px"], sc["minimal_0px"]
    targets: dict[str, dict[str, object]] = {"noise_free_best_within_1e-5deg": {
        "value": m0["quest"]["best_frac_rot_below_1e-5deg"], "target": ">= 0.99"}}
    if "poselib_5pt" in mn:
        ratio = mn["quest"]["fail_rate"] / max(mn["poselib_5pt"]["fail_rate"], 1e-12)
        targets["minimal_1px_fail_ratio_vs_poselib_5pt"] = {"value": ratio, "target": "<= 0.6"}
    if "poselib" in ref:
        targets["reference_rot_ratio_vs_poselib"] = {
            "value": ref["quest"]["rot_err_med_deg"] / ref["poselib"]["rot_err_med_deg"],
            "target": "<= 1.05"}
        targets["reference_tdir_ratio_vs_poselib"] = {
            "value": ref["quest"]["tdir_err_med_deg"] / ref["poselib"]["tdir_err_med_deg"],
            "target": "<= 1.05"}
    if "opencv_usac" in ref:
        targets["reference_time_ratio_vs_opencv_usac"] = {
            "value": ref["quest"]["time_med_ms"] / ref["opencv_usac"]["time_med_ms"],
            "target": "<= 2.0", "note": "wall clock"}
        targets["reference_cpu_time_ratio_vs_opencv_usac"] = {
            "value": ref["quest"]["cpu_med_ms"] / ref["opencv_usac"]["cpu_med_ms"],
            "target": "<= 2.0", "note": "thread CPU time (robust to a loaded machine)"}
    # The issue-11 targets (stricter than the ones above, which are kept as they were).
    if "poselib" in ref:
        for key in ("rot", "tdir"):
            targets[f"reference_{key}_ratio_vs_poselib_issue11"] = {
                "value": ref["quest"][f"{key}_err_med_deg"] / ref["poselib"][f"{key}_err_med_deg"],
                "target": "<= 1.0"}
    if "opencv_usac" in ref:
        targets["reference_time_ratio_vs_opencv_usac_issue11"] = {
            "value": ref["quest"]["time_med_ms"] / ref["opencv_usac"]["time_med_ms"],
            "target": "<= 1.0", "note": "wall clock"}
        targets["reference_cpu_time_ratio_vs_opencv_usac_issue11"] = {
            "value": ref["quest"]["cpu_med_ms"] / ref["opencv_usac"]["cpu_med_ms"],
            "target": "<= 1.0", "note": "thread CPU time"}
    o60 = sc["outliers_60"]
    if "opencv_usac" in o60:
        targets["outliers_60_time_ratio_vs_opencv_usac"] = {
            "value": o60["quest"]["cpu_med_ms"] / o60["opencv_usac"]["cpu_med_ms"],
            "target": "<= 2.0", "note": "thread CPU time"}
    solver = {k: {"per_sample_solver_cpu_ms": v["cpu_med_ms"],
                  "per_sample_solver_wall_ms": v["time_med_ms"]} for k, v in mn.items()}
    for k, method in (("quest", "quest"), ("poselib_5pt", "poselib"),
                      ("opencv_5pt", "opencv_usac")):
        if k in solver and "samples_med" in ref.get(method, {}):
            solver[k]["reference_samples_per_problem_med"] = ref[method]["samples_med"]
    print("solver", solver)
    for target in targets.values():
        print(target)
    out = {"scenarios": sc, "startup": startup, "targets": targets, "solver": solver,
           "settings": {"quick": args.quick, "seed": args.seed, "n_reference": n_ref,
                        "n_sweep": n_sweep, "n_minimal": n_min,
                        "threads": "single-threaded peers (cv2.setNumThreads(1), "
                                   "pycolmap num_threads=1)",
                        "quest_options": repr(relpose.RansacOptions())}}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1, default=_json_default))
    return 0


def _json_default(o: object) -> None:
    """JSON for non-finite floats: null."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(type(o))


if __name__ == "__main__":
    sys.exit(main())
