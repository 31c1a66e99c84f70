"""Ground station over real Zenoh on loopback: gains queryable, presence, commands, rogue
peers (two sessions, explicit endpoints, multicast scouting off)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from agent.controller import GainsController
from agent.core import AgentCore, CoreConfig
from ground.cli import gains_provider
from ground.mission_core import OutCommand
from ground.station import GroundStation, clock_sequence
from protocol.keys import FleetKeys
from protocol.messages import (
    Ack,
    AgentPhase,
    AgentReport,
    Command,
    GainsReply,
    GroundStatus,
)
from protocol.mission import load_mission
from protocol.transport import Received, ZenohTransport
from protocol.zenoh_config import ZenohSettings, open_session


@pytest.fixture()
def pair(tmp_path, free_port):
    mission = load_mission("triangle3")
    port = free_port()
    gs = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",))
    ags = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",))
    with open_session(gs) as session, ZenohTransport(ags) as agent:
        station = GroundStation(mission, session, gains_provider(mission, tmp_path / "cache"),
                                out_dir=tmp_path, live=False)
        station.open()
        try:
            yield mission, station, agent
        finally:
            station.close()


def _wait(cond, timeout_s: float = 10.0) -> bool:
    """Poll ``cond`` until true or the ceiling passes (only a ceiling: never a fixed wait)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def _get_gains(agent: ZenohTransport, keys: FleetKeys, vid: int) -> list[Received]:
    """The successful replies of the gains queryable (error replies are skipped)."""
    return agent.query(keys.gains(vid), timeout_s=3.0)


def test_gains_queryable_hands_out_valid_gains(pair, tmp_path) -> None:
    mission, station, agent = pair
    keys = FleetKeys.for_fleet(mission.fleet)
    ok: list[Received] = []

    def answered() -> bool:  # the queryable's declaration may still be on its way
        ok[:] = _get_gains(agent, keys, 1)
        return bool(ok)

    assert _wait(answered)
    assert len(ok) == 1
    gr = GainsReply.decode(ok[0].payload)
    assert gr.vehicle_id == 1 and gr.gains_version == 1 and gr.active == (0, 1, 2)
    ctrl = GainsController(gr.gains, gr.active, 1, mission.flight)
    assert ctrl.neighbours == (0, 2)
    # the agent core accepts them and then obeys 'start'
    core = AgentCore(1, np.asarray(mission.formation.shape),
                     CoreConfig(flight=mission.flight),
                     controller_factory=lambda g: GainsController(g[0], g[1], 1, mission.flight))
    assert core.set_gains((gr.gains, gr.active), gr.gains_version) is None
    # the design went to the cache and is reused
    assert list((tmp_path / "cache").glob("*.json"))
    again = gains_provider(mission, tmp_path / "cache")((0, 1, 2))
    assert again == gr.gains
    # a vehicle outside the mission gets an error reply (seen as such), not gains
    replies = list(agent.session.get(keys.gains(7), timeout=3.0))
    assert len(replies) == 1 and replies[0].ok is None
    assert replies[0].err is not None and b"no gains" in replies[0].err.payload.to_bytes()
    assert _get_gains(agent, keys, 7) == []


def test_presence_reports_and_rogue_messages(pair) -> None:
    mission, station, agent = pair
    keys = FleetKeys.for_fleet(mission.fleet)
    agent.declare_token(keys.alive_uav(2))
    # what a healthy agent on the ground reports
    good = AgentReport(sender=2, sequence=1, stamp_us=1, phase=AgentPhase.READY, failsafes=(),
                       altitude_m=0.0, gains_version=0, local_error=float("nan"),
                       avoidance_rad=0.0, stopped=False, gridlock="", speed_mps=0.0,
                       neighbours=()).encode()
    garbage = [b"", b"\x00", b"\x95\x14\x01\x00\x00\x00", b"\xff" * 3000,
               Command(1, 1, 1, "land").encode(), good[:-3] + b"\xc1\xc1\xc1"]
    # publish only once the station's subscriptions have reached this peer (an event, not
    # a fixed sleep): the exact reject counts below need every sample delivered
    assert _wait(lambda: agent.has_subscribers(keys.status(2))
                 and agent.has_subscribers(keys.status(1)) and agent.has_subscribers(keys.ack(2)))
    for g in garbage:
        agent.publish(keys.status(2), g)
        agent.publish(keys.ack(2), g)
    agent.publish(keys.status(1), good)  # sender 2 on vehicle 1's key: rejected
    agent.publish(keys.status(2), good)
    agent.publish(keys.ack(2), Ack(2, 1, 5, 99, True, "").encode())
    def done() -> bool:  # every sample delivered and handled (a loaded machine is slow)
        r = station.rejects.snapshot()
        return (2 in station.views and 2 in station.alive
                and sum(v for k, v in r.items() if k.startswith("status/")) >= len(garbage)
                and sum(v for k, v in r.items() if k.startswith("ack/")) >= len(garbage) - 1
                and r.get("status/sender", 0) >= 1)

    deadline = time.time() + 10
    while time.time() < deadline and not done():
        station.poll_inputs(1.0)
        time.sleep(0.05)
    assert 2 in station.alive
    assert station.views[2].phase == "ready"
    rej = station.rejects.snapshot()
    assert sum(v for k, v in rej.items() if k.startswith("status/")) >= len(garbage)
    assert sum(v for k, v in rej.items() if k.startswith("ack/")) >= len(garbage) - 1
    assert rej.get("status/sender", 0) >= 1


def test_commands_and_status_reach_agents(pair) -> None:
    mission, station, agent = pair
    keys = FleetKeys.for_fleet(mission.fleet)
    cmds = agent.subscribe(keys.command)
    st = agent.subscribe(keys.ground_status)
    # the station cannot see this subscription, so it repeats (as it does in flight) until
    # both have arrived: delivery is the event waited for, with a generous ceiling
    deadline = time.time() + 10
    got_c = got_s = None
    while time.time() < deadline and (got_c is None or got_s is None):
        station.send_command(OutCommand(3, "takeoff"))
        station.publish_status()
        got_c = got_c or cmds.get(0.2)
        got_s = got_s or st.get(0.05)
    assert got_c is not None and got_s is not None
    c = Command.decode(got_c.payload)
    # the wire number follows the clock (increases across a ground restart)
    assert c.command == "takeoff" and c.sequence == station.wire_sequence(3)
    assert c.sequence >= clock_sequence(time.time() - 60) and c.args["gains_version"] == 1
    s = GroundStatus.decode(got_s.payload)
    assert s.phase == "wait_agents" and s.active == (0, 1, 2)
    # every resend of core command 3 keeps its wire number, and the agent's ack of that
    # number comes back to the core as an ack of command 3
    for item in cmds.drain():
        assert Command.decode(item.payload).sequence == c.sequence
    time.sleep(0.3)  # a later resend: the wire number must not follow the clock any more
    station.send_command(OutCommand(3, "takeoff"))
    again = cmds.get(5.0)
    assert again is not None and Command.decode(again.payload).sequence == c.sequence
    assert _wait(lambda: agent.has_subscribers(keys.ack(1)))
    agent.publish(keys.ack(1), Ack(1, 1, 5, c.sequence, True, "").encode())
    acks: list = []
    assert _wait(lambda: bool(acks.extend(station.poll_inputs(0.2)) or acks))
    assert acks == [(1, 3, True, "")]
