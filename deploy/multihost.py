"""How the launcher spreads one run over the hosts of a host map (``deploy.hosts``),
over loopback or, with ``--netns``, over network namespaces (``deploy.netns``).

:func:`zenoh_flags` gives each process its Zenoh mode and endpoints from the host map
(a mesh of peers, or clients of the router); :class:`HostRun` owns the namespaces of a
``--netns`` run, the ``ip netns exec`` prefix of each process, the MAVLink URLs across
them, and the partition fault (``--partition VEHICLE --partition-at S --partition-for S``:
that vehicle's radio link down at S simulated seconds after the formation phase started,
up again S seconds later). ``DIR/hosts.json`` records the hosts, each process's host and
namespace, and the partition events, for the report.
"""

from __future__ import annotations

import ipaddress
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.hosts import ROUTER, SIM, VEHICLE_PREFIX, Host, HostMap, dial_order
from deploy.netns import SIM_SUBNET, Fabric
from protocol.mission import Mission


def process_of(child: str) -> str:
    """``agent3`` -> ``vehicle-3``; other child names are their role."""
    return f"{VEHICLE_PREFIX}{child[5:]}" if child.startswith("agent") else child


def loopback_map(hm: HostMap, mission: Mission) -> HostMap:
    """``hm`` with every host at the mission's ``listen_base`` address (one machine)."""
    addr = mission.network.listen_base.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    return hm.model_copy(update={"hosts": tuple(h.model_copy(update={"address": addr})
                                                for h in hm.hosts)})


def sim_address(hm: HostMap) -> str | None:
    """The simulator's address on the namespaces' sim network (None: no sim host)."""
    for k, h in enumerate(hm.hosts):
        if SIM in h.runs:
            return str(ipaddress.ip_network(SIM_SUBNET).network_address + 1 + k)
    return None


def _sim_net_endpoint(m: Mission, hm: HostMap) -> str | None:
    addr = sim_address(hm)
    if addr is None:
        return None
    host = hm.host_of(SIM)
    assert host is not None
    return hm.endpoint(m, SIM).replace(f"/{host.address}:", f"/{addr}:")


def zenoh_flags(m: Mission, hm: HostMap, child: str, names: list[str], netns: bool
                ) -> list[str]:
    """``--mode/--listen/--connect`` flags of launcher child ``child`` among ``names`` (in
    start order): in a mesh every peer listens on its host-map endpoint and dials the
    processes :func:`dial_order` gives, so each pair has one session (under ``--netns``
    the simulator listens and is reached on the sim network); in the router topology
    every process is a client of the router."""
    proc = process_of(child)
    mode = hm.mode_of(proc)
    flags = ["--mode", mode]
    sim_ep = _sim_net_endpoint(m, hm) if netns else None

    def ep(p: str) -> str:
        return sim_ep if (p == SIM and sim_ep and hm.topology == "mesh") else hm.endpoint(m, p)

    if hm.topology == "router":
        if proc == ROUTER:
            return flags + ["--listen", hm.endpoint(m, ROUTER)]
        return flags + ["--connect", hm.endpoint(m, ROUTER)]
    flags += ["--listen", ep(proc)]
    for n in dial_order(child, names):
        flags += ["--connect", ep(process_of(n))]
    for e in m.network.connect:
        flags += ["--connect", e]
    return flags


