"""PX4 behaviour at the MAVLink level, with a pymavlink ground station on real UDP sockets.

The simulator is stepped with ``advance`` (no wall clock), so these tests are fast and
deterministic; the real-time MAVSDK flows are in test_sim_mavsdk.py.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from protocol.mission import load_mission
from sim_bridge import px4
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base
from sim_bridge.truth import read_truth
from tests.sim_bridge.mav_peer import MavPeer as Gcs


@pytest.fixture()
def rig():
    """A 3-vehicle simulator (no rendering, no Zenoh) and a GCS on vehicle 0's port."""
    base = find_free_port_base(3)
    mission = load_mission("triangle3")
    mission = replace(mission, sim=replace(mission.sim, position_drift_mps=0.5,
                                           position_offset_m=(3.0, -2.0)))
    sim = Simulator(mission, SimOptions(render="off", port_base=base))
    gcs = Gcs(base, sim.endpoints[0].local_address)
    try:
        sim.advance(1.5)
        assert gcs.pump(), "vehicle never sent anything"
        yield sim, gcs
    finally:
        sim.close()
        gcs.close()


def _step(sim: Simulator, gcs: Gcs, seconds: float) -> list:
    # loopback UDP is delivered in softirq context, which a loaded machine defers: give
    # what the test just sent, and the last replies, a moment of wall time to arrive
    time.sleep(0.003)
    out = []
    for _ in range(max(1, int(round(seconds / 0.02)))):
        sim.advance(0.02)
        out += gcs.pump()
    time.sleep(0.003)
    return out + gcs.pump()


def _cmd(gcs: Gcs, command: int, *params: float, target: int = 1) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    gcs.mav.command_long_send(target, 1, command, 0, *p)


def _ack(msgs: list, command: int):
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
    return acks[-1].result if acks else None


def _velocity_sp(gcs: Gcs, vn: float, ve: float, vd: float, frame: int = 1, target: int = 1,
                 yaw: float = 0.0) -> None:
    mask = 0b0000_1001_1100_0111  # use velocity + yaw (ignore position, accel, yaw rate)
    gcs.mav.set_position_target_local_ned_send(0, target, 1, frame, mask, 0, 0, 0, vn, ve, vd,
                                               0, 0, 0, yaw, 0)


def _mode(hb) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


def test_px4_identity_health_and_streams(rig) -> None:
    sim, gcs = rig
    msgs = _step(sim, gcs, 1.5)
    types = {m.get_type() for m in msgs}
    for t in ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
              "GLOBAL_POSITION_INT", "DISTANCE_SENSOR", "ALTITUDE", "EXTENDED_SYS_STATE",
              "BATTERY_STATUS", "HOME_POSITION"):
        assert t in types, t
    hb = gcs.of("HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert _mode(hb) == px4.HOLD
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    st = gcs.of("SYS_STATUS")[-1]
    need = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_PREARM_CHECK)
    absent = mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_GPS  # VIO, no compass
    for field in ("onboard_control_sensors_present", "onboard_control_sensors_enabled",
                  "onboard_control_sensors_health"):
        assert getattr(st, field) & need == need
        assert getattr(st, field) & absent == 0
    ds = gcs.of("DISTANCE_SENSOR")[-1]
    assert ds.orientation == mav.MAV_SENSOR_ROTATION_PITCH_270 and ds.current_distance < 20
    assert gcs.of("EXTENDED_SYS_STATE")[-1].landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    n_att = len([m for m in msgs if m.get_type() == "ATTITUDE"])
    assert 35 <= n_att <= 55  # 30 Hz default over 1.5 s


def test_reported_position_drifts_but_truth_does_not(rig) -> None:
    sim, gcs = rig
    truth0 = sim.truth_positions_enu()[0].copy()
    _step(sim, gcs, 0.2)
    p0 = gcs.of("LOCAL_POSITION_NED")[-1]
    _step(sim, gcs, 4.0)
    p1 = gcs.of("LOCAL_POSITION_NED")[-1]
    moved = math.hypot(p1.x - p0.x, p1.y - p0.y)
    assert moved == pytest.approx(0.5 * 4.0, rel=0.1)  # drift 0.5 m/s
    assert math.hypot(p1.vx, p1.vy) < 0.1  # velocity stays honest
    assert np.allclose(sim.truth_positions_enu()[0], truth0)
    assert abs(p0.x - 3.0) < 1.0 and abs(p0.y + 2.0) < 1.0  # offset applied (plus drift)


