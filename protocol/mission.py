"""The mission file: one versioned YAML document shared by simulator, agents, ground, launcher.

Load with :func:`load_mission` (path) or :func:`parse_mission` (already-parsed mapping).
Every problem raises :class:`MissionError` whose message names the offending field with a
dotted path, e.g. ``vehicles[2].camera.hfov_deg: must be in (10, 170), got 200``.
Unknown keys are errors too (a typo must not silently fall back to a default).

Frames and units: formation shape in metres in an arbitrary world frame (only the shape
up to translation, rotation and scale matters); altitudes in metres above ground;
speeds in m/s; angles in degrees in the file, radians in code where the name says ``_rad``.
The ``sim:`` section is read only by the simulator, so the same file flies hardware with
``sim:`` ignored.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

FILEVERSION = 1
#: the example missions shipped with the project (deployment files, ``deploy/missions``);
#: a bare name such as ``triangle3`` is looked up there
MISSIONS_DIR = Path(__file__).resolve().parents[1] / "deploy" / "missions"
#: exit code of every process started with a mission file that does not validate
EXIT_BAD_MISSION = 2


class MissionError(ValueError):
    """A mission file is invalid; the message names the field (dotted path)."""


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class NetworkConfig:
    """Zenoh settings. Vehicle i listens on ``listen_base`` port + i (loopback in sim)."""

    mode: str = "peer"
    multicast_scouting: bool = False
    listen_base: str = "tcp/127.0.0.1:7450"
    connect: tuple[str, ...] = ()
    ground_port_offset: int = 100  # ground listens on base + 100
    profiler_port_offset: int = 101  # bandwidth profiler on base + 101
    sim_port_offset: int = 102  # simulator on base + 102

    def endpoint(self, offset: int) -> str:
        """The listen endpoint ``proto/host:(base_port + offset)``."""
        proto_host, port = self.listen_base.rsplit(":", 1)
        return f"{proto_host}:{int(port) + offset}"

    def vehicle_endpoint(self, vehicle_id: int) -> str:
        return self.endpoint(vehicle_id)

    @property
    def ground_endpoint(self) -> str:
        return self.endpoint(self.ground_port_offset)

    @property
    def profiler_endpoint(self) -> str:
        return self.endpoint(self.profiler_port_offset)

    @property
    def sim_endpoint(self) -> str:
        return self.endpoint(self.sim_port_offset)


@dataclass(frozen=True)
class LinkConfig:
    """Per directed link budget, in wire bytes per second (payload + framing + TCP/IP)."""

    budget_bytes_per_s: int = 5000


@dataclass(frozen=True)
class FormationConfig:
    """Desired formation: ``shape`` (n, dim) metres; ``edges`` undirected sensing graph."""

    dim: int
    shape: tuple[tuple[float, ...], ...]
    edges: tuple[tuple[int, int], ...]

    @property
    def n(self) -> int:
        return len(self.shape)

    def adjacency(self) -> np.ndarray:
        """Symmetric boolean adjacency ``(n, n)`` numpy array of the sensing graph."""
        adj = np.zeros((self.n, self.n), dtype=bool)
        for i, j in self.edges:
            adj[i, j] = adj[j, i] = True
        return adj

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Sorted neighbour ids of agent ``i`` in the sensing graph."""
        out = {j for a, j in self.edges if a == i} | {a for a, j in self.edges if j == i}
        return tuple(sorted(out))


@dataclass(frozen=True)
class FlightConfig:
    """Flight limits shared by every vehicle."""

    altitude_m: float = 20.0
    max_speed_mps: float = 1.0
    safety_radius_m: float = 1.5
    body_radius_m: float = 0.25
    control_rate_hz: float = 10.0
    takeoff_timeout_s: float = 60.0
    mission_timeout_s: float = 300.0
    converge_error: float = 0.05  # similarity-aligned error / formation size
    converge_hold_s: float = 3.0
    estimate_max_age_s: float = 3.0  # older neighbour estimates are not used
    no_estimate_hover_s: float = 5.0  # no estimate of any neighbour for this long -> hover
    ground_lost_land_s: float = 30.0  # ground station silent this long -> land
    gridlock: bool = False  # agents resolve gridlock by agreed slot swaps (agent.control.gridlock)


