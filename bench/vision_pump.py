"""Vision pump CPU benchmark: the agent's vision thread (``agent.vision_link.VisionLink`` with
its worker process) fed as in flight, event-driven against the 50 Hz polling it replaced, in
the same run.

One agent of ``triangle3`` hovering at its flight altitude, two real Zenoh sessions on
loopback: its camera delivers a rendered frame at the camera rate (2 Hz), each of its two
neighbours publishes a feature frame at 2 Hz (a real feature frame of the rendered view,
re-sent under the neighbour's sender id), the worker extracts, encodes, matches and
estimates. Reported per mode: CPU seconds per second of the pump thread (its whole loop,
``time.thread_time``), of the worker process, and the number of pump passes per second.
The polling mode is the same pump with a camera that cannot notify (``idle_wait_s`` =
``POLL_WAIT_S``, as before).

    .venv/bin/python bench/vision_pump.py [--seconds 20] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import psutil

from agent.shell import AgentShell
from agent.types import Telemetry
from agent.vision_link import VisionLink
from protocol.camera import Frame
from protocol.feature_frame import FeatureFrame
from protocol.mission import load_mission
from protocol.transport import ZenohTransport
from protocol.zenoh_config import ZenohSettings
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World


class _Hover:
    url = "bench://hover"

    def telemetry(self) -> Telemetry:
        return Telemetry(connected=True, healthy=True, in_air=True, altitude_m=20.0)


class _Camera:
    """Frames handed in by the feeder (a camera that cannot notify: the pump polls)."""

    def __init__(self) -> None:
        self._frame: Frame | None = None
        self._lock = threading.Lock()
        self._listener: Callable[[], None] | None = None

    def put(self, f: Frame) -> None:
        with self._lock:
            self._frame = f
        if self._listener is not None:
            self._listener()

    def latest(self) -> Frame | None:
        with self._lock:
            f, self._frame = self._frame, None
            return f

    def close(self) -> None:
        return None


class _NotifyingCamera(_Camera):
    """The same camera telling the pump of each new frame (as ``ZenohCamera`` does)."""

    def set_listener(self, fn: Callable[[], None] | None) -> None:
        self._listener = fn


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _frame(m: Any, stamp_us: int) -> Frame:
    world = World(m.sim.world_seed)
    renderer = create_renderer(world, "auto")
    try:
        K = m.vehicles[0].camera.intrinsics()
        pos = np.array([3.0, -4.0, float(world.ground_height(3.0, -4.0)) + 20.0])
        cp, R = camera_pose_from_vehicle(pos, 0.02, -0.01, 0.3, 90.0)
        return Frame(0, 0, stamp_us, renderer.render(cp, R, K, 320, 240), K, 0.02, -0.01,
                     0.3, 90.0)
    finally:
        renderer.close()


def run_mode(notify: bool, seconds: float) -> dict[str, float]:
    """One pump fed for ``seconds`` (after its worker is ready): CPU figures."""
    m = load_mission("triangle3")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    ta = ZenohTransport(ZenohSettings(listen=(ep,)))
    tb = ZenohTransport(ZenohSettings(connect=(ep,)), seed=3)
    cam: _Camera = _NotifyingCamera() if notify else _Camera()
    shell = AgentShell(m, 0, ta, _Hover(), cam)
    link = VisionLink(shell.vision_port(), shell.vision_executor)
    base = _frame(m, 1_000_000)
    stop = threading.Event()
    passes = [0]
    cpu_pump = [0.0]

    def pump() -> None:
        t0 = time.thread_time()
        while not stop.is_set():
            link.step(wait_s=link.idle_wait_s)
            passes[0] += 1
        cpu_pump[0] = time.thread_time() - t0

    try:
        link.warm_up()
        # one real feature frame of this view, to be re-sent as each neighbour's
        got: list[bytes] = []
        sub = tb.subscribe(shell.keys.features(0), maxsize=4)
        cam.put(base)
        deadline = time.monotonic() + 60
        while not got and time.monotonic() < deadline:
            link.step(wait_s=0.05)
            got = [r.payload for r in sub.drain()]
        payload = got[-1]
        fr = FeatureFrame.decode(payload)
        nb = {j: replace(fr, sender=j) for j in (1, 2)}
        proc = psutil.Process(link.executor.pid)
        th = threading.Thread(target=pump, daemon=True)
        w0 = proc.cpu_times()
        t_start = time.monotonic()
        passes[0] = 0
        th.start()
        k = 0
        while time.monotonic() - t_start < seconds:
            k += 1
            stamp = 1_000_000 + 500_000 * k
            cam.put(Frame(0, 0, stamp, base.image, base.K, base.roll_rad, base.pitch_rad,
                          base.yaw_rad, base.mount_pitch_deg))
            for j, f in nb.items():
                tb.publish(shell.keys.features(j), replace(f, stamp_us=stamp).encode())
            time.sleep(max(0.0, t_start + 0.5 * k - time.monotonic()))
        stop.set()
        link.wake()
        th.join(5.0)
        wall = time.monotonic() - t_start
        w1 = proc.cpu_times()
        worker = (w1.user + w1.system) - (w0.user + w0.system)
        st = shell.vision_stats
        return {"seconds": round(wall, 2),
                "pump_cpu_s_per_s": round(cpu_pump[0] / wall, 4),
                "worker_cpu_s_per_s": round(worker / wall, 4),
                "pump_passes_per_s": round(passes[0] / wall, 1),
                "frames": st["frames"], "fixes": st["fixes"], "received": st["received"]}
    finally:
        link.stop()
        tb.close()
        ta.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    out: dict[str, Any] = {"load_avg_before": os.getloadavg()}
    for name, notify in (("event_driven", True), ("polling_50hz", False),
                         ("event_driven_again", True)):
        out[name] = run_mode(notify, args.seconds)
        print(name, out[name], flush=True)
    out["load_avg_after"] = os.getloadavg()
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
