"""``swarmsight ground --mission FILE`` + Zenoh flags: the ground station.

Validates the mission (errors name the bad field), designs the formation gains or loads
them from the cache (keyed by the formation inputs and the active vehicle set), serves them
through the gains queryable, runs the mission state machine with a live text status, and
records the run in ``--out DIR`` (``ground.jsonl``). Operator commands (start, hold, land,
abort) are read from stdin when it is a terminal, and come from the browser dashboard's
buttons with ``--dashboard [PORT]`` (``ground.dashboard``, 127.0.0.1); ``--foxglove [PORT]``
serves the live channels to Foxglove (``ground.live``). Exit code 0 only if the mission succeeded,
``protocol.mission.EXIT_BAD_MISSION`` (2) for an invalid mission file.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Protocol

import numpy as np

from ground.consistency import ConsistencyConfig
from ground.gains import design_gains, design_switching_gains
from ground.mission_core import GroundConfig
from ground.station import GainsProvider, GroundStation
from ground.steering import script_duration_s
from ground.verdict import VERDICT_SPREAD_K, camera_verdict_margin
from protocol.gains_file import (
    dumps_gains,
    dumps_gains_family,
    is_gains_family,
    loads_gains,
    loads_gains_family,
)
from protocol.mission import EXIT_BAD_MISSION, Mission, load_mission_or_report
from protocol.security import (
    GROUND,
    add_security_arguments,
    process_settings,
)
from protocol.zenoh_config import add_zenoh_arguments, link_lease_s, open_session


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/swarmsight/gains`` (default ``~/.cache/swarmsight/gains``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "swarmsight" / "gains"


def gains_provider(mission: Mission, cache_dir: Path | None,
                   log: Callable[[str], object] = print) -> GainsProvider:
    """A function ``active -> gains file bytes`` (``protocol.gains_file``) for ``mission``:
    designs the gains for the sub-formation of the ``active`` vehicles, cached on disk in
    ``cache_dir`` (None: no cache) by the inputs' hash; ``log`` receives progress lines."""
    shape = np.asarray(mission.formation.shape, float)
    adj = mission.formation.adjacency()

    def provide(active: tuple[int, ...]) -> bytes:
        idx = list(active)
        key = hashlib.sha256(f"{mission.digest()}:{idx}".encode()).hexdigest()[:20]
        path = cache_dir / f"{key}.json" if cache_dir else None
        if path is not None and path.exists():
            text = path.read_text()
            try:
                (loads_gains_family if is_gains_family(text) else loads_gains)(text)
                log(f"gains loaded from cache {path}")
                return text.encode()
            except ValueError as exc:
                log(f"gains cache {path} invalid ({exc}); redesigning")
        sw = mission.formation.switching
        if sw is not None and sw.gains == "joint" and len(idx) == mission.n:
            # switching sensing graphs: the family designed jointly (one gain set per graph)
            fam = design_switching_gains(shape, [mission.formation.adjacency(g)
                                                 for g in range(len(sw.graphs))],
                                         dim=mission.formation.dim)
            text = dumps_gains_family(fam.designs)
            log(f"switching gains designed for {len(sw.graphs)} graphs: "
                f"lambda*={fam.lambda_star:.3f} ({fam.solver}, {fam.solve_time_s:.2f} s)")
            _cache_write(path, text)
            return text.encode()
        lead = mission.formation.leader  # leader-follower: the leader's row is free
        design = design_gains(shape[idx], adj[np.ix_(idx, idx)], dim=mission.formation.dim,
                              leader=idx.index(lead) if lead in idx else None)
        if not design.eig_ok:
            raise ValueError("designed gains failed the eigen-checks")
        text = dumps_gains(design)
        log(f"gains designed for {idx}: lambda*={design.lambda_star:.3f} "
            f"({design.solver}, {design.solve_time_s:.2f} s)")
        _cache_write(path, text)
        return text.encode()

    return provide


