"""The mission file: one versioned YAML document shared by simulator, agents, ground, launcher.

Load with :func:`load_mission` (path) or :func:`parse_mission` (already-parsed mapping).
Every problem raises :class:`MissionError` whose message names the offending field with a
dotted path, e.g. ``vehicles[2].camera.hfov_deg: must be <= 170, got 200``. Unknown keys
are errors too (a typo must not silently fall back to a default).

The model is declared once, as pydantic dataclasses (they stay plain frozen dataclasses:
``dataclasses.replace``/``asdict`` work); :func:`mission_json_schema` is the JSON Schema of
the file that editors use (``swarmsight mission --schema``, shipped as
``deploy/missions/mission.schema.json``). Cross-field rules (vehicle count, sensing graph,
spawn count, safety radius) are validators on the owning dataclass.

Frames and units: formation shape in metres in an arbitrary world frame (only the shape
up to translation, rotation and scale matters); altitudes in metres above ground;
speeds in m/s; angles in degrees in the file, radians in code where the name says ``_rad``.
The ``sim:`` section is read only by the simulator, so the same file flies hardware with
``sim:`` ignored. The optional ``security:`` section names the key folder made by
``swarmsight keys`` (relative to the mission file), or ``insecure: true``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BeforeValidator,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic.dataclasses import dataclass
from pydantic_core import ArgsKwargs, PydanticCustomError

FILEVERSION = 1
#: the example missions shipped with the project (deployment files, ``deploy/missions``);
#: a bare name such as ``triangle3`` is looked up there
MISSIONS_DIR = Path(__file__).resolve().parents[1] / "deploy" / "missions"
#: exit code of every process started with a mission file that does not validate
EXIT_BAD_MISSION = 2
#: ``$id`` of the mission file's JSON Schema
SCHEMA_ID = "https://swarmsight.invalid/schema/mission-v1.json"
URL_SCHEMES = ("udpin://", "udpout://", "tcpin://", "tcpout://", "serial://")


class MissionError(ValueError):
    """A mission file is invalid; the message names the field (dotted path)."""


def _problem(msg: str, at: str = "", **ctx: Any) -> PydanticCustomError:
    """A validation problem ``msg`` at sub-path ``at`` below the validator's field."""
    return PydanticCustomError("mission", msg, {"at": at, **ctx})


