"""``swarmsight sim --mission FILE``: run the embedded simulator until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from protocol.mission import EXIT_BAD_MISSION, load_mission_or_report
from protocol.security import (
    SIM,
    add_security_arguments,
    process_settings,
)
from protocol.zenoh_config import add_zenoh_arguments
from sim_bridge.simulator import SimOptions, Simulator

#: exit status for bad options, faults or ports in use
EXIT_BAD_OPTIONS = 2


def build_parser() -> argparse.ArgumentParser:
    """The ``swarmsight sim`` argument parser (zenoh-python's flags included)."""
    ap = argparse.ArgumentParser(prog="swarmsight sim", description=__doc__)
    ap.add_argument("--mission", required=True, help="mission file or bundled mission name")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="run folder for truth.jsonl and sim_summary.json (default: none)")
    ap.add_argument("--speed", type=float, default=None,
                    help="real-time factor to run at (default: mission sim.speed_factor)")
    ap.add_argument("--port-base", type=int, default=None,
                    help="MAVLink UDP port of vehicle 0 (vehicle i uses base + i)")
    ap.add_argument("--render", choices=["worker", "inline", "off"], default="worker",
                    help="render cameras in a worker process (default), inline, or not at all")
    ap.add_argument("--render-workers", type=int, default=1,
                    help="render processes in worker mode (default 1)")
    ap.add_argument("--backend", choices=["auto", "gl", "cv"], default=None,
                    help="renderer backend (default: mission sim.render_backend)")
    ap.add_argument("--duration", type=float, default=None,
                    help="stop after this many simulated seconds")
    ap.add_argument("--gcs", default=None, metavar="URL",
                    help="ground-control link of every vehicle, PX4 SITL style: the GCS "
                         "listens at udpin://HOST:PORT or sends to udpout://HOST:PORT; "
                         "'none' turns it off (default: mission sim.gcs_mavlink, "
                         "udpin://0.0.0.0:14550)")
    ap.add_argument("--no-zenoh", action="store_true",
                    help="do not open a Zenoh session (no cameras or clock published)")
    add_zenoh_arguments(ap)
    add_security_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 on a clean shutdown, :data:`EXIT_BAD_MISSION` on a bad
    mission, :data:`EXIT_BAD_OPTIONS` on bad options or ports in use."""
    args = build_parser().parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight sim")
    if mission is None:
        return EXIT_BAD_MISSION
    if args.speed is not None and not 0 < args.speed <= 100:
        print("swarmsight sim: --speed must be in (0, 100]", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    zenoh_settings = None
    if not args.no_zenoh:
        got = process_settings(args, mission, SIM, "swarmsight sim")
        if got is None:
            return EXIT_BAD_OPTIONS
        zenoh_settings = got[0]
    opts = SimOptions(out_dir=Path(args.out) if args.out else None, speed_factor=args.speed,
                      port_base=args.port_base, render=args.render,
                      render_workers=args.render_workers,
                      render_backend=args.backend, zenoh=zenoh_settings,
                      gcs_url=None if args.gcs is None else
                      ("" if args.gcs.lower() == "none" else args.gcs))
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Simulator(mission, opts) as sim:
            ports = [ep.remote[1] if ep.remote else ep.local_address[1] for ep in sim.endpoints]
            gcs = sim.gcs.url if sim.gcs is not None else "off"
            print(f"swarmsight sim: {mission.name}, {mission.n} vehicles, MAVLink ports "
                  f"{ports}, GCS {gcs}, render {sim.render_backend}, speed {sim.speed:g}",
                  flush=True)
            t0 = time.monotonic()

            def status(st: dict[str, Any]) -> None:
                print("swarmsight sim: " + " ".join(f"{k}={v}" for k, v in st.items()),
                      flush=True)

            sim.run(stop, duration_s=args.duration, on_status=status)
            summary = sim.summary()
            print(f"swarmsight sim: stopped at t={sim.t:.2f} s after "
                  f"{time.monotonic() - t0:.1f} s wall, achieved RTF "
                  f"{summary['achieved_rtf']}", flush=True)
            print(json.dumps({"achieved_rtf": summary["achieved_rtf"],
                              "counters": summary["counters"]}), flush=True)
    except (ValueError, OSError) as exc:  # bad faults/options, ports in use
        print(f"swarmsight sim: {exc}", file=sys.stderr)
        return EXIT_BAD_OPTIONS
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0
