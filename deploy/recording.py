"""``DIR/run.mcap``: the run folder's records merged into one MCAP file for Foxglove.

The launcher calls :func:`write_run_mcap` at the end of a run (after the report). Two kinds
of channel:

- **Source records** (``/records/<file>``, JSON encoding, one message per line of the
  run's JSON-lines files, byte for byte) and **attachments** (the small files: mission,
  launch options, bandwidth profile, simulator summary, fault, report): everything
  ``deploy.report`` reads, so ``swarmsight replay`` rebuilds the report from the recording
  alone (``deploy.replay``).
- **Views** with Foxglove's well-known schemas (protobuf), on the simulated clock
  (``log_time`` = recording epoch + simulated seconds, ns):

  ========================== ================= =================================================
  channel                    schema            content
  ========================== ================= =================================================
  /eval/truth/poses          PosesInFrame      true vehicle poses, frame ``world`` (ENU m)
  /eval/truth/tf             FrameTransforms   ``world`` -> ``uav<i>`` (true level pose)
  /eval/truth/scene          SceneUpdate       vehicles, sensing graph, desired formation
                                               placed on the team (similarity fit)
  /uav<i>/estimates          SceneUpdate       agent i's fused neighbour estimates, frame
                                               ``uav<i>``, sphere size = uncertainty, and
                                               its velocity setpoint (arrow)
  /uav<i>/status             JSON              phase, altitude, local error, setpoint
  /uav<i>/camera/image       CompressedImage   low-rate JPEG snapshots (simulator)
  /uav<i>/camera/features    ImageAnnotations  features the snapshot shares with each
                                               neighbour's (ORB + RANSAC; toggled in the
                                               image panel: drawn on demand)
  /ground/phase              JSON              mission phase on every transition
  /ground/commands           JSON              every command the ground sent (seq, name)
  /ground/team_error         JSON              the ground's team formation error (2 Hz)
  /links/wire                JSON              per directed link wire bytes/s vs the budget
  /log                       Log               events of the ground and of every agent
  ========================== ================= =================================================

``/eval/...`` carries simulation truth: evaluation only, no process of the swarm reads it.
Frames: ``world`` is ENU metres; ``uav<i>`` is vehicle i's level frame x forward, y left,
z up (FLU, yaw only), so an agent's estimate (forward, right) is drawn at (x, -y, 0).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ground.live import (
    color,
    estimates_scene,
    json_channel,
    layout_scene,
    log_message,
    pose,
    quaternion,
    strict_json,
    timestamp,
)
from protocol.mission import Mission

#: small files carried as attachments (name in the run folder, media type)
ATTACHED_FILES: tuple[tuple[str, str], ...] = (
    ("mission.yaml", "application/yaml"), ("launch.json", "application/json"),
    ("bandwidth.json", "application/json"), ("sim_summary.json", "application/json"),
    ("fault.json", "application/json"), ("report.json", "application/json"),
    ("bandwidth_links.png", "image/png"), ("processes.json", "application/json"),
)
#: the process logs are attached too: the report counts refusals in them (issue 12)
LOG_GLOB = "logs/*.log"
#: every JSON-lines record of a run folder the recording carries, besides agent<i>.jsonl
RECORD_FILES: tuple[str, ...] = ("truth.jsonl", "ground.jsonl")
#: the channels with Foxglove's well-known schemas: topic (``{i}``: vehicle id) -> schema
VIEW_SCHEMAS: dict[str, str] = {
    "/eval/truth/poses": "foxglove.PosesInFrame",
    "/eval/truth/tf": "foxglove.FrameTransforms",
    "/eval/truth/scene": "foxglove.SceneUpdate",
    "/uav{i}/estimates": "foxglove.SceneUpdate",
    "/uav{i}/camera/image": "foxglove.CompressedImage",
    "/uav{i}/camera/features": "foxglove.ImageAnnotations",
    "/log": "foxglove.Log",
}
#: the launcher's dashboard port before its ``--port-offset`` (``ground --dashboard``)
DEFAULT_DASHBOARD_PORT = 8600
SNAPSHOT_DIR = "snapshots"  # DIR/snapshots/uav<i>/<stamp_us>.jpg (sim_bridge.snapshots)


@dataclass
class RecordingStats:
    """What :func:`write_run_mcap` wrote: messages per topic, attachments, path."""

    path: Path
    messages: dict[str, int] = field(default_factory=dict)
    attachments: list[str] = field(default_factory=list)
    sim_duration_s: float = 0.0

    def count(self, topic: str) -> None:
        self.messages[topic] = self.messages.get(topic, 0) + 1


# --------------------------------------------------------------------------- pure helpers


def read_lines(path: Path) -> list[str]:
    """The non-empty lines of a JSON-lines file without their newline (none if missing)."""
    if not path.exists():
        return []
    with open(path, encoding="utf-8", errors="replace") as fh:
        return [ln.rstrip("\n") for ln in fh if ln.strip()]


def parse_lines(lines: list[str]) -> list[dict[str, Any]]:
    """Decoded records of ``lines`` (a line cut by a killed process is skipped)."""
    out = []
    for ln in lines:
        try:
            rec = json.loads(ln)
        except ValueError:
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


@dataclass(frozen=True)
class SimClock:
    """Maps a process's wall-clock seconds to simulated seconds (the agents' records carry
    both: ``wall`` and simulated ``t``) and simulated seconds to MCAP ``log_time`` (ns
    since the epoch ``epoch_s``: the wall time of simulated t = 0)."""

    wall: np.ndarray  # (K,) s, increasing
    sim: np.ndarray  # (K,) s
    epoch_s: float

    @classmethod
    def from_agent_records(cls, recs: list[dict[str, Any]], fallback_epoch_s: float
                           ) -> SimClock:
        """From every agent record with ``wall`` and ``t``."""
        pairs = sorted((float(r["wall"]), float(r["t"])) for r in recs
                       if isinstance(r.get("wall"), int | float)
                       and isinstance(r.get("t"), int | float))
        if len(pairs) < 2:
            return cls(np.array([0.0, 1.0]), np.array([0.0, 1.0]), fallback_epoch_s)
        w = np.array([p[0] for p in pairs])
        s = np.maximum.accumulate(np.array([p[1] for p in pairs]))
        return cls(w, s, float(w[0] - s[0]))

    def sim_of_wall(self, wall_s: float) -> float:
        """Simulated seconds at wall time ``wall_s`` (clamped to the records' span)."""
        return float(np.interp(wall_s, self.wall, self.sim))

    def ns(self, sim_s: float) -> int:
        """MCAP log time (ns) of simulated second ``sim_s``."""
        return int(round((self.epoch_s + max(0.0, sim_s)) * 1e9))


def yaw_quaternion(yaw_ned_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation world ENU -> vehicle level FLU for NED yaw ``yaw_ned_rad``
    (clockwise from north): a rotation about z by the ENU heading pi/2 - yaw."""
    h = math.pi / 2 - float(yaw_ned_rad)
    return 0.0, 0.0, math.sin(h / 2), math.cos(h / 2)


def link_rates(report: dict[str, Any], mission: Mission) -> dict[str, float]:
    """Per directed link ``uav<i>->uav<j>`` (sensing-graph neighbours) the wire bytes/s
    agent i reports sending on the inter-agent streams (``tx_bps`` of its status: every
    put goes to each subscribing neighbour)."""
    i = int(report.get("id", -1))
    if not 0 <= i < mission.n:
        return {}
    tx = float(report.get("tx_bps") or 0.0)
    return {f"uav{i}->uav{j}": tx for j in mission.formation.neighbours(i)}


# --------------------------------------------------------------------------- writer


class _Channels:
    """The foxglove-sdk channels of one recording (own context: never the global one)."""

    def __init__(self, mission: Mission) -> None:
        import foxglove
        from foxglove import channels as ch

        self.ctx = foxglove.Context()
        c = self.ctx
        self.poses = ch.PosesInFrameChannel("/eval/truth/poses", context=c)
        self.tf = ch.FrameTransformsChannel("/eval/truth/tf", context=c)
        self.scene = ch.SceneUpdateChannel("/eval/truth/scene", context=c)
        self.log = ch.LogChannel("/log", context=c)
        self.est = {v.id: ch.SceneUpdateChannel(f"/uav{v.id}/estimates", context=c)
                    for v in mission.vehicles}
        self.image = {v.id: ch.CompressedImageChannel(f"/uav{v.id}/camera/image", context=c)
                      for v in mission.vehicles}
        self.features = {v.id: ch.ImageAnnotationsChannel(f"/uav{v.id}/camera/features",
                                                          context=c)
                         for v in mission.vehicles}
        self._json: dict[str, foxglove.Channel] = {}

    def json(self, topic: str) -> Any:
        """A schemaless JSON channel on ``topic`` (created on first use)."""
        if topic not in self._json:
            self._json[topic] = json_channel(topic, self.ctx)
        return self._json[topic]


def _truth_views(ch: _Channels, clock: SimClock, mission: Mission, rec: dict[str, Any],
                 stats: RecordingStats) -> None:
    """Poses, transforms and the evaluation scene of one truth state line."""
    from foxglove.messages import FrameTransform, FrameTransforms, PosesInFrame, Vector3

    t = float(rec["t"])
    pos = np.asarray(rec["pos_enu"], float)
    yaw = np.asarray(rec["att"], float)[:, 2]
    ns = clock.ns(t)
    ts = timestamp(ns)
    quats = [yaw_quaternion(y) for y in yaw]
    ch.poses.log(PosesInFrame(timestamp=ts, frame_id="world",
                              poses=[pose(p[0], p[1], p[2], q)
                                     for p, q in zip(pos, quats, strict=True)]),
                 log_time=ns)
    ch.tf.log(FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id=f"uav{i}",
                       translation=Vector3(x=p[0], y=p[1], z=p[2]), rotation=quaternion(q))
        for i, (p, q) in enumerate(zip(pos, quats, strict=True))]), log_time=ns)
    shape = np.asarray(mission.formation.shape, float)[:, :2]
    ch.scene.log(layout_scene("world", list(range(len(pos))), pos[:, :2],
                              list(mission.formation.edges), shape, float(np.mean(pos[:, 2])),
                              ns), log_time=ns)
    for topic in ("/eval/truth/poses", "/eval/truth/tf", "/eval/truth/scene"):
        stats.count(topic)


def _log(ch: _Channels, clock: SimClock, t: float, name: str, text: str,
         stats: RecordingStats) -> None:
    ns = clock.ns(t)
    ch.log.log(log_message(text, name, ns), log_time=ns)
    stats.count("/log")


def _json(ch: _Channels, clock: SimClock, topic: str, t: float, msg: dict[str, Any],
          stats: RecordingStats) -> None:
    ch.json(topic).log(strict_json(msg), log_time=clock.ns(t))
    stats.count(topic)


def snapshot_files(run_dir: Path, vehicle_id: int) -> list[tuple[int, Path]]:
    """``(stamp_us, path)`` of vehicle ``vehicle_id``'s camera snapshots, in time order."""
    d = Path(run_dir) / SNAPSHOT_DIR / f"uav{vehicle_id}"
    out = []
    for p in d.glob("*.jpg") if d.is_dir() else ():
        try:
            out.append((int(p.stem), p))
        except ValueError:
            continue
    return sorted(out)


def orb_features(img: np.ndarray, max_features: int = 400) -> tuple[np.ndarray, Any]:
    """ORB keypoints of a ``(H, W)`` uint8 grayscale image: ``(k, 2)`` float32 pixel
    coordinates and their ``(k, 32)`` uint8 descriptors (None when there are none)."""
    import cv2

    kps, desc = cv2.ORB.create(max_features).detectAndCompute(img, None)
    return np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2), desc


def match_orb(a: tuple[np.ndarray, Any], b: tuple[np.ndarray, Any]) -> np.ndarray:
    """``(k, 2)`` coordinates of the features of ``a`` (:func:`orb_features`) that match
    ``b``: mutual nearest neighbours, then the inliers of a RANSAC fundamental matrix;
    empty when fewer than 8 survive."""
    import cv2

    (p1, d1), (p2, d2) = a, b
    if d1 is None or d2 is None or len(p1) < 8 or len(p2) < 8:
        return np.zeros((0, 2))
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    if len(matches) < 8:
        return np.zeros((0, 2))
    q1 = p1[[m.queryIdx for m in matches]]
    q2 = p2[[m.trainIdx for m in matches]]
    _f, mask = cv2.findFundamentalMat(q1, q2, cv2.FM_RANSAC, 2.0, 0.99)
    if mask is None:
        return np.zeros((0, 2))
    inl = q1[mask.ravel().astype(bool)]
    return inl.astype(float) if len(inl) >= 8 else np.zeros((0, 2))


def matched_features(img: np.ndarray, other: np.ndarray) -> np.ndarray:
    """``(k, 2)`` pixel coordinates in ``img`` of the features it shares with ``other`` (both
    ``(H, W)`` uint8 grayscale; :func:`match_orb`): what two vehicles' cameras see in
    common."""
    return match_orb(orb_features(img), orb_features(other))


def _camera_views(ch: _Channels, clock: SimClock, run_dir: Path, mission: Mission,
                  stats: RecordingStats) -> None:
    """Snapshots as CompressedImage; per snapshot, the features it shares with each
    sensing-graph neighbour's snapshot of the same slot as ImageAnnotations (one points
    annotation per neighbour, in the neighbour's colour)."""
    import cv2
    from foxglove.messages import (
        CompressedImage,
        ImageAnnotations,
        Point2,
        PointsAnnotation,
        PointsAnnotationType,
    )

    period_us = 2_000_000  # sim_bridge.snapshots.SnapshotSink default slot
    snaps = {v.id: {stamp // period_us: (stamp, path) for stamp, path in
                    snapshot_files(run_dir, v.id)} for v in mission.vehicles}
    for slot in sorted({s for per in snaps.values() for s in per}):
        here = {i: per[slot] for i, per in snaps.items() if slot in per}
        data = {i: path.read_bytes() for i, (_stamp, path) in here.items()}
        gray = {i: cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE)
                for i, b in data.items()}
        feats = {i: orb_features(g) for i, g in gray.items() if g is not None}
        for i, (stamp_us, _path) in sorted(here.items()):
            t = stamp_us * 1e-6
            ts = timestamp(clock.ns(t))
            ch.image[i].log(CompressedImage(timestamp=ts, frame_id=f"uav{i}_camera",
                                            data=data[i], format="jpeg"), log_time=clock.ns(t))
            stats.count(f"/uav{i}/camera/image")
            notes = []
            for j in mission.formation.neighbours(i):
                if i not in feats or j not in feats:
                    continue
                pts = match_orb(feats[i], feats[j])
                notes.append(PointsAnnotation(
                    timestamp=ts, type=PointsAnnotationType.Points,
                    points=[Point2(x=float(x), y=float(y)) for x, y in pts],
                    outline_color=color(j), thickness=4.0))
            ch.features[i].log(ImageAnnotations(timestamp=ts, points=notes),
                               log_time=clock.ns(t))
            stats.count(f"/uav{i}/camera/features")


