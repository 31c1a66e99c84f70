"""An agent's inputs under a rogue peer (real Zenoh, loopback): malformed commands, ground
status and feature frames are rejected and counted; valid ones still get through."""

from __future__ import annotations

import time

import numpy as np

from agent.shell import AgentShell
from protocol.feature_frame import FeatureFrame
from protocol.messages import Command, GroundStatus
from protocol.mission import load_mission
from protocol.transport import ZenohTransport


def test_agent_inputs_survive_rogue_peer(zenoh_pair: tuple[ZenohTransport, ZenohTransport]
                                         ) -> None:
    m = load_mission("triangle3")
    agent_tr, rogue = zenoh_pair
    shell = AgentShell(m, 0, agent_tr, autopilot=None, camera=None)
    shell.open_inputs()
    k = shell.keys
    # publish once the agent's subscriptions have reached the rogue (an event, not a fixed
    # sleep): the exact reject counts below need every sample delivered
    deadline = time.monotonic() + 10
    while not (rogue.has_subscribers(k.command) and rogue.has_subscribers(k.ground_status)):
        assert time.monotonic() < deadline, "the agent's subscriptions never arrived"
        time.sleep(0.02)
    rng = np.random.default_rng(0)
    good_cmd = Command(65535, 7, 1, "takeoff", -1, {"epoch": 3.0}).encode()
    good_status = GroundStatus(3, 1, 1, "takeoff", 1, (0, 1, 2)).encode()
    junk = [b"", b"\xc1", b"\x93\x03\x01", bytes(rng.integers(0, 256, 300, dtype=np.uint8)),
            good_cmd[:-2], good_status + b"\x00", FeatureFrame.__name__.encode()]
    for j in junk:
        rogue.publish(k.command, j)
        rogue.publish(k.ground_status, j)
    rogue.publish(k.command, Command(65535, 8, 1, "takeoff", 5).encode())  # not for us
    rogue.publish(k.ground_status, good_status)
    # the agent judges a command's age against the ground's clock seen in its status
    # (agent.command_gate): the status comes first, as the ground's 2 Hz beat does
    deadline = time.time() + 5
    cmds: list = []
    while time.time() < deadline and shell.ground_phase != "takeoff":
        shell.poll_ground_status()
        cmds += shell.poll_commands()
        time.sleep(0.05)
    rogue.publish(k.command, good_cmd)
    while time.time() < deadline and not cmds:
        shell.poll_ground_status()
        cmds += shell.poll_commands()
        time.sleep(0.05)
    assert [c.name for c in cmds] == ["takeoff"] and cmds[0].epoch == 3
    assert shell.ground_phase == "takeoff" and shell.ground_active == (0, 1, 2)
    rej = shell.rejects.snapshot()
    assert sum(v for key, v in rej.items() if key.startswith("cmd/")) == len(junk)
    assert sum(v for key, v in rej.items() if key.startswith("ground_status/")) == len(junk)
