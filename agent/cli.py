"""``swarmsight agent --mission FILE --vehicle-id N`` + Zenoh flags: one vehicle's agent.

Connects to its vehicle over MAVLink (the URL from the mission's vehicle entry), to the
swarm over Zenoh (default endpoints: listen on the mission's port for this vehicle, connect
to the ground station's), takes frames from its camera (``--camera sim``: the simulator's
frames over Zenoh sim keys), and runs :class:`agent.runtime.AgentShell` until the mission
is over or SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

from deploy.mission import MissionError, load_mission
from protocol.zenoh_config import add_zenoh_arguments, settings_from_args


def _camera(kind: str, transport: object, mission: object, vehicle_id: int) -> object | None:
    if kind == "none":
        return None
    from protocol.keys import FleetKeys
    from sim_bridge.camera_client import ZenohCamera

    keys = FleetKeys.for_fleet(mission.fleet)  # type: ignore[attr-defined]
    return ZenohCamera(transport.session, keys, vehicle_id)  # type: ignore[attr-defined]


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code (0 after a clean end of mission or signal)."""
    ap = argparse.ArgumentParser(prog="swarmsight agent", description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", required=True, help="mission file or bundled mission name")
    ap.add_argument("--vehicle-id", type=int, required=True)
    ap.add_argument("--mavlink", default=None, help="override the vehicle's MAVLink URL")
    ap.add_argument("--camera", choices=["sim", "none"], default="sim")
    ap.add_argument("--out", type=Path, default=None, help="folder for agent<N>.jsonl")
    ap.add_argument("--drop-features", type=float, default=0.0, metavar="P",
                    help="fault injection: drop this fraction of received feature messages")
    ap.add_argument("--max-runtime", type=float, default=None, metavar="S")
    add_zenoh_arguments(ap)
    args = ap.parse_args(argv)
    try:
        mission = load_mission(args.mission)
        vehicle = mission.vehicle(args.vehicle_id)
    except MissionError as exc:
        print(f"swarmsight agent: invalid mission: {exc}", file=sys.stderr)
        return 2
    if not 0.0 <= args.drop_features <= 1.0:
        print("swarmsight agent: --drop-features must be in [0, 1]", file=sys.stderr)
        return 2

    from agent.autopilot import MavsdkAutopilot
    from agent.runtime import AgentShell
    from protocol.transport import ZenohTransport

    settings = settings_from_args(args, default_mode=mission.network.mode).with_endpoints(
        listen=[mission.network.vehicle_endpoint(vehicle.id)],
        connect=[mission.network.ground_endpoint])
    url = args.mavlink or vehicle.mavlink
    with ZenohTransport(settings, seed=1000 + vehicle.id) as transport:
        camera = clock = None
        try:
            camera = _camera(args.camera, transport, mission, vehicle.id)
            clock_us = None
            if args.camera == "sim":
                from protocol.keys import FleetKeys
                from sim_bridge.camera_client import SimClock

                clock = SimClock(transport.session, FleetKeys.for_fleet(mission.fleet))
                clock_us = clock.now_us
            autopilot = MavsdkAutopilot(url, log=lambda s: shell.log(s))
            shell = AgentShell(mission, vehicle.id, transport, autopilot, camera, args.out,
                               clock_us=clock_us)
            shell.drop_features = float(args.drop_features)

            async def run() -> int:
                loop = asyncio.get_running_loop()
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.add_signal_handler(sig, shell.stop)
                return await shell.run(args.max_runtime)

            return asyncio.run(run())
        finally:
            for res in (camera, clock):
                if res is not None:
                    res.close()  # type: ignore[attr-defined]


if __name__ == "__main__":
    sys.exit(main())
