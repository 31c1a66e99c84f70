"""Missions end to end: the paper's two runs and the fault cases, as a benchmark.

``python bench/missions.py --json OUT.json [--quick] [--only NAME ...] [--speed F]``

Each scenario is a full multi-process run through the launcher (simulator, ground station,
one agent per vehicle, bandwidth profiler) in its own run folder under ``--runs``; the
figures come from each run's ``report.json`` (truth joined after the run). Targets are
checked here and reported as booleans next to the figures; nothing is loosened.

Scenarios:
- ``triangle3``: 3 UAVs, line start, 20 m, downward cameras, equilateral triangle.
- ``grid9``: 9 UAVs, line start, 40 m, forward cameras, 3x3 grid.
- ``triangle3_drift``: the simulator reports drifting, offset horizontal positions; the
  result must not change (the agents never use horizontal position).
- ``triangle3_drop20``: 20% loss on every feature stream.
- ``grid9_drop20`` (with ``--only``): 20% loss on every feature stream of grid9.
- ``grid9_swap`` (with ``--only``): gridlock resolution (slot swaps) on, from a 4 m grid start
  with permuted vehicles (``deploy/missions/grid9_swap.yaml``).
- ``grid9_pitch30`` (with ``--only``): grid9 with the forward cameras pitched 30 deg down.
- ``triangle3_lead`` (with ``--only``): leader-follower, the operator's scripted 165 m path
  with two turns after forming (``deploy/missions/triangle3_lead.yaml``); also checks the
  formation error while moving (<= 5 %) and the settling after the path (<= 10 s).
- ``grid9_gridlock`` / ``grid9_gridlock_off`` (with ``--only``): a start that gridlocks the
  agents' own code (``bench/gridlock_search.py``), slot swaps on (must converge) and off
  (must stay gridlocked).
- ``grid25`` (with ``--only``): 25 UAVs, 5x5 grid, 20 m, downward cameras at 1 Hz
  (``deploy/missions/grid25.yaml``), default speed factor 0.3.
- ``triangle3_kill`` (and ``grid9_kill`` with ``--only``): kill -9 one agent mid-formation;
  the others must stay
  collision-free and hold (default) or re-form.
- ``triangle3_arb`` / ``grid9_arb`` (with ``--only``; issue 19): ``--arbitrary-frames``:
  every vehicle with its own local frame yaw, spawn heading and clock (+-0.3 s, drift),
  drawn from the run's seed; ``--seeds N`` runs each scenario with seeds 1..N (the figures
  must match the runs without, within noise, and the clock offsets be estimated within
  10 ms: ``clock_sync``).
- ``quad4_switch`` / ``quad4_switch_single`` (with ``--only``; issue 15): switching sensing
  graphs by the mission's schedule, gains designed jointly for the family / for the union
  graph only; run both (same seeds) for ``switching_comparison``. Speed factor 0.5.
- ``triangle3_delta`` / ``grid9_delta`` (with ``--only``; issue 16): the feature stream as
  keyframes and tracked deltas (``link.feature_wire: delta``), otherwise the same missions.
- ``prism6`` (with ``--only``; issue 15): 6 UAVs on two altitude layers, a triangular prism,
  3-D formation error; speed factor 0.5 (six vision pipelines on two cores).
``--quick`` runs ``triangle3`` only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from deploy.launch import LaunchOptions, launch

ROOT = Path(__file__).resolve().parents[1]

SCENARIOS: dict[str, dict] = {
    "triangle3": {"mission": "triangle3"},
    "grid9": {"mission": "grid9", "speed": 0.5},
    "triangle3_drift": {"mission": "triangle3", "drift": True},
    "triangle3_drop20": {"mission": "triangle3", "drop_features": 0.2},
    "triangle3_kill": {"mission": "triangle3", "kill_agent": 2, "kill_at_s": 4.0},
    # formation converges in ~15 s now: the kill (of the centre vehicle, six neighbours)
    # comes 8 s into the formation phase, while the team is still moving
    "grid9_kill": {"mission": "grid9", "kill_agent": 4, "kill_at_s": 8.0, "speed": 0.25},
    "grid9_drop20": {"mission": "grid9", "drop_features": 0.2, "speed": 0.25},
    # gridlock resolution on, from a start that needs crossing paths (deploy/missions)
    "grid9_swap": {"mission": "grid9_swap", "speed": 0.25},
    # the forward cameras pitched 30 deg down (deploy/missions/grid9_pitch30.yaml)
    "grid9_pitch30": {"mission": "grid9_pitch30", "speed": 0.25},
    # 25 UAVs, 5x5 grid (deploy/missions/grid25.yaml); 50 processes on two cores
    "grid25": {"mission": "grid25", "speed": 0.3},
    # issue 19: arbitrary local frames, spawn headings and unsynchronised clocks
    "triangle3_arb": {"mission": "triangle3", "arbitrary_frames": True},
    "grid9_arb": {"mission": "grid9", "arbitrary_frames": True, "speed": 0.5},
    # issue 15: leader-follower, operator-steered (deploy/missions/triangle3_lead.yaml)
    "triangle3_lead": {"mission": "triangle3_lead"},
    # issue 15: a real gridlock (bench/gridlock_search.py), swaps on and off
    # speed 0.5: at 1.0 this machine held 0.87 of real time, fixes aged 1-4 s and the
    # crowded start collided (issue 15's closing figures)
    "grid9_gridlock": {"mission": "grid9_gridlock", "speed": 0.5},
    "grid9_gridlock_off": {"mission": "grid9_gridlock_off", "speed": 0.5},
    # issue 15: a 3-D formation, two altitude layers (deploy/missions/prism6.yaml)
    "prism6": {"mission": "prism6", "speed": 0.5},
    # issue 15: switching sensing graphs, joint gains and the union graph's gains only
    "quad4_switch": {"mission": "quad4_switch", "speed": 0.5},
    "quad4_switch_single": {"mission": "quad4_switch_single", "speed": 0.5},
    # issue 16: the feature stream as keyframes and tracked deltas (link.feature_wire: delta)
    "triangle3_delta": {"mission": "triangle3_delta"},
    "grid9_delta": {"mission": "grid9_delta", "speed": 0.5},
}
#: run only when named with --only (long)
ONLY_NAMED = ("grid9_kill", "grid9_drop20", "grid9_swap", "grid9_pitch30", "grid25",
              "triangle3_arb", "grid9_arb", "triangle3_lead", "grid9_gridlock",
              "grid9_gridlock_off", "prism6", "quad4_switch", "quad4_switch_single",
              "triangle3_delta", "grid9_delta")

TARGETS = {
    "triangle3": {"convergence_time_s": 60.0, "final_formation_error": 0.05,
                  "max_link_wire_kbps": 5.0, "real_time_factor": 1.0},
    "grid9": {"convergence_time_s": 120.0, "max_link_wire_kbps": 5.0,
              # issue 11: the whole run at most 1.8 CPU-s per simulated second, and the
              # simulator holding 0.95 of the speed factor asked for (at --speed 1.0)
              "cpu_per_sim_s": 1.8, "speed_held": 0.95},
    # the speed factor asked for held (the highest one that holds is the one to report)
    "grid25": {"max_link_wire_kbps": 5.0, "speed_held": 0.95},
    # 3-D formation error (protocol.formation.formation_error_3d on the true ENU positions)
    "prism6": {"final_formation_error": 0.05, "max_link_wire_kbps": 5.0},
    "quad4": {"final_formation_error": 0.05, "max_link_wire_kbps": 5.0},
}


def check(name: str, rep: dict, speed: float = 1.0) -> dict[str, bool | None]:
    """Target checks for one scenario's report (None when the figure is missing); ``speed``:
    the speed factor the run asked for."""
    base = name.split("_")[0]
    t = TARGETS.get(base, {})
    out: dict[str, bool | None] = {"collision_free": rep.get("collisions") == 0}

    def le(key: str, lim: float) -> bool | None:
        v = rep.get(key)
        return None if v is None else bool(v <= lim)

    if name.endswith("_kill"):
        out["others_safe"] = rep.get("collisions") == 0
        return out
    cs = rep.get("clock_sync") or {}
    if cs.get("error_max_ms") is not None:  # issue 19: neighbour clock offsets within 10 ms
        out["clock_offsets_10ms"] = bool(cs["error_max_ms"] <= 10.0)
    out["converged"] = bool(rep.get("converged"))
    # the ground's own verdict (agents' figures, no truth): what the exit code follows
    out["ground_converged"] = bool(rep.get("ground_success"))
    if "convergence_time_s" in t:
        out["convergence_time"] = le("convergence_time_s", t["convergence_time_s"])
    if "final_formation_error" in t:
        out["final_error"] = le("final_formation_error", t["final_formation_error"])
    if "max_link_wire_kbps" in t:
        out["link_budget"] = le("max_link_wire_kbps", t["max_link_wire_kbps"])
    if "cpu_per_sim_s" in t:
        out["cpu_per_sim_s"] = le("cpu_per_sim_s", t["cpu_per_sim_s"])
    if "speed_held" in t:
        v = rep.get("real_time_factor")
        out["speed_held"] = None if v is None else bool(v >= t["speed_held"] * speed)
    if "real_time_factor" in t:
        v = rep.get("real_time_factor")
        out["real_time"] = None if v is None else bool(v >= t["real_time_factor"])
    if name.endswith("_gridlock_off"):  # must not converge without the swaps
        out["stays_gridlocked"] = not rep.get("converged", False)
    if name == "quad4_switch":  # switching graphs: at least 5 switches while forming
        v = rep.get("switches_to_convergence")
        out["switches_5"] = None if v is None else bool(v >= 5)
    if "lead_moving_s" in rep:  # leader-follower (issue 15)
        out["lead_moving_error"] = le("lead_moving_error_med", 0.05)
        out["lead_reconverge"] = le("lead_reconverge_s", 10.0)
    return out


def switching_comparison(results: dict[str, dict]) -> dict[str, object] | None:
    """quad4_switch against quad4_switch_single on the same seeds (issue 15): the joint
    design must do better — converged where the single one is not, or a smaller final
    error. None unless both ran."""
    pairs = [(k, k.replace("quad4_switch", "quad4_switch_single", 1)) for k in results
             if k.split("@")[0] == "quad4_switch"]
    rows = {}
    for j, s in pairs:
        if s not in results:
            continue
        a, b = results[j], results[s]
        ea, eb = a.get("final_formation_error"), b.get("final_formation_error")
        better = (bool(a.get("converged")) and not b.get("converged")) or (
            ea is not None and eb is not None and ea < eb)
        rows[j] = {"joint_converged": a.get("converged"), "single_converged": b.get("converged"),
                   "joint_final_error": ea, "single_final_error": eb,
                   "joint_convergence_s": a.get("convergence_time_s"),
                   "single_convergence_s": b.get("convergence_time_s"),
                   "joint_better": better}
    return rows or None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--quick", action="store_true", help="triangle3 only")
    ap.add_argument("--only", nargs="*", default=None, choices=sorted(SCENARIOS))
    ap.add_argument("--speed", type=float, default=None,
                    help="simulation speed factor for every scenario (default: 1; grid9 0.5, "
                         "the check every agent or ground change gets; its fault and "
                         "variant runs 0.25)")
    ap.add_argument("--seeds", type=int, default=None, metavar="N",
                    help="run every scenario once per seed (1..N; results NAME@SEED)")
    ap.add_argument("--first-seed", type=int, default=1, metavar="S",
                    help="with --seeds: seeds S .. S+N-1")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench")
    ap.add_argument("--port-offset", type=int, default=2000,
                    help="shift Zenoh/MAVLink ports (keeps clear of a swarm on the defaults)")
    args = ap.parse_args(argv)
    names = args.only or (["triangle3"] if args.quick else
                          [k for k in SCENARIOS if k not in ONLY_NAMED])
    stamp = time.strftime("%Y%m%d-%H%M%S")
    results: dict[str, dict] = {}
    runs = [(n, None) for n in names] if args.seeds is None else \
        [(n, s) for n in names for s in range(args.first_seed, args.first_seed + args.seeds)]
    for name, seed in runs:
        spec = dict(SCENARIOS[name])
        if seed is not None:
            spec["seed"] = seed
        out = args.runs / f"{stamp}-{name}" if seed is None else \
            args.runs / f"{stamp}-{name}-s{seed}"
        speed = args.speed if args.speed is not None else spec.pop("speed", None)
        spec.pop("speed", None)
        opts = LaunchOptions(mission=spec.pop("mission"), out=out, speed=speed,
                             headless=True, quiet=True, port_offset=args.port_offset, **spec)
        load0 = round(os.getloadavg()[0], 2)  # the machine may be shared: say how busy
        t0 = time.monotonic()
        rc = launch(opts)
        wall = time.monotonic() - t0
        rep_path = out / "report.json"
        rep = json.loads(rep_path.read_text()) if rep_path.exists() else {}
        dur = rep.get("sim_duration_s")
        if rep.get("cpu_total_s") is not None and dur:
            # the whole run's CPU (every process the launcher started) per simulated second
            rep["cpu_per_sim_s"] = round(float(rep["cpu_total_s"]) / float(dur), 3)
        key = name if seed is None else f"{name}@{seed}"
        results[key] = {"exit_code": rc, "wall_s": round(wall, 1), "run": str(out),
                        "load_avg_1min_start": load0,
                        "targets": check(name, rep, speed or 1.0), **rep}
        keys = ("converged", "convergence_time_s", "final_formation_error", "min_separation_m",
                "collisions", "max_link_wire_kbps", "real_time_factor", "estimate_error_med",
                "fused_error_med", "ground_result", "cpu_per_sim_s", "clock_sync_max_ms",
                "heading_spread_deg",
                "lead_moving_error_med", "lead_reconverge_s", "lead_path_error_m",
                "lead_velocity_error_med_mps")
        rep["clock_sync_max_ms"] = (rep.get("clock_sync") or {}).get("error_max_ms")
        print(f"{name}{'' if seed is None else f'@{seed}'}: exit {rc}, {wall:.0f} s wall; "
              + ", ".join(f"{k}={rep.get(k)}" for k in keys), flush=True)
    doc = {"scenarios": results, "speed_factor": args.speed,
           "switching_comparison": switching_comparison(results)}
    text = json.dumps(doc, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