def _records(run_dir: Path, mission: Mission) -> dict[str, list[str]]:
    names = list(RECORD_FILES) + [f"agent{v.id}.jsonl" for v in mission.vehicles]
    return {name: read_lines(Path(run_dir) / name) for name in names}


def _merged_events(run_dir: Path, mission: Mission, lines: dict[str, list[str]],
                   clock: SimClock) -> Iterator[tuple[float, str, dict[str, Any]]]:
    """Every decoded record as ``(sim_s, source file, record)``, in simulated-time order."""
    evs: list[tuple[float, int, str, dict[str, Any]]] = []
    k = 0
    for name, ls in lines.items():
        for rec in parse_lines(ls):
            if name == "truth.jsonl":
                if "t" not in rec:
                    continue
                t = float(rec["t"])
            elif name == "ground.jsonl":
                if not isinstance(rec.get("wall"), int | float):
                    continue
                t = clock.sim_of_wall(float(rec["wall"]))
            else:
                if not isinstance(rec.get("t"), int | float):
                    continue
                t = float(rec["t"])
            evs.append((t, k, name, rec))
            k += 1
    evs.sort(key=lambda e: (e[0], e[1]))
    for t, _, name, rec in evs:
        yield t, name, rec


def write_run_mcap(run_dir: Path, mission: Mission, path: Path | None = None
                   ) -> RecordingStats:
    """Merge the records of ``run_dir`` into ``path`` (default ``run_dir/run.mcap``,
    overwritten); returns what was written (module docstring)."""
    import foxglove

    run_dir = Path(run_dir)
    path = Path(path) if path is not None else run_dir / "run.mcap"
    stats = RecordingStats(path)
    lines = _records(run_dir, mission)
    agent_recs = [r for v in mission.vehicles for r in parse_lines(lines[f"agent{v.id}.jsonl"])]
    truth_file = run_dir / "truth.jsonl"
    fallback = truth_file.stat().st_mtime if truth_file.exists() else 0.0
    clock = SimClock.from_agent_records(agent_recs, fallback)
    ch = _Channels(mission)
    tmp = path.with_suffix(".mcap.tmp")
    writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ch.ctx)
    try:
        writer.write_metadata("swarmsight", {
            "mission": mission.name, "vehicles": str(mission.n),
            "clock": "log_time = epoch + simulated seconds", "epoch_s": repr(clock.epoch_s),
            "frames": "world: ENU m; uav<i>: level FLU of vehicle i (yaw only)",
            "truth": "/eval/* channels are simulation truth: evaluation only"})
        logs = [(str(f.relative_to(run_dir)), "text/plain")
                for f in sorted(run_dir.glob(LOG_GLOB))]
        for name, media in (*ATTACHED_FILES, *logs):
            f = run_dir / name
            if f.exists():
                writer.attach(log_time=clock.ns(0.0), create_time=int(f.stat().st_mtime * 1e9),
                              name=name, media_type=media, data=f.read_bytes())
                stats.attachments.append(name)
        # the source records, byte for byte (replay reads these)
        for name, ls in lines.items():
            topic = f"/records/{name}"
            chan = ch.json(topic)
            for ln in ls:
                try:
                    rec = json.loads(ln)
                    t = float(rec["t"]) if name != "ground.jsonl" else \
                        clock.sim_of_wall(float(rec["wall"]))
                except (ValueError, KeyError, TypeError):
                    t = 0.0
                chan.log(ln.encode(), log_time=clock.ns(t))
                stats.count(topic)
        _views(ch, clock, run_dir, mission, lines, stats)
        _camera_views(ch, clock, run_dir, mission, stats)
    finally:
        writer.close()
    tmp.replace(path)
    return stats


