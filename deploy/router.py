"""``swarmsight router --mission M [--hosts FILE]``: the fleet's Zenoh router, opened
in-process by zenoh-python (``mode: "router"``; no ``zenohd`` binary needed).

Used by the ``router`` topology of a host map (``deploy.hosts``): every other process is a
Zenoh client of this router, which forwards between them. Same conventions as every
process (``protocol.zenoh_config``: multicast scouting and shared memory off, explicit
endpoints; ``--listen`` overrides the host map's router endpoint) and secure by default:
with a key set made for the router topology (``swarmsight keys M --hosts FILE``) it runs
mutual TLS as the role ``router`` and enforces, per connected role, what that role may say
and receive (``protocol.security.router_access_control``). It runs until SIGINT/SIGTERM
(or ``--duration`` seconds), printing the sessions connected to it every ``--interval`` s.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from types import FrameType

from deploy.hosts import ROUTER, HostMapError, host_map_for
from protocol.mission import EXIT_BAD_MISSION, load_mission_or_report
from protocol.security import (
    add_security_arguments,
    process_settings,
)
from protocol.zenoh_config import add_zenoh_arguments, open_session


def main(argv: list[str] | None = None) -> int:
    """``swarmsight router --mission M [--hosts FILE] [--keys DIR | --insecure]``."""
    ap = argparse.ArgumentParser(prog="swarmsight router", description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", required=True, help="mission file or bundled mission name")
    ap.add_argument("--hosts", default=None, metavar="FILE",
                    help="host map (deploy.hosts); its router endpoint is the listen default")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="stop after S wall seconds (default: until SIGINT/SIGTERM)")
    ap.add_argument("--interval", type=float, default=10.0, metavar="S",
                    help="print the connected sessions every S seconds (0: never)")
    add_zenoh_arguments(ap)
    add_security_arguments(ap)
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight router")
    if mission is None:
        return EXIT_BAD_MISSION
    try:
        hm = host_map_for(mission, args.hosts)
    except HostMapError as exc:
        print(f"swarmsight router: {exc}", file=sys.stderr)
        return EXIT_BAD_MISSION
    default_listen = ([hm.endpoint(mission, ROUTER)] if hm.router_host is not None
                      else [mission.network.endpoint(103)])
    args.mode = "router"
    got = process_settings(args, mission, ROUTER, "swarmsight router", default_mode="router",
                           listen=default_listen)
    if got is None:
        return 2
    settings, security = got
    stop = threading.Event()

    def on_signal(_signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    with open_session(settings) as session:
        print(f"swarmsight router: fleet {mission.fleet!r} ({security}) listening on "
              f"{', '.join(settings.listen)}; zid {session.info.zid()}", flush=True)
        last = 0.0
        while not stop.wait(0.2):
            now = time.monotonic() - t0
            if args.duration is not None and now >= args.duration:
                break
            if args.interval > 0 and now - last >= args.interval:
                last = now
                print(f"swarmsight router: {now:.0f} s, "
                      f"{len(list(session.info.peers_zid()))} peers, "
                      f"{len(list(session.info.routers_zid()))} routers connected", flush=True)
    print("swarmsight router: closed", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
