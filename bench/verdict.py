"""The ground's convergence verdict against the truth, on recorded mission runs.

For every run folder given (or found under the given roots: folders holding
``ground.jsonl``, ``truth.jsonl`` and ``mission.yaml``), the ground's logged team figure
(``ground.jsonl`` records ``kind: team``:
:func:`ground.mission_core.team_formation_error` of the agents' estimates) is put on
simulated time next to the true formation error of the same vehicles, and the ground's
criterion (``window_settled``: median and trend line over the hold window <= threshold) is
replayed with a verdict margin (:func:`ground.verdict.verdict_margin`) and without. A
verdict is *false* when the truth's median over the same window is above the threshold.

    .venv/bin/python bench/verdict.py ROOT_OR_RUN ... [--margin 0.015] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from deploy.frames_report import load_frames, to_sim_time
from deploy.report import _jsonl, error_series, load_truth
from ground.mission_core import GroundConfig
from ground.verdict import (
    VERDICT_SPREAD_K,
    camera_verdict_margin,
    verdict_margin,
    window_settled,
)
from protocol.mission import load_mission


def run_folders(roots: list[Path]) -> list[Path]:
    """Run folders under ``roots`` (each root may itself be one), sorted, de-duplicated."""
    out: set[Path] = set()
    for r in roots:
        for g in [r / "ground.jsonl", *r.rglob("ground.jsonl")]:
            d = g.parent
            if g.exists() and (d / "truth.jsonl").exists() and (d / "mission.yaml").exists():
                out.add(d.resolve())
    return sorted(out)


def series(run: Path) -> dict[str, Any] | None:
    """``t_s`` (sim s), ``team`` (ground figure) and ``truth`` (true formation error at
    the same sim times) of one run, plus its threshold and hold window (sim s); None when
    the run has no team records or cannot be aligned."""
    mission = load_mission(run / "mission.yaml")
    ground = _jsonl(run / "ground.jsonl")
    team = [r for r in ground if r.get("kind") == "team" and r.get("err") is not None]
    offs = [r["wall"] - r["t"] for r in ground if "wall" in r and "t" in r]
    ids = [v.id for v in mission.vehicles]
    status = {i: [r for r in _jsonl(run / f"agent{i}.jsonl") if r.get("kind") == "status"]
              for i in ids[:1]}
    status = to_sim_time(load_frames(run), status)
    pairs = sorted((r["wall"], r["t"]) for r in status[ids[0]] if "wall" in r and "t" in r)
    if not team or not offs or len(pairs) < 2:
        return None
    off = float(np.median(offs))
    w = np.array([p[0] for p in pairs])
    ts = np.array([p[1] for p in pairs])
    t_sim = np.interp(np.array([r["t"] for r in team]) + off, w, ts)
    truth = load_truth(run, mission.n)
    shape = np.asarray(mission.formation.shape, float)
    err = error_series(truth.pos_enu, shape, ids)
    e_at = np.interp(t_sim, truth.t_s, err)
    fl = mission.flight
    res = next((r for r in reversed(ground) if r.get("kind") == "result"), None)
    t_verdict = math.nan
    if res and res.get("converged_at") is not None:
        speed = float(json.loads((run / "report.json").read_text()).get("speed_factor") or 1.0) \
            if (run / "report.json").exists() else 1.0
        t_verdict = float(np.interp(float(res["converged_at"]) + fl.converge_hold_s / speed
                                    + off, w, ts))
    win = (truth.t_s >= t_verdict - fl.converge_hold_s) & (truth.t_s <= t_verdict)
    oblique = any(v.camera.effective_pitch_deg < 45.0 for v in mission.vehicles)
    return {"run": str(run), "mission": mission.name, "t_s": t_sim, "t_verdict_s": t_verdict,
            "base_margin": camera_verdict_margin(oblique),
            "truth_at_verdict": float(np.median(err[win])) if win.any() else math.nan,
            "team": np.array([float(r["err"]) for r in team]), "truth": e_at,
            "threshold": float(fl.converge_error), "hold_s": float(fl.converge_hold_s)}


def replay(s: dict[str, Any], margin: bool) -> dict[str, Any]:
    """The ground's criterion (:func:`ground.verdict.window_settled`) on the logged
    team figures: the first time the hold window's median and trend line (+ the verdict
    margin of the run's cameras when ``margin``) are at or below the threshold, and the
    truth's median over that window."""
    t, team, truth = s["t_s"], s["team"], s["truth"]
    thr, hold = s["threshold"], s["hold_s"]
    for k in range(len(t)):
        win = (t >= t[k] - hold) & (t <= t[k])
        if win.sum() < 2 or t[k] - t[win][0] < 0.5 * hold:
            continue
        med = float(np.median(team[win]))
        fig = med + (verdict_margin(list(team[win]), s["base_margin"], VERDICT_SPREAD_K)
                     if margin else 0.0)
        cfg = GroundConfig(converge_margin=s["base_margin"] if margin else 0.0,
                           converge_spread_k=VERDICT_SPREAD_K if margin else 0.0)
        if window_settled(list(zip(t[win], team[win], strict=True)), thr, cfg):
            tr = float(np.median(truth[win]))
            return {"declared_at_s": round(float(t[k]), 2), "ground_fig": round(fig, 4),
                    "team_med": round(med, 4), "truth_med": round(tr, 4),
                    "false_verdict": bool(tr > thr)}
    return {"declared_at_s": None, "false_verdict": False}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("roots", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for run in run_folders(args.roots):
        try:
            s = series(run)
        except (OSError, ValueError, KeyError) as exc:
            rows.append({"run": str(run), "skipped": str(exc)[:120]})
            continue
        if s is None:
            continue
        tv = s["t_verdict_s"]
        tw = (s["t_s"] >= tv - s["hold_s"]) & (s["t_s"] <= tv)
        gap = s["truth"] - s["team"]
        thr = s["threshold"]
        fig = math.nan
        if tw.sum() >= 1:
            fig = float(np.median(s["team"][tw])) + verdict_margin(
                list(s["team"][tw]), s["base_margin"], VERDICT_SPREAD_K)
        rows.append({"run": s["run"], "mission": s["mission"],
                     "ground_verdict_s": round(tv, 2) if math.isfinite(tv) else None,
                     "truth_at_verdict": round(s["truth_at_verdict"], 4),
                     "team_at_verdict": round(float(np.median(s["team"][tw])), 4)
                     if tw.any() else None,
                     "truth_minus_team_med": round(float(np.median(gap)), 4),
                     "false_actual": bool(s["truth_at_verdict"] > thr),
                     "margin_fig_at_verdict": round(fig, 4),
                     "false_with_margin": bool(s["truth_at_verdict"] > thr and fig <= thr),
                     "no_margin": replay(s, False), "margin": replay(s, True)})
        print(json.dumps(rows[-1]), flush=True)
    done = [r for r in rows if "no_margin" in r]
    at = [r for r in done if r["ground_verdict_s"] is not None]
    summ = {"runs": len(done), "ground_verdicts": len(at),
            "false_verdicts_actual": sum(r["false_actual"] for r in at),
            "false_verdicts_with_margin": sum(r["false_with_margin"] for r in at),
            "true_verdicts_kept_with_margin": sum((not r["false_actual"]) and
                                                  r["margin_fig_at_verdict"] <= r.get(
                                                      "threshold", 0.05) for r in at),
            "false_no_margin": sum(r["no_margin"]["false_verdict"] for r in done),
            "false_margin": sum(r["margin"]["false_verdict"] for r in done),
            "declared_no_margin": sum(r["no_margin"]["declared_at_s"] is not None for r in done),
            "declared_margin": sum(r["margin"]["declared_at_s"] is not None for r in done)}
    print(json.dumps(summ))
    if args.json:
        args.json.write_text(json.dumps({"summary": summ, "runs": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
