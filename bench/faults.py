"""The fault campaign: one fault of the failure table per run, at a random time and target.

``python bench/faults.py --json OUT.json [--mission triangle3|grid9 ...] [--runs N]
[--faults KIND,...] [--double K] [--seed S] [--port-offset 2500] [--budget-s S]``;
``--reevaluate A.json B.json`` judges the run folders of earlier outputs again, ``--merge
A.json B.json`` joins earlier outputs as they were judged (``bench/results/`` keeps the
campaigns' JSON).

Each run is a full launch (``python -m deploy.cli launch``, its own run folder under
``--runs-dir``) with one ``--fault KIND[:TARGET]@AT_S[+FOR_S]`` (``deploy.faults``) drawn
from :data:`TABLE` (round robin over the kinds, so every kind gets runs; the time ``AT_S``
uniform in :data:`AT_WINDOW_S` simulated seconds after the formation phase started, the
target uniform over the vehicles, ``FOR_S`` from the table), plus ``--double K`` runs with
two faults. ``link_loss`` (30 % loss, 200 ms on every link: ``--netns --link-loss
--link-delay-ms``) and ``clock_step`` (``--clock-step ID:AT_S:STEP_S``) come from other
parts of the launcher; when ``swarmsight launch --help`` does not list those flags they
are reported as ``"not available in this build"``.

Every run is checked against the table (README "Failure table"):

- always: 0 collisions; no process of the run left after the launcher returned; a
  complete ``report.json`` (the keys of :data:`REPORT_KEYS`) and a ``run.mcap``;
- ``outcome`` ``converges``: the mission converged (report ``converged``);
- ``outcome`` ``lands``: the mission ended in a safe state: every vehicle whose agent
  still runs landed (the truth's last altitude), and the report names the reason
  (``ground_result`` non-empty or the launcher's end reason);
- ``detect``: the reaction named in the table was seen within ``detect_s`` simulated
  seconds of the fault (``time_to_detect_s``); ``time_to_safe_s``: fault -> every
  vehicle landed (``lands``) or -> the mission converged (``converges``).

JSON: ``{"faults": {kind: {"runs", "as_expected", "as_expected_rate", "collisions",
"time_to_detect_s": {"med", "max"}, "time_to_safe_s": {"med", "max"}, "failures": [...],
"by_mission": {mission: {"runs", "as_expected", "collisions", "time_to_detect_s"}}}},
"runs": [...], "missions", "load_avg_1min_start"}``; kinds not available are listed with
``"available": false``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]

#: per fault: targeted?, FOR_S (None: permanent), outcome, the detection event and its
#: limit (simulated s); the README's failure table states the same. ``detect_no_ground``:
#: the detection looked for when the same run kills or restarts the ground (a double
#: fault: no ground, or a new one, to record the loss; the agents' failsafe says it)
TABLE: dict[str, dict[str, Any]] = {
    "agent_kill": {"target": True, "for": None, "outcome": "lands",
                   "detect": ("ground", "vehicle {t} liveliness lost"), "detect_s": 3.0,
                   "detect_no_ground": ("agents", "failsafe on: neighbour_lost:{t}")},
    "agent_hang": {"target": True, "for": None, "outcome": "lands",
                   "detect": ("ground", "vehicle {t} liveliness lost"), "detect_s": 3.0,
                   "detect_no_ground": ("agents", "failsafe on: neighbour_lost:{t}")},
    "vision_crash": {"target": True, "for": None, "outcome": "converges",
                     "detect": ("agent{t}", "failsafe on: vision_down"), "detect_s": 3.0},
    "ground_kill": {"target": False, "for": None, "outcome": "lands",
                    "detect": ("agents", "failsafe on: ground_lost"), "detect_s": 3.0},
    "ground_restart": {"target": False, "for": 2.0, "outcome": "converges",
                       "detect": ("ground", "resumed in flight"), "detect_s": 15.0},
    "sim_stall": {"target": False, "for": 5.0, "outcome": "converges", "detect": None},
    "profiler_kill": {"target": False, "for": None, "outcome": "converges", "detect": None},
    "mavlink_cut": {"target": True, "for": 5.0, "outcome": "converges",
                    "detect": ("agent{t}", "failsafe on: mavlink_lost"), "detect_s": 3.0},
    "camera_freeze": {"target": True, "for": 5.0, "outcome": "converges", "detect": None},
    "features_lost": {"target": True, "for": 5.0, "outcome": "converges", "detect": None},
    "link_loss": {"target": False, "for": None, "outcome": "converges", "detect": None,
                  "flags": ["--netns", "--link-loss", "0.3", "--link-delay-ms", "200",
                            "--lease-ms", "10000"],  # the lossy radio's lease (README)
                  "needs": "--link-loss"},
    "clock_step": {"target": True, "for": None, "outcome": "converges", "detect": None,
                   "needs": "--clock-step"},
}
AT_WINDOW_S = (1.0, 9.0)  # simulated s after the formation phase started (converged ~10 s)
SPEED = {"triangle3": 1.0, "grid9": 0.5}
REPORT_KEYS = ("converged", "collisions", "min_separation_m", "ground_result", "died",
               "sim_duration_s", "processes")


def available_flags() -> str:
    """``swarmsight launch --help`` of this build."""
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "launch", "--help"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    return r.stdout


def fault_args(kind: str, n: int, rng: random.Random, help_text: str) -> list[str] | None:
    """The launch flags of one ``kind`` drawn at random; None when not in this build."""
    row = TABLE[kind]
    need = row.get("needs")
    if need and need not in help_text:
        return None
    at = round(rng.uniform(*AT_WINDOW_S), 1)
    tgt = rng.randrange(n)
    if kind == "link_loss":
        return list(row["flags"])
    if kind == "clock_step":
        return ["--clock-step", f"{tgt}:{at + 20.0:g}:{rng.choice([-2.0, 2.0, 30.0]):g}"]
    spec = kind + (f":{tgt}" if row["target"] else "") + f"@{at:g}"
    if row["for"] is not None:
        spec += f"+{row['for']:g}"
    return ["--fault", spec]


def _jsonl(path: Path) -> list[dict[str, Any]]:
    out = []
    try:
        with open(path) as fh:
            for ln in fh:
                try:
                    out.append(json.loads(ln))
                except ValueError:
                    continue
    except OSError:
        pass
    return out


def _wall_to_sim(run: Path, n: int) -> tuple[list[float], list[float]]:
    """(wall, sim) pairs from the agents' records (they log simulated and wall seconds)."""
    pairs = []
    for i in range(n):
        for r in _jsonl(run / f"agent{i}.jsonl"):
            if r.get("kind") == "status" and "wall" in r and "t" in r:
                pairs.append((float(r["wall"]), float(r["t"])))
    pairs.sort()
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _sim_of(wall: float, walls: list[float], sims: list[float]) -> float | None:
    """Simulated time at wall time ``wall``, interpolated between the agents' records
    (None outside them)."""
    import bisect
    k = bisect.bisect_left(walls, wall)
    if not walls or k == 0 or k >= len(walls):
        return None
    w0, w1, s0, s1 = walls[k - 1], walls[k], sims[k - 1], sims[k]
    return s0 if w1 <= w0 else s0 + (s1 - s0) * (wall - w0) / (w1 - w0)


