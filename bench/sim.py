"""Simulator benchmark: CPU per simulated second and real-time factor for 3 and 9 vehicles,
render time per backend, and feature counts of the rendered world.

    python bench/sim.py --json OUT.json [--quick]

JSON: {"vehicles": {"3": {"cpu_s_per_sim_s", "rtf", ...}, "9": {...}},
       "render_ms": {BACKEND: ms}, "features": {VIEW: {"sift", "orb"}}, ...}

Vehicle runs are the real simulator (200 Hz physics, PX4 logic and MAVLink telemetry for
every vehicle, 2 Hz 320x240 cameras rendered in the worker process and published over Zenoh
to a subscriber in another process), flying: each vehicle is armed and taken off through
its MAVLink command handler first (3 vehicles: triangle3, downward cameras at 20 m;
9 vehicles: grid9, forward cameras at 40 m). CPU = simulator process + render worker.
Targets: 9 vehicles under 1 CPU core in total; 300+ SIFT features per view. Peers in the
same run: 9 vehicles with two render workers, and at speed 0.5 (CPU per simulated second
with every frame delivered when the machine is too busy for real time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mav

from protocol.mission import CameraConfig, load_mission
from protocol.zenoh_config import ZenohSettings
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base
from sim_bridge.world import World

CAMERA_HZ = 2.0

SUBSCRIBER = textwrap.dedent("""
    import sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("connect/endpoints", '["%s"]')
    count = [0, 0]
    def on(s):
        count[0] += 1
        count[1] += len(s.payload.to_bytes())
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber("%s", on)
        print("ready", flush=True)
        while sys.stdin.readline().strip() == "count":
            print(count[0], flush=True)
