"""The vision engine in its own process: started, fed rendered frames, killed for real
(SIGKILL), restarted by the agent's pump, stopped; and the agent's control loop keeps its
rate while the worker is busy."""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from agent.shell import AgentShell
from agent.types import Setpoint, Telemetry
from agent.vision_link import VisionLink
from protocol.camera import Frame
from protocol.mission import Mission, load_mission
from protocol.transport import ZenohTransport
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World

#: generous: a spawned interpreter imports OpenCV/numba and warms up on a shared machine
START_S = 120.0


class HoverAutopilot:
    """A vehicle hovering at a known altitude: telemetry only, setpoints counted."""

    url = "test://hover"

    def __init__(self, altitude_m: float) -> None:
        self.altitude_m = altitude_m
        self.applied = 0

    def telemetry(self) -> Telemetry:
        return Telemetry(connected=True, healthy=True, in_air=True, altitude_m=self.altitude_m)

    async def connect(self, timeout_s: float = 30.0) -> None:
        return None

    async def apply(self, setpoint: Setpoint) -> None:
        self.applied += 1

    async def close(self) -> None:
        return None


class QueueCamera:
    """Hands out the frames put in ``frames`` (or, with ``repeat``, one frame forever under
    new stamps: a camera that always has a new frame)."""

    def __init__(self, repeat: Frame | None = None) -> None:
        self.frames: list[Frame] = []
        self.repeat = repeat
        self.taken = 0
        self._lock = threading.Lock()

    def latest(self) -> Frame | None:
        with self._lock:
            if self.repeat is not None:
                self.taken += 1
                f = self.repeat
                return Frame(f.vehicle_id, f.camera_id, f.stamp_us + 500_000 * self.taken,
                             f.image, f.K, f.roll_rad, f.pitch_rad, f.yaw_rad,
                             f.mount_pitch_deg)
            if not self.frames:
                return None
            self.taken += 1
            return self.frames.pop(0)

    def close(self) -> None:
        return None


def rendered_frame(m: Mission, vid: int, stamp_us: int) -> Frame:
    world = World(m.sim.world_seed)
    renderer = create_renderer(world, "auto")
    try:
        K = m.vehicles[0].camera.intrinsics()
        pos = np.array([3.0, -4.0, float(world.ground_height(3.0, -4.0)) + 20.0])
        cp, R = camera_pose_from_vehicle(pos, 0.02, -0.01, 0.3, 90.0)
        return Frame(vid, 0, stamp_us, renderer.render(cp, R, K, 320, 240), K, 0.02, -0.01,
                     0.3, 90.0)
    finally:
        renderer.close()


def step_until(link: VisionLink, cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        link.step(wait_s=0.05)
        if cond():
            return True
    return cond()


def test_worker_started_fed_killed_restarted_stopped(
        zenoh_pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    m = load_mission("triangle3")
    ta, _ = zenoh_pair
    cam = QueueCamera()
    shell = AgentShell(m, 0, ta, HoverAutopilot(20.0), cam)
    link = VisionLink(shell.vision_port(), shell.vision_executor)
    link.start()
    try:
        assert step_until(link, lambda: link.up, START_S), "worker never became ready"
        pid = link.executor.pid
        assert pid is not None and pid != os.getpid()
        frame = rendered_frame(m, 0, 1_000_000)
        cam.frames.append(frame)
        assert step_until(link, lambda: shell.vision_stats["frames"] == 1, 30.0)
        st = shell.vision_stats
        assert st["sent"] == 1, st  # airborne, features found, budget available
        cpu = shell.cpu.snapshot()
        assert cpu["extract"] > 0 and cpu["encode"] > 0, cpu

        os.kill(pid, signal.SIGKILL)  # a real crash
        assert step_until(link, lambda: shell.vision_stats.get("worker_restarts") == 1, 10.0)
        assert not link.up  # the agent holds while the new worker warms up
        cam.frames.append(frame)  # a frame that arrives meanwhile waits in the slot
        link.step()
        assert shell.vision_stats["frames"] == 1
        assert step_until(link, lambda: link.up, START_S), "restarted worker not ready"
        assert link.executor.pid not in (None, pid)
        assert link.executor.restarts == 1
        assert step_until(link, lambda: shell.vision_stats["frames"] == 2, 30.0)
        new_pid = link.executor.pid
    finally:
        link.stop()
    assert link.executor.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(new_pid, 0)  # type: ignore[arg-type]


def test_control_loop_keeps_its_rate_while_the_worker_is_busy(
        zenoh_pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    """A camera with a new frame at every look keeps the worker extracting without pause;
    meanwhile the asyncio control loop (10 Hz) runs its ticks on time: counted by the
    shell, against the shell's own clock."""
    m = load_mission("triangle3")
    ta, _ = zenoh_pair
    cam = QueueCamera(repeat=rendered_frame(m, 0, 1_000_000))
    auto = HoverAutopilot(20.0)
    shell = AgentShell(m, 0, ta, auto, cam)

    async def run() -> None:
        task = asyncio.create_task(shell.run())
        # wait (by counters) for the worker to be up and through 10 frames, then count
        while shell.vision_stats["frames"] < 10 and not task.done():
            await asyncio.sleep(0.1)
        frames0, ticks0, late0, t0 = (shell.vision_stats["frames"], shell.ticks,
                                      shell.ticks_late, shell.now())
        cpu0 = shell.cpu.snapshot()
        while shell.vision_stats["frames"] < frames0 + 20 and not task.done():
            await asyncio.sleep(0.1)
        frames1, ticks1, late1, t1 = (shell.vision_stats["frames"], shell.ticks,
                                      shell.ticks_late, shell.now())
        cpu1 = shell.cpu.snapshot()
        shell.stop()
        assert await task == 0
        assert frames1 - frames0 >= 20
        expected = (t1 - t0) * m.flight.control_rate_hz
        # every tick ran (none dropped), and nearly all started within one period
        assert ticks1 - ticks0 >= 0.9 * expected - 1, (ticks1 - ticks0, expected)
        assert late1 - late0 <= 0.1 * (ticks1 - ticks0) + 1, (late1 - late0, ticks1 - ticks0)
        # the compute ran in the worker: the pump thread spent a small fraction of it
        worker = sum(cpu1.get(k, 0.0) - cpu0.get(k, 0.0) for k in ("extract", "encode"))
        pump = cpu1.get("vision_pump", 0.0) - cpu0.get("vision_pump", 0.0)
        assert worker > 0 and pump < 0.25 * worker, (pump, worker)

    asyncio.run(run())
    assert shell.vision_stats.get("worker_restarts", 0) == 0