def _cache_write(path: Path | None, text: str) -> None:
    """Write a gains file into the cache atomically (None: no cache)."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)


DEFAULT_DASHBOARD_PORT = 8600
DEFAULT_FOXGLOVE_PORT = 8765


class _Closable(Protocol):
    def close(self) -> None: ...


def start_views(station: GroundStation, dashboard_port: int | None,
                foxglove_port: int | None) -> list[_Closable]:
    """Start the dashboard and/or the live Foxglove server on 127.0.0.1 as observers of
    ``station`` (None: not wanted), print their URLs; returns them (close at the end)."""
    views: list[_Closable] = []
    if dashboard_port is not None:
        from ground.dashboard import DashboardServer, DashboardState

        state = DashboardState(station.mission)
        station.observers.append(state)

        def command(cmd: str) -> str:
            station.operator(cmd)
            return "queued for the station"

        def steer(forward: float, right: float, yaw_rate: float) -> str:
            station.steer(forward, right, yaw_rate)
            return f"leader {station.leader} steered"

        try:
            srv = DashboardServer(state, port=dashboard_port, command_sink=command,
                                  steer_sink=steer if station.leader is not None else None
                                  ).start()
        except OSError as exc:  # port taken: the mission goes on without a dashboard
            print(f"dashboard: cannot listen on 127.0.0.1:{dashboard_port}: {exc}", flush=True)
        else:
            views.append(srv)
            print(f"dashboard: {srv.url}", flush=True)
    if foxglove_port is not None:
        from ground.live import LiveFoxglove

        try:
            live = LiveFoxglove(station.mission, port=foxglove_port)
        except Exception as exc:  # foxglove-sdk raises its own error type for a taken port
            print(f"foxglove: cannot listen on 127.0.0.1:{foxglove_port}: {exc}", flush=True)
        else:
            station.observers.append(live)
            views.append(live)
            print(f"foxglove: ws://127.0.0.1:{live.port}", flush=True)
    return views


def main(argv: list[str] | None = None) -> int:
    """``swarmsight ground --mission FILE``; returns 0 only if the mission succeeded."""
    ap = argparse.ArgumentParser(prog="swarmsight ground", description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", required=True, help="mission file or bundled mission name")
    ap.add_argument("--out", type=Path, default=None, help="run folder (ground.jsonl)")
    ap.add_argument("--gains-cache", type=Path, default=None,
                    help=f"gains cache folder (default {default_cache_dir()}); 'none' disables")
    ap.add_argument("--no-auto-start", action="store_true",
                    help="wait for the operator's 'start' instead of starting when all are ready")
    ap.add_argument("--timeout", type=float, default=None,
                    help="wall-clock limit in seconds (default: from the mission)")
    ap.add_argument("--quiet", action="store_true", help="no live status lines")
    ap.add_argument("--rejoin", type=float, default=0.0, metavar="S",
                    help="held for a lost vehicle: resume when it reports again within S "
                         "simulated seconds, else land (0: land after the hold)")
    ap.add_argument("--ready-timeout", type=float, default=180.0, metavar="S",
                    help="end the mission when not every vehicle is ready S wall seconds "
                         "after the start was asked for, naming who and why (0: wait)")
    ap.add_argument("--reform-on-loss", action="store_true",
                    help="when a vehicle is lost in flight, redesign the gains for the rest "
                         "(>= 3) and re-form, instead of holding and landing")
    ap.add_argument("--dashboard", type=int, nargs="?", const=DEFAULT_DASHBOARD_PORT,
                    default=None, metavar="PORT",
                    help=f"serve the browser dashboard on 127.0.0.1:PORT "
                         f"(default {DEFAULT_DASHBOARD_PORT}; 0: any free port)")
    ap.add_argument("--foxglove", type=int, nargs="?", const=DEFAULT_FOXGLOVE_PORT,
                    default=None, metavar="PORT",
                    help=f"serve the live channels to Foxglove (WebSocket) on 127.0.0.1:PORT "
                         f"(default {DEFAULT_FOXGLOVE_PORT})")
    add_zenoh_arguments(ap)
    add_security_arguments(ap)
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight ground")
    if mission is None:
        return EXIT_BAD_MISSION
    cache = None if str(args.gains_cache) == "none" else (args.gains_cache or default_cache_dir())
    fl = mission.flight
    speed = mission.sim.speed_factor
    # the ground runs on wall time; mission times are simulated seconds (speed factor)
    cfg = GroundConfig(converge_error=fl.converge_error, converge_hold_s=fl.converge_hold_s / speed,
                       hold_after_converged_s=5.0 / speed, report_timeout_s=5.0 / speed,
                       formation_timeout_s=fl.mission_timeout_s / speed,
                       takeoff_timeout_s=max(60.0, fl.takeoff_timeout_s) / speed,
                       landing_timeout_s=90.0 / speed, auto_start=not args.no_auto_start,
                       ready_timeout_s=args.ready_timeout,
                       reform_on_loss=args.reform_on_loss, rejoin_s=args.rejoin / speed,
                       shape=[list(r) for r in mission.formation.shape],
                       steer_duration_s=script_duration_s(mission.formation.steer) / speed,
                       converge_margin=camera_verdict_margin(any(
                           v.camera.effective_pitch_deg < 45.0 for v in mission.vehicles)),
                       converge_spread_k=VERDICT_SPREAD_K,
                       consistency=ConsistencyConfig(grace_s=2.0 / speed, silent_s=3.0 / speed,
                                                     stuck_takeoff_s=20.0 / speed))
    got = process_settings(args, mission, GROUND, "swarmsight ground",
                           listen=[mission.network.ground_endpoint])
    if got is None:
        return 2
    settings = got[0]
    lease = link_lease_s(settings)
    if lease is not None and lease > cfg.consistency.silent_s:  # a lossy radio's lease
        cfg = replace(cfg, consistency=replace(cfg.consistency, silent_s=lease))
    timeout = args.timeout or (fl.mission_timeout_s + 3 * 90.0) / speed + 60.0
    with open_session(settings) as session:
        station = GroundStation(mission, session, gains_provider(mission, cache),
                                out_dir=args.out, config=cfg, live=not args.quiet)
        views = start_views(station, args.dashboard, args.foxglove)
        try:
            station.open()
            if sys.stdin is not None and sys.stdin.isatty():
                def read_operator() -> None:
                    for line in sys.stdin:
                        parts = line.split()
                        if parts[:1] == ["steer"] and len(parts) == 4:  # steer F R YAW
                            try:
                                f, r, w = (float(x) for x in parts[1:])
                                station.steer(f, r, w, hold_s=3.0)
                            except ValueError:
                                print("steer FORWARD RIGHT YAW_RATE (m/s, m/s, deg/s)")
                            continue
                        station.operator(line)

                threading.Thread(target=read_operator, daemon=True).start()
                print("operator commands: start, hold, land, abort"
                      + (", steer FORWARD RIGHT YAW_RATE (3 s)" if station.leader is not None
                         else ""), flush=True)
            ok = station.run(timeout)
        except KeyboardInterrupt:
            station.say("interrupted: commanding land")
            ok = False
        finally:
            station.close()
            for v in views:
                v.close()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