""")


def _free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _subscriber_count(sub: subprocess.Popen[str]) -> int:
    """Samples the subscriber process has received so far."""
    assert sub.stdin is not None and sub.stdout is not None
    sub.stdin.write("count\n")
    sub.stdin.flush()
    return int(sub.stdout.readline())


def _take_off(sim: Simulator, altitude_m: float) -> None:
    """Arm and take off every vehicle through its MAVLink handlers (no wall clock)."""
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    sim.advance(0.1, poll=False)  # first sensor readings
    for px in sim.vehicles:
        sid = px.sysid
        px.handle(enc.param_set_encode(sid, 1, b"MIS_TAKEOFF_ALT", altitude_m,
                                       mav.MAV_PARAM_TYPE_REAL32), sim.t)
        px.handle(enc.command_long_encode(sid, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0,
                                          0, 0, 0, 0), sim.t)
        nan = float("nan")
        px.handle(enc.command_long_encode(sid, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, nan, 0, 0, nan,
                                          nan, nan, nan), sim.t)
    for _ in range(int(altitude_m / 1.5 + 15)):
        sim.advance(1.0, poll=False)
        if np.all(sim.agl_m > altitude_m - 1.5):
            break


def bench_vehicles(mission_name: str, seconds: float, workers: int = 1,
                   speed: float = 1.0) -> dict[str, Any]:
    """The simulator flying ``mission_name`` for ``seconds``: CPU, real-time factor, frames."""
    mission = load_mission(mission_name)
    # the benchmark's configuration: 2 Hz cameras whatever the mission file says today
    mission = replace(mission, vehicles=tuple(
        replace(v, camera=replace(v.camera, rate_hz=CAMERA_HZ)) for v in mission.vehicles))
    zport = _free_tcp_port()
    key = f"swarmsight/{mission.fleet}/@v1/sim/uav/*/camera/*"
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER % (f"tcp/127.0.0.1:{zport}", key)],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert sub.stdin is not None and sub.stdout is not None
    opts = SimOptions(render="worker", render_workers=workers, speed_factor=speed,
                      port_base=find_free_port_base(mission.n),
                      zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{zport}",)))
    with Simulator(mission, opts) as sim:
        assert sub.stdout.readline().strip() == "ready"
        if not sim.wait_render_ready(180):
            raise RuntimeError("render worker did not start")
        _take_off(sim, mission.flight.altitude_m)
        airborne = float(np.mean(sim.agl_m))
        time.sleep(1.0)  # let the subscriber connect
        for _ in range(200):  # deliver the frames queued while taking off
            sim.poll_io()
            if sim.render_backlog() == 0:
                break
            time.sleep(0.05)
        sub_base = _subscriber_count(sub)
        cpu0, w0 = time.process_time(), sim.render_worker_cpu_s()
        frames0 = sim.counters["frames"]
        over0 = sim.counters.get("render_overrun", 0)
        run = sim.run(duration_s=seconds)
        cpu_main = time.process_time() - cpu0
        cpu_worker = sim.render_worker_cpu_s() - w0
        frames = sim.counters["frames"] - frames0
        summ = sim.summary()
        sim_s = run["sim_s"]
        rtf = run["rtf"]
        backend = sim.render_backend
        overruns = sim.counters.get("render_overrun", 0) - over0
        time.sleep(0.5)
    got = _subscriber_count(sub) - sub_base
    sub.stdin.write("quit\n")
    sub.stdin.flush()
    sub.wait(10)
    tx = sum(m["tx_bytes"] for m in summ["mavlink"])
    return {
        "cpu_s_per_sim_s": round((cpu_main + cpu_worker) / sim_s, 4),
        "rtf": round(rtf, 4),
        "cpu_main_s_per_sim_s": round(cpu_main / sim_s, 4),
        "cpu_render_worker_s_per_sim_s": round(cpu_worker / sim_s, 4),
        "sim_s": round(sim_s, 2), "frames_rendered": frames,
        "frames_expected": int(round(sim_s * sum(v.camera.rate_hz for v in mission.vehicles))),
        "frames_received_by_subscriber": got, "render_overruns": overruns,
        "render_backend": backend, "render_workers": workers, "speed_factor": speed,
        "mean_agl_m": round(airborne, 2),
        "mavlink_tx_bytes_per_s": int(tx / max(sim.t, 1e-9)),
        "camera": f"{mission.vehicles[0].camera.mount} {mission.vehicles[0].camera.width}x"
                  f"{mission.vehicles[0].camera.height} @ {mission.vehicles[0].camera.rate_hz} Hz",
    }


Pose = tuple[np.ndarray, np.ndarray]  # camera centre (ENU, m), R_world_cam


def _views(world: World, n: int) -> dict[str, list[Pose]]:
    """``n`` random downward (20 m) and forward (40 m) camera poses over the world."""
    rng = np.random.default_rng(7)
    out: dict[str, list[Pose]] = {"down_20m": [], "forward_40m": []}
    for _ in range(n):
        x, y = rng.uniform(-500, 500, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        for name, alt, mount in (("down_20m", 20.0, 90.0), ("forward_40m", 40.0, 0.0)):
            pos = np.array([x, y, world.ground_height(x, y) + alt])
            out[name].append(camera_pose_from_vehicle(pos, 0.0, 0.0, yaw, mount))
    return out


def bench_render(world: World, views: dict[str, list[Pose]], repeats: int
                 ) -> tuple[dict[str, float], dict[str, Any], dict[str, dict[str, Any]]]:
    """Render time per backend (ms per 320x240 view) and SIFT/ORB counts of the views."""
    K = CameraConfig().intrinsics()
    ms: dict[str, float] = {}
    cpu_ms: dict[str, float] = {}
    per_view: dict[str, dict[str, float | str]] = {}
    images: dict[tuple[str, str], list[np.ndarray]] = {}
    for backend in ("gl", "cv"):
        try:
            r = create_renderer(world, backend)
        except Exception as exc:
            ms[backend] = float("nan")
            per_view[backend] = {"error": str(exc)[:200]}
            continue
        per_view[backend] = {}
        tot_wall = tot_cpu = 0.0
        count = 0
        for name, poses in views.items():
            r.render(poses[0][0], poses[0][1], K, 320, 240)  # warm-up
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(repeats):
                for c, R in poses:
                    img = r.render(c, R, K, 320, 240)
            wall = time.perf_counter() - w0
            cpu = time.process_time() - c0
            k = repeats * len(poses)
            per_view[backend][name] = round(1000 * wall / k, 2)
            tot_wall += wall
            tot_cpu += cpu
            count += k
            images[(backend, name)] = [r.render(c, R, K, 320, 240) for c, R in poses]
            del img
        ms[backend] = round(1000 * tot_wall / count, 2)
        cpu_ms[backend] = round(1000 * tot_cpu / count, 2)
        r.close()
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]
    orb = cv2.ORB_create(nfeatures=5000)  # type: ignore[attr-defined]
    feats: dict[str, dict[str, Any]] = {}
    backend = "gl" if ("gl", "down_20m") in images else "cv"
    for name in views:
        s = [len(sift.detect(img)) for img in images[(backend, name)]]
        o = [len(orb.detect(img)) for img in images[(backend, name)]]
        feats[name] = {"sift": int(np.mean(s)), "orb": int(np.mean(o)), "sift_min": int(min(s)),
                       "orb_min": int(min(o)), "views": len(s), "backend": backend}
    return ms, {"cpu_ms": cpu_ms, "per_view_ms": per_view}, feats


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output JSON file")
    ap.add_argument("--quick", action="store_true", help="short runs (CI)")
    args = ap.parse_args(argv)
    seconds = 8.0 if args.quick else 30.0
    t0 = time.time()
    world = World(1)
    views = _views(world, 3 if args.quick else 8)
    render_ms, render_extra, features = bench_render(world, views, 2 if args.quick else 5)
    vehicles = {"3": bench_vehicles("triangle3", seconds), "9": bench_vehicles("grid9", seconds)}
    v3, v9 = vehicles["3"], vehicles["9"]
    v9w2 = bench_vehicles("grid9", seconds, workers=2)
    v9half = bench_vehicles("grid9", seconds, speed=0.5)
    result = {
        "vehicles": vehicles,
        "vehicles_9_two_render_workers": v9w2,
        "vehicles_9_speed_0.5": v9half,
        "render_ms": render_ms,
        "features": features,
        "render": render_extra,
        "ratios": {
            "cpu_9_over_3": round(v9["cpu_s_per_sim_s"] / v3["cpu_s_per_sim_s"], 3),
            "render_cv_over_gl": round(render_ms.get("cv", np.nan) / render_ms.get("gl", np.nan),
                                       3),
        },
        "targets": {
            "9_vehicles_under_1_core": v9["cpu_s_per_sim_s"] < 1.0,
            "sift_300_per_view": all(f["sift_min"] >= 300 for f in features.values()),
        },
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_1m": round(os.getloadavg()[0], 2)},
        "quick": args.quick, "bench_wall_s": round(time.time() - t0, 1),
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