@dataclass(frozen=True)
class CameraConfig:
    """One onboard camera. ``mount``: down | forward | pitch (forward pitched down by
    ``pitch_deg``). Pinhole with square pixels; fx from the horizontal FOV."""

    mount: str = "down"
    width: int = 320
    height: int = 240
    hfov_deg: float = 90.0
    rate_hz: float = 2.0
    pitch_deg: float = 0.0  # downward pitch for mount=pitch (0 = forward, 90 = down)

    def intrinsics(self) -> np.ndarray:
        """3x3 float64 intrinsics K (OpenCV camera frame: x right, y down, z forward)."""
        fx = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2.0)
        return np.array(
            [[fx, 0.0, self.width / 2.0], [0.0, fx, self.height / 2.0], [0.0, 0.0, 1.0]]
        )

    @property
    def effective_pitch_deg(self) -> float:
        """Downward pitch of the optical axis below the horizon: down=90, forward=0."""
        return {"down": 90.0, "forward": 0.0}.get(self.mount, self.pitch_deg)


@dataclass(frozen=True)
class VehicleConfig:
    """One vehicle: id (0-based, sysid = id + 1), MAVLink URL, cameras."""

    id: int
    mavlink: str
    camera: CameraConfig


@dataclass(frozen=True)
class SimConfig:
    """Simulator-only settings (ignored on hardware)."""

    world_seed: int = 1
    spawn: str | tuple[tuple[float, float], ...] = "line"
    spawn_spacing_m: float = 4.0
    speed_factor: float = 1.0
    physics_hz: float = 200.0
    mavlink_port_base: int = 14540
    render_backend: str = "auto"  # auto | gl | cv
    wind_mps: tuple[float, float] = (0.0, 0.0)
    gust_mps: float = 0.0
    position_drift_mps: float = 0.0  # reported horizontal position drifts (proof of no use)
    position_offset_m: tuple[float, float] = (0.0, 0.0)
    faults: tuple[Mapping[str, Any], ...] = ()
    attitude_noise_deg: float = 0.2  # IMU roll/pitch/yaw noise (1 sigma)
    heading_bias_deg: float = 2.0  # per-vehicle constant IMU yaw error (1 sigma)
    velocity_noise_mps: float = 0.02
    range_noise_m: float = 0.02  # rangefinder noise
    baro_noise_m: float = 0.1  # barometric altitude noise
    truth_rate_hz: float = 20.0  # ground-truth record rate


@dataclass(frozen=True)
class SecurityConfig:
    """Fleet security (``protocol.security``): ``keys`` is the key set folder made by
    ``swarmsight keys`` (relative to the mission file) or None (the launcher makes a fresh
    one per run); ``insecure`` runs plain TCP without rules; an agent refuses commands
    older than ``command_window_s`` seconds."""

    keys: str | None = None
    insecure: bool = False
    command_window_s: float = 5.0