def _wall_of(sim: float, walls: list[float], sims: list[float]) -> float | None:
    """The first wall time at which an agent's record reached simulated ``sim`` (None when
    none did)."""
    return next((w for w, s in zip(walls, sims, strict=True) if s >= sim), None)


def _events(run: Path, who: str, n: int) -> list[tuple[float, str, str]]:
    """(wall, source, text) of the event records of ``who`` (ground, agentK, agents)."""
    srcs = ["ground"] if who == "ground" else (
        [f"agent{i}" for i in range(n)] if who == "agents" else [who])
    out = []
    for s in srcs:
        for r in _jsonl(run / f"{s}.jsonl"):
            if r.get("kind") == "event" and "wall" in r:
                out.append((float(r["wall"]), s, str(r.get("text", ""))))
    return sorted(out)


def _landed(run: Path, n: int, skip: set[int]) -> tuple[bool, float | None]:
    """Every vehicle not in ``skip`` below 0.5 m above its start at the truth's end, and the
    sim time the last of them touched down (None when unknown)."""
    truth = _jsonl(run / "truth.jsonl")
    states = [r for r in truth if r.get("type") == "state"]
    if not states:
        return False, None
    z0 = [p[2] for p in states[0]["pos_enu"]]
    last = states[-1]
    ok = all(last["pos_enu"][i][2] - z0[i] < 0.5 for i in range(n) if i not in skip)
    down_t = None
    if ok:
        for r in reversed(states):
            if any(r["pos_enu"][i][2] - z0[i] >= 0.5 for i in range(n) if i not in skip):
                down_t = float(r["t"])
                break
    return ok, down_t


