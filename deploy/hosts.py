"""The host map: which computer runs which process of a mission, at which address, and
how their Zenoh sessions are joined (the deployment file next to a mission).

A host map is a separate YAML file (``--hosts FILE`` of ``swarmsight launch``, ``deploy``,
``router``, ``keys``); the mission file stays what the fleet flies, the host map says
where it runs. Example (``deploy/missions/hosts/triangle3-hosts.yaml``)::

    fileversion: 1
    topology: router          # mesh | router
    hosts:
      - {name: base, address: 192.168.50.1, runs: [ground, sim, profiler, router]}
      - {name: uav0, address: 192.168.50.10, runs: [vehicle-0]}
      - {name: uav1, address: 192.168.50.11, runs: [vehicle-1]}
      - {name: uav2, address: 192.168.50.12, runs: [vehicle-2]}

Process names are the security roles (``protocol.security``): ``ground``, ``sim``,
``profiler``, ``router`` and ``vehicle-<id>``. Every process of the mission runs on exactly
one host (``router`` only with ``topology: router``; ``sim`` and ``profiler`` may be left
out: a real fleet has no simulator, the profiler is optional). Ports keep the mission's
convention (``network.listen_base`` port + vehicle id, + ``ground_port_offset`` ...; the
router at + :data:`ROUTER_PORT_OFFSET`); only the host part of each endpoint comes from the
host map.

Topologies: ``mesh`` — every process a Zenoh peer listening on its own endpoint and
connecting to every other (today's loopback behaviour; fits a radio network where every
node hears every other: Wi-Fi ad hoc / mesh radios); ``router`` — every process a Zenoh
client of the router (fits a star radio: one base station every vehicle talks to; all
traffic passes the router).

Without a host map :func:`default_host_map` derives one host running everything at the
mission's ``listen_base`` address, in the mission's mode: exactly the one-host behaviour.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from protocol.mission import Mission

#: the router listens on ``listen_base`` port + this
ROUTER_PORT_OFFSET = 103
GROUND, SIM, PROFILER, ROUTER = "ground", "sim", "profiler", "router"
VEHICLE_PREFIX = "vehicle-"
HOSTS_DIR = Path(__file__).resolve().parent / "missions" / "hosts"

Name = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_-]{0,30}$")]


class HostMapError(ValueError):
    """A host map that does not fit its mission, or an unreadable file; says why."""


class Host(BaseModel):
    """One computer: its ``name``, its ``address`` on the fleet network (IP or DNS name)
    and the processes it ``runs``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: Name
    address: str = Field(min_length=1)
    runs: tuple[str, ...] = Field(min_length=1)

    @field_validator("runs")
    @classmethod
    def _known(cls, runs: tuple[str, ...]) -> tuple[str, ...]:
        for r in runs:
            if r not in (GROUND, SIM, PROFILER, ROUTER) and not (
                    r.startswith(VEHICLE_PREFIX) and r[len(VEHICLE_PREFIX):].isdigit()):
                raise ValueError(f"unknown process {r!r} (ground, sim, profiler, router, "
                                 f"vehicle-<id>)")
        if len(set(runs)) != len(runs):
            raise ValueError("lists a process twice")
        return runs


