"""``swarmsight agent --mission FILE --vehicle-id N`` + Zenoh flags: one vehicle's agent.

Connects to its vehicle over MAVLink (the URL from the mission's vehicle entry), to the
swarm over Zenoh (default endpoints: listen on the mission's port for this vehicle, connect
to the ground station's), takes frames from its camera (``--camera sim``: the simulator's
frames over Zenoh sim keys; the vision engine runs in a worker process of its own unless
``--vision thread``), and runs :class:`agent.shell.AgentShell` until the mission
is over or SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

from agent.autopilot import MavsdkAutopilot
from agent.shell import AgentShell
from agent.sim_camera import SimClock, ZenohCamera
from protocol.keys import FleetKeys
from protocol.mission import EXIT_BAD_MISSION, MissionError, load_mission_or_report
from protocol.security import (
    add_security_arguments,
    process_settings,
    vehicle_role,
)
from protocol.transport import ZenohTransport
from protocol.zenoh_config import add_zenoh_arguments, link_lease_s

PROG = "swarmsight agent"


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 after a clean end of mission or signal)."""
    ap = argparse.ArgumentParser(prog=PROG, description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--mission", required=True, help="mission file or bundled mission name")
    ap.add_argument("--vehicle-id", type=int, required=True)
    ap.add_argument("--mavlink", default=None, help="override the vehicle's MAVLink URL")
    ap.add_argument("--camera", choices=["sim", "none"], default="sim")
    ap.add_argument("--out", type=Path, default=None, help="folder for agent<N>.jsonl")
    ap.add_argument("--drop-features", type=float, default=0.0, metavar="P",
                    help="fault injection: drop this fraction of received feature messages")
    ap.add_argument("--max-runtime", type=float, default=None, metavar="S")
    ap.add_argument("--vision", choices=["process", "thread"], default="process",
                    help="run the vision engine in a worker process (default) or on a thread "
                         "of the agent")
    add_zenoh_arguments(ap)
    add_security_arguments(ap)
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, PROG)
    if mission is None:
        return EXIT_BAD_MISSION
    try:
        vehicle = mission.vehicle(args.vehicle_id)
    except MissionError as exc:
        print(f"{PROG}: invalid mission: {exc}", file=sys.stderr)
        return EXIT_BAD_MISSION
    if not 0.0 <= args.drop_features <= 1.0:
        print(f"{PROG}: --drop-features must be in [0, 1]", file=sys.stderr)
        return 2

    got = process_settings(args, mission, vehicle_role(vehicle.id), PROG,
                           listen=[mission.network.vehicle_endpoint(vehicle.id)],
                           connect=[mission.network.ground_endpoint])
    if got is None:
        return 2
    settings, security = got
    url = args.mavlink or vehicle.mavlink
    keys = FleetKeys.for_fleet(mission.fleet)
    with ZenohTransport(settings, seed=1000 + vehicle.id) as transport:
        camera: ZenohCamera | None = None
        clock: SimClock | None = None
        try:
            clock_us = None
            if args.camera == "sim":
                camera = ZenohCamera(transport.session, keys, vehicle.id)
                clock = SimClock(transport.session, keys, vehicle.id)
                clock_us = clock.now_us
            autopilot = MavsdkAutopilot(url, log=lambda s: shell.log(s))
            shell = AgentShell(mission, vehicle.id, transport, autopilot, camera, args.out,
                               clock_us=clock_us)
            shell.drop_features = float(args.drop_features)
            lease = link_lease_s(settings)  # wall s; the agent's clock runs at the speed
            if lease is not None:
                shell.ground_status_s = max(3.0, lease * mission.sim.speed_factor)
            if clock is not None:
                shell.clock_rate = clock.rate
            shell.vision_process = args.vision == "process"
            shell.open_inputs()  # every declaration before the peers that dial us connect

            async def run() -> int:
                loop = asyncio.get_running_loop()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.add_signal_handler(sig, shell.stop)
                return await shell.run(args.max_runtime)

            return asyncio.run(run())
        finally:
            if camera is not None:
                camera.close()
            if clock is not None:
                clock.close()


if __name__ == "__main__":
    sys.exit(main())