def leftovers(run: Path) -> list[int]:
    """Pids of processes whose command line names the run folder."""
    key = str(run)
    out = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        try:
            if key in " ".join(p.info["cmdline"] or []):
                out.append(p.info["pid"])
        except (psutil.Error, OSError, TypeError):
            continue
    return out


def detection(kind: str, kinds: list[str], target: int | None) -> tuple[str, str]:
    """Where (``ground``, ``agentK``, ``agents``) and which event text shows that fault
    ``kind`` of a run with faults ``kinds`` on vehicle ``target`` was detected: the
    table's ``detect``, or its ``detect_no_ground`` when the run also kills or restarts the
    ground."""
    row = TABLE[kind]
    alt = row.get("detect_no_ground")
    who, text = alt if alt and any(k.startswith("ground_") for k in kinds) else row["detect"]
    return who.format(t=target), text.format(t=target)


def run_faults(run: Path, kinds: list[str], flags: list[str]) -> list[dict[str, Any]]:
    """Every fault of one run: ``DIR/faults.json`` (the ``--fault`` ones, in the order they
    were applied) and the launcher's own (:func:`launcher_faults`) for the kinds it holds
    none of (a double fault mixes both)."""
    fp = run / "faults.json"
    try:
        faults = json.loads(fp.read_text()) if fp.exists() else []
    except ValueError:
        faults = []
    have = {f.get("kind") for f in faults}
    own = [k for k in kinds if k not in have and k in ("clock_step", "link_loss")]
    return faults + (launcher_faults(run, own, flags) if own else [])


def launcher_faults(run: Path, kinds: list[str], flags: list[str]) -> list[dict[str, Any]]:
    """The faults the launcher applies itself rather than through ``--fault`` (no entry in
    ``faults.json``), as ``faults.json`` entries: ``clock_step`` (``--clock-step
    ID:AT_S:STEP_S``: applied at simulated ``AT_S`` once the simulator counted the
    ``clock_step`` event in ``sim_summary.json``) and ``link_loss`` (the namespaces' loss and
    delay from the start: simulated 0 s)."""
    try:
        counters = json.loads((run / "sim_summary.json").read_text()).get("counters", {})
    except (OSError, ValueError):
        counters = {}
    out: list[dict[str, Any]] = []
    for k in kinds:
        f: dict[str, Any] = {"kind": k}
        if k == "clock_step" and "--clock-step" in flags:
            tgt, at, _step = flags[flags.index("--clock-step") + 1].split(":")
            f["target"] = int(tgt)
            if counters.get("event:clock_step", 0) >= 1:
                f["applied_sim_s"] = float(at)
        elif k == "link_loss" and "--link-loss" in flags:
            f["applied_sim_s"] = 0.0
        out.append(f)
    return out


