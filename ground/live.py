"""Live Foxglove view of the ground station: ``swarmsight ground --foxglove [PORT]``.

:class:`LiveFoxglove` is a ``ground.station.StationObserver`` that serves, with
foxglove-sdk's WebSocket server (Foxglove's protocol, bound to 127.0.0.1), the channels the
ground can fill (the recording, ``deploy.recording``, adds the simulator's truth):

- ``/uav<i>/estimates`` (``foxglove.SceneUpdate``, frame ``uav<i>``: vehicle i's level
  frame x forward, y left, z up): its latest neighbour estimates, sphere size = uncertainty;
- ``/ground/layout`` (``foxglove.SceneUpdate``, frame ``ground_estimate``): the team as the
  ground solves it from relative estimates, the sensing graph and the desired formation
  placed on it;
- ``/uav<i>/status``, ``/ground/phase``, ``/ground/commands``, ``/ground/acks``,
  ``/ground/team_error``, ``/links/wire`` (JSON) and ``/log`` (``foxglove.Log``).

The message builders (:func:`estimates_scene`, :func:`log_message`, ...) are shared with
the recording so live and recorded channels look the same. Times: ns since the epoch.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from ground.mission_core import AgentView, team_layout
from protocol.formation import placed_formation
from protocol.mission import Mission

PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))
WARN_WORDS = ("lost", "fail", "timeout", "abort", "refused", "no ack")


def color(i: int, alpha: float = 1.0) -> Color:
    """A ``foxglove.Color`` of vehicle ``i``'s palette entry."""

    r, g, b = PALETTE[i % len(PALETTE)]
    return Color(r=r, g=g, b=b, a=alpha)


def timestamp(ns: int) -> Timestamp:
    """A ``foxglove.Timestamp`` of ``ns`` nanoseconds since the epoch."""

    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def quaternion(q: tuple[float, float, float, float]) -> Quaternion:
    """A ``foxglove.Quaternion`` of ``(x, y, z, w)``."""

    return Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])


def pose(x: float, y: float, z: float, q: tuple[float, float, float, float] = (0, 0, 0, 1)
         ) -> Pose:
    """A ``foxglove.Pose`` at ``(x, y, z)`` metres with orientation ``q`` (x, y, z, w)."""

    return Pose(position=Vector3(x=x, y=y, z=z), orientation=quaternion(q))


def estimates_scene(i: int, est: dict[int, tuple[float, float]], quality: dict[int, float],
                    ns: int, setpoint_mps: tuple[float, float] | None = None
                    ) -> SceneUpdate:
    """``foxglove.SceneUpdate`` of agent ``i``'s estimates ``{j: (forward_m, right_m)}``
    (its level frame) in frame ``uav<i>`` (FLU: drawn at (forward, -right, 0)); sphere
    diameter ``0.2 + 1.5 (1 - quality)`` metres (``quality`` in [0, 1], default 0.5).
    ``setpoint_mps``: its horizontal velocity setpoint (forward, right; m/s), drawn as an
    arrow 2 s of travel long."""

    ts = timestamp(ns)
    ents = []
    for j, (fwd, right) in sorted(est.items()):
        size = 0.2 + 1.5 * (1.0 - min(1.0, max(0.0, quality.get(j, 0.5))))
        ents.append(SceneEntity(
            timestamp=ts, frame_id=f"uav{i}", id=f"uav{i}/est{j}", frame_locked=True,
            spheres=[SpherePrimitive(pose=pose(fwd, -right, 0.0),
                                     size=Vector3(x=size, y=size, z=size),
                                     color=color(j, 0.5))],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03,
                                 points=[Point3(x=0, y=0, z=0), Point3(x=fwd, y=-right, z=0)],
                                 color=color(i, 0.6))]))
    if setpoint_mps is not None and math.hypot(*setpoint_mps) > 1e-3:
        fwd, right = setpoint_mps
        h = math.atan2(-right, fwd)
        ents.append(SceneEntity(
            timestamp=ts, frame_id=f"uav{i}", id=f"uav{i}/setpoint", frame_locked=True,
            arrows=[ArrowPrimitive(pose=pose(0.0, 0.0, 0.0, (0.0, 0.0, math.sin(h / 2),
                                                            math.cos(h / 2))),
                                   shaft_length=2.0 * math.hypot(fwd, right),
                                   shaft_diameter=0.06, head_length=0.25, head_diameter=0.18,
                                   color=color(i))]))
    return SceneUpdate(entities=ents)


