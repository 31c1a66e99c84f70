"""The ground-control link (PX4 SITL's GCS port): what a GCS sees and what an operator can do.

Layer 2: the simulator stepped with ``advance`` and pymavlink clients on real UDP sockets
(an offboard-API client on vehicle 1's port, a GCS on the GCS port). Layer 3: a real GCS,
MAVProxy from PyPI, attached to a running ``swarmsight sim`` (skipped, with the reason, when
MAVProxy is not installed).
"""

from __future__ import annotations

import asyncio
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from agent.autopilot import MavsdkAutopilot
from agent.types import Mode, Setpoint
from protocol.mission import MissionError, load_mission, parse_mission
from sim_bridge import px4
from sim_bridge.gcs import GCS_RATES_HZ, ftp_nak, parse_gcs_url, statustext
from sim_bridge.simulator import SimOptions, Simulator, find_free_port_base
from tests.sim_bridge.mav_peer import MavPeer as Client

ROOT = Path(__file__).resolve().parents[2]
HOLD_CUSTOM_MODE = (px4.MAIN_AUTO << 16) | (px4.SUB_LOITER << 24)


@pytest.fixture()
def rig() -> Iterator[tuple[Simulator, Client, Client]]:
    """triangle3 without rendering or Zenoh; ``(sim, offboard client of vehicle 1, GCS)``."""
    base = find_free_port_base(4)  # vehicles base..base+2, the GCS base+3
    mission = load_mission("triangle3")
    sim = Simulator(mission, SimOptions(render="off", port_base=base,
                                        gcs_url=f"udpin://127.0.0.1:{base + 3}"))
    assert sim.gcs is not None
    offboard = Client(base + 1, sim.endpoints[1].local_address)
    gcs = Client(base + 3, sim.gcs.local_address, sysid=254)
    try:
        _step(sim, (offboard, gcs), 1.5)
        yield sim, offboard, gcs
    finally:
        sim.close()
        offboard.close()
        gcs.close()


def _step(sim: Simulator, clients: tuple[Client, ...], seconds: float) -> list:
    time.sleep(0.003)  # let loopback datagrams just sent arrive (loaded machine)
    out: list = []
    for _ in range(max(1, int(round(seconds / 0.02)))):
        sim.advance(0.02)
        for c in clients:
            out += c.pump()
    time.sleep(0.003)
    for c in clients:
        out += c.pump()
    return out


def _cmd(link: Client, command: int, *params: float, target: int = 2) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    link.mav.command_long_send(target, 1, command, 0, *p)


def _ack(msgs: list, command: int, sysid: int = 2) -> int | None:
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command
            and m.get_srcSystem() == sysid]
    return acks[-1].result if acks else None


def _mode(hb) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


def _forward(link: Client, speed_mps: float) -> None:
    mask = 0b0000_1001_1100_0111  # velocity + yaw
    link.mav.set_position_target_local_ned_send(0, 2, 1, mav.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                               speed_mps, 0, 0, 0, 0, 0, 0, 0)