def evaluate(run: Path, kinds: list[str], faults: list[dict[str, Any]], n: int,
             launcher_rc: int, launch_log: str) -> dict[str, Any]:
    """Check one run against :data:`TABLE` (module docstring)."""
    res: dict[str, Any] = {"rc": launcher_rc}
    rep_path = run / "report.json"
    rep = json.loads(rep_path.read_text()) if rep_path.exists() else {}
    res["report_complete"] = all(k in rep for k in REPORT_KEYS)
    res["record"] = (run / "run.mcap").exists() and (run / "run.mcap").stat().st_size > 0
    res["collisions"] = rep.get("collisions")
    res["converged"] = rep.get("converged")
    res["ground_result"] = rep.get("ground_result")
    left = leftovers(run)
    res["leftover_processes"] = len(left)
    for pid in left:  # do not leave them for the next run
        try:
            psutil.Process(pid).kill()
        except psutil.Error:
            pass
    walls, sims = _wall_to_sim(run, n)
    gone = {int(f["target"]) for f in faults
            if f.get("kind") in ("agent_kill", "agent_hang") and f.get("target") is not None}
    landed, down_t = _landed(run, n, gone)
    res["landed"] = landed
    problems = []
    if rep.get("collisions", 1) != 0:
        problems.append(f"collisions={rep.get('collisions')}")
    if left:
        problems.append(f"{len(left)} processes left")
    if not res["report_complete"]:
        problems.append("report incomplete")
    if not res["record"]:
        problems.append("no run.mcap")
    applied = [f for f in faults if f.get("applied_sim_s") is not None]
    for f in applied:  # the launcher's own faults carry only their simulated time
        if f.get("applied_wall") is None:
            f["applied_wall"] = _wall_of(float(f["applied_sim_s"]), walls, sims)
    applied = [f for f in applied if f.get("applied_wall") is not None]
    t_fault = min((float(f["applied_sim_s"]) for f in applied), default=None)
    res["fault_sim_s"] = t_fault
    # nobody is lost before the first fault (a false alarm: load, a too short lease)
    w_first = min((float(f["applied_wall"]) for f in applied), default=None)
    early = [e for w, _s, e in _events(run, "ground", n)
             if (w_first is None or w < w_first) and " lost" in e and e.startswith("vehicle")]
    if early:
        problems.append(f"lost before the fault: {early[0]}")
    if faults and not applied:
        problems.append("fault never applied (formation not reached)")
    det, safe = [], []
    # two faults: a mission that must land for one of them need not converge for the other
    lands = any(TABLE[k]["outcome"] == "lands" for k in kinds)
    for kind in kinds:
        # each kind with its own record (faults.json is in the order they were applied)
        f = next((x for x in faults if x.get("kind") == kind), {})
        row = TABLE[kind]
        outcome = "lands" if lands else row["outcome"]
        if outcome == "converges" and not rep.get("converged"):
            problems.append(f"{kind}: did not converge ({rep.get('ground_result')})")
        if outcome == "lands" and not landed:
            problems.append(f"{kind}: not every vehicle landed")
        ended = any("run ended" in str(x.get("detail", "")) for x in faults)
        if outcome in ("lands", "safe") and not (rep.get("ground_result") or ended or
                                                  "every vehicle landed" in launch_log):
            problems.append(f"{kind}: the report names no reason")
        if row.get("detect") and f.get("applied_wall") is not None:
            who, text = detection(kind, kinds, f.get("target"))
            hit = next(((w, s) for w, s, e in _events(run, who, n)
                        if w >= float(f["applied_wall"]) - 0.5 and text in e), None)
            if hit is None:
                problems.append(f"{kind}: no '{text}' in {who}")
            else:
                t_hit = _sim_of(hit[0], walls, sims)
                t0 = f.get("applied_sim_s")
                if t_hit is not None and t0 is not None:
                    dt = round(max(0.0, t_hit - float(t0)), 2)
                    det.append(dt)
                    if dt > row["detect_s"]:
                        problems.append(f"{kind}: detected after {dt} s > {row['detect_s']} s")
        if t_fault is not None:
            if outcome == "lands" and down_t is not None:
                safe.append(round(down_t - t_fault, 2))
            elif outcome == "converges" and rep.get("convergence_time_s") is not None and \
                    rep.get("altitude_reached_s") is not None:
                # the report's convergence time counts from the altitude reached
                t_conv = float(rep["altitude_reached_s"]) + float(rep["convergence_time_s"])
                safe.append(round(max(0.0, t_conv - t_fault), 2))
    res["time_to_detect_s"] = det[0] if det else None
    res["time_to_safe_s"] = safe[0] if safe else None
    res["problems"] = problems
    res["as_expected"] = not problems
    return res