def layout_scene(frame: str, ids: list[int], xy: np.ndarray, edges: list[tuple[int, int]],
                 shape: np.ndarray, z_m: float, ns: int) -> SceneUpdate:
    """``foxglove.SceneUpdate`` in ``frame``: vehicles ``ids`` at ``(k, 2)`` positions ``xy``
    (metres, height ``z_m``), the sensing ``edges`` between them and the desired ``(k, 2)``
    ``shape`` placed on them (``protocol.formation.placed_formation``)."""

    ts = timestamp(ns)
    at = {vid: (float(p[0]), float(p[1])) for vid, p in zip(ids, xy, strict=True)}
    ents = [SceneEntity(timestamp=ts, frame_id=frame, id=f"{frame}/uav{vid}",
                        cubes=[CubePrimitive(pose=pose(x, y, z_m),
                                             size=Vector3(x=0.5, y=0.5, z=0.15),
                                             color=color(vid))],
                        texts=[TextPrimitive(pose=pose(x, y, z_m + 0.6), billboard=True,
                                             font_size=14, scale_invariant=True,
                                             color=color(vid), text=str(vid))])
            for vid, (x, y) in at.items()]
    pts = [Point3(x=at[k][0], y=at[k][1], z=z_m) for e in edges if e[0] in at and e[1] in at
           for k in e]
    ents.append(SceneEntity(timestamp=ts, frame_id=frame, id=f"{frame}/sensing_graph",
                            lines=[LinePrimitive(type=LinePrimitiveLineType.LineList,
                                                 thickness=0.05, points=pts,
                                                 color=color(7, 0.8))]))
    placed = placed_formation(np.asarray(xy, float), np.asarray(shape, float))
    if np.all(np.isfinite(placed)):
        ents.append(SceneEntity(timestamp=ts, frame_id=frame, id=f"{frame}/desired_formation",
                                spheres=[SpherePrimitive(pose=pose(x, y, z_m),
                                                         size=Vector3(x=0.6, y=0.6, z=0.6),
                                                         color=color(vid, 0.35))
                                         for vid, (x, y) in zip(ids, placed, strict=True)]))
    return SceneUpdate(entities=ents)


def log_message(text: str, name: str, ns: int) -> Log:
    """``foxglove.Log`` of event ``text`` from process ``name`` (warning for losses,
    failures, timeouts, aborts, refusals)."""

    bad = any(w in text for w in WARN_WORDS)
    return Log(timestamp=timestamp(ns), level=LogLevel.Warning if bad else LogLevel.Info,
               message=text, name=name)


#: the named JSON schema of each JSON channel kind (topic suffix -> schema name)
JSON_SCHEMAS = {"status": "swarmsight.AgentStatus", "phase": "swarmsight.MissionPhase",
                "commands": "swarmsight.Command", "acks": "swarmsight.Ack",
                "team_error": "swarmsight.TeamError", "wire": "swarmsight.LinkWire"}


def json_channel(topic: str, context: Any) -> Any:
    """A JSON ``foxglove.Channel`` on ``topic`` with a named, permissive JSON schema
    (``swarmsight.<Kind>``: :data:`JSON_SCHEMAS`; ``/records/...``: ``swarmsight.Record``)."""
    import foxglove

    kind = topic.rsplit("/", 1)[-1]
    name = "swarmsight.Record" if topic.startswith("/records/") else \
        JSON_SCHEMAS.get(kind, "swarmsight.Json")
    schema = foxglove.Schema(name=name, encoding="jsonschema",
                             data=json.dumps({"title": name, "type": "object"}).encode())
    return foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)


