"""Issue 19 in the simulator: each vehicle's local frame turned by its own frame yaw
(consistently on everything PX4 reports, undone on every setpoint), random spawn headings,
and each vehicle computer's own clock (frame stamps, the clock message, clock steps).

The simulator is stepped with ``advance`` and MAVLink messages are handed to the vehicles
directly (no sockets): deterministic and fast."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from protocol.camera import decode_clock, decode_vehicle_clock, encode_clock
from protocol.geometry import wrap_pi
from protocol.mission import load_mission
from sim_bridge import px4
from sim_bridge.frames import arbitrary_settings, from_record, parse_clock_step, resolve
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base

FRAME_DEG = (90.0, -135.0, 20.0)
SPAWN_DEG = (10.0, 170.0, -60.0)


class _Capture:
    def __init__(self) -> None:
        self.data = b""

    def write(self, buf: bytes) -> None:
        self.data += bytes(buf)


def _sent(px: px4.Px4Vehicle, mid: int) -> mav.MAVLink_message:
    """The message ``mid`` vehicle ``px`` would stream now (encoded and parsed back)."""
    cap = _Capture()
    px.send_message(mid, mav.MAVLink(cap, srcSystem=px.sysid, srcComponent=1))
    msgs = mav.MAVLink(None).parse_buffer(cap.data)
    assert msgs
    return msgs[0]


_GCS = mav.MAVLink(None, srcSystem=255, srcComponent=190)


def _cmd(sim: Simulator, i: int, command: int, *p: float) -> None:
    q = list(p) + [0.0] * (7 - len(p))
    sim.vehicles[i].handle(_GCS.command_long_encode(i + 1, 1, command, 0, *q), sim.t)


def _setpoint(sim: Simulator, i: int, frame: int, mask: int, v: tuple[float, float, float],
              yaw: float = 0.0, p: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    msg = _GCS.set_position_target_local_ned_encode(0, i + 1, 1, frame, mask, *p, *v,
                                                    0, 0, 0, yaw, 0)
    sim.vehicles[i].handle(msg, sim.t)


VEL_YAW = 0b0000_1001_1100_0111  # velocity + yaw
VEL_YAWRATE = 0b0000_0101_1100_0111  # velocity + yaw rate
POS_YAW = 0b0000_1001_1111_1000


@pytest.fixture()
def sim():
    m = load_mission("triangle3")
    m = replace(m, sim=replace(m.sim, frame_yaw=FRAME_DEG, spawn_yaw=SPAWN_DEG,
                               heading_bias_deg=0.0, attitude_noise_deg=0.0,
                               velocity_noise_mps=0.0, gcs_mavlink=None))
    s = Simulator(m, SimOptions(render="off", port_base=find_free_port_base(3)))
    try:
        s.advance(1.0, poll=False)
        yield s
    finally:
        s.close()


def _fly(sim: Simulator, i: int, seconds: float, send) -> None:  # type: ignore[no-untyped-def]
    for _ in range(int(seconds / 0.05)):
        send()
        sim.advance(0.05, poll=False)


def _takeoff(sim: Simulator, i: int) -> None:
    _cmd(sim, i, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    nan = float("nan")
    _cmd(sim, i, mav.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan)
    sim.advance(5.0, poll=False)
    assert sim.vehicles[i].mode == px4.HOLD and not sim.state.on_ground[i]


def test_spawn_headings_and_reported_heading_in_the_local_frame(sim: Simulator) -> None:
    true = np.degrees(sim.state.att[:, 2])
    assert np.allclose(wrap_pi(np.radians(true - SPAWN_DEG)), 0, atol=1e-3)
    for i in range(3):
        want = math.radians(SPAWN_DEG[i] - FRAME_DEG[i])
        px = sim.vehicles[i]
        att = _sent(px, mav.MAVLINK_MSG_ID_ATTITUDE)
        assert abs(wrap_pi(att.yaw - want)) < 1e-3
        q = _sent(px, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
        yaw_q = math.atan2(2 * (q.q1 * q.q4 + q.q2 * q.q3), 1 - 2 * (q.q3 ** 2 + q.q4 ** 2))
        assert abs(wrap_pi(yaw_q - want)) < 1e-3
        gp = _sent(px, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
        assert abs(wrap_pi(math.radians(gp.hdg / 100) - want)) < 1e-3
    # the truth record has the true headings and the frames in its header
    assert sim.frames.record()["frame_yaw_deg"] == list(FRAME_DEG)


@pytest.mark.parametrize("i", [0, 1])
def test_local_velocity_and_yaw_setpoints_are_read_in_the_turned_frame(sim: Simulator,
                                                                        i: int) -> None:
    """1 m/s "north" with yaw 0 in the vehicle's local frame flies along its frame's x axis
    in truth (true bearing = frame yaw) and faces it; everything reported agrees."""
    _takeoff(sim, i)
    _setpoint(sim, i, mav.MAV_FRAME_LOCAL_NED, VEL_YAW, (0.0, 0.0, 0.0))
    _cmd(sim, i, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    assert sim.vehicles[i].mode == px4.OFFBOARD
    _fly(sim, i, 4.0, lambda: _setpoint(sim, i, mav.MAV_FRAME_LOCAL_NED, VEL_YAW,
                                         (0.0, 0.0, 0.0)))
    p0 = sim.truth_positions_enu()[i].copy()
    _fly(sim, i, 6.0, lambda: _setpoint(sim, i, mav.MAV_FRAME_LOCAL_NED, VEL_YAW,
                                         (1.0, 0.0, 0.0)))
    d = sim.truth_positions_enu()[i] - p0  # ENU
    psi = math.radians(FRAME_DEG[i])
    bearing = math.atan2(d[0], d[1])  # from north, clockwise
    assert np.hypot(d[0], d[1]) > 4.0
    assert abs(wrap_pi(bearing - psi)) < math.radians(5)
    assert abs(wrap_pi(sim.state.att[i, 2] - psi)) < math.radians(3)  # facing it in truth
    px = sim.vehicles[i]
    lp = _sent(px, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    assert lp.vx == pytest.approx(1.0, abs=0.1) and abs(lp.vy) < 0.1
    gp = _sent(px, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert gp.vx == pytest.approx(100, abs=10) and abs(gp.vy) < 10
    assert abs(_sent(px, mav.MAVLINK_MSG_ID_ATTITUDE).yaw) < math.radians(3)
    # body frame: forward flies along the true heading (here the frame's x axis again)
    p1 = sim.truth_positions_enu()[i].copy()
    _fly(sim, i, 4.0, lambda: _setpoint(sim, i, mav.MAV_FRAME_BODY_NED, VEL_YAWRATE,
                                         (1.0, 0.0, 0.0)))
    d = sim.truth_positions_enu()[i] - p1
    assert abs(wrap_pi(math.atan2(d[0], d[1]) - psi)) < math.radians(6)


def test_position_setpoints_and_hold_stay_consistent(sim: Simulator) -> None:
    """A LOCAL_NED position 6 m along the local x axis lands 6 m along the frame's bearing;
    HOME_POSITION and LOCAL_POSITION_NED agree on the distance flown."""
    i = 1
    _takeoff(sim, i)
    lp = _sent(sim.vehicles[i], mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    start = sim.truth_positions_enu()[i].copy()
    target = (lp.x + 6.0, lp.y, lp.z)
    _setpoint(sim, i, mav.MAV_FRAME_LOCAL_NED, POS_YAW, (0, 0, 0), p=target)
    _cmd(sim, i, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    _fly(sim, i, 10.0, lambda: _setpoint(sim, i, mav.MAV_FRAME_LOCAL_NED, POS_YAW, (0, 0, 0),
                                         p=target))
    d = sim.truth_positions_enu()[i] - start
    psi = math.radians(FRAME_DEG[i])
    assert d[1] == pytest.approx(6.0 * math.cos(psi), abs=0.3)  # north
    assert d[0] == pytest.approx(6.0 * math.sin(psi), abs=0.3)  # east
    lp2 = _sent(sim.vehicles[i], mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    assert lp2.x - lp.x == pytest.approx(6.0, abs=0.3) and abs(lp2.y - lp.y) < 0.3
    home = _sent(sim.vehicles[i], mav.MAVLINK_MSG_ID_HOME_POSITION)
    assert math.hypot(lp2.x - home.x, lp2.y - home.y) == pytest.approx(6.0, abs=0.5)
    # HOLD where it is: stays put in truth
    _cmd(sim, i, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_AUTO, px4.SUB_LOITER)
    sim.advance(2.0, poll=False)
    here = sim.truth_positions_enu()[i].copy()
    sim.advance(3.0, poll=False)
    assert np.linalg.norm(sim.truth_positions_enu()[i] - here) < 0.3


def test_no_magnetometer_and_no_gps_in_sys_status(sim: Simulator) -> None:
    st = _sent(sim.vehicles[0], mav.MAVLINK_MSG_ID_SYS_STATUS)
    for f in ("onboard_control_sensors_present", "onboard_control_sensors_enabled",
              "onboard_control_sensors_health"):
        v = getattr(st, f)
        assert not v & (mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_GPS)
        assert v & mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION and v & mav.MAV_SYS_STATUS_PREARM_CHECK


def test_vehicle_clocks_stamp_frames_and_step() -> None:
    m = load_mission("triangle3")
    m = replace(m, sim=replace(m.sim, clock_offset_s=(0.3, -0.25, 0.0),
                               clock_drift_ppm=(0.0, 0.0, 1000.0), gcs_mavlink=None,
                               faults=({"kind": "clock_step", "at_s": 2.0, "vehicle": 0,
                                        "step_s": -0.7},)))
    frames: list = []
    opts = SimOptions(render="inline", render_backend="cv", port_base=find_free_port_base(3),
                      frame_sinks=[frames.append])
    with Simulator(m, opts) as sim:
        sim.advance(4.0, poll=False)
        by = {i: [f for f in frames if f.vehicle_id == i] for i in range(3)}
        # capture times are on each vehicle's schedule (sim time); stamps on its clock
        # (captures happen at 50 Hz control ticks; vehicle 1's first at 0.68 s)
        assert by[1][0].stamp_us == 680_000 - 250_000
        assert all((f.stamp_us + 250_000) % 20_000 == 0 for f in by[1])
        before = [f.stamp_us for f in by[0] if f.stamp_us < 2_300_000]
        after = [f.stamp_us for f in by[0] if f.stamp_us >= 2_300_000]
        assert before and after
        assert min(np.diff([f.stamp_us for f in by[0]])) < 0  # the step went backwards
        err = sim.frames.clock_error_s(sim.t)
        assert err[0] == pytest.approx(-0.4) and err[1] == pytest.approx(-0.25)
        assert err[2] == pytest.approx(1000e-6 * sim.t, rel=1e-6)
        assert sim.counters["event:clock_step"] == 1
        # the record reproduces the clocks (the report maps agent stamps with it)
        fr = from_record({"vehicle_frames": sim.frames.record()},
                         [{"event": "clock_step", "t": 2.0, "vehicle": 0, "step_s": -0.7}])
        assert fr is not None
        assert fr.sim_time_s(0, fr.vehicle_time_s(0, 3.0)) == pytest.approx(3.0)
        assert fr.sim_time_s(2, fr.vehicle_time_s(2, 3.0)) == pytest.approx(3.0)


def test_clock_message_carries_each_vehicles_clock_for_its_own_agent() -> None:
    data = encode_clock(5_000_000, 1.0, 1.0, [300_000, -250_000])
    assert decode_clock(data) == (5_000_000, 1.0, 1.0)
    assert decode_vehicle_clock(data, 0)[0] == 5_300_000
    assert decode_vehicle_clock(data, 1)[0] == 4_750_000
    assert decode_vehicle_clock(encode_clock(7, 1.0, 1.0), 3)[0] == 7  # no clocks: sim time


def test_arbitrary_settings_and_clock_step_flag() -> None:
    a = arbitrary_settings(9, 4)
    assert a == arbitrary_settings(9, 4) and a != arbitrary_settings(9, 5)
    assert all(abs(x) <= 0.3 for x in a["clock_offset_s"])
    yaw = np.asarray(a["spawn_yaw"])
    assert np.ptp(yaw) > 90  # large and varied
    m = load_mission("grid9")
    fr = resolve(replace(m.sim, heading_bias_deg=0.0, **a), 9, np.random.default_rng(0))
    assert np.allclose(np.degrees(fr.frame_yaw), a["frame_yaw"], atol=1e-6)
    assert parse_clock_step("3:40:0.5") == {"kind": "clock_step", "at_s": 40.0, "vehicle": 3,
                                            "step_s": 0.5}
    for bad in ("3:40", "x:1:2", "1:-1:0.5", "1:2:nan"):
        with pytest.raises(ValueError, match="ID:AT_S:STEP_S"):
            parse_clock_step(bad)