class HostMap(BaseModel):
    """Where every process of a mission runs, and the Zenoh ``topology``."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    fileversion: Literal[1] = 1
    topology: Literal["mesh", "router"] = "mesh"
    #: prefix length of the fleet network (network namespaces use it for their addresses)
    prefix_len: int = Field(default=24, ge=8, le=30)
    hosts: tuple[Host, ...] = Field(min_length=1)
    source: str | None = None

    @field_validator("hosts")
    @classmethod
    def _unique(cls, hosts: tuple[Host, ...]) -> tuple[Host, ...]:
        names = [h.name for h in hosts]
        if len(set(names)) != len(names):
            raise ValueError(f"host names repeat: {names}")
        procs = [p for h in hosts for p in h.runs]
        dup = sorted({p for p in procs if procs.count(p) > 1})
        if dup:
            raise ValueError(f"processes on more than one host: {dup}")
        return hosts

    # ------------------------------------------------------------------ queries
    def host_of(self, process: str) -> Host | None:
        """The host that runs ``process`` (a role name), or None."""
        return next((h for h in self.hosts if process in h.runs), None)

    def processes(self) -> tuple[str, ...]:
        """Every process of the map, host by host."""
        return tuple(p for h in self.hosts for p in h.runs)

    @property
    def router_host(self) -> Host | None:
        """The host running the router (None in a mesh)."""
        return self.host_of(ROUTER)

    def check(self, mission: Mission) -> HostMap:
        """Raise :class:`HostMapError` unless every process of ``mission`` runs exactly
        once (vehicles and ground required; sim and profiler optional) and the router
        matches the topology. Returns self."""
        need = [GROUND, *(f"{VEHICLE_PREFIX}{v.id}" for v in mission.vehicles)]
        missing = [p for p in need if self.host_of(p) is None]
        if missing:
            raise HostMapError(f"host map{_of(self)}: no host runs {', '.join(missing)}")
        ids = {v.id for v in mission.vehicles}
        extra = [p for p in self.processes() if p.startswith(VEHICLE_PREFIX)
                 and int(p[len(VEHICLE_PREFIX):]) not in ids]
        if extra:
            raise HostMapError(f"host map{_of(self)}: the mission has no {', '.join(extra)}")
        if (self.topology == "router") != (self.router_host is not None):
            raise HostMapError(f"host map{_of(self)}: topology {self.topology} "
                               + ("needs a host that runs the router" if
                                  self.topology == "router" else "runs no router"))
        return self

    def endpoint(self, mission: Mission, process: str) -> str:
        """The listen endpoint ``proto/address:port`` of ``process`` (module docstring);
        the port follows the mission's ``network`` convention."""
        host = self.host_of(process)
        if host is None:
            raise HostMapError(f"host map{_of(self)}: no host runs {process}")
        net = mission.network
        proto = net.listen_base.split("/", 1)[0]
        if process == ROUTER:
            offset = ROUTER_PORT_OFFSET
        elif process == GROUND:
            offset = net.ground_port_offset
        elif process == PROFILER:
            offset = net.profiler_port_offset
        elif process == SIM:
            offset = net.sim_port_offset
        else:
            offset = int(process[len(VEHICLE_PREFIX):])
        port = int(net.listen_base.rsplit(":", 1)[1]) + offset
        addr = f"[{host.address}]" if ":" in host.address else host.address
        return f"{proto}/{addr}:{port}"

    def mode_of(self, process: str) -> str:
        """The Zenoh mode of ``process``: ``router`` for the router, ``client`` in the
        router topology, ``peer`` in a mesh."""
        if process == ROUTER:
            return "router"
        return "client" if self.topology == "router" else "peer"

    def connect_of(self, mission: Mission, process: str) -> list[str]:
        """The endpoints ``process`` connects to: the router (router topology; nothing for
        the router itself), else those :func:`dial_order` gives in the map's process
        order (mesh: one session per pair; the processes re-dial until the other is up)."""
        if self.topology == "router":
            return [] if process == ROUTER else [self.endpoint(mission, ROUTER)]
        procs = list(self.processes())
        return [self.endpoint(mission, p) for p in dial_order(process, procs)]

    def listens(self, process: str) -> bool:
        """Whether ``process`` listens (peers and the router; clients only connect)."""
        return self.mode_of(process) != "client"

    def addresses(self) -> list[str]:
        """Every host address (certificates carry them as subjectAltNames)."""
        return [h.address for h in self.hosts]

    def to_yaml(self) -> str:
        """The file form (without ``source``)."""
        return yaml.safe_dump(self.model_dump(mode="json", exclude={"source"}),
                              sort_keys=False)