def strict_json(x: Any) -> bytes:
    """``x`` as strict JSON bytes (non-finite floats become null)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list | tuple):
            return [clean(e) for e in v]
        if isinstance(v, dict):
            return {str(k): clean(e) for k, e in v.items()}
        return v

    return json.dumps(clean(x), allow_nan=False, default=str).encode()


class LiveFoxglove:
    """The ground's live Foxglove server on ``host:port`` (module docstring). Its own
    foxglove ``Context``, so several servers and recordings never mix channels."""

    def __init__(self, mission: Mission, port: int = 8765, host: str = "127.0.0.1") -> None:
        import foxglove
        from foxglove import channels as ch

        self.mission = mission
        self.ctx = foxglove.Context()
        c = self.ctx
        self.estimates = {v.id: ch.SceneUpdateChannel(f"/uav{v.id}/estimates", context=c)
                          for v in mission.vehicles}
        self.layout = ch.SceneUpdateChannel("/ground/layout", context=c)
        self.log = ch.LogChannel("/log", context=c)
        self._json: dict[str, Any] = {}
        self.views: dict[int, AgentView] = {}
        self._links: dict[str, float] = {}
        self._phase = ""
        self._last_layout = 0.0
        self.server = foxglove.start_server(name=f"swarmsight {mission.name}", host=host,
                                            port=port, context=c)

    @property
    def port(self) -> int:
        """The bound TCP port."""
        return int(self.server.port)

    def json_channel(self, topic: str) -> Any:
        """The schemaless JSON channel on ``topic`` (created on first use)."""
        if topic not in self._json:
            self._json[topic] = json_channel(topic, self.ctx)
        return self._json[topic]

    def _put(self, topic: str, doc: Any) -> None:
        self.json_channel(topic).log(strict_json(doc), log_time=time.time_ns())

    # ------------------------------------------------------------ observer
    def on_report(self, record: dict[str, Any], view: AgentView, t: float) -> None:
        """An agent's report: its estimates scene, status and link use."""
        i = int(record["id"])
        ns = time.time_ns()
        self.views[i] = view
        est = {int(nb[0]): (float(nb[3]), float(nb[4])) for nb in view.neighbours}
        qual = {int(nb[0]): float(nb[2]) for nb in view.neighbours}
        self.estimates[i].log(estimates_scene(i, est, qual, ns), log_time=ns)
        self._put(f"/uav{i}/status", {k: record.get(k) for k in (
            "phase", "alt", "err", "failsafes", "gains", "vel", "slot")})
        tx = float(record.get("tx_bps") or 0.0)
        for j in self.mission.formation.neighbours(i):
            self._links[f"uav{i}->uav{j}"] = tx
        self._put("/links/wire", {"budget_bytes_per_s": self.mission.link.budget_bytes_per_s,
                                  "links": dict(sorted(self._links.items()))})

    def on_command(self, seq: int, name: str, t: float) -> None:
        """A command sent (or resent)."""
        self._put("/ground/commands", {"seq": seq, "name": name})

    def on_ack(self, vehicle: int, seq: int, ok: bool, reason: str, t: float) -> None:
        """An agent's ack."""
        self._put("/ground/acks", {"vehicle": vehicle, "seq": seq, "ok": ok, "reason": reason})

    def on_event(self, text: str, t: float) -> None:
        """A station event."""
        ns = time.time_ns()
        self.log.log(log_message(text, "ground", ns), log_time=ns)

    def on_status(self, phase: str, team_error: float, alive: frozenset[int], t: float
                  ) -> None:
        """After a tick: phase changes, the team error and (2 Hz) the team layout."""
        if phase != self._phase:
            self._phase = phase
            self._put("/ground/phase", {"phase": phase})
        if t - self._last_layout < 0.5:
            return
        self._last_layout = t
        if math.isfinite(team_error):
            self._put("/ground/team_error", {"err": team_error})
        ids = tuple(sorted(self.views))
        xy = team_layout(self.views, ids) if len(ids) >= 3 else None
        if xy is not None:
            shape = np.asarray(self.mission.formation.shape, float)[list(ids), :2]
            alt = [self.views[i].altitude_m for i in ids]
            z = float(np.nanmean(alt)) if np.isfinite(alt).any() else 0.0
            ns = time.time_ns()
            self.layout.log(layout_scene("ground_estimate", list(ids), xy,
                                         list(self.mission.formation.edges), shape, z, ns),
                            log_time=ns)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        try:
            self.server.stop()
        except Exception:  # already stopped
            pass