def test_gcs_sees_every_vehicle_with_px4_streams(rig) -> None:
    sim, _, gcs = rig
    gcs.inbox.clear()
    _step(sim, (gcs,), 5.0)
    hbs = gcs.of("HEARTBEAT")
    assert {m.get_srcSystem() for m in hbs} == {1, 2, 3}  # vehicles told apart by sysid
    for hb in hbs:
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.custom_mode == HOLD_CUSTOM_MODE  # disarmed on the ground in HOLD
    for sysid in (1, 2, 3):
        for mtype in ("SYS_STATUS", "ATTITUDE", "ALTITUDE", "LOCAL_POSITION_NED",
                      "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "VFR_HUD"):
            assert gcs.of(mtype, sysid), (mtype, sysid)
        assert abs(gcs.of("GLOBAL_POSITION_INT", sysid)[-1].lat - 473977420) < 10_000
    # the GCS profile, not the offboard one: ~1 Hz heartbeats, ~5 Hz attitude per vehicle
    assert 4 <= len(gcs.of("HEARTBEAT", 2)) <= 7
    assert 20 <= len(gcs.of("ATTITUDE", 2)) <= 30
    assert not gcs.of("ATTITUDE_QUATERNION") and not gcs.of("DISTANCE_SENSOR")
    assert sim.summary()["gcs"]["tx"] > 0


def test_gcs_parameters_mission_list_and_ftp_refusal(rig) -> None:
    sim, _, gcs = rig
    gcs.mav.param_request_read_send(3, 1, b"MIS_TAKEOFF_ALT", -1)
    gcs.mav.param_request_list_send(2, 1)
    gcs.mav.mission_request_list_send(1, 1, 0)
    gcs.mav.file_transfer_protocol_send(0, 1, 1, [7, 0, 0, 4] + [0] * 247)
    msgs = _step(sim, (gcs,), 0.3)
    values = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    from_3 = [m for m in values if m.get_srcSystem() == 3]
    assert [m.param_id for m in from_3] == ["MIS_TAKEOFF_ALT"]
    assert from_3[0].param_value == pytest.approx(2.5)
    from_2 = [m for m in values if m.get_srcSystem() == 2]
    assert len(from_2) == len(px4.PARAMS) == from_2[0].param_count
    assert not [m for m in values if m.get_srcSystem() == 1]
    counts = [m for m in msgs if m.get_type() == "MISSION_COUNT"]
    assert [(m.get_srcSystem(), m.count) for m in counts] == [(1, 0)]
    naks = [m for m in msgs if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert len(naks) == 1 and list(naks[0].payload[:4]) == [8, 0, 0, 129]
    assert naks[0].payload[5] == 4 and naks[0].payload[12] == 10  # of OpenFileRO: not found


def test_operator_hold_and_land_from_the_gcs_as_px4_obeys_them(rig) -> None:
    sim, offboard, gcs = rig
    both = (offboard, gcs)
    # the companion (offboard API) arms, takes off and flies forward in offboard
    _cmd(offboard, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(offboard, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, float("nan"))
    _step(sim, both, 6.0)
    assert _mode(offboard.of("HEARTBEAT")[-1]) == px4.HOLD  # takeoff done
    for _ in range(10):
        _forward(offboard, 2.0)
        _step(sim, both, 0.05)
    _cmd(offboard, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0)
    for _ in range(60):
        _forward(offboard, 2.0)
        _step(sim, both, 0.05)
    assert _mode(offboard.of("HEARTBEAT")[-1]) == px4.OFFBOARD
    assert _mode(gcs.of("HEARTBEAT", 2)[-1]) == px4.OFFBOARD  # the GCS shows it too
    assert np.linalg.norm(sim.state.v[1, :2]) > 1.0
    # the operator takes HOLD (what QGroundControl's "Hold" and MAVProxy's
    # `long DO_SET_MODE 1 4 3` send); the companion keeps streaming setpoints
    _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_AUTO, px4.SUB_LOITER)
    msgs = []
    for _ in range(20):
        _forward(offboard, 2.0)
        msgs += _step(sim, both, 0.05)
    assert _ack(msgs, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    assert [m for m in msgs if m.get_type() == "COMMAND_ACK"
            and m in offboard.inbox] == []  # answered on the GCS link only
    # the companion sees PX4 report HOLD on its own link at once, as from PX4
    assert _mode([m for m in msgs if m in offboard.inbox and m.get_type() == "HEARTBEAT"][-1]) \
        == px4.HOLD
    for _ in range(30):  # PX4 brakes to the hold point: let it settle
        _forward(offboard, 2.0)
        _step(sim, both, 0.05)
    p0 = sim.truth_positions_enu()[1].copy()
    for _ in range(50):
        _forward(offboard, 2.0)
        _step(sim, both, 0.05)
    p1 = sim.truth_positions_enu()[1]
    assert np.linalg.norm(p1 - p0) < 0.3, "the held vehicle still moves with the setpoints"
    assert np.linalg.norm(sim.state.v[1]) < 0.3 and sim.agl_m[1] > 0.5
    assert _mode(offboard.of("HEARTBEAT")[-1]) == px4.HOLD  # setpoints do not re-enter
    texts = [m.text for m in gcs.of("STATUSTEXT", 2)]
    assert "Mode HOLD (GCS)" in texts and "Armed" in texts and "Mode OFFBOARD" in texts
    # disarming in the air is refused, landing from the GCS is obeyed
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    msgs = _step(sim, both, 0.2)
    assert _ack(msgs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_DENIED
    _cmd(gcs, mav.MAV_CMD_NAV_LAND)
    msgs = _step(sim, both, 0.2)
    assert _ack(msgs, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    _step(sim, both, 12.0)
    assert not sim.vehicles[1].armed and sim.agl_m[1] < 0.2
    assert "Disarmed: landed" in [m.text for m in gcs.of("STATUSTEXT", 2)]
    assert {m.get_srcSystem() for m in gcs.of("STATUSTEXT")} == {2}  # the others: no events


def test_gcs_events_in_the_truth_record_name_the_gcs(tmp_path: Path) -> None:
    base = find_free_port_base(4)
    sim = Simulator(load_mission("triangle3"),
                    SimOptions(render="off", port_base=base, out_dir=tmp_path,
                               gcs_url=f"udpin://127.0.0.1:{base + 3}"))
    assert sim.gcs is not None
    gcs = Client(base + 3, sim.gcs.local_address, sysid=254)
    try:
        _step(sim, (gcs,), 1.0)
        _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=1)
        _step(sim, (gcs,), 0.5)
        _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=1)
        _step(sim, (gcs,), 0.5)
    finally:
        sim.close()
        gcs.close()
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    events = [ln for ln in lines if '"armed"' in ln and '"event"' in ln or '"disarmed"' in ln]
    assert any('"via":"gcs"' in ln.replace(" ", "") for ln in events), events


def test_gcs_intervals_bad_input_and_strangers(rig) -> None:
    sim, offboard, gcs = rig
    assert sim.gcs is not None
    offboard_rates = dict(sim.vehicles[0].rates)
    _cmd(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1, target=1)
    _cmd(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, float("nan"), 0, target=1)
    msgs = _step(sim, (gcs,), 0.1)
    results = [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 1]
    assert results == [mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED]
    assert sim.vehicles[0].rates == offboard_rates  # the offboard link's streams untouched
    gcs.inbox.clear()
    _step(sim, (gcs,), 2.0)
    assert not gcs.of("ATTITUDE", 1) and gcs.of("ATTITUDE", 2)
    before = sim.gcs.ep.bad_packets
    gcs.sock.sendto(b"\xfd\x09garbage-not-mavlink" * 3, sim.gcs.local_address)
    gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    _cmd(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=77)  # no such vehicle
    _step(sim, (gcs,), 0.2)
    assert sim.gcs.ep.bad_packets > before
    assert sim.gcs.counters["not_for_any_vehicle"] == 1
    assert not any(v.armed for v in sim.vehicles)
    assert sim.gcs.operators == {254}  # GCS heartbeats: not needed, but noted
    assert set(GCS_RATES_HZ) <= set(sim.gcs.rates[0])


def test_gcs_url_forms_and_mission_field() -> None:
    assert parse_gcs_url("udpin://0.0.0.0:14550") == (("127.0.0.1", 14550), ("127.0.0.1", 0))
    assert parse_gcs_url("udpin://10.0.0.5:14550")[0] == ("10.0.0.5", 14550)
    assert parse_gcs_url("udpout://127.0.0.1:18570") == (None, ("127.0.0.1", 18570))
    for bad in ("udp://:14550", "udpin://0.0.0.0", "tcpin://0.0.0.0:5760", "udpin://h:99999"):
        with pytest.raises(ValueError):
            parse_gcs_url(bad)
    m = load_mission("grid9")
    assert m.sim.gcs_mavlink == "udpin://0.0.0.0:14550"  # PX4 SITL's default
    d = m.to_dict()
    d["sim"]["gcs_mavlink"] = None
    assert parse_mission(d).sim.gcs_mavlink is None
    d["sim"]["gcs_mavlink"] = "qgc"
    with pytest.raises(MissionError, match=r"sim.gcs_mavlink: must look like udpin://"):
        parse_mission(d)
    off = Simulator(replace(m, sim=replace(m.sim, gcs_mavlink=None)), SimOptions(
        render="off", port_base=find_free_port_base(9)))
    try:
        assert off.gcs is None and off.summary()["gcs"] is None
    finally:
        off.close()
    assert statustext({"event": "mode", "mode": "LAND", "via": "gcs"}) == "Mode LAND (GCS)"
    assert statustext({"event": "fault"}) is None
    assert len(ftp_nak(b"")) == 251


def test_agent_autopilot_follows_an_operator_hold_and_a_hand_back() -> None:
    """The agent's MAVSDK adapter flying offboard; the operator takes HOLD from the GCS:
    the vehicle holds although the agent keeps commanding, the adapter sees PX4's mode
    change (logged, counted) and does not re-enter offboard; when the operator hands back
    with OFFBOARD, the agent's setpoints fly it again."""
    base = find_free_port_base(4)
    sim = Simulator(load_mission("triangle3"), SimOptions(
        render="off", port_base=base, gcs_url=f"udpin://127.0.0.1:{base + 3}"))
    assert sim.gcs is not None
    gcs = Client(base + 3, sim.gcs.local_address, sysid=254)
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), daemon=True)
    th.start()
    log: list[str] = []

    async def fly_right(ap: MavsdkAutopilot, seconds: float) -> None:
        t0 = sim.t  # simulated seconds: a loaded machine runs the simulator slower
        while sim.t - t0 < seconds:
            tel = ap.telemetry()
            down = max(-2.0, min(2.0, 0.8 * (tel.altitude_m - 6.0)))
            await ap.apply(Setpoint(Mode.VELOCITY, 0.0, 1.0, down, 0.0))  # 1 m/s right
            await asyncio.sleep(0.1)
            gcs.pump()  # keep the GCS socket's receive buffer from overflowing

    async def scenario() -> dict:
        ap = MavsdkAutopilot(f"udpin://0.0.0.0:{base}", log=log.append)
        out: dict = {}
        try:
            await ap.connect(10)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 30 and not (ap.telemetry().in_air and
                                                       ap.telemetry().altitude_m > 2.0):
                await ap.apply(Setpoint(Mode.TAKEOFF))
                await asyncio.sleep(0.1)
            await fly_right(ap, 4.0)
            out["mode_flying"] = ap.flight_mode
            _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_AUTO, px4.SUB_LOITER, target=1)
            await fly_right(ap, 1.5)  # PX4 brakes
            p0 = sim.truth_positions_enu()[0].copy()
            await fly_right(ap, 4.0)  # the agent keeps commanding 1 m/s right
            out["held_moved_m"] = float(np.linalg.norm(sim.truth_positions_enu()[0] - p0))
            out["mode_held"] = ap.flight_mode
            out["px4_mode_held"] = px4.mode_name(sim.vehicles[0].mode)
            _cmd(gcs, mav.MAV_CMD_DO_SET_MODE, 1, px4.MAIN_OFFBOARD, 0, target=1)  # hand back
            p1 = sim.truth_positions_enu()[0].copy()
            await fly_right(ap, 4.0)
            out["back_moved_m"] = float(np.linalg.norm(sim.truth_positions_enu()[0] - p1))
            out["mode_back"] = ap.flight_mode
            out["errors"] = dict(ap.errors)
            out["offboard_starts"] = sum("offboard started" in x for x in log)
        finally:
            await ap.close()
        return out

    try:
        out = asyncio.run(asyncio.wait_for(scenario(), 120))
        gcs.pump()
    finally:
        stop.set()
        th.join(10)
        sim.close()
        gcs.close()
    assert out["mode_flying"] == "OFFBOARD", (out, log)
    assert out["px4_mode_held"] == "HOLD" and out["mode_held"] == "HOLD", (out, log)
    assert out["held_moved_m"] < 0.5, out
    assert out["errors"].get("px4_mode:HOLD") == 1, (out, log)
    assert [x for x in log if x.startswith("PX4 ")] == [
        "PX4 left offboard for HOLD (operator or failsafe): following PX4, offboard is not "
        "re-entered by the agent",
        "PX4 back in offboard (handed back): following the agent's setpoints"]
    assert out["offboard_starts"] == 1, log  # never re-entered by the agent
    assert out["mode_back"] == "OFFBOARD" and out["back_moved_m"] > 1.0, out
    acks = [m.result for m in gcs.of("COMMAND_ACK", 1) if m.command == mav.MAV_CMD_DO_SET_MODE]
    assert acks == [mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_ACCEPTED], acks


