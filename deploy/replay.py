"""``swarmsight replay RUN_DIR|FILE.mcap``: the report and plots again, from the recording alone.

Reads ``run.mcap`` (``deploy.recording``): the source records (``/records/<file>``, byte
for byte) and the attached small files go back into a folder (``--out``, default
``RUN_DIR/replay``), and ``deploy.report.write_report`` runs on it, so the figures are the
ones of the run's ``report.json`` exactly (the launcher's CPU accounting, measured on the
live processes, is carried over from the recorded report). Prints the summary and whether
every figure matches the recorded ``report.json``.

``--serve foxglove`` plays the recording's channels on a Foxglove WebSocket server
(``--port``, 127.0.0.1) at ``--speed`` times the simulated clock; ``--serve dashboard``
feeds the ground's recorded view (reports, commands, acks, events, phase, team error) to a
read-only dashboard (``ground.dashboard``). Exit code 0 when the report was rebuilt (and,
if a recorded report exists, matches it), 1 otherwise, 2 for an unusable input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.recording import read_recording
from deploy.report import write_report
from protocol.mission import MissionError, load_mission

if TYPE_CHECKING:
    from ground.dashboard import DashboardState

#: report keys the launcher adds from its own measurements of the live processes
LAUNCHER_KEYS = ("cpu_s", "cpu_total_s")
SUMMARY_KEYS = ("converged", "convergence_time_s", "final_formation_error", "min_separation_m",
                "collisions", "max_link_wire_kbps", "real_time_factor", "estimate_error_med")


def recording_path(source: Path) -> Path:
    """``source`` itself when it is a file, else ``source/run.mcap``."""
    source = Path(source)
    return source if source.is_file() else source / "run.mcap"


def restore_run_folder(mcap_path: Path, out: Path) -> dict[str, Any] | None:
    """Write the recording's records and attached files into ``out``; returns the recorded
    ``report.json`` (None when the recording has none). The recorded report itself is not
    written (``write_report`` makes the new one)."""
    records, attachments = read_recording(mcap_path)
    out.mkdir(parents=True, exist_ok=True)
    for name, lines in records.items():
        with open(out / name, "wb") as fh:
            for ln in lines:
                fh.write(ln + b"\n")
    recorded = None
    for name, data in attachments.items():
        if name == "report.json":
            recorded = json.loads(data)
            continue
        target = (out / name).resolve()
        if out.resolve() not in target.parents:  # a hostile attachment name: not written
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
    return recorded


def differences(new: dict[str, Any], old: dict[str, Any]) -> list[str]:
    """The keys whose values differ between two reports (either side missing counts)."""
    return [k for k in sorted(set(new) | set(old)) if new.get(k) != old.get(k)]


def replay(source: Path, out: Path | None = None) -> tuple[dict[str, Any], list[str] | None]:
    """Rebuild the report of the recording at ``source`` (a run folder or ``.mcap``) in
    ``out``; returns (report, differing keys vs the recorded report or None without one)."""
    path = recording_path(source)
    if not path.exists():
        raise FileNotFoundError(f"no recording at {path}")
    out = Path(out) if out is not None else (
        path.parent / "replay" if path.name == "run.mcap" else path.with_suffix(""))
    recorded = restore_run_folder(path, out)
    if not (out / "mission.yaml").exists():
        raise MissionError(f"{path}: the recording carries no mission.yaml")
    mission = load_mission(out / "mission.yaml")
    report = write_report(out, mission)
    diff = None
    if recorded is not None:
        for k in LAUNCHER_KEYS:
            if k in recorded:
                report[k] = recorded[k]
        (out / "report.json").write_text(json.dumps(report, indent=2))
        diff = differences(report, recorded)
    return report, diff


def serve_foxglove(path: Path, port: int, speed: float,
                   on_ready: Callable[[int], object] | None = None) -> int:
    """Play every channel of the recording (but the source records) on a Foxglove
    WebSocket server at ``speed`` times the recorded clock (127.0.0.1:``port``), until the
    end or Ctrl-C; returns the number of messages played. ``on_ready`` receives the bound
    port once the server listens."""
    import foxglove
    from mcap.reader import make_reader

    ctx = foxglove.Context()
    server = foxglove.start_server(name=f"swarmsight replay {path.name}", host="127.0.0.1",
                                   port=port, context=ctx)
    print(f"foxglove: ws://127.0.0.1:{server.port} (replay at {speed:g}x)", flush=True)
    if on_ready is not None:
        on_ready(int(server.port))
    chans: dict[int, foxglove.Channel] = {}
    played = 0
    try:
        with open(path, "rb") as fh:
            t_rec0 = None
            t_wall0 = time.monotonic()
            for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
                if channel.topic.startswith("/records/"):
                    continue
                if channel.id not in chans:
                    sch = None if schema is None else foxglove.Schema(
                        name=schema.name, encoding=schema.encoding, data=schema.data)
                    chans[channel.id] = foxglove.Channel(
                        channel.topic, schema=sch, message_encoding=channel.message_encoding,
                        context=ctx)
                t_rec0 = message.log_time if t_rec0 is None else t_rec0
                due = t_wall0 + (message.log_time - t_rec0) * 1e-9 / max(speed, 1e-6)
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                chans[channel.id].log(message.data, log_time=message.log_time)
                played += 1
    finally:
        server.stop()
    return played


def serve_dashboard(run: Path, port: int, speed: float, linger: bool = True,
                    on_ready: Callable[[str], object] | None = None) -> DashboardState:
    """Feed the ground's recorded view of the run in ``run`` (a restored run folder) to a
    read-only dashboard on 127.0.0.1:``port`` at ``speed`` times the ground's clock; at the
    end keep serving until Ctrl-C (``linger``) or return the final state. ``on_ready``
    receives the URL once the server listens."""
    from deploy.recording import parse_lines, read_lines
    from ground.dashboard import DashboardServer, DashboardState, report_from_record
    from ground.station import view_of

    mission = load_mission(run / "mission.yaml")
    state = DashboardState(mission, replay=True)
    with DashboardServer(state, port=port) as srv:
        print(f"dashboard: {srv.url} (replay at {speed:g}x)", flush=True)
        if on_ready is not None:
            on_ready(srv.url)
        recs = parse_lines(read_lines(run / "ground.jsonl"))
        t0 = time.monotonic()
        alive: set[int] = set()
        phase = "wait_agents"
        for rec in recs:
            t = float(rec.get("t", 0.0))
            wait = t0 + t / max(speed, 1e-6) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            kind = rec.get("kind")
            try:
                if kind == "report":
                    alive.add(int(rec["id"]))
                    state.on_report(rec, view_of(report_from_record(rec), t), t)
                elif kind == "command":
                    state.on_command(int(rec["seq"]), str(rec["name"]), t)
                elif kind == "event":
                    text = str(rec.get("text", ""))
                    state.on_event(text, t)
                    if text.startswith("mission ") and " -> " in text:
                        phase = text.split(" -> ", 1)[1].split(" ", 1)[0]
                    if text.startswith("ack ") and " from " in text:
                        head, tail = text[4:].split(" from ", 1)
                        vid, res = tail.split(":", 1)
                        state.on_ack(int(vid), int(head.split("#", 1)[1]),
                                     res.strip().startswith("ok"), "", t)
                team = float(rec["err"]) if kind == "team" else float("nan")
                state.on_status(phase, team, frozenset(alive), t)
            except (KeyError, TypeError, ValueError, IndexError):
                continue  # a record of another shape: skipped
        print("dashboard: end of the recording" + (" (Ctrl-C to stop)" if linger else ""),
              flush=True)
        while linger:
            time.sleep(1.0)
    return state


def main(argv: list[str] | None = None) -> int:
    """``swarmsight replay RUN_DIR|FILE.mcap [--out DIR] [--serve foxglove|dashboard]``."""
    ap = argparse.ArgumentParser(prog="swarmsight replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("source", type=Path, help="run folder (with run.mcap) or an .mcap file")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the rebuilt records, report and plots "
                         "(default RUN_DIR/replay)")
    ap.add_argument("--serve", choices=("foxglove", "dashboard"), default=None,
                    help="also play the recording to Foxglove or the dashboard")
    ap.add_argument("--port", type=int, default=None,
                    help="port to serve on (default 8765 foxglove, 8600 dashboard)")
    ap.add_argument("--speed", type=float, default=1.0, help="playback speed factor")
    args = ap.parse_args(argv)
    try:
        report, diff = replay(args.source, args.out)
    except (OSError, ValueError) as exc:
        print(f"swarmsight replay: {exc}", file=sys.stderr)
        return 2
    print("report: " + ", ".join(f"{k}={report.get(k)}" for k in SUMMARY_KEYS), flush=True)
    if diff is None:
        print("no recorded report.json to compare with")
    elif diff:
        print(f"differs from the recorded report.json in: {', '.join(diff)}")
    else:
        print(f"identical to the recorded report.json ({len(report)} keys)")
    path = recording_path(args.source)
    try:
        if args.serve == "foxglove":
            serve_foxglove(path, 8765 if args.port is None else args.port, args.speed)
        elif args.serve == "dashboard":
            out = args.out or (path.parent / "replay" if path.name == "run.mcap"
                               else path.with_suffix(""))
            serve_dashboard(Path(out), 8600 if args.port is None else args.port, args.speed)
    except KeyboardInterrupt:
        pass
    return 0 if not diff else 1


if __name__ == "__main__":
    sys.exit(main())