@dataclass
class HostRun:
    """The hosts of one launcher run: the host map, and with ``netns`` the fabric."""

    host_map: HostMap
    netns: bool = False
    loss: float = 0.0
    delay_ms: float = 0.0
    partition: int | None = None
    partition_at_s: float = 10.0
    partition_for_s: float = 10.0
    fabric: Fabric | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    _cut_wall: float | None = None
    _restored: bool = False
    _t0: float | None = None  # wall time the formation phase started (monotonic)

    def up(self, log_dir: Path) -> None:
        """Make the namespaces (``netns`` only)."""
        if self.netns:
            self.fabric = Fabric([(h.name, h.address) for h in self.host_map.hosts],
                                 prefix_len=self.host_map.prefix_len, loss=self.loss,
                                 delay_ms=self.delay_ms, log_dir=log_dir).up()

    def down(self) -> None:
        """Remove the namespaces (safe to call twice)."""
        if self.fabric is not None:
            self.fabric.down()

    def extra_addresses(self) -> list[str]:
        """The sim-network addresses of a ``--netns`` run (certificates name them too)."""
        if not self.netns:
            return []
        net = ipaddress.ip_network(SIM_SUBNET)
        return [str(net.network_address + 1 + k) for k in range(len(self.host_map.hosts))]

    def host(self, child: str) -> Host:
        h = self.host_map.host_of(process_of(child))
        assert h is not None, child
        return h

    def prefix(self, child: str) -> list[str]:
        """``ip netns exec <ns>`` for ``child`` (empty without namespaces)."""
        if self.fabric is None:
            return []
        return self.fabric.exec_prefix(self.host(child).name)

    def mission_overrides(self, d: dict[str, Any]) -> None:
        """Under ``--netns``: every vehicle's MAVLink URL becomes ``udpout://<sim
        address on the sim network>:<its port>`` (the agent sends to the simulator, which
        binds there and answers the sender), in the mission dict ``d``."""
        addr = sim_address(self.host_map) if self.netns else None
        if addr is None:
            return
        for v in d["vehicles"]:
            port = v["mavlink"].rsplit(":", 1)[1]
            v["mavlink"] = f"udpout://{addr}:{port}"

    def tick(self, formation_started: Callable[[], float | None], speed: float,
             say: Callable[[str], None]) -> None:
        """Apply the partition fault when due (called by the launcher's watch loop)."""
        if self.partition is None or self.fabric is None or self._restored:
            return
        if self._t0 is None:
            self._t0 = formation_started()
        t0 = self._t0
        if t0 is None:
            return
        now = time.monotonic()
        host = self.host(f"agent{self.partition}").name
        if self._cut_wall is None and now - t0 >= self.partition_at_s / speed:
            self.fabric.set_link(host, up=False)
            self._cut_wall = now
            self.events.append({"event": "partition", "vehicle": self.partition,
                                "host": host, "wall": time.time()})
            say(f"fault: radio link of {host} (vehicle {self.partition}) down for "
                f"{self.partition_for_s:g} s")
        elif self._cut_wall is not None and now - self._cut_wall >= self.partition_for_s / speed:
            self.fabric.set_link(host, up=True)
            self._restored = True
            self.events.append({"event": "partition_end", "vehicle": self.partition,
                                "host": host, "wall": time.time()})
            say(f"fault: radio link of {host} (vehicle {self.partition}) up again")

    def describe(self, children: list[str]) -> dict[str, Any]:
        """``DIR/hosts.json``: host count, topology, per process its host and namespace,
        the fabric and the partition events."""
        procs = {}
        for c in children:
            h = self.host(c)
            ns = self.fabric.ns_of(h.name) if self.fabric is not None else None
            procs[c] = {"host": h.name, "address": h.address, "netns": ns}
        return {"hosts": len({p["host"] for p in procs.values()}),
                "topology": self.host_map.topology, "netns": self.netns,
                "processes": procs,
                "fabric": self.fabric.describe() if self.fabric is not None else None,
                "partition": {"vehicle": self.partition, "at_s": self.partition_at_s,
                              "for_s": self.partition_for_s, "events": self.events}
                if self.partition is not None else None}

    def write(self, out: Path, children: list[str]) -> None:
        """Write ``DIR/hosts.json`` (:meth:`describe`)."""
        try:
            (Path(out) / "hosts.json").write_text(json.dumps(self.describe(children),
                                                              indent=2))
        except OSError:
            pass