# ------------------------------------------------------------------ MAVProxy, a real GCS

#: a MAVProxy module (its standard plug-in mechanism) listing every vehicle it hears
SWARMLIST_MODULE = '''
from pymavlink import mavutil
from MAVProxy.modules.lib import mp_module


class SwarmList(mp_module.MPModule):
    def __init__(self, mpstate):
        super().__init__(mpstate, "swarmlist", "every vehicle's mode and altitude",
                         multi_vehicle=True)
        self.vehicles = {}
        self.add_command("swarmlist", self.cmd_list, "list every vehicle")

    def mavlink_packet(self, m):
        sysid, mtype = m.get_srcSystem(), m.get_type()
        if mtype == "HEARTBEAT" and m.type != mavutil.mavlink.MAV_TYPE_GCS:
            v = self.vehicles.setdefault(sysid, {"alt": float("nan")})
            v["mode"] = mavutil.mode_string_v10(m)
            v["armed"] = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mtype == "GLOBAL_POSITION_INT" and sysid in self.vehicles:
            self.vehicles[sysid]["alt"] = m.relative_alt / 1000.0

    def cmd_list(self, args):
        for sysid in sorted(self.vehicles):
            v = self.vehicles[sysid]
            print("SWARM %d %s %d %.2f" % (sysid, v.get("mode"), v["armed"], v["alt"]),
                  flush=True)
        print("SWARM END %d" % len(self.vehicles), flush=True)


def init(mpstate):
    return SwarmList(mpstate)
'''


