"""The MAVSDK 4.x autopilot adapter against the simulated PX4 vehicle (real MAVLink over
UDP, unmodified MAVSDK): connect, health, arm + takeoff, body-frame velocity with altitude
hold, land. Only attitude, velocity and altitude telemetry is read."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from agent.autopilot import MavsdkAutopilot
from agent.types import Mode, Setpoint, Telemetry
from protocol.mission import load_mission
from sim_bridge.simulator import SimOptions, Simulator


def test_takeoff_body_velocity_and_land() -> None:
    m = load_mission("triangle3")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = Simulator(m, SimOptions(render="off", port_base=port))
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), daemon=True)
    th.start()
    log: list[str] = []

    async def fly() -> dict:
        ap = MavsdkAutopilot(f"udpin://0.0.0.0:{port}", log=log.append)
        out: dict = {}
        try:
            await ap.connect(60)  # an upper bound: a cold first run compiles the sim first
            for _ in range(50):
                if ap.telemetry().healthy:
                    break
                await asyncio.sleep(0.1)
            out["healthy"] = ap.telemetry().healthy
            t0 = time.monotonic()
            while time.monotonic() - t0 < 20:
                await ap.apply(Setpoint(Mode.TAKEOFF))
                tel = ap.telemetry()
                if tel.in_air and tel.altitude_m > 2.0:
                    break
                await asyncio.sleep(0.1)
            out["airborne"] = ap.telemetry().in_air
            p0 = sim.truth_positions_enu()[0].copy()
            yaw0 = ap.telemetry().yaw_rad
            sent0, applied = ap.setpoints_sent, 0
            stamps: list[int] = []
            t_start = sim.t  # simulated time: the test's length does not depend on load
            while sim.t < t_start + 6.0:
                tel = ap.telemetry()
                stamps.append(tel.stamp_us)
                down = max(-2.0, min(2.0, 0.8 * (tel.altitude_m - 6.0)))
                await ap.apply(Setpoint(Mode.VELOCITY, 0.0, 1.0, down, 0.0))  # 1 m/s right
                applied += 1
                await asyncio.sleep(0.1)
            out["tel"] = ap.telemetry()
            out["moved"] = sim.truth_positions_enu()[0] - p0
            out["yaw0"] = yaw0
            out["stamps_flying"] = stamps
            # the caller sets the stream's rate (the agent's 10 Hz loop): every velocity
            # setpoint it applies must go out as one MAVLink setpoint
            out["sent_per_apply"] = (ap.setpoints_sent - sent0) / max(applied, 1)
            out["offboard_starts_before_cut"] = sum("offboard started" in x for x in log)
            # MAVLink to vehicle 0 cut from now until MAVSDK reports the loss (its timeout is
            # on the wall clock, the sim's on simulated time: a cut of fixed length could end
            # before a loaded machine's MAVSDK notices), then restored: PX4 holds, the adapter
            # must see the loss and re-enter offboard when the link returns. Keep commanding.
            sim.apply_fault({"kind": "cut_link", "vehicle": 0, "camera": 0})
            states = []
            cut_stamps: list[int] = []

            async def command_until(done: Callable[[Telemetry], bool], wall_s: float) -> None:
                t0 = time.monotonic()
                while time.monotonic() - t0 < wall_s:
                    tel = ap.telemetry()
                    states.append(tel.connected)
                    cut_stamps.append(tel.stamp_us)
                    if done(tel):
                        return
                    down = max(-2.0, min(2.0, 0.8 * (tel.altitude_m - 6.0)))
                    await ap.apply(Setpoint(Mode.VELOCITY, 0.5, 0.0, down, 0.0))
                    await asyncio.sleep(0.1)

            await command_until(lambda tel: not tel.connected, 30.0)
            out["stamps_cut"] = list(cut_stamps)
            sim.apply_fault({"kind": "restore_link", "vehicle": 0, "camera": 0})
            await command_until(lambda tel: tel.connected, 30.0)
            t_back = sim.t
            await command_until(lambda tel: sim.t > t_back + 3.0, 30.0)
            out["offboard_starts"] = sum("offboard started" in x for x in log)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 30:
                await ap.apply(Setpoint(Mode.LAND))
                await asyncio.sleep(0.2)
                if not ap.telemetry().in_air:
                    break
            out["landed"] = not ap.telemetry().in_air
            out["states"] = states
            out["errors"] = dict(ap.errors)
        finally:
            await ap.close()
        return out

    try:
        out = asyncio.run(fly())
    finally:
        stop.set()
        th.join(5)
        sim.close()
    assert out["healthy"] and out["airborne"] and out["landed"], (out, log)
    assert out["sent_per_apply"] == 1.0
    assert out["offboard_starts_before_cut"] == 1, log  # the stream never starved offboard
    assert not all(out["states"]) and out["states"][-1], "link loss not seen or not recovered"
    assert any("lost" in x for x in log) and any("reconnected" in x for x in log), log
    assert out["offboard_starts"] == 2, log
    # the attitude's own stamp (agent.link_watch): it advances while the link carries
    # telemetry, and freezes as soon as the link is cut, long before MAVSDK's declaration
    flying = out["stamps_flying"]
    assert all(flying) and len(set(flying)) >= 0.8 * len(flying), flying
    assert flying == sorted(flying)
    cut = out["stamps_cut"]
    assert len(cut) >= 15 and len(set(cut[-10:])) == 1, cut  # MAVSDK takes 3 s to notice
    assert abs(out["tel"].altitude_m - 6.0) < 1.5
    # 'right' in the body frame: east-north direction (yaw measured from north to east)
    true_yaw = float(sim.state.att[0, 2])
    right_enu = np.array([math.cos(true_yaw), -math.sin(true_yaw)])  # (east, north)
    moved = out["moved"][:2]
    assert float(moved @ right_enu) > 3.0, moved
    assert abs(float(moved @ np.array([right_enu[1], -right_enu[0]]))) < 1.5