def _integral(value: Any) -> Any:
    """Numbers only (no bool, no numeric strings); a float must be a whole number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _problem("must be a number, got {got}", got=repr(value))
    if isinstance(value, float) and not value.is_integer():
        raise _problem("must be an integer, got {got}", got=repr(value))
    return int(value)


def _non_empty(value: Any) -> Any:
    if not isinstance(value, str) or not value:
        raise _problem("must be a non-empty string, got {got}", got=repr(value))
    return value


#: unknown keys are errors; field docstrings become schema descriptions; the validators are
#: built once, when the mission adapter first validates (not at import)
_STRICT = ConfigDict(extra="forbid", use_attribute_docstrings=True, defer_build=True)
Int = Annotated[int, BeforeValidator(_integral)]
Str = Annotated[str, BeforeValidator(_non_empty)]
Bool = Annotated[bool, Field(strict=True)]
Point = tuple[Annotated[float, Field(strict=True, allow_inf_nan=False)], ...]
Pair = tuple[Annotated[float, Field(strict=True, allow_inf_nan=False)],
             Annotated[float, Field(strict=True, allow_inf_nan=False)]]
_F = Annotated[float, Field(strict=True, allow_inf_nan=False)]
#: one point of the operator's scripted steering: (t_s, forward_mps, right_mps, yaw_rate_dps)
SteerPoint = tuple[_F, _F, _F, _F]


def num(default: float, lo: float, hi: float, *, open_lo: bool = False) -> Any:
    """A finite number field in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``)."""
    return Field(default=default, strict=True, allow_inf_nan=False, le=hi,
                 gt=lo if open_lo else None, ge=None if open_lo else lo)


def integer(default: int, lo: int, hi: int | None = None) -> Any:
    """An integer field in ``[lo, hi]``."""
    return Field(default=default, ge=lo, le=hi)


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True, config=_STRICT)
class NetworkConfig:
    """Zenoh settings. Vehicle i listens on ``listen_base`` port + i (loopback in sim)."""

    mode: Literal["peer", "client", "router"] = "peer"
    multicast_scouting: Bool = False
    listen_base: Str = Field(default="tcp/127.0.0.1:7450",
                             json_schema_extra={"pattern": "^[a-z0-9]+/.+:[0-9]{1,5}$"})
    """Zenoh endpoint of vehicle 0 (vehicle i: port + i), e.g. tcp/127.0.0.1:7450"""
    connect: tuple[Str, ...] = ()
    ground_port_offset: Int = integer(100, 0, 10000)
    """the ground station listens on the listen_base port + this"""
    profiler_port_offset: Int = integer(101, 0, 10000)
    """the bandwidth profiler listens on the listen_base port + this"""
    sim_port_offset: Int = integer(102, 0, 10000)
    """the simulator listens on the listen_base port + this"""

    @field_validator("listen_base")
    @classmethod
    def _endpoint_with_port(cls, s: str) -> str:
        proto_host, _, port = s.rpartition(":")
        if "/" not in proto_host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise _problem("must look like tcp/127.0.0.1:7450, got {got}", got=repr(s))
        return s

    def endpoint(self, offset: int) -> str:
        """The listen endpoint ``proto/host:(base_port + offset)``."""
        proto_host, port = self.listen_base.rsplit(":", 1)
        return f"{proto_host}:{int(port) + offset}"

    def vehicle_endpoint(self, vehicle_id: int) -> str:
        """Zenoh listen endpoint of vehicle ``vehicle_id``."""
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


@dataclass(frozen=True, config=_STRICT)
class LinkConfig:
    """Per directed link budget, in wire bytes per second (payload + framing + TCP/IP)."""

    budget_bytes_per_s: Int = integer(5000, 200, 10_000_000)
    feature_wire: Literal["full", "delta"] = "full"
    """feature stream form: full (every frame all its features) or delta (keyframes and
    tracked deltas in between, protocol.feature_delta)"""


_GRAPH_SCHEMA = {"description": "sensing graph: 'complete' or undirected edges [[i, j], ...]",
                 "oneOf": [{"const": "complete"},
                           {"type": "array", "items": {"type": "array", "minItems": 2,
                                                       "maxItems": 2,
                                                       "items": {"type": "integer",
                                                                 "minimum": 0}}}]}


@dataclass(frozen=True, kw_only=True, config=_STRICT)
class SwitchingConfig:
    """Switching sensing graphs (issue 15): links appear and disappear by a scripted
    ``schedule`` of ``[t_s, graph]`` points (seconds from the start of formation flight,
    the first at 0, increasing; ``graph`` indexes ``graphs``; each graph holds from its
    time to the next point's, the last one to the end). ``graphs``: the family, each an
    edge list inside ``formation.graph`` (the links that may exist). ``gains``: ``joint``
    designs the family jointly (``ground.gains.design_switching_gains``: one Lyapunov
    function, an agent's gains the same wherever its neighbour set is) and every agent flies
    the row of the current graph; ``single`` designs ``formation.graph`` alone and agents
    just leave the absent links out of the sum (the comparison)."""

    graphs: tuple[tuple[tuple[Int, Int], ...], ...]
    schedule: tuple[tuple[_F, Int], ...]
    gains: Literal["joint", "single"] = "joint"

    @field_validator("graphs")
    @classmethod
    def _graphs(cls, graphs: tuple[tuple[tuple[int, int], ...], ...]
                ) -> tuple[tuple[tuple[int, int], ...], ...]:
        if len(graphs) < 2:
            raise _problem("needs at least 2 graphs, got {k}", k=len(graphs))
        out = []
        for g, edges in enumerate(graphs):
            if not edges:
                raise _problem("graph {g} has no edges", at=f"[{g}]", g=g)
            seen: list[tuple[int, int]] = []  # file order kept (error paths), normalised
            for k, (i, j) in enumerate(edges):
                if i == j:
                    raise _problem("self-loop on agent {i}", at=f"[{g}][{k}]", i=i)
                if (min(i, j), max(i, j)) in seen:
                    raise _problem("edge {e} listed twice", at=f"[{g}][{k}]", e=[i, j])
                seen.append((min(i, j), max(i, j)))
            out.append(tuple(seen))
        return tuple(out)

    @field_validator("schedule")
    @classmethod
    def _schedule(cls, schedule: tuple[tuple[float, int], ...]
                  ) -> tuple[tuple[float, int], ...]:
        if not schedule:
            raise _problem("needs at least one point [t_s, graph]")
        prev = -math.inf
        for k, (t, _g) in enumerate(schedule):
            if not math.isfinite(t) or (k == 0 and t != 0) or not t > prev:
                raise _problem("times must start at 0 and increase, got {t}", at=f"[{k}]",
                               t=t)
            prev = t
        return schedule

    @model_validator(mode="after")
    def _indices(self) -> SwitchingConfig:
        for k, (_t, g) in enumerate(self.schedule):
            if not 0 <= g < len(self.graphs):
                raise _problem("graph must be in 0..{hi}, got {g}", at=f"schedule[{k}]",
                               hi=len(self.graphs) - 1, g=g)
        return self


@dataclass(frozen=True, kw_only=True, config=ConfigDict(**_STRICT, populate_by_name=True))
class FormationConfig:
    """Desired formation: ``shape`` (n, dim) metres; ``edges`` undirected sensing graph
    (``graph:`` in the file)."""

    dim: Literal[2, 3] = 2
    shape: tuple[Point, ...] = Field(description="desired positions, metres; scale is free")
    edges: Annotated[tuple[tuple[Int, Int], ...], WithJsonSchema(_GRAPH_SCHEMA)] = Field(
        validation_alias="graph")
    leader: Int | None = None
    """leader-follower: the vehicle the operator steers (flies the operator's velocity; its
    row of the gains is free, ``ground.gains.design_gains(leader=)``); null: no leader"""
    steer: tuple[SteerPoint, ...] = ()
    """the operator's scripted steering of the leader for tests: [t_s, forward_mps,
    right_mps, yaw_rate_dps] points (leader's level frame, yaw rate clockwise +), linear
    between points, t in seconds from the formation's first convergence, nothing after the
    last point (make it zero); needs a leader"""
    switching: SwitchingConfig | None = None
    """switching sensing graphs by a scripted schedule (:class:`SwitchingConfig`); null:
    the graph is fixed"""

    @model_validator(mode="before")
    @classmethod
    def _graph_not_edges(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and "edges" in data:  # the file says graph:
            raise _problem("unknown field (allowed: dim, graph, leader, shape, steer, "
                           "switching)",
                           at="edges")
        return data

    @field_validator("shape")
    @classmethod
    def _shape(cls, shape: tuple[tuple[float, ...], ...], info: ValidationInfo
               ) -> tuple[tuple[float, ...], ...]:
        # the coordinate count against ``dim`` is checked after the model (the fields'
        # validation order does not give ``dim`` here)
        if len(shape) < 2:
            raise _problem("needs at least 2 agents, got {n}", n=len(shape))
        for i, p in enumerate(shape):
            if len(p) not in (2, 3):
                raise _problem("must have 2 or 3 coordinates, got {k}", at=f"[{i}]", k=len(p))
            for j in range(i):
                if len(p) == len(shape[j]) and math.dist(p, shape[j]) < 1e-6:
                    raise _problem("duplicates shape[{j}] {p}", at=f"[{i}]", j=j,
                                   p=str(list(shape[j])))
        return shape

    @field_validator("edges", mode="before")
    @classmethod
    def _complete(cls, graph: Any, info: ValidationInfo) -> Any:
        n = len(info.data.get("shape", ()))
        if graph == "complete":
            return [(i, j) for i in range(n) for j in range(i + 1, n)]
        if not isinstance(graph, (list, tuple)):
            raise _problem("must be 'complete' or a list of edges, got {got}", got=repr(graph))
        for k, e in enumerate(graph):
            if not isinstance(e, (list, tuple)) or len(e) != 2:
                raise _problem("must be an edge [i, j], got {got}", at=f"[{k}]", got=repr(e))
        return graph

    @field_validator("edges")
    @classmethod
    def _edges(cls, graph: tuple[tuple[int, int], ...], info: ValidationInfo
               ) -> tuple[tuple[int, int], ...]:
        if "shape" not in info.data:
            return graph  # the shape error is reported
        n = len(info.data["shape"])
        edges = set()
        for k, (i, j) in enumerate(graph):
            for c, x in enumerate((i, j)):
                if not 0 <= x <= n - 1:
                    raise _problem("must be in 0..{hi}, got {x}", at=f"[{k}][{c}]", hi=n - 1, x=x)
            if i == j:
                raise _problem("self-loop on agent {i}", at=f"[{k}]", i=i)
            edges.add((min(i, j), max(i, j)))
        for i in range(n):
            if not any(i in e for e in edges):
                raise _problem("agent {i} has no neighbour", i=i)
        return tuple(sorted(edges))

    @model_validator(mode="after")
    def _leader_and_steer(self) -> FormationConfig:
        n = len(self.shape)
        for i, p in enumerate(self.shape):
            if len(p) != self.dim:
                raise _problem("must have {dim} coordinates, got {k}", at=f"shape[{i}]",
                               dim=self.dim, k=len(p))
        if self.leader is not None and not 0 <= self.leader < n:
            raise _problem("must be in 0..{hi}, got {x}", at="leader", hi=n - 1, x=self.leader)
        if self.steer and self.leader is None:
            raise _problem("needs formation.leader (the vehicle the operator steers)",
                           at="steer")
        prev = -math.inf
        for k, (t, vf, vr, yr) in enumerate(self.steer):
            if not t > prev or t < 0:
                raise _problem("times must be >= 0 and increasing, got {t}", at=f"steer[{k}]",
                               t=t)
            prev = t
            if max(abs(vf), abs(vr)) > 20 or abs(yr) > 90:
                raise _problem("speeds must be within 20 m/s and 90 deg/s", at=f"steer[{k}]")
        sw = self.switching
        if sw is not None:
            union = set(self.edges)
            for g, edges in enumerate(sw.graphs):
                for k, e in enumerate(edges):
                    if not all(0 <= x < n for x in e):
                        raise _problem("agents must be in 0..{hi}, got {e}",
                                       at=f"switching.graphs[{g}][{k}]", hi=n - 1, e=list(e))
                    if e not in union:
                        raise _problem("edge {e} is not in formation.graph (the links that "
                                       "may exist)", at=f"switching.graphs[{g}][{k}]",
                                       e=list(e))
            if self.leader is not None:
                raise _problem("switching graphs with a leader are not supported",
                               at="switching")
        return self

    def graph_edges(self, g: int | None) -> tuple[tuple[int, int], ...]:
        """Edges of switching graph ``g`` (None, or no switching: the mission's graph)."""
        if g is None or self.switching is None:
            return self.edges
        return self.switching.graphs[g]

    @property
    def n(self) -> int:
        return len(self.shape)

    def adjacency(self, graph: int | None = None) -> np.ndarray:
        """Symmetric boolean adjacency ``(n, n)`` numpy array of the sensing graph (of
        switching graph ``graph`` when given, :meth:`graph_edges`)."""
        adj = np.zeros((self.n, self.n), dtype=bool)
        for i, j in self.graph_edges(graph):
            adj[i, j] = adj[j, i] = True
        return adj

    def neighbours(self, i: int) -> tuple[int, ...]:
        """Sorted neighbour ids of agent ``i`` in the sensing graph."""
        out = {j for a, j in self.edges if a == i} | {a for a, j in self.edges if j == i}
        return tuple(sorted(out))


@dataclass(frozen=True, config=_STRICT)
class FlightConfig:
    """Flight limits shared by every vehicle."""

    altitude_m: float = num(20.0, 1, 500)
    max_speed_mps: float = num(1.0, 0, 20, open_lo=True)
    safety_radius_m: float = num(1.5, 0, 100, open_lo=True)
    body_radius_m: float = num(0.25, 0, 10, open_lo=True)
    control_rate_hz: float = num(10.0, 1, 100)
    takeoff_timeout_s: float = num(60.0, 1, 3600)
    mission_timeout_s: float = num(300.0, 1, 36000)
    converge_error: float = num(0.05, 0, 1, open_lo=True)
    """similarity-aligned formation error / formation size that counts as converged"""
    converge_hold_s: float = num(3.0, 0, 600)
    estimate_max_age_s: float = num(3.0, 0, 60, open_lo=True)
    """older neighbour estimates are not used"""
    no_estimate_hover_s: float = num(5.0, 0, 600, open_lo=True)
    """no estimate of any neighbour for this long -> hover"""
    ground_lost_land_s: float = num(30.0, 0, 3600, open_lo=True)
    """ground station silent this long -> land"""
    gridlock: Bool = False
    """agents resolve gridlock by agreed slot swaps (agent.control.gridlock)"""
    heading_consensus: Literal["auto", "on", "off"] = "auto"
    """agents turn towards their neighbours' mean heading, from vision-measured relative
    yaws only (agent.control.heading); auto: on for forward/oblique cameras"""


@dataclass(frozen=True, config=_STRICT)
class CameraConfig:
    """One onboard camera. ``mount``: down | forward | pitch (forward pitched down by
    ``pitch_deg``). Pinhole with square pixels; fx from the horizontal FOV."""

    mount: Literal["down", "forward", "pitch"] = "down"
    width: Int = integer(320, 16, 4096)
    height: Int = integer(240, 16, 4096)
    hfov_deg: float = num(90.0, 10, 170)
    rate_hz: float = num(2.0, 0, 60, open_lo=True)
    pitch_deg: float = num(0.0, -10, 90)
    """downward pitch for mount=pitch (0 = forward, 90 = down)"""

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


@dataclass(frozen=True, config=_STRICT)
class VehicleConfig:
    """One vehicle: id (0-based, sysid = id + 1; default: its place in the list), MAVLink
    URL (default ``udpin://0.0.0.0:<sim.mavlink_port_base + id>``), camera."""

    id: Int = Field(ge=0)
    mavlink: Str = Field(description="e.g. udpin://0.0.0.0:14540 or serial:///dev/ttyACM0:921600")
    camera: CameraConfig = Field(default_factory=CameraConfig)

    @field_validator("mavlink")
    @classmethod
    def _url(cls, url: str) -> str:
        if not url.startswith(URL_SCHEMES):
            raise _problem("unsupported MAVLink URL {got}", got=repr(url))
        return url


def _spawn(value: Any) -> Any:
    if isinstance(value, str) and value not in ("line", "random"):
        raise _problem("must be one of line, random, got {got}", got=repr(value))
    return value


def _random_or_numbers(value: Any) -> Any:
    """``random``, one number, or a list of numbers (one per vehicle)."""
    if isinstance(value, str) and value != "random":
        raise _problem("must be random, a number or a list of numbers, got {got}",
                       got=repr(value))
    return value


#: ``random`` | one value for every vehicle | one value per vehicle
PerVehicle = Annotated[Literal["random"] | Annotated[float, Field(strict=True,
                                                                  allow_inf_nan=False)]
                       | Point, BeforeValidator(_random_or_numbers)]


@dataclass(frozen=True, config=_STRICT)
class SimConfig:
    """Simulator-only settings (ignored on hardware)."""

    world_seed: Int = integer(1, 0)
    spawn: Annotated[Literal["line", "random"] | tuple[Pair, ...],
                     BeforeValidator(_spawn)] = "line"
    """line | random | explicit [[x, y], ...] ENU metres on the ground, one per vehicle"""
    spawn_spacing_m: float = num(4.0, 0, 1000, open_lo=True)
    speed_factor: float = num(1.0, 0, 100, open_lo=True)
    physics_hz: float = num(200.0, 50, 5000)
    mavlink_port_base: Int = integer(14540, 1024, 65000)
    gcs_mavlink: Str | None = "udpin://0.0.0.0:14550"
    """ground-control link of every vehicle, PX4 SITL style (the GCS listens here; null: off)"""
    render_backend: Literal["auto", "gl", "cv"] = "auto"
    wind_mps: Pair = (0.0, 0.0)
    gust_mps: float = num(0.0, 0, 50)
    position_drift_mps: float = num(0.0, 0, 50)
    """reported horizontal position drifts (proof of no use)"""
    position_offset_m: Pair = (0.0, 0.0)
    faults: tuple[dict[str, Any], ...] = ()
    """e.g. [{at_s: 40, kind: kill, vehicle: 1}] (checked by the simulator)"""
    attitude_noise_deg: float = num(0.2, 0, 30)
    """IMU roll/pitch/yaw noise (1 sigma)"""
    heading_bias_deg: float = num(2.0, 0, 180)
    """per-vehicle constant heading error (1 sigma, deg): a small extra yaw of the vehicle's
    local frame, applied like ``frame_yaw`` to everything it reports"""
    frame_yaw: PerVehicle = 0.0
    """yaw (deg) of each vehicle's local frame against true north (VIO without compass):
    applied to everything its PX4 reports, undone on every setpoint; random: uniform"""
    spawn_yaw: PerVehicle = 0.0
    """true heading (deg, clockwise from north) each vehicle starts with; random: uniform"""
    clock_offset_s: PerVehicle = 0.0
    """offset (s) of each vehicle computer's clock from simulated time (camera stamps, the
    agent's clock); random: uniform in +-0.3 s"""
    clock_drift_ppm: PerVehicle = 0.0
    """rate error of each vehicle's clock (parts per million); random: uniform in +-20"""
    velocity_noise_mps: float = num(0.02, 0, 10)
    range_noise_m: float = num(0.02, 0, 10)
    baro_noise_m: float = num(0.1, 0, 100)
    truth_rate_hz: float = num(20.0, 0, 1000, open_lo=True)
    """ground-truth record rate"""

    @field_validator("gcs_mavlink")
    @classmethod
    def _gcs_url(cls, url: str | None) -> str | None:
        if url is not None and not (url.startswith(("udpin://", "udpout://"))
                                    and url.rpartition(":")[2].isdigit()):
            raise _problem("must look like udpin://0.0.0.0:14550 or be null, got {got}",
                           got=repr(url))
        return url


@dataclass(frozen=True, config=_STRICT)
class SecurityConfig:
    """Link security: ``keys`` is the folder made by ``swarmsight keys`` (relative to the
    mission file), ``insecure`` runs without it, ``command_window_s`` is how old a ground
    command may be and still be obeyed."""

    keys: Str | None = None
    insecure: Bool = False
    command_window_s: float = num(5.0, 0, 3600, open_lo=True)


def _chunk(value: str) -> str:
    bad = set(value) & set("/*$?#@ -.")
    if bad:
        raise _problem("must be one Zenoh key chunk without {bad}", bad=repr("".join(sorted(bad))))
    return value


@dataclass(frozen=True, kw_only=True, config=_STRICT)
class Mission:
    """A validated mission. ``source`` is the file it came from (or None)."""

    fileversion: Int = FILEVERSION
    name: Str
    fleet: Str = Field(default="demo", description="Zenoh key chunk: swarmsight/<fleet>/@v1/...",
                       json_schema_extra={"pattern": "^[^/*$?#@ .-]+$"})
    network: NetworkConfig = Field(default_factory=NetworkConfig)
    link: LinkConfig = Field(default_factory=LinkConfig)
    formation: FormationConfig
    flight: FlightConfig = Field(default_factory=FlightConfig)
    vehicles: tuple[VehicleConfig, ...]
    sim: SimConfig = Field(default_factory=SimConfig)
    security: SecurityConfig = Field(default_factory=SecurityConfig)
    source: Annotated[str | None, WithJsonSchema({})] = None

    @model_validator(mode="before")
    @classmethod
    def _vehicle_defaults(cls, data: Any) -> Any:
        """File form: a vehicle's id defaults to its place, its URL to the sim port."""
        if isinstance(data, ArgsKwargs) or not isinstance(data, Mapping):
            return data
        vehicles = data.get("vehicles")
        if not isinstance(vehicles, list):
            return data
        sim = data.get("sim")
        base = sim.get("mavlink_port_base", 14540) if isinstance(sim, Mapping) else 14540
        filled = []
        for k, v in enumerate(vehicles):
            if isinstance(v, Mapping):
                vid = v.get("id", k)
                v = {"id": vid, **v}
                if "mavlink" not in v and isinstance(vid, int) and isinstance(base, int):
                    v["mavlink"] = f"udpin://0.0.0.0:{base + vid}"
            filled.append(v)
        return {**data, "vehicles": filled}

    @field_validator("fileversion")
    @classmethod
    def _version(cls, version: int) -> int:
        if version != FILEVERSION:
            raise _problem("unsupported version {v} (reads {r})", v=version, r=FILEVERSION)
        return version

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, fleet: str) -> str:
        return _chunk(fleet)

    @model_validator(mode="after")
    def _cross_checks(self) -> Mission:
        n = self.formation.n
        if len(self.vehicles) != n:
            raise _problem("has {k} vehicles but formation.shape has {n} points",
                           at="vehicles", k=len(self.vehicles), n=n)
        for k, v in enumerate(self.vehicles):
            if v.id != k:
                raise _problem("vehicles must be listed in id order 0..{hi}, got {vid}",
                               at=f"vehicles[{k}].id", hi=n - 1, vid=v.id)
        if isinstance(self.sim.spawn, tuple) and len(self.sim.spawn) != n:
            raise _problem("has {k} points for {n} vehicles", at="sim.spawn",
                           k=len(self.sim.spawn), n=n)
        if self.formation.leader is not None and self.flight.gridlock:
            raise _problem("slot swaps cannot move the leader: set flight.gridlock false",
                           at="formation.leader")
        if self.flight.safety_radius_m <= 2 * self.flight.body_radius_m:
            raise _problem("must exceed twice flight.body_radius_m", at="flight.safety_radius_m")
        return self

    @property
    def n(self) -> int:
        return len(self.vehicles)

    @property
    def keys_dir(self) -> Path | None:
        """``security.keys`` resolved against the mission file's folder (None if unset)."""
        if self.security.keys is None:
            return None
        p = Path(self.security.keys).expanduser()
        if not p.is_absolute() and self.source is not None:
            p = Path(self.source).resolve().parent / p
        return p

    def vehicle(self, vehicle_id: int) -> VehicleConfig:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise MissionError(f"vehicles: no vehicle with id {vehicle_id}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON/YAML-serialisable) that :func:`parse_mission` accepts;
        ``security.keys`` is made absolute so a copy of the file elsewhere still finds it."""
        d = dataclasses.asdict(self)
        d.pop("source", None)
        form = d["formation"]
        form["graph"] = [list(e) for e in form.pop("edges")]
        form["shape"] = [list(p) for p in form["shape"]]
        form["steer"] = [list(p) for p in form["steer"]]
        if form.get("switching") is not None:
            sw = form["switching"]
            sw["graphs"] = [[list(e) for e in g] for g in sw["graphs"]]
            sw["schedule"] = [list(p) for p in sw["schedule"]]
        sim = d["sim"]
        if not isinstance(sim["spawn"], str):
            sim["spawn"] = [list(p) for p in sim["spawn"]]
        sim["wind_mps"] = list(sim["wind_mps"])
        sim["position_offset_m"] = list(sim["position_offset_m"])
        sim["faults"] = [dict(f) for f in sim["faults"]]
        d["network"]["connect"] = list(d["network"]["connect"])
        keys = self.keys_dir
        d["security"]["keys"] = None if keys is None else str(keys)
        return d

    def digest(self) -> str:
        """Stable hash of the formation-relevant inputs (gain cache key)."""
        inputs: dict[str, Any] = {"dim": self.formation.dim, "shape": self.formation.shape,
                                  "edges": self.formation.edges}
        if self.formation.leader is not None:  # a leader design has other gains
            inputs["leader"] = self.formation.leader
        sw = self.formation.switching
        if sw is not None and sw.gains == "joint":  # a joint family design
            inputs["switching"] = sw.graphs
        payload = json.dumps(inputs, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- validation

_ADAPTER: TypeAdapter[Mission] = TypeAdapter(Mission)


def mission_json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a mission file, for editors and validators."""
    schema = _ADAPTER.json_schema(by_alias=True)
    schema["properties"].pop("source", None)
    schema["properties"]["fileversion"]["const"] = FILEVERSION
    schema["$defs"]["VehicleConfig"].pop("required", None)  # id, URL: defaults by position
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": SCHEMA_ID,
            **schema, "title": "swarmsight mission file"}


def _path(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _allowed(loc: tuple[int | str, ...]) -> list[str]:
    """Field names of the mapping at ``loc`` (walked through the JSON Schema)."""
    schema = mission_json_schema()
    node: dict[str, Any] = schema
    for part in loc:
        if "$ref" in node:
            node = schema["$defs"][node["$ref"].rsplit("/", 1)[1]]
        node = node.get("items", {}) if isinstance(part, int) else \
            node.get("properties", {}).get(part, {})
    if "$ref" in node:
        node = schema["$defs"][node["$ref"].rsplit("/", 1)[1]]
    return sorted(node.get("properties", {}))


_TYPE_MESSAGES = {
    "float_type": "must be a number", "int_type": "must be an integer",
    "finite_number": "must be finite", "bool_type": "must be true or false",
    "string_type": "must be a non-empty string", "dict_type": "must be a mapping",
    "dataclass_type": "must be a mapping", "tuple_type": "must be a list",
    "list_type": "must be a list", "int_from_float": "must be an integer",
}


def _message(err: Mapping[str, Any]) -> str:
    """One pydantic error as ``dotted.path: what is wrong, got VALUE``."""
    loc, kind, ctx = tuple(err["loc"]), err["type"], err.get("ctx") or {}
    got = err.get("input")
    path = _path(loc)
    if kind == "mission":
        at = str(ctx.get("at", ""))  # the validator's sub-path below its own field
        if at:
            path = f"{path}{at}" if at.startswith("[") or not path else f"{path}.{at}"
        return f"{path}: {err['msg']}" if path else str(err["msg"])
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        text = f"unknown field (allowed: {', '.join(_allowed(loc[:-1]))})"
    elif kind == "missing":
        text = "is missing (the list is too short)" if isinstance(loc[-1], int) else "is required"
    elif kind in _TYPE_MESSAGES:
        shown = type(got).__name__ if kind in ("dict_type", "dataclass_type") else repr(got)
        text = f"{_TYPE_MESSAGES[kind]}, got {shown}"
    elif kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        op = {"greater_than_equal": ">=", "less_than_equal": "<=", "greater_than": ">",
              "less_than": "<"}[kind]
        bound = next(iter(ctx.values()))
        text = f"must be {op} {bound:g}, got {got!r}"
    elif kind == "literal_error":
        text = f"must be one of {ctx['expected']}, got {got!r}"
    elif kind in ("too_long", "too_short"):
        text = f"must have {ctx.get('max_length', ctx.get('min_length'))} items, got " \
               f"{ctx.get('actual_length')}"
    else:
        text = str(err["msg"])
    return f"{path}: {text}" if path else text


def parse_mission(doc: Any, source: str | None = None) -> Mission:
    """Validate a parsed mission document and return a :class:`Mission`.

    Raises :class:`MissionError` naming the first bad field (further problems follow).
    """
    if isinstance(doc, Mapping):
        bad = [k for k in doc if not isinstance(k, str)]
        if bad:
            raise MissionError(f"keys must be strings, got {bad[0]!r}")
        if "source" in doc:
            raise MissionError(f"source: unknown field (allowed: {', '.join(_allowed(()))})")
        doc = {**doc, "source": source}
    try:
        return _ADAPTER.validate_python(doc)
    except ValidationError as exc:
        problems = [_message(e) for e in exc.errors(include_url=False)]
        more = f" (and {len(problems) - 1} more: {'; '.join(problems[1:4])})" \
            if len(problems) > 1 else ""
        raise MissionError(problems[0] + more) from None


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