def _mavproxy() -> str | None:
    here = Path(sys.executable).parent / "mavproxy.py"
    return str(here) if here.exists() else shutil.which("mavproxy.py")


class Session:
    """A headless interactive process: commands on stdin, stdout lines in a queue."""

    def __init__(self, argv: list[str], env: dict[str, str], cwd: Path) -> None:
        self.proc = subprocess.Popen(argv, env=env, cwd=cwd, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip())

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout_s: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            self.log.append(line)
            found = re.search(pattern, line)
            if found:
                return found
        raise AssertionError(f"no {pattern!r} within {timeout_s} s; output:\n" +
                             "\n".join(self.log[-40:]))

    def swarm(self, timeout_s: float = 10.0) -> dict[int, tuple[str, bool, float]]:
        """``swarmlist``: sysid -> (mode, armed, relative altitude m)."""
        self.send("swarmlist")
        out: dict[int, tuple[str, bool, float]] = {}
        while True:
            m = self.expect(r"SWARM (END \d+|(\d+) (\S+) ([01]) (\S+))", timeout_s)
            if m.group(1).startswith("END"):
                return out
            out[int(m.group(2))] = (m.group(3), m.group(4) == "1", float(m.group(5)))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.mark.slow
def test_mavproxy_lists_grid9_and_takes_one_vehicle_over(tmp_path: Path) -> None:
    mavproxy = _mavproxy()
    if mavproxy is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    base = find_free_port_base(10)  # vehicles base..base+8, the GCS base+9
    gcs_port = base + 9
    (tmp_path / "swarmlist.py").write_text(SWARMLIST_MODULE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path)])}
    sim = Session([sys.executable, "-m", "deploy.cli", "sim", "--mission", "grid9",
                   "--render", "off", "--no-zenoh", "--port-base", str(base),
                   "--gcs", f"udpin://127.0.0.1:{gcs_port}", "--out", str(tmp_path / "run")],
                  env, tmp_path)
    gcs = None
    try:
        sim.expect(rf"GCS udpin://127\.0\.0\.1:{gcs_port}", 60)
        gcs = Session([sys.executable, mavproxy, f"--master=udpin:127.0.0.1:{gcs_port}",
                       "--no-state", "--nowait", "--load-module=swarmlist"], env, tmp_path)
        for k in range(1, 10):
            gcs.expect(rf"Detected vehicle {k}:1", 60)
        deadline = time.monotonic() + 20
        seen = gcs.swarm()
        while not all(np.isfinite(v[2]) for v in seen.values()) and time.monotonic() < deadline:
            time.sleep(0.5)  # a vehicle's first GLOBAL_POSITION_INT may still be on its way
            seen = gcs.swarm()
        assert sorted(seen) == list(range(1, 10))  # every vehicle, told apart by sysid
        assert {mode for mode, _, _ in seen.values()} == {"LOITER"}  # PX4 HOLD
        assert all(not armed and abs(alt) < 2.0 for _, armed, alt in seen.values())
        # the operator picks vehicle 4, reads and sets a parameter, arms, takes off
        gcs.send("vehicle 4")
        gcs.expect(r"Set vehicle 4", 10)
        gcs.send("param fetch")
        gcs.expect(r"Received 14 parameters", 30)
        gcs.send("param set MIS_TAKEOFF_ALT 30")
        for _ in range(20):  # the vehicle's PARAM_VALUE echo updates MAVProxy's table
            time.sleep(0.5)
            gcs.send("param show MIS_TAKEOFF_ALT")
            if gcs.expect(r"MIS_TAKEOFF_ALT\s+(\S+)", 10).group(1).startswith("30"):
                break
        else:
            raise AssertionError("MIS_TAKEOFF_ALT not set to 30 from MAVProxy")
        gcs.send("arm throttle")
        gcs.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 10)
        gcs.send("long NAV_TAKEOFF 0 0 0 nan 0 0 nan")
        gcs.expect(r"NAV_TAKEOFF: ACCEPTED", 10)
        deadline = time.monotonic() + 30
        while (alt := gcs.swarm()[4][2]) < 3.0:
            assert time.monotonic() < deadline, f"vehicle 4 did not climb (at {alt} m)"
            time.sleep(0.5)
        assert gcs.swarm()[4][0] == "TAKEOFF"
        # ... and takes HOLD in the climb (MAVProxy's `mode loiter` passes PX4's mode
        # tuple where a number is expected in 1.8.x: the DO_SET_MODE it means is sent)
        gcs.send("long DO_SET_MODE 1 4 3")
        gcs.expect(r"DO_SET_MODE: ACCEPTED", 10)
        time.sleep(2.0)
        mode, armed, alt0 = gcs.swarm()[4]
        assert (mode, armed) == ("LOITER", True)
        time.sleep(3.0)
        after = gcs.swarm()
        assert after[4][0] == "LOITER" and abs(after[4][2] - alt0) < 0.7, (alt0, after[4])
        assert after[4][2] < 29.0  # held, not climbing to MIS_TAKEOFF_ALT
        assert all(after[k][0] == "LOITER" and not after[k][1] for k in after if k != 4)
    finally:
        if gcs is not None:
            gcs.close()
        sim.close()
    truth = (tmp_path / "run" / "truth.jsonl").read_text()
    assert '"via":"gcs"' in truth.replace(" ", "")
