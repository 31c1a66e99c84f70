"""Unmodified MAVSDK 4.x code flies the simulated PX4 vehicles (real time, real UDP).

The flows follow MAVSDK's own examples (takeoff_and_land, offboard_velocity_ned,
offboard_velocity_body): connect, wait for health, arm, take off, offboard velocity in NED
and in body frame, offboard stop, land, (auto-)disarm. Ground truth checks the motion.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time

import mavsdk
import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from protocol.mission import load_mission
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base
from sim_bridge.truth import read_truth

SPEED = 2.0  # simulated seconds per wall second (MAVSDK's timing rules still hold)


@pytest.fixture(scope="module", autouse=True)
def _quiet_mavsdk():
    mavsdk.log_subscribe(lambda level, msg, file, line: True)  # swallow MAVSDK's log lines
    yield


@pytest.fixture()
def running_sim(tmp_path):
    base = find_free_port_base(3)
    sim = Simulator(load_mission("triangle3"),
                    SimOptions(render="off", port_base=base, speed_factor=SPEED,
                               out_dir=tmp_path))
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), daemon=True)
    th.start()
    try:
        yield sim, base, tmp_path
    finally:
        stop.set()
        th.join(10)
        sim.close()


async def _until(agen, pred, timeout_s: float):
    async def first():
        async for item in agen:
            if pred(item):
                return item
        return None

    return await asyncio.wait_for(first(), timeout_s)


async def _sleep_sim(sim: Simulator, seconds: float) -> None:
    """Wait until ``seconds`` of *simulated* time have passed (distances flown then depend
    on the simulation, not on how loaded the machine is)."""
    t0 = sim.t
    deadline = time.monotonic() + 10.0 * seconds / SPEED + 10.0  # a ceiling, never the wait
    while sim.t < t0 + seconds:
        if time.monotonic() > deadline:
            raise TimeoutError(f"simulation stalled at t={sim.t:.2f} s")
        await asyncio.sleep(0.01)


def test_mavsdk_examples_flow(running_sim) -> None:
    sim, base, out = running_sim
    log: dict[str, object] = {}

    async def flight() -> None:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as m:
            await m.add_any_connection(f"udpin://0.0.0.0:{base}")
            system = await m.first_autopilot(10.0)
            assert system is not None
            action, tel, off = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)

            health = await _until(tel.subscribe_health(), lambda h: h.is_local_position_ok
                                  and h.is_home_position_ok and h.is_armable, 10)
            log["health"] = health
            await action.set_takeoff_altitude(4.0)
            log["takeoff_alt"] = await action.get_takeoff_altitude()
            await action.arm()
            await _until(tel.subscribe_armed(), bool, 5)
            await action.takeoff()
            await _until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 3.7, 20)
            log["in_air"] = await _until(tel.subscribe_in_air(), lambda x: True, 3)
            dist = await _until(tel.subscribe_distance_sensor(), lambda d: True, 3)
            log["distance_m"] = dist.current_distance_m
            mode = await _until(tel.subscribe_flight_mode(), lambda f: f.name == "HOLD", 10)
            log["after_takeoff"] = mode.name

            # offboard, velocity in NED (offboard_velocity_ned.py)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.start()
            log["offboard_active"] = await off.is_active()
            p0 = sim.truth_positions_enu()[0].copy()
            await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 90.0))  # north, face east
            await _sleep_sim(sim, 4.0)
            log["ned_move"] = sim.truth_positions_enu()[0] - p0
            att = await _until(tel.subscribe_attitude_euler(), lambda a: True, 3)
            log["yaw_deg"] = att.yaw_deg

            # offboard, velocity in body frame (offboard_velocity_body.py): forward = east
            p1 = sim.truth_positions_enu()[0].copy()
            await off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            await _sleep_sim(sim, 4.0)
            log["body_move"] = sim.truth_positions_enu()[0] - p1
            await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
            await _sleep_sim(sim, 1.0)
            await off.stop()
            mode = await _until(tel.subscribe_flight_mode(), lambda f: True, 3)
            log["after_stop"] = mode.name

            await action.land()
            await _until(tel.subscribe_in_air(), lambda x: not x, 30)
            await _until(tel.subscribe_armed(), lambda a: not a, 15)
            log["landed"] = True


    asyncio.run(asyncio.wait_for(flight(), 120))

    h = log["health"]
    # PX4 on VIO without compass or GPS: local position ok, no global position, no mag
    assert h.is_gyrometer_calibration_ok and h.is_local_position_ok
    assert not h.is_global_position_ok and not h.is_magnetometer_calibration_ok
    assert log["takeoff_alt"] == pytest.approx(4.0)
    assert log["in_air"] is True
    assert log["distance_m"] == pytest.approx(4.0, abs=1.0)
    assert log["after_takeoff"] == "HOLD"
    assert log["offboard_active"] is True
    ned = log["ned_move"]
    assert ned[1] > 2.8 and abs(ned[0]) < 0.6  # north in ENU is +y
    assert abs(((log["yaw_deg"] - 90.0) + 180) % 360 - 180) < 10.0
    body = log["body_move"]
    assert body[0] > 2.8 and abs(body[1]) < 0.8  # forward while facing east = +x ENU
    assert log["after_stop"] == "HOLD"
    assert log["landed"]
    # the flight is in the ground-truth record, in order
    sim.recorder.flush()

    tr = read_truth(out / "truth.jsonl")
    seq = [(e["event"], e.get("mode", e.get("reason"))) for e in tr.events
           if e.get("vehicle") == 0]
    assert seq[:4] == [("armed", None), ("mode", "TAKEOFF"), ("mode", "HOLD"),
                       ("mode", "OFFBOARD")]
    assert ("disarmed", "landed") in seq
    assert tr.pos_enu[:, 0, 2].max() - tr.pos_enu[0, 0, 2] > 3.7
    assert sim.counters.get("event:ground_collision", 0) == 0
    assert math.isfinite(sim.achieved_rtf) and sim.achieved_rtf > 0.5 * SPEED
    # other vehicles sat still on the ground the whole time
    assert np.allclose(sim.truth_positions_enu()[1:, :2], [[12, 8], [16, 8]], atol=1e-6)
