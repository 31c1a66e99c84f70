"""The agent's autopilot link cost: CPU per second of N MAVSDK links flying the simulator.

    python bench/autopilot.py [--vehicles 9|3] [--seconds 20] [--impl FILE ...] [--json OUT]

The simulator (grid9's vehicles, triangle3's with ``--vehicles 3``; rendering off) runs in
a process of its own; this process holds one :class:`agent.autopilot.MavsdkAutopilot` per
vehicle on one asyncio loop and does what the agent's shell does with it: a control tick at
10 Hz reading ``telemetry()`` and applying a setpoint (take off, then a slowly turning
body-frame velocity with altitude hold).
After every vehicle flies offboard, CPU seconds are taken over ``--seconds`` wall seconds:
this process (the autopilot link: MAVSDK's native threads and its Python side) and the
simulator process (its MAVLink share included), both per vehicle per second.

``--impl FILE`` (repeatable) runs another implementation of the class (a copy of an older
``agent/autopilot.py``) in turn with the current one, each in a fresh process, for same-run
ratios. JSON: ``{"runs": [{"impl", "agent_cpu_per_vehicle_s", "sim_cpu_per_vehicle_s",
"telemetry_ok", ...}], "ratio_to_first": {...}, "load_avg_1min": ...}``.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import json
import math
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _sim_main(port: int, n: int, stop: Any) -> None:
    from protocol.mission import load_mission  # noqa: PLC0415
    from sim_bridge.simulator import SimOptions, Simulator  # noqa: PLC0415

    m = load_mission("grid9" if n > 3 else "triangle3")
    sim = Simulator(m, SimOptions(render="off", port_base=port, gcs_url=""))
    done = threading.Event()
    th = threading.Thread(target=sim.run, args=(done,), daemon=True)
    th.start()
    stop.wait()
    done.set()
    th.join(5)
    sim.close()


def _proc_cpu_s(pid: int) -> float:
    rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


def _load_impl(path: str | None) -> Any:
    if path is None:
        from agent.autopilot import MavsdkAutopilot  # noqa: PLC0415
        return MavsdkAutopilot
    spec = importlib.util.spec_from_file_location("autopilot_impl", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod.MavsdkAutopilot


async def _fly(cls: Any, port: int, n: int, seconds: float, sim_pid: int) -> dict[str, Any]:
    from agent.types import Mode, Setpoint  # noqa: PLC0415

    aps = [cls(f"udpin://0.0.0.0:{port + i}", takeoff_altitude_m=6.0) for i in range(n)]
    await asyncio.gather(*(ap.connect(120.0) for ap in aps))

    async def tick(phase: str, t: float) -> None:
        for i, ap in enumerate(aps):
            tel = ap.telemetry()
            if phase == "takeoff":
                await ap.apply(Setpoint(Mode.TAKEOFF))
            else:
                down = max(-1.0, min(1.0, 0.8 * (tel.altitude_m - 6.0))) \
                    if math.isfinite(tel.altitude_m) else 0.0
                a = 0.3 * t + i
                await ap.apply(Setpoint(Mode.VELOCITY, 0.5 * math.cos(a), 0.5 * math.sin(a),
                                        down, 0.0))

    t0 = time.monotonic()
    while time.monotonic() - t0 < 90.0:  # take off
        await tick("takeoff", 0.0)
        if all(ap.telemetry().in_air and ap.telemetry().altitude_m > 4.0 for ap in aps):
            break
        await asyncio.sleep(0.1)
    airborne = sum(ap.telemetry().in_air for ap in aps)
    for _ in range(30):  # into offboard
        await tick("fly", time.monotonic() - t0)
        await asyncio.sleep(0.1)
    c0, s0, w0 = time.process_time(), _proc_cpu_s(sim_pid), time.monotonic()
    ticks = late = 0
    nxt = w0
    alt_err = []
    while time.monotonic() - w0 < seconds:
        nxt += 0.1
        await tick("fly", time.monotonic() - t0)
        ticks += 1
        alt_err.extend(abs(ap.telemetry().altitude_m - 6.0) for ap in aps)
        d = nxt - time.monotonic()
        if d < 0:
            late += 1
        await asyncio.sleep(max(0.0, d))
    wall = time.monotonic() - w0
    c1, s1 = time.process_time(), _proc_cpu_s(sim_pid)
    tel = [ap.telemetry() for ap in aps]
    out = {"vehicles": n, "airborne": airborne, "wall_s": round(wall, 2),
           "agent_cpu_per_vehicle_s": round((c1 - c0) / wall / n, 4),
           "sim_cpu_per_vehicle_s": round((s1 - s0) / wall / n, 4),
           "ticks": ticks, "late_ticks": late,
           "alt_err_med_m": round(sorted(alt_err)[len(alt_err) // 2], 3) if alt_err else None,
           "telemetry_ok": all(t.connected and t.in_air and t.healthy
                               and math.isfinite(t.altitude_m) for t in tel),
           "setpoints_per_tick": round(sum(ap.setpoints_sent for ap in aps) / max(1, n) /
                                       max(1, ticks + 30), 2)}
    for ap in aps:
        await ap.close()
    return out


def run_one(impl: str | None, n: int, seconds: float) -> dict[str, Any]:
    """One measurement in this process (a fresh one per implementation)."""
    import socket  # noqa: PLC0415

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    proc = ctx.Process(target=_sim_main, args=(port, n, stop), daemon=True)
    proc.start()
    try:
        assert proc.pid is not None
        out = asyncio.run(_fly(_load_impl(impl), port, n, seconds, proc.pid))
    finally:
        stop.set()
        proc.join(10)
        if proc.is_alive():
            proc.kill()
    out["impl"] = impl or "agent/autopilot.py"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=9, choices=(3, 9))
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--impl", action="append", default=[], help="another autopilot.py")
    ap.add_argument("--repeats", type=int, default=1, help="alternate the implementations")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # child: one run
    args = ap.parse_args(argv)
    if args.one is not None:
        print(json.dumps(run_one(args.one or None, args.vehicles, args.seconds)))
        return 0
    runs = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for _ in range(args.repeats):
        for impl in ["", *args.impl]:
            r = subprocess.run([sys.executable, __file__, "--one", impl, "--vehicles",
                                str(args.vehicles), "--seconds", str(args.seconds)],
                               capture_output=True, text=True, env=env, check=False)
            lines = [x for x in r.stdout.splitlines() if x.startswith("{")]
            runs.append(json.loads(lines[-1]) if lines else
                        {"impl": impl or "agent/autopilot.py", "error": r.stderr[-800:]})
    first = [r for r in runs if r.get("impl") == "agent/autopilot.py" and "error" not in r]
    ratio: dict[str, float] = {}
    if first:
        base = sum(r["agent_cpu_per_vehicle_s"] for r in first) / len(first)
        by_impl: dict[str, list[float]] = {}
        for r in runs:
            if "error" not in r:
                by_impl.setdefault(r["impl"], []).append(r["agent_cpu_per_vehicle_s"])
        if base > 0:  # mean over the repeats of each implementation
            ratio = {k: round(sum(v) / len(v) / base, 3) for k, v in by_impl.items()}
    doc = {"runs": runs, "agent_cpu_ratio_to_current": ratio,
           "load_avg_1min": round(os.getloadavg()[0], 2)}
    text = json.dumps(doc, indent=2)
    if args.json:
        args.json.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