def test_arm_takeoff_hold_land_disarm(rig) -> None:
    sim, gcs = rig
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 6.0, mav.MAV_PARAM_TYPE_REAL32)
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    msgs = _step(sim, gcs, 0.1)
    assert _ack(msgs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    pv = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    assert pv and pv[-1].param_id == "MIS_TAKEOFF_ALT" and pv[-1].param_value == 6.0
    assert gcs.of("HEARTBEAT")[-1].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    nan = float("nan")
    _cmd(gcs, mav.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan)  # as MAVSDK sends it
    msgs = _step(sim, gcs, 0.1)
    assert _ack(msgs, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
    assert _mode(gcs.of("HEARTBEAT")[-1]) == px4.TAKEOFF
    _step(sim, gcs, 7.0)
    assert _mode(gcs.of("HEARTBEAT")[-1]) == px4.HOLD  # takeoff done -> hold
    height_above_home = sim.truth_positions_enu()[0, 2] + sim.origin[0, 2]
    assert height_above_home == pytest.approx(6.0, abs=0.35)
    # reported positions drift at 0.5 m/s (rig), yet PX4's own hold stays put in truth
    here = sim.truth_positions_enu()[0].copy()
    lp0 = gcs.of("LOCAL_POSITION_NED")[-1]
    _step(sim, gcs, 4.0)
    lp1 = gcs.of("LOCAL_POSITION_NED")[-1]
    assert np.linalg.norm(sim.truth_positions_enu()[0, :2] - here[:2]) < 0.3
    assert math.hypot(lp1.x - lp0.x, lp1.y - lp0.y) == pytest.approx(2.0, rel=0.15)
    assert gcs.of("EXTENDED_SYS_STATE")[-1].landed_state == mav.MAV_LANDED_STATE_IN_AIR
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)  # no disarm in flight
    msgs = _step(sim, gcs, 0.1)
    assert _ack(msgs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_DENIED
    _cmd(gcs, mav.MAV_CMD_NAV_LAND)
    msgs = _step(sim, gcs, 0.1)
    assert _ack(msgs, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    _step(sim, gcs, 1.0)
    assert gcs.of("EXTENDED_SYS_STATE")[-1].landed_state == mav.MAV_LANDED_STATE_LANDING
    _step(sim, gcs, 12.0)
    assert sim.state.on_ground[0]
    assert not gcs.of("HEARTBEAT")[-1].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED  # auto
    assert sim.counters.get("event:ground_collision", 0) == 0  # a soft landing


def test_offboard_entry_rules_frames_and_loss(rig) -> None:
    sim, gcs = rig
    _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    msgs = _step(sim, gcs, 0.1)
    assert _ack(msgs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_DENIED  # no setpoint yet
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _velocity_sp(gcs, 0, 0, 0)
    _step(sim, gcs, 0.1)
    _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    msgs = _step(sim, gcs, 0.1)
    assert _ack(msgs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    assert _mode(gcs.of("HEARTBEAT")[-1]) == px4.OFFBOARD
    # climb at 1 m/s for 4 s in local NED, streaming at 20 Hz like MAVSDK
    for _ in range(80):
        _velocity_sp(gcs, 0, 0, -1.0)
        _step(sim, gcs, 0.05)
    height_above_home = sim.truth_positions_enu()[0, 2] + sim.origin[0, 2]
    assert height_above_home == pytest.approx(3.6, abs=0.6)
    # body frame: turn to face east (yaw 90 deg), then "forward" must move east
    for _ in range(80):
        _velocity_sp(gcs, 0, 0, 0, yaw=math.pi / 2)
        _step(sim, gcs, 0.05)
    start = sim.truth_positions_enu()[0].copy()
    mask_vel_yawrate = 0b0000_0101_1100_0111
    for _ in range(60):
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED,
                                                    mask_vel_yawrate, 0, 0, 0, 1.0, 0, 0,
                                                    0, 0, 0, 0, 0)
        _step(sim, gcs, 0.05)
    moved = sim.truth_positions_enu()[0] - start
    assert moved[0] > 1.8 and abs(moved[1]) < 0.6  # ENU x = east
    # setpoints stop: PX4 falls back to hold after COM_OF_LOSS_T
    _step(sim, gcs, 0.5)
    assert _mode(gcs.of("HEARTBEAT")[-1]) == px4.OFFBOARD
    _step(sim, gcs, 1.2)
    assert _mode(gcs.of("HEARTBEAT")[-1]) == px4.HOLD
    here = sim.truth_positions_enu()[0].copy()
    _step(sim, gcs, 3.0)
    assert np.linalg.norm(sim.truth_positions_enu()[0][2] - here[2]) < 0.3  # holding height


def test_commands_answered_and_unknown_unsupported(rig) -> None:
    sim, gcs = rig
    _cmd(gcs, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    _cmd(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 20000)
    _cmd(gcs, mav.MAV_CMD_DO_SET_ROI_LOCATION)  # something PX4 would do but we do not
    _cmd(gcs, 31999)  # not a command at all
    gcs.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    gcs.mav.ping_send(123, 7, 0, 0)
    msgs = _step(sim, gcs, 1.0)
    assert _ack(msgs, mav.MAV_CMD_REQUEST_MESSAGE) == mav.MAV_RESULT_ACCEPTED
    assert _ack(msgs, mav.MAV_CMD_SET_MESSAGE_INTERVAL) == mav.MAV_RESULT_ACCEPTED
    assert _ack(msgs, mav.MAV_CMD_DO_SET_ROI_LOCATION) == mav.MAV_RESULT_UNSUPPORTED
    assert _ack(msgs, 31999) == mav.MAV_RESULT_UNSUPPORTED
    av = [m for m in msgs if m.get_type() == "AUTOPILOT_VERSION"]
    assert av and av[0].capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    n_imu = len([m for m in msgs if m.get_type() == "HIGHRES_IMU"])
    assert 40 <= n_imu <= 55  # 50 Hz as requested
    pv = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    assert pv and pv[0].param_id == "COM_OF_LOSS_T" and pv[0].param_value == 1.0
    assert any(m.get_type() == "PING" and m.seq == 7 for m in msgs)


def test_bad_and_hostile_packets_are_ignored(rig) -> None:
    sim, gcs = rig
    rng = np.random.default_rng(4)
    for _ in range(50):
        gcs.raw(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
    gcs.raw(b"\xfd\x09\x00\x00\x00\xff\xbe\x00\x00\x00")  # truncated MAVLink 2 header
    # commands for another system: no answer, no effect
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7)
    # bad parameters: refused with an ACK
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, float("nan"))
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 5.0)
    msgs = _step(sim, gcs, 0.3)
    arm_acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in arm_acks] == [mav.MAV_RESULT_DENIED] * 2
    assert not sim.vehicles[0].armed
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _step(sim, gcs, 0.1)
    # hostile setpoints: NaN, absurd speeds, wrong target, unknown frame -> all dropped
    _velocity_sp(gcs, float("nan"), 0, 0)
    _velocity_sp(gcs, 1e6, 0, 0)
    _velocity_sp(gcs, 0, 0, -1, target=9)
    _velocity_sp(gcs, 0, 0, -1, frame=mav.MAV_FRAME_GLOBAL)
    gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0b1101_1111_1111, 0, 0, 0, 0, 0, 0,
                                               0, 0, 0, 0, 0)  # ignores everything
    _step(sim, gcs, 0.1)
    _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    msgs = _step(sim, gcs, 0.2)
    assert _ack(msgs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_DENIED  # none was valid
    rej = sim.vehicles[0].rejects
    assert rej["nan"] == 1 and rej["out_of_range"] == 1 and rej["not_for_me"] == 2
    assert rej["frame"] == 1 and rej["empty_setpoint"] == 1
    assert sim.endpoints[0].bad_packets > 0
    # the simulation keeps running and talking
    before = len(gcs.of("HEARTBEAT"))
    _step(sim, gcs, 2.0)
    assert len(gcs.of("HEARTBEAT")) >= before + 2
    assert sim.state.on_ground.all()


def test_cut_link_and_kill_faults(rig) -> None:
    sim, gcs = rig
    sim.apply_fault({"kind": "cut_link", "vehicle": 0, "camera": 0, "duration_s": 1.0})
    _step(sim, gcs, 0.2)
    gcs.inbox.clear()
    _step(sim, gcs, 0.5)
    assert gcs.inbox == []  # silent while cut
    _step(sim, gcs, 1.0)
    assert gcs.of("HEARTBEAT")  # restored after duration_s
    sim.apply_fault({"kind": "kill", "vehicle": 0, "camera": 0, "duration_s": None})
    _step(sim, gcs, 0.2)
    gcs.inbox.clear()
    _step(sim, gcs, 1.5)
    assert gcs.inbox == [] and not sim.alive[0]


def test_vehicle_collisions_are_recorded(tmp_path) -> None:
    base = find_free_port_base(3)
    m = load_mission("triangle3")
    m = replace(m, sim=replace(m.sim, spawn=((0.0, 0.0), (0.3, 0.0), (10.0, 0.0))))
    with Simulator(m, SimOptions(render="off", port_base=base, out_dir=tmp_path)) as sim:
        sim.advance(0.5)
        assert sim.counters["event:vehicle_collision"] == 1
        assert sim.collisions == {(0, 1)}

    tr = read_truth(tmp_path / "truth.jsonl")
    ev = tr.events_of("vehicle_collision")
    assert ev and ev[0]["vehicles"] == [0, 1]


def test_mission_fault_schedule_and_validation() -> None:
    m = load_mission("triangle3")
    faults = ({"kind": "drop_camera", "at_s": 0.4, "vehicle": 1, "duration_s": 1.2},
              {"kind": "kill", "at_s": 1.0, "vehicle": 2})
    m = replace(m, sim=replace(m.sim, faults=faults, gust_mps=1.0))
    frames: list = []
    # the schedule needs frames, not a particular renderer: the CV one runs everywhere
    opts = SimOptions(render="inline", render_backend="cv", port_base=find_free_port_base(3),
                      frame_sinks=[frames.append])
    with Simulator(m, opts) as sim:
        sim.advance(3.0)
        assert not sim.alive[2] and sim.alive[:2].all()
        stamps = {i: [f.stamp_us for f in frames if f.vehicle_id == i] for i in range(3)}
        assert len(stamps[0]) == 5  # 2 Hz, first capture after one period
        # vehicle 1's camera was dark from 0.4 s to 1.6 s, then came back
        assert all(not 400_000 < t < 1_600_000 for t in stamps[1]) and max(stamps[1]) > 1.6e6
        assert max(stamps[2]) < 1_000_000  # dead after 1.0 s
        f = frames[0]
        assert f.image.shape == (240, 320) and f.K[0, 0] == pytest.approx(160.0)
    bad = replace(m, sim=replace(m.sim, faults=({"kind": "kill", "at_s": 1.0, "vehicle": 9},)))
    with pytest.raises(ValueError, match=r"sim.faults\[0\].vehicle"):
        Simulator(bad, SimOptions(render="off", port_base=find_free_port_base(3)))
    bad = replace(m, sim=replace(m.sim, faults=({"kind": "melt", "at_s": 1.0, "vehicle": 0},)))
    with pytest.raises(ValueError, match=r"sim.faults\[0\].kind"):
        Simulator(bad, SimOptions(render="off", port_base=find_free_port_base(3)))


def test_local_ned_position_setpoints_are_read_in_the_reported_frame(rig) -> None:
    """A position setpoint = reported position + (6 m north, 5 m up) moves the vehicle by
    that much in truth, although the reported frame is offset and drifting."""
    sim, gcs = rig
    _step(sim, gcs, 0.2)
    lp = gcs.of("LOCAL_POSITION_NED")[-1]
    start = sim.truth_positions_enu()[0].copy()
    mask_pos_yaw = 0b0000_1001_1111_1000
    target = (lp.x + 6.0, lp.y, lp.z - 5.0)

    def send() -> None:
        # the target drifts with the reported frame (as an agent using it would see)
        t = sim.t
        drift = sim.drift_vel[0] * (t - lp_t)
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED,
                                                    mask_pos_yaw, target[0] + drift[0],
                                                    target[1] + drift[1], target[2],
                                                    0, 0, 0, 0, 0, 0, 0.0, 0)

    lp_t = sim.t
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    send()
    _step(sim, gcs, 0.1)
    _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    for _ in range(240):  # 12 s at 20 Hz
        send()
        _step(sim, gcs, 0.05)
    moved = sim.truth_positions_enu()[0] - start
    # in the vehicle's local frame (turned by its heading error, sim.frames): 6 m along x
    psi = sim.frames.frame_yaw[0]
    x = moved[1] * math.cos(psi) + moved[0] * math.sin(psi)  # ENU -> local north
    y = -moved[1] * math.sin(psi) + moved[0] * math.cos(psi)
    assert x == pytest.approx(6.0, abs=0.3)
    assert abs(y) < 0.3
    assert moved[2] == pytest.approx(5.0, abs=0.3)