def _views(ch: _Channels, clock: SimClock, run_dir: Path, mission: Mission,
           lines: dict[str, list[str]], stats: RecordingStats) -> None:
    """The 3-D scene, status, phase, commands, links and logs, in simulated-time order."""
    budget = mission.link.budget_bytes_per_s
    est: dict[int, dict[int, tuple[float, float]]] = {v.id: {} for v in mission.vehicles}
    quality: dict[int, dict[int, float]] = {v.id: {} for v in mission.vehicles}
    links: dict[str, float] = {}
    setpoint: dict[int, tuple[float, float]] = {}  # latest (forward, right) m/s per agent
    t_first = t_last = None
    for t, name, rec in _merged_events(run_dir, mission, lines, clock):
        t_first = t if t_first is None else t_first
        t_last = t
        kind = rec.get("kind")
        if name == "truth.jsonl":
            if rec.get("type") == "state":
                _truth_views(ch, clock, mission, rec, stats)
            elif rec.get("type") == "event":
                _log(ch, clock, t, "sim", f"{rec.get('event')}", stats)
        elif name == "ground.jsonl":
            if kind == "event":
                text = str(rec.get("text", ""))
                _log(ch, clock, t, "ground", text, stats)
                if text.startswith("mission ") and " -> " in text:
                    new = text.split(" -> ", 1)[1].split(" ", 1)[0].rstrip(":")
                    _json(ch, clock, "/ground/phase", t, {"phase": new, "text": text}, stats)
            elif kind == "command":
                _json(ch, clock, "/ground/commands", t,
                      {"seq": rec.get("seq"), "name": rec.get("name")}, stats)
            elif kind == "team":
                _json(ch, clock, "/ground/team_error", t, {"err": rec.get("err")}, stats)
            elif kind == "report":
                links.update(link_rates(rec, mission))
                _json(ch, clock, "/links/wire", t, {
                    "budget_bytes_per_s": budget,
                    "links": {k: round(v, 1) for k, v in sorted(links.items())}}, stats)
        else:
            i = int(name[len("agent"):-len(".jsonl")])
            if kind == "est":
                j = int(rec["j"])
                est[i][j] = (float(rec["x"]), float(rec["y"]))
                ch.est[i].log(estimates_scene(i, est[i], quality[i], clock.ns(t),
                                              setpoint.get(i)), log_time=clock.ns(t))
                stats.count(f"/uav{i}/estimates")
            elif kind == "fix":
                quality[i][int(rec["j"])] = float(rec.get("q", 0.5))
            elif kind == "status":
                sp = rec.get("sp")
                if isinstance(sp, list) and len(sp) >= 3:
                    setpoint[i] = (float(sp[1]), float(sp[2]))
                _json(ch, clock, f"/uav{i}/status", t, {
                    "phase": rec.get("phase"), "altitude_m": rec.get("alt"),
                    "local_error": rec.get("err"), "failsafes": rec.get("failsafes"),
                    "setpoint": rec.get("sp"), "slot": rec.get("slot")}, stats)
            elif kind == "event":
                _log(ch, clock, t, f"agent{i}", str(rec.get("text", "")), stats)
    if t_first is not None and t_last is not None:
        stats.sim_duration_s = float(t_last - t_first)


def record_run(run_dir: Path, mission: Mission, say: Callable[[str], object] = print
               ) -> RecordingStats | None:
    """:func:`write_run_mcap` for the launcher: says what was written, or why not (a failed
    recording never fails the run: the JSON-lines records stay)."""
    try:
        st = write_run_mcap(run_dir, mission)
    except Exception as exc:
        say(f"recording failed: {type(exc).__name__}: {exc}")
        return None
    size = st.path.stat().st_size / 1e6
    say(f"recording: {st.path} ({sum(st.messages.values())} messages on "
        f"{len(st.messages)} channels, {size:.1f} MB)")
    return st


def read_recording(path: Path) -> tuple[dict[str, list[bytes]], dict[str, bytes]]:
    """The source records (``file name -> lines``) and attachments (``name -> bytes``) of a
    recording written by :func:`write_run_mcap` (``mcap`` reader)."""
    from mcap.reader import make_reader

    records: dict[str, list[bytes]] = {}
    attachments: dict[str, bytes] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic.startswith("/records/"):
                records.setdefault(channel.topic[len("/records/"):], []).append(message.data)
        fh.seek(0)
        for att in make_reader(fh).iter_attachments():
            attachments[att.name] = bytes(att.data)
    return records, attachments