def run_one(mission: str, args_f: list[str], run: Path, port_offset: int, speed: float,
            timeout_s: float, lock: str | None = None) -> tuple[int, str]:
    """One launch (under ``flock LOCK`` when given: runs whose figures are reported must
    not overlap other measurements); returns (exit code, the launcher's output)."""
    cmd = [*(["flock", lock] if lock else []), sys.executable, "-m", "deploy.cli", "launch",
           mission, "--out", str(run),
           "--port-offset", str(port_offset), "--speed", f"{speed:g}", "--no-dashboard",
           "--timeout", f"{timeout_s:g}", *args_f]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                     else "")
    return run_stoppable(cmd, env, timeout_s + (1800 if lock else 120))


def run_stoppable(cmd: list[str], env: dict[str, str], timeout_s: float,
                  grace_s: float = 40.0) -> tuple[int, str]:
    """Run a launcher to its end and return (exit code, its output). On a timeout, or when
    this process is interrupted (SIGINT, or SIGTERM: :func:`main` turns it into
    KeyboardInterrupt), the launcher gets SIGINT and ``grace_s`` seconds to stop its own
    children and write its records (it escalates to TERM and KILL itself), then SIGKILL.
    Before, a timeout killed the launcher outright and a stopped bench left it running:
    either way the run's processes outlived the bench. Exit code -1 on a timeout."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=ROOT, env=env)

    def stop() -> str:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.communicate(timeout=grace_s)[0] or ""
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.communicate()[0] or ""

    try:
        out = proc.communicate(timeout=timeout_s)[0] or ""
        return proc.returncode, out
    except subprocess.TimeoutExpired:
        return -1, stop() + "\nbench: launcher timed out"
    except BaseException:
        stop()
        raise


def _raise_interrupt(_sig: int, _frame: object) -> None:
    """SIGTERM handler: stop like Ctrl-C (the running launcher is stopped first)."""
    raise KeyboardInterrupt


def _per_mission(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """One mission's share of a kind: runs, as expected, collisions, detection times."""
    det = [r["time_to_detect_s"] for r in rs if r["time_to_detect_s"] is not None]
    return {"runs": len(rs), "as_expected": sum(1 for r in rs if r["as_expected"]),
            "collisions": sum(int(r["collisions"] or 0) for r in rs),
            "time_to_detect_s": {"min": min(det), "max": max(det)} if det else None}


def summarise(runs: list[dict[str, Any]], unavailable: list[str]) -> dict[str, Any]:
    """Per fault kind: runs, as expected (count, rate), collisions, detect / safe times."""
    out: dict[str, Any] = {}
    for kind in TABLE:
        if kind in unavailable:
            out[kind] = {"available": False, "note": "not available in this build"}
            continue
        rs = [r for r in runs if r["kinds"] == [kind]]
        if not rs:
            continue
        det = [r["time_to_detect_s"] for r in rs if r["time_to_detect_s"] is not None]
        safe = [r["time_to_safe_s"] for r in rs if r["time_to_safe_s"] is not None]
        ok = sum(1 for r in rs if r["as_expected"])
        out[kind] = {
            "runs": len(rs), "as_expected": ok, "as_expected_rate": round(ok / len(rs), 3),
            "collisions": sum(int(r["collisions"] or 0) for r in rs),
            "outcome": TABLE[kind]["outcome"],
            "by_mission": {m: _per_mission([r for r in rs if r["mission"] == m])
                           for m in sorted({r["mission"] for r in rs})},
            "time_to_detect_s": {"med": statistics.median(det), "max": max(det)} if det else None,
            "time_to_safe_s": {"med": statistics.median(safe), "max": max(safe)} if safe else None,
            "failures": [f"{r['run']}: {'; '.join(r['problems'])}" for r in rs
                         if not r["as_expected"]],
        }
    doubles = [r for r in runs if len(r["kinds"]) > 1]
    if doubles:
        ok = sum(1 for r in doubles if r["as_expected"])
        out["double"] = {"runs": len(doubles), "as_expected": ok,
                         "as_expected_rate": round(ok / len(doubles), 3),
                         "collisions": sum(int(r["collisions"] or 0) for r in doubles),
                         "failures": [f"{r['run']}: {'; '.join(r['problems'])}"
                                      for r in doubles if not r["as_expected"]]}
    return out