@dataclass(frozen=True)
class Mission:
    """A validated mission. ``source`` is the file it came from (or None)."""

    name: str
    fleet: str
    network: NetworkConfig
    link: LinkConfig
    formation: FormationConfig
    flight: FlightConfig
    vehicles: tuple[VehicleConfig, ...]
    sim: SimConfig = field(default_factory=SimConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)
    fileversion: int = FILEVERSION
    source: str | None = None

    @property
    def n(self) -> int:
        return len(self.vehicles)

    def vehicle(self, vehicle_id: int) -> VehicleConfig:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise MissionError(f"vehicles: no vehicle with id {vehicle_id}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON/YAML-serialisable) that :func:`parse_mission` accepts."""
        d = asdict(self)
        d.pop("source", None)
        form = d["formation"]
        form["graph"] = [list(e) for e in form.pop("edges")]
        form["shape"] = [list(p) for p in form["shape"]]
        sim = d["sim"]
        if not isinstance(sim["spawn"], str):
            sim["spawn"] = [list(p) for p in sim["spawn"]]
        sim["wind_mps"] = list(sim["wind_mps"])
        sim["position_offset_m"] = list(sim["position_offset_m"])
        sim["faults"] = [dict(f) for f in sim["faults"]]
        d["network"]["connect"] = list(d["network"]["connect"])
        return d

    def digest(self) -> str:
        """Stable hash of the formation-relevant inputs (gain cache key)."""
        payload = json.dumps(
            {"dim": self.formation.dim, "shape": self.formation.shape,
             "edges": self.formation.edges},
            sort_keys=True,
        )
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- validation


def _fail(path: str, msg: str) -> MissionError:
    return MissionError(f"{path}: {msg}" if path else msg)


def _mapping(value: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise _fail(path, f"must be a mapping, got {type(value).__name__}")
    for k in value:
        if not isinstance(k, str):
            raise _fail(path, f"keys must be strings, got {k!r}")
    return value


def _no_unknown(m: Mapping[str, Any], allowed: Sequence[str], path: str) -> None:
    unknown = sorted(set(m) - set(allowed))
    if unknown:
        where = f"{path}." if path else ""
        raise MissionError(
            f"{where}{unknown[0]}: unknown field (allowed: {', '.join(sorted(allowed))})"
        )


def _number(value: Any, path: str, lo: float | None = None, hi: float | None = None,
            *, open_lo: bool = False, integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(path, f"must be a number, got {value!r}")
    if integer and not float(value).is_integer():
        raise _fail(path, f"must be an integer, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise _fail(path, f"must be finite, got {value!r}")
    if lo is not None and (x < lo or (open_lo and x <= lo)):
        raise _fail(path, f"must be {'>' if open_lo else '>='} {lo:g}, got {value!r}")
    if hi is not None and x > hi:
        raise _fail(path, f"must be <= {hi:g}, got {value!r}")
    return x


def _int(value: Any, path: str, lo: int | None = None, hi: int | None = None) -> int:
    return int(_number(value, path, lo, hi, integer=True))


def _str(value: Any, path: str, choices: Sequence[str] | None = None) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(path, f"must be a non-empty string, got {value!r}")
    if choices is not None and value not in choices:
        raise _fail(path, f"must be one of {', '.join(choices)}, got {value!r}")
    return value


def _bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(path, f"must be true or false, got {value!r}")
    return value


def _key_chunk(value: Any, path: str) -> str:
    s = _str(value, path)
    bad = set(s) & set("/*$?#@ -.")
    if bad:
        raise _fail(path, f"must be one Zenoh key chunk without {''.join(sorted(bad))!r}")
    return s


def _fill(cls: type, m: Mapping[str, Any], path: str, checks: Mapping[str, Any]) -> Any:
    """Build dataclass ``cls`` from ``m``: every key must have a check; missing -> default."""
    _no_unknown(m, list(checks), path)
    kwargs = {k: checks[k](m[k], f"{path}.{k}" if path else k) for k in m}
    return cls(**kwargs)


def _point_list(value: Any, path: str, dim: int | None = None) -> tuple[tuple[float, ...], ...]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) == 0:
        raise _fail(path, "must be a non-empty list of points")
    pts = []
    for i, p in enumerate(value):
        if not isinstance(p, Sequence) or isinstance(p, str):
            raise _fail(f"{path}[{i}]", f"must be a list of coordinates, got {p!r}")
        if dim is not None and len(p) != dim:
            raise _fail(f"{path}[{i}]", f"must have {dim} coordinates, got {len(p)}")
        pts.append(tuple(_number(c, f"{path}[{i}][{k}]") for k, c in enumerate(p)))
    return tuple(pts)


def _pair(value: Any, path: str) -> tuple[float, float]:
    pts = _point_list([value], path, 2)
    return (pts[0][0], pts[0][1])


def _parse_formation(value: Any, path: str) -> FormationConfig:
    m = _mapping(value, path)
    _no_unknown(m, ["dim", "shape", "graph"], path)
    for req in ("shape", "graph"):
        if req not in m:
            raise _fail(f"{path}.{req}", "is required")
    dim = _int(m.get("dim", 2), f"{path}.dim", 2, 3)
    if dim not in (2, 3):
        raise _fail(f"{path}.dim", f"must be 2 or 3, got {dim}")
    shape = _point_list(m["shape"], f"{path}.shape", dim)
    n = len(shape)
    if n < 2:
        raise _fail(f"{path}.shape", f"needs at least 2 agents, got {n}")
    for i in range(n):
        for j in range(i):
            if math.dist(shape[i], shape[j]) < 1e-6:
                raise _fail(f"{path}.shape[{i}]", f"duplicates shape[{j}] {list(shape[j])}")
    graph = m["graph"]
    edges: set[tuple[int, int]] = set()
    if graph == "complete":
        edges = {(i, j) for i in range(n) for j in range(i + 1, n)}
    elif isinstance(graph, Sequence) and not isinstance(graph, str):
        for k, e in enumerate(graph):
            ep = f"{path}.graph[{k}]"
            if not isinstance(e, Sequence) or isinstance(e, str) or len(e) != 2:
                raise _fail(ep, f"must be an edge [i, j], got {e!r}")
            i, j = _int(e[0], f"{ep}[0]", 0, n - 1), _int(e[1], f"{ep}[1]", 0, n - 1)
            if i == j:
                raise _fail(ep, f"self-loop on agent {i}")
            edges.add((min(i, j), max(i, j)))
    else:
        raise _fail(f"{path}.graph", f"must be 'complete' or a list of edges, got {graph!r}")
    for i in range(n):
        if not any(i in e for e in edges):
            raise _fail(f"{path}.graph", f"agent {i} has no neighbour")
    return FormationConfig(dim=dim, shape=shape, edges=tuple(sorted(edges)))


def _parse_camera(value: Any, path: str) -> CameraConfig:
    m = _mapping(value, path)
    cam = _fill(CameraConfig, m, path, {
        "mount": lambda v, p: _str(v, p, ("down", "forward", "pitch")),
        "width": lambda v, p: _int(v, p, 16, 4096),
        "height": lambda v, p: _int(v, p, 16, 4096),
        "hfov_deg": lambda v, p: _number(v, p, 10, 170),
        "rate_hz": lambda v, p: _number(v, p, 0, 60, open_lo=True),
        "pitch_deg": lambda v, p: _number(v, p, -10, 90),
    })
    return cam


def _parse_vehicles(value: Any, path: str, n: int, port_base: int) -> tuple[VehicleConfig, ...]:
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise _fail(path, "must be a list of vehicles")
    if len(value) != n:
        raise _fail(path, f"has {len(value)} vehicles but formation.shape has {n} points")
    out = []
    for k, v in enumerate(value):
        vp = f"{path}[{k}]"
        m = _mapping(v, vp)
        _no_unknown(m, ["id", "mavlink", "camera"], vp)
        vid = _int(m.get("id", k), f"{vp}.id", 0, n - 1)
        if vid != k:
            raise _fail(f"{vp}.id", f"vehicles must be listed in id order 0..{n - 1}, got {vid}")
        url = _str(m.get("mavlink", f"udpin://0.0.0.0:{port_base + vid}"), f"{vp}.mavlink")
        if not url.startswith(("udpin://", "udpout://", "tcpin://", "tcpout://", "serial://")):
            raise _fail(f"{vp}.mavlink", f"unsupported MAVLink URL {url!r}")
        cam = _parse_camera(m.get("camera", {}), f"{vp}.camera")
        out.append(VehicleConfig(id=vid, mavlink=url, camera=cam))
    return tuple(out)


def _parse_faults(value: Any, path: str) -> tuple[Mapping[str, Any], ...]:
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise _fail(path, "must be a list of fault mappings")
    return tuple(dict(_mapping(f, f"{path}[{k}]")) for k, f in enumerate(value))


def _parse_spawn(value: Any, path: str) -> str | tuple[tuple[float, float], ...]:
    if isinstance(value, str):
        return _str(value, path, ("line", "random"))
    return tuple((p[0], p[1]) for p in _point_list(value, path, 2))


def parse_mission(doc: Any, source: str | None = None) -> Mission:
    """Validate a parsed mission document and return a :class:`Mission`.

    Raises :class:`MissionError` naming the first bad field.
    """
    m = _mapping(doc, "")
    top = ["fileversion", "name", "fleet", "network", "link", "formation", "flight",
           "vehicles", "sim", "security"]
    _no_unknown(m, top, "")
    for req in ("name", "formation", "vehicles"):
        if req not in m:
            raise _fail(req, "is required")
    version = _int(m.get("fileversion", FILEVERSION), "fileversion")
    if version != FILEVERSION:
        raise _fail("fileversion", f"unsupported version {version} (reads {FILEVERSION})")
    name = _str(m["name"], "name")
    fleet = _key_chunk(m.get("fleet", "demo"), "fleet")

    net = _fill(NetworkConfig, _mapping(m.get("network", {}), "network"), "network", {
        "mode": lambda v, p: _str(v, p, ("peer", "client", "router")),
        "multicast_scouting": _bool,
        "listen_base": _endpoint_with_port,
        "connect": lambda v, p: tuple(_str(e, f"{p}[{i}]") for i, e in enumerate(_list(v, p))),
        "ground_port_offset": lambda v, p: _int(v, p, 0, 10000),
        "profiler_port_offset": lambda v, p: _int(v, p, 0, 10000),
        "sim_port_offset": lambda v, p: _int(v, p, 0, 10000),
    })
    link = _fill(LinkConfig, _mapping(m.get("link", {}), "link"), "link", {
        "budget_bytes_per_s": lambda v, p: _int(v, p, 200, 10_000_000),
    })
    formation = _parse_formation(m["formation"], "formation")
    flight = _fill(FlightConfig, _mapping(m.get("flight", {}), "flight"), "flight", {
        "altitude_m": lambda v, p: _number(v, p, 1, 500),
        "max_speed_mps": lambda v, p: _number(v, p, 0, 20, open_lo=True),
        "safety_radius_m": lambda v, p: _number(v, p, 0, 100, open_lo=True),
        "body_radius_m": lambda v, p: _number(v, p, 0, 10, open_lo=True),
        "control_rate_hz": lambda v, p: _number(v, p, 1, 100),
        "takeoff_timeout_s": lambda v, p: _number(v, p, 1, 3600),
        "mission_timeout_s": lambda v, p: _number(v, p, 1, 36000),
        "converge_error": lambda v, p: _number(v, p, 0, 1, open_lo=True),
        "converge_hold_s": lambda v, p: _number(v, p, 0, 600),
        "estimate_max_age_s": lambda v, p: _number(v, p, 0, 60, open_lo=True),
        "no_estimate_hover_s": lambda v, p: _number(v, p, 0, 600, open_lo=True),
        "ground_lost_land_s": lambda v, p: _number(v, p, 0, 3600, open_lo=True),
        "gridlock": _bool,
    })
    sim = _fill(SimConfig, _mapping(m.get("sim", {}), "sim"), "sim", {
        "world_seed": lambda v, p: _int(v, p, 0),
        "spawn": _parse_spawn,
        "spawn_spacing_m": lambda v, p: _number(v, p, 0, 1000, open_lo=True),
        "speed_factor": lambda v, p: _number(v, p, 0, 100, open_lo=True),
        "physics_hz": lambda v, p: _number(v, p, 50, 5000),
        "mavlink_port_base": lambda v, p: _int(v, p, 1024, 65000),
        "render_backend": lambda v, p: _str(v, p, ("auto", "gl", "cv")),
        "wind_mps": _pair,
        "gust_mps": lambda v, p: _number(v, p, 0, 50),
        "position_drift_mps": lambda v, p: _number(v, p, 0, 50),
        "position_offset_m": _pair,
        "faults": _parse_faults,
        "attitude_noise_deg": lambda v, p: _number(v, p, 0, 30),
        "heading_bias_deg": lambda v, p: _number(v, p, 0, 180),
        "velocity_noise_mps": lambda v, p: _number(v, p, 0, 10),
        "range_noise_m": lambda v, p: _number(v, p, 0, 10),
        "baro_noise_m": lambda v, p: _number(v, p, 0, 100),
        "truth_rate_hz": lambda v, p: _number(v, p, 0, 1000, open_lo=True),
    })
    vehicles = _parse_vehicles(m["vehicles"], "vehicles", formation.n, sim.mavlink_port_base)
    security = _fill(SecurityConfig, _mapping(m.get("security") or {}, "security"), "security", {
        "keys": lambda v, p: None if v is None else _str(v, p),
        "insecure": _bool,
        "command_window_s": lambda v, p: _number(v, p, 0, 3600, open_lo=True),
    })
    if isinstance(sim.spawn, tuple) and len(sim.spawn) != formation.n:
        raise _fail("sim.spawn", f"has {len(sim.spawn)} points for {formation.n} vehicles")
    if flight.safety_radius_m <= 2 * flight.body_radius_m:
        raise _fail("flight.safety_radius_m", "must exceed twice flight.body_radius_m")
    return Mission(name=name, fleet=fleet, network=net, link=link, formation=formation,
                   flight=flight, vehicles=vehicles, sim=sim, security=security,
                   fileversion=version,
                   source=source)


def _list(value: Any, path: str) -> Sequence[Any]:
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise _fail(path, f"must be a list, got {value!r}")
    return value


def _endpoint_with_port(value: Any, path: str) -> str:
    s = _str(value, path)
    try:
        proto_host, port = s.rsplit(":", 1)
        if "/" not in proto_host or not 1 <= int(port) <= 65535:
            raise ValueError
    except ValueError:
        raise _fail(path, f"must look like tcp/127.0.0.1:7450, got {s!r}") from None
    return s


def resolve_mission_path(name_or_path: str | Path) -> Path:
    """A path as given, or the name of a bundled mission (``triangle3`` -> deploy/missions)."""
    p = Path(name_or_path)
    if p.exists():
        return p
    bundled = MISSIONS_DIR / f"{name_or_path}.yaml"
    if bundled.exists():
        return bundled
    raise MissionError(f"mission file not found: {name_or_path} (bundled: "
                       f"{', '.join(sorted(q.stem for q in MISSIONS_DIR.glob('*.yaml')))})")


def load_mission(name_or_path: str | Path) -> Mission:
    """Read and validate a mission file (path, or the name of a bundled mission)."""
    path = resolve_mission_path(name_or_path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise MissionError(f"{path}: not valid YAML: {exc}") from None
    except OSError as exc:
        raise MissionError(f"{path}: cannot read: {exc}") from None
    try:
        return parse_mission(doc, source=str(path))
    except MissionError as exc:
        raise MissionError(f"{path}: {exc}") from None


def load_mission_or_report(name_or_path: str | Path, prog: str) -> Mission | None:
    """:func:`load_mission`, or None after printing ``prog: invalid mission: ...`` on
    stderr (every process CLI then exits with :data:`EXIT_BAD_MISSION`)."""
    try:
        return load_mission(name_or_path)
    except MissionError as exc:
        print(f"{prog}: invalid mission: {exc}", file=sys.stderr)
        return None