def dial_order(child: str, names: list[str]) -> list[str]:
    """The processes of ``names`` (in start order: launcher child names or host-map
    process names) that ``child`` dials in a mesh, so that each pair has one session: the
    simulator, which every process dials (it starts first; under ``--netns`` the vehicles
    reach it on the sim network), and every other process started **after** ``child``.

    The earlier process dials because it has made all its declarations by then: a
    process's declarations made before a session opens go out in one batch when it opens,
    while those made after go out one TLS record and TCP segment each (measured on
    loopback, two peers with 12 subscribers each: 950 + 1400 B instead of 1700 + 1700 B
    for the session's opening). The later process only listens, declares at once, and is
    reached on the dialler's next retry (``protocol.zenoh_config.PEER_RETRY``); Zenoh
    re-dials a restarted process the same way."""
    me = names.index(child)
    return [n for k, n in enumerate(names)
            if n not in (child, ROUTER) and (n == SIM or (k > me and child != SIM))]


def _of(hm: HostMap) -> str:
    return f" {hm.source}" if hm.source else ""


def mission_processes(mission: Mission, *, sim: bool = True, profiler: bool = True,
                      router: bool = False) -> list[str]:
    """The process names of ``mission``: ground, sim, profiler, router (as asked), then
    vehicle-<id>."""
    out = [GROUND] + ([SIM] if sim else []) + ([PROFILER] if profiler else [])
    out += [ROUTER] if router else []
    return out + [f"{VEHICLE_PREFIX}{v.id}" for v in mission.vehicles]


def default_host_map(mission: Mission) -> HostMap:
    """One host running every process at the mission's ``listen_base`` address, in the
    mission's mode (``client`` -> the router topology): today's one-host behaviour."""
    host = mission.network.listen_base.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    topo: Literal["mesh", "router"] = "router" if mission.network.mode == "client" else "mesh"
    runs = mission_processes(mission, router=topo == "router")
    return HostMap(topology=topo, hosts=(Host(name="local", address=host, runs=tuple(runs)),))


def spread_host_map(mission: Mission, topology: Literal["mesh", "router"] = "mesh",
                    subnet: str = "10.213.0.0/24") -> HostMap:
    """One host per vehicle plus a base host (ground, simulator, profiler and, in the
    router topology, the router), addressed in ``subnet``: the base at ``.1``, vehicle
    ``i`` at ``.10+i`` (what ``launch --netns`` uses without ``--hosts``)."""
    net = ipaddress.ip_network(subnet)
    if net.num_addresses < mission.n + 12:
        raise HostMapError(f"subnet {subnet} is too small for {mission.n} vehicles")
    base = [GROUND, SIM, PROFILER] + ([ROUTER] if topology == "router" else [])
    hosts = [Host(name="base", address=str(net.network_address + 1), runs=tuple(base))]
    hosts += [Host(name=f"uav{v.id}", address=str(net.network_address + 10 + v.id),
                   runs=(f"{VEHICLE_PREFIX}{v.id}",)) for v in mission.vehicles]
    return HostMap(topology=topology, prefix_len=net.prefixlen, hosts=tuple(hosts))


def parse_host_map(doc: Any, source: str | None = None) -> HostMap:
    """A :class:`HostMap` from a parsed document; :class:`HostMapError` names the
    problem (field path and reason)."""
    if not isinstance(doc, dict):
        raise HostMapError(f"host map {source or ''}: expected a mapping, got "
                           f"{type(doc).__name__}")
    try:
        return HostMap.model_validate({**doc, "source": source})
    except ValidationError as exc:
        probs = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}"
                          for e in exc.errors())
        raise HostMapError(f"host map {source or ''}: {probs}") from None


def load_host_map(path: str | Path, mission: Mission | None = None) -> HostMap:
    """Read and check the host map file ``path`` (against ``mission`` when given)."""
    p = Path(path)
    if not p.exists() and not p.suffix and (HOSTS_DIR / f"{p}.yaml").exists():
        p = HOSTS_DIR / f"{p}.yaml"
    try:
        doc = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise HostMapError(f"host map {p}: cannot read: {exc}") from None
    hm = parse_host_map(doc, str(p))
    return hm.check(mission) if mission is not None else hm


def host_map_for(mission: Mission, path: str | Path | None) -> HostMap:
    """The host map ``path`` checked against ``mission``, else the default one."""
    return load_host_map(path, mission) if path else default_host_map(mission).check(mission)