def reevaluate(inputs: list[Path], out_json: Path) -> int:
    """Check the runs of earlier outputs again (the table or the checks changed) and
    write one merged JSON."""
    from protocol.mission import load_mission
    runs, meta = [], {}
    for p in inputs:
        d = json.loads(p.read_text())
        meta = {k: v for k, v in d.items() if k not in ("faults", "runs")}
        for r in d["runs"]:
            run = Path(r["run"])
            faults = run_faults(run, r["kinds"], r.get("flags") or [])
            res = evaluate(run, r["kinds"], faults, load_mission(r["mission"]).n, r["rc"], "")
            res["leftover_processes"] = r["leftover_processes"]  # as found right after it
            if r["leftover_processes"]:
                res["problems"].append(f"{r['leftover_processes']} processes left")
            res["as_expected"] = not res["problems"]
            for k in ("run", "mission", "kinds", "flags", "wall_s"):
                res[k] = r[k]
            runs.append(res)
    out_json.write_text(json.dumps({**meta, "inputs": [str(p) for p in inputs],
                                    "faults": summarise(runs, []), "runs": runs},
                                   indent=2, default=str))
    print(json.dumps(summarise(runs, [])))
    return 0


def merge(inputs: list[Path], out_json: Path, retire: list[str] | None = None,
          missions: list[str] | None = None) -> int:
    """Join earlier outputs as they were judged (their run folders may be gone: another
    machine, an earlier session) into one JSON, summarised again over all their runs.
    ``retire``: ``FILE:KIND`` entries, runs of KIND from input FILE (its path as given, or
    its name) left out: that kind's behaviour changed after FILE's tree, so those runs no
    longer say what the landed tree does (they are counted in ``"retired"``); ``missions``:
    only the runs of these missions."""
    drop: dict[str, set[str]] = {}
    for item in retire or []:
        f, sep, kind = item.rpartition(":")
        if not sep or kind not in TABLE:
            raise SystemExit(f"--retire expects FILE:KIND with a known kind, got {item!r}")
        drop.setdefault(f, set()).add(kind)
    runs: list[dict[str, Any]] = []
    meta: dict[str, Any] = {}
    sources: list[str] = []
    retired: dict[str, dict[str, int]] = {}
    for p in inputs:
        d = json.loads(p.read_text())
        meta = {k: v for k, v in d.items() if k not in ("faults", "runs", "inputs", "retired")}
        sources += [str(x) for x in d.get("inputs", [])] or [str(p)]
        for f, kinds in (d.get("retired") or {}).items():
            for k, c in kinds.items():
                retired.setdefault(f, {})[k] = retired.get(f, {}).get(k, 0) + c
        gone = drop.get(str(p), set()) | drop.get(p.name, set())
        for r in d["runs"]:
            if missions and r.get("mission") not in missions:
                continue
            hit = [k for k in r["kinds"] if k in gone]
            if hit:
                retired.setdefault(str(p), {})[hit[0]] = \
                    retired.get(str(p), {}).get(hit[0], 0) + 1
                continue
            runs.append(r)
    out = {**meta, "inputs": sources, "faults": summarise(runs, []), "runs": runs}
    if retired:
        out["retired"] = retired
    out_json.write_text(json.dumps(out, indent=2, default=str))
    print(json.dumps(summarise(runs, [])))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the campaign and write the JSON (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--mission", action="append", default=None,
                    help="triangle3 and/or grid9 (repeatable; default triangle3; with "
                         "--merge: only their runs)")
    ap.add_argument("--runs", type=int, default=1, help="runs per fault kind and mission")
    ap.add_argument("--faults", default=",".join(TABLE), help="comma-separated kinds")
    ap.add_argument("--double", type=int, default=0, help="extra runs with two faults")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--port-offset", type=int, default=2500)
    ap.add_argument("--runs-dir", type=Path, default=Path("/tmp/swarmsight-faults"))
    ap.add_argument("--lock", default=None, metavar="FILE",
                    help="run each launch under flock FILE (e.g. /work/cpu.lock)")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="stop starting runs after this many wall seconds")
    ap.add_argument("--reevaluate", type=Path, nargs="*", default=None, metavar="JSON",
                    help="check the run folders of earlier JSON outputs again (no new runs); "
                         "the merged result goes to --json")
    ap.add_argument("--merge", type=Path, nargs="*", default=None, metavar="JSON",
                    help="join earlier outputs as judged (no run folders needed, no new "
                         "runs); the merged result goes to --json")
    ap.add_argument("--retire", action="append", default=[], metavar="FILE:KIND",
                    help="with --merge: leave out FILE's runs of KIND (that kind's behaviour "
                         "changed since; repeatable)")
    args = ap.parse_args(argv)
    if args.reevaluate is not None:
        return reevaluate(args.reevaluate, args.json)
    if args.merge is not None:
        return merge(args.merge, args.json, args.retire, args.mission)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # stopped: the running launch stops too
    missions = args.mission or ["triangle3"]
    kinds = [k.strip() for k in args.faults.split(",") if k.strip()]
    bad = [k for k in kinds if k not in TABLE]
    if bad:
        ap.error(f"unknown fault kinds {bad} (known: {', '.join(TABLE)})")
    rng = random.Random(args.seed)
    help_text = available_flags()
    from protocol.mission import load_mission
    t0 = time.monotonic()
    plan: list[tuple[str, list[str]]] = []
    for _ in range(args.runs):
        for m in missions:
            plan += [(m, [k]) for k in kinds]
    for _ in range(args.double):
        m = rng.choice(missions)
        pair = rng.sample([k for k in kinds if TABLE[k].get("needs") is None], 2)
        while sum(k.startswith("ground") for k in pair) > 1:  # one ground fault at a time
            pair = rng.sample([k for k in kinds if TABLE[k].get("needs") is None], 2)
        plan.append((m, pair))
    unavailable = sorted({k for k in kinds if TABLE[k].get("needs")
                          and TABLE[k]["needs"] not in help_text})
    runs: list[dict[str, Any]] = []
    stamp = time.strftime("%Y%m%d-%H%M%S")
    load0 = os.getloadavg()[0]
    for k_run, (mission, ks) in enumerate(plan):
        if any(k in unavailable for k in ks):
            continue
        if args.budget_s is not None and time.monotonic() - t0 > args.budget_s:
            break
        n = load_mission(mission).n
        flags: list[str] = []
        for k in ks:
            fa = fault_args(k, n, rng, help_text)
            flags += fa or []
        run = args.runs_dir / f"{stamp}-{k_run:03d}-{mission}-{'+'.join(ks)}"
        speed = SPEED.get(mission, 1.0)
        t_run = time.monotonic()
        rc, log = run_one(mission, flags, run, args.port_offset, speed,
                          timeout_s=(420.0 if mission == "triangle3" else 900.0) / speed,
                          lock=args.lock)
        faults = run_faults(run, ks, flags)
        res = evaluate(run, ks, faults, n, rc, log)
        res.update(run=str(run), mission=mission, kinds=ks, flags=flags,
                   wall_s=round(time.monotonic() - t_run, 1))
        runs.append(res)
        print(json.dumps({"run": run.name, "as_expected": res["as_expected"],
                          "problems": res["problems"], "detect_s": res["time_to_detect_s"],
                          "safe_s": res["time_to_safe_s"], "wall_s": res["wall_s"]}),
              flush=True)
        out = {"missions": missions, "speed": {m: SPEED.get(m, 1.0) for m in missions},
               "load_avg_1min_start": round(load0, 2), "seed": args.seed,
               "at_window_s": AT_WINDOW_S, "faults": summarise(runs, unavailable),
               "runs": runs}
        args.json.write_text(json.dumps(out, indent=2, default=str))
    print(json.dumps(summarise(runs, unavailable)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
