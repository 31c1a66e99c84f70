"""The browser dashboard of the ground station: ``swarmsight ground --dashboard [PORT]``.

:class:`DashboardState` is the page's model, fed by the station (it is a
``ground.station.StationObserver``) or by ``swarmsight replay`` from a recording:
the agents' reports, the commands sent and their acks, events, the mission phase and the
team error. :meth:`DashboardState.snapshot` is the JSON the page polls.

:class:`DashboardServer` serves it on 127.0.0.1 (standard library HTTP server, one thread
per request): ``GET /`` the page and ``/static/<file>`` (``ground/static``: HTML, JS and
CSS shipped with the package, no build step, nothing fetched from the network),
``GET /api/state`` the snapshot, ``POST /api/command`` ``{"command": "hold"}`` an operator
command (start, hold, land, abort) handed to the station's operator queue, so it takes
the station's normal command path (sequence numbers, resends, acks, authentication).
In a leader-follower mission ``POST /api/steer`` ``{"forward": 1.0, "right": 0.0,
"yaw_rate": 5.0}`` (m/s in the leader's frame, deg/s clockwise +) steers the leader (the
page sends it 5 times a second while the arrow keys, or W A S D and Q E, are held).
Malformed requests get a 4xx answer and are counted; a browser that goes away mid-answer
is ignored.

The top view shows the team as the ground sees it: positions solved from the agents'
relative estimates (``ground.mission_core.team_layout``, vehicle ``ids[0]`` at the origin,
heading 0; no truth), with the desired formation placed on it
(``protocol.formation.placed_formation``). Metres; x east-like, y north-like.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from ground.mission_core import AgentView, team_layout
from protocol.errors import RejectCounter
from protocol.formation import placed_formation
from protocol.messages import AgentReport
from protocol.mission import Mission

STATIC_DIR = Path(__file__).resolve().parent / "static"
OPERATOR_COMMANDS = ("start", "hold", "land", "abort")
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                  ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
MAX_BODY_BYTES = 4096


def report_from_record(rec: dict[str, Any]) -> AgentReport:
    """The :class:`AgentReport` of one ``report`` record of ``ground.jsonl``
    (``AgentReport.to_record``; replay). Raises ``KeyError``/``TypeError``/``ValueError``
    on a record of another shape."""
    err = rec.get("err")
    return AgentReport(
        sender=int(rec["id"]), sequence=int(rec["seq"]), stamp_us=int(rec["stamp_us"]),
        phase=str(rec["phase"]), failsafes=tuple(str(f) for f in rec.get("failsafes", ())),
        altitude_m=float(rec["alt"]), gains_version=int(rec.get("gains", 0)),
        local_error=float("nan") if err is None else float(err),
        avoidance_rad=float(rec.get("avoid", 0.0)), stopped=bool(rec.get("stopped", False)),
        gridlock=str(rec.get("gridlock", "none")), speed_mps=float(rec.get("speed", 0.0)),
        neighbours=tuple(tuple(int(x) for x in nb) for nb in rec.get("nb", ())),  # type: ignore[misc]
        tx_bps=float(rec.get("tx_bps", 0.0)), rx_bps=float(rec.get("rx_bps", 0.0)),
        rejects=int(rec.get("rejects", 0)),
        velocity_cmps=tuple(int(v) for v in rec.get("vel", (0, 0)))[:2],  # type: ignore[arg-type]
        slot=int(rec.get("slot", -1)))


def _finite(x: float) -> float | None:
    return round(float(x), 4) if x is not None and math.isfinite(x) else None


class DashboardState:
    """What the page shows (module docstring); thread-safe. Times ``t`` are the feeder's
    clock in seconds (the station's mission clock, or simulated seconds in replay)."""

    def __init__(self, mission: Mission, replay: bool = False, history: int = 600) -> None:
        self.mission = mission
        self.replay = replay
        self._lock = threading.Lock()
        self.reports: dict[int, dict[str, Any]] = {}
        self.views: dict[int, AgentView] = {}
        self.alive: set[int] = set()
        self.phase = "wait_agents"
        self.team_error = float("nan")
        self.t = 0.0
        self.errors: deque[tuple[float, float]] = deque(maxlen=history)
        self.events: deque[tuple[float, str]] = deque(maxlen=14)
        self.commands: deque[dict[str, Any]] = deque(maxlen=8)
        self.operator_log: deque[tuple[float, str, str]] = deque(maxlen=8)

    # ------------------------------------------------------------ observer (station)
    def on_report(self, record: dict[str, Any], view: AgentView, t: float) -> None:
        """An agent's decoded report (its ``to_record`` form) and the core's view of it."""
        with self._lock:
            vid = int(record["id"])
            self.reports[vid] = dict(record)
            self.views[vid] = view
            self.t = max(self.t, t)

    def on_command(self, seq: int, name: str, t: float) -> None:
        """The station sent (or resent) command ``seq``."""
        with self._lock:
            for c in self.commands:
                if c["seq"] == seq:
                    c["sent"] += 1
                    return
            self.commands.append({"seq": int(seq), "name": str(name), "t": round(t, 2),
                                  "sent": 1, "acks": {}})

    def on_ack(self, vehicle: int, seq: int, ok: bool, reason: str, t: float) -> None:
        """Vehicle ``vehicle`` acknowledged command ``seq``."""
        with self._lock:
            for c in self.commands:
                if c["seq"] == seq:
                    c["acks"][str(vehicle)] = "ok" if ok else f"refused {reason}".strip()

    def on_event(self, text: str, t: float) -> None:
        """A station event line (phase changes, acks, losses ...)."""
        with self._lock:
            self.events.append((t, str(text)))

    def on_status(self, phase: str, team_error: float, alive: set[int] | frozenset[int],
                  t: float) -> None:
        """The station's state after a tick."""
        with self._lock:
            self.phase = str(phase)
            self.alive = set(alive)
            self.t = max(self.t, t)
            if math.isfinite(team_error) and (team_error != self.team_error or
                                              not self.errors or t - self.errors[-1][0] >= 0.5):
                self.errors.append((round(t, 2), round(float(team_error), 5)))
            self.team_error = float(team_error)

    def on_operator(self, command: str, answer: str, t: float) -> None:
        """An operator request from the page and what became of it."""
        with self._lock:
            self.operator_log.append((t, command, answer))

    # ------------------------------------------------------------ page model
    def snapshot(self) -> dict[str, Any]:
        """The JSON document the page polls (``GET /api/state``)."""
        m = self.mission
        with self._lock:
            reports = dict(self.reports)
            views = dict(self.views)
            alive = set(self.alive)
            ids = tuple(v.id for v in m.vehicles if v.id in views)
            layout = team_layout(views, ids) if len(ids) >= 3 else None
            vehicles = []
            for v in m.vehicles:
                r = reports.get(v.id, {})
                view = views.get(v.id)
                ages = [nb[1] for nb in view.neighbours] if view else []
                vehicles.append({
                    "id": v.id, "alive": v.id in alive, "phase": r.get("phase", "unknown"),
                    "altitude_m": _finite(float(r["alt"])) if "alt" in r else None,
                    "local_error": r.get("err"), "failsafes": r.get("failsafes", []),
                    "gains": r.get("gains"), "estimates": len(ages),
                    "estimate_age_s": round(min(ages), 2) if ages else None,
                    "report_age_s": round(self.t - view.seen_s, 2) if view else None,
                    "tx_bps": r.get("tx_bps"), "rx_bps": r.get("rx_bps")})
            links = {f"uav{i}->uav{j}": reports[i].get("tx_bps", 0.0)
                     for i in sorted(reports) for j in m.formation.neighbours(i)}
            top: dict[str, Any] = {"positions": None, "desired": None}
            if layout is not None:
                lay = {vid: layout[k] for k, vid in enumerate(ids)}
                pos = np.array([lay[i] for i in ids])
                shape = np.asarray(m.formation.shape, float)[list(ids), :2]
                placed = placed_formation(pos, shape)
                top = {"ids": list(ids), "positions": np.round(pos, 3).tolist(),
                       "desired": np.round(placed, 3).tolist()
                       if np.all(np.isfinite(placed)) else None}
            return {
                "mission": m.name, "n": m.n, "replay": self.replay, "t": round(self.t, 2),
                "phase": self.phase, "team_error": _finite(self.team_error),
                "converge_error": m.flight.converge_error,
                "budget_bytes_per_s": m.link.budget_bytes_per_s,
                "edges": [list(e) for e in m.formation.edges], "vehicles": vehicles,
                "top": top, "links": links, "error_history": list(self.errors),
                "commands": [dict(c, acks=dict(c["acks"])) for c in self.commands],
                "events": [f"{t:7.1f}s {e}" for t, e in self.events],
                "operator": [{"t": round(t, 2), "command": c, "answer": a}
                             for t, c, a in self.operator_log]}


#: ``sink(command) -> answer``: queue an operator command; raises ValueError when refused
CommandSink = Callable[[str], str]
#: ``sink(forward_mps, right_mps, yaw_rate_dps) -> answer``: steer the leader
SteerSink = Callable[[float, float, float], str]
#: bounds of a steering request (m/s, deg/s)
MAX_STEER_MPS = 5.0
MAX_STEER_DPS = 30.0


class DashboardServer:
    """The dashboard's HTTP server on ``host:port`` (``port`` 0: any free one) in a daemon
    thread; ``command_sink`` None makes the page read-only (replay)."""

    def __init__(self, state: DashboardState, port: int = 0, host: str = "127.0.0.1",
                 command_sink: CommandSink | None = None,
                 steer_sink: SteerSink | None = None) -> None:
        self.state = state
        self.command_sink = command_sink
        self.steer_sink = steer_sink
        self.rejects = RejectCounter()
        self._t0 = time.monotonic()
        handler = _make_handler(self)
        self.httpd = ThreadingHTTPServer((host, port), handler)
        self.httpd.daemon_threads = True
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="dashboard",
                                        daemon=True)

    @property
    def port(self) -> int:
        """The bound TCP port."""
        return int(self.httpd.server_address[1])

    @property
    def url(self) -> str:
        """``http://host:port/``."""
        host = self.httpd.server_address[0]
        return f"http://{host!s}:{self.port}/"

    def start(self) -> DashboardServer:
        """Serve in the background; returns self."""
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and release the port (idempotent)."""
        if self._thread.is_alive():
            self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> DashboardServer:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def command(self, body: bytes) -> tuple[int, dict[str, Any]]:
        """Handle a ``POST /api/command`` body: (HTTP status, JSON answer)."""
        try:
            req = json.loads(body.decode("utf-8"))
            cmd = str(req["command"]).strip().lower() if isinstance(req, dict) else ""
        except (ValueError, KeyError, UnicodeDecodeError):
            self.rejects.add("command", "malformed")
            return HTTPStatus.BAD_REQUEST, {"error": 'expected {"command": "hold"}'}
        if cmd not in OPERATOR_COMMANDS:
            self.rejects.add("command", "unknown")
            return HTTPStatus.BAD_REQUEST, {"error": f"unknown command {cmd!r}",
                                            "commands": list(OPERATOR_COMMANDS)}
        t = time.monotonic() - self._t0
        if self.command_sink is None:
            self.state.on_operator(cmd, "refused: read-only (replay)", t)
            return HTTPStatus.CONFLICT, {"error": "read-only dashboard (replay)"}
        try:
            answer = self.command_sink(cmd)
        except ValueError as exc:
            self.state.on_operator(cmd, f"refused: {exc}", t)
            return HTTPStatus.CONFLICT, {"error": str(exc)}
        self.state.on_operator(cmd, answer, t)
        return HTTPStatus.ACCEPTED, {"command": cmd, "answer": answer}


    def steer(self, body: bytes) -> tuple[int, dict[str, Any]]:
        """Handle a ``POST /api/steer`` body (module docstring): (HTTP status, answer)."""
        try:
            req = json.loads(body.decode("utf-8"))
            vals = [float(req[k]) for k in ("forward", "right", "yaw_rate")]
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            self.rejects.add("steer", "malformed")
            return HTTPStatus.BAD_REQUEST, {
                "error": 'expected {"forward": m/s, "right": m/s, "yaw_rate": deg/s}'}
        if not all(map(math.isfinite, vals)) or max(abs(vals[0]), abs(vals[1])) > \
                MAX_STEER_MPS or abs(vals[2]) > MAX_STEER_DPS:
            self.rejects.add("steer", "range")
            return HTTPStatus.BAD_REQUEST, {
                "error": f"speeds within {MAX_STEER_MPS} m/s, yaw rate {MAX_STEER_DPS} deg/s"}
        if self.steer_sink is None:
            return HTTPStatus.CONFLICT, {"error": "no leader to steer (or read-only)"}
        return HTTPStatus.ACCEPTED, {"answer": self.steer_sink(*vals)}


def _make_handler(server: DashboardServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "swarmsight-dashboard"
        protocol_version = "HTTP/1.1"
        timeout = 15.0  # s: a client that stalls mid-request loses its connection

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (stdlib name)
            return  # quiet: the ground's terminal shows the mission, not HTTP requests

        def _send(self, status: int, body: bytes, ctype: str) -> None:
            try:
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                server.rejects.add("http", "client_gone")

        def _json(self, status: int, doc: dict[str, Any]) -> None:
            self._send(status, json.dumps(doc, allow_nan=False, default=str).encode(),
                       "application/json")

        def do_GET(self) -> None:  # noqa: N802 (stdlib name)
            path = self.path.split("?", 1)[0]
            if path == "/api/state":
                self._json(HTTPStatus.OK, server.state.snapshot())
                return
            name = "index.html" if path in ("/", "/index.html") else \
                path[len("/static/"):] if path.startswith("/static/") else ""
            f = (STATIC_DIR / name).resolve() if name else None
            if f is None or f.parent != STATIC_DIR or not f.is_file():
                server.rejects.add("http", "not_found")
                self._json(HTTPStatus.NOT_FOUND, {"error": "not found"})
                return
            self._send(HTTPStatus.OK, f.read_bytes(),
                       _CONTENT_TYPES.get(f.suffix, "application/octet-stream"))

        def do_POST(self) -> None:  # noqa: N802 (stdlib name)
            route = self.path.split("?", 1)[0]
            if route not in ("/api/command", "/api/steer"):
                server.rejects.add("http", "not_found")
                self._json(HTTPStatus.NOT_FOUND, {"error": "not found"})
                return
            try:
                n = int(self.headers.get("Content-Length", "0"))
            except ValueError:
                n = -1
            if not 0 <= n <= MAX_BODY_BYTES:
                server.rejects.add("http", "length")
                self.close_connection = True
                self._json(HTTPStatus.BAD_REQUEST, {"error": "bad Content-Length"})
                return
            try:
                body = self.rfile.read(n)
            except (ConnectionResetError, TimeoutError):
                server.rejects.add("http", "client_gone")
                return
            status, doc = server.command(body) if route == "/api/command" else \
                server.steer(body)
            self._json(status, doc)

    return Handler
