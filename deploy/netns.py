"""A multi-host fleet on one machine: one Linux network namespace per host of a host map
(``deploy.hosts``), joined by veth links to bridges that live in a namespace of their own.
Nothing touches the machine's own interfaces; every name starts with ``ssg``.

Two networks join the hosts (both inside the namespaces):

- the **radio** network: every host's ``ssgr0`` (its host-map address) on the bridge
  ``ssgbr``. Zenoh traffic between vehicles, ground, profiler and router crosses it; link
  faults (:meth:`Fabric.set_link` partitions, loss and delay) act on it only;
- the **sim** network: every host's ``ssgs0`` (``172.31.0.<k+1>``) on ``ssgbs``. It stands
  for what a real vehicle has on board — the autopilot's MAVLink (the simulator binds
  ``udpout://<sim address>:port`` per vehicle) and, in a mesh, the camera stream (the
  agents connect to the simulator's Zenoh endpoint there). A partitioned vehicle keeps
  flying, sensing and talking to its autopilot, as a real one out of radio range does.

Link impairments: this machine's kernel has no ``netem`` qdisc (nor tc actions), so loss
and delay are made in user space: with ``loss``/``delay_ms`` the radio ends in the bridge
namespace are not enslaved to ``ssgbr`` but served by :func:`switch_main`, a learning
Ethernet switch over ``AF_PACKET`` sockets (run in the bridge namespace) that drops each
forwarded frame with probability ``loss`` and delivers it ``delay_ms`` later — once per
hop (sender -> switch -> receiver), so every directed link between two hosts sees exactly
that loss and latency. Where the kernel has ``netem`` (:func:`netem_available`) the same
figures go on every radio veth inside the host namespaces instead (egress only, so each
direction is impaired once).

Namespaces are removed by :meth:`Fabric.down` (the launcher calls it on exit, failure and
Ctrl-C); :func:`clean_stale` removes those of fabrics whose owner process is gone
(owners are recorded in :data:`STATE_DIR`).
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import ipaddress
import itertools
import json
import os
import random
import select
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

PREFIX = "ssg"
STATE_DIR = Path("/tmp/ssg-netns")
SIM_SUBNET = "172.31.0.0/24"
RADIO_IF, SIM_IF = "ssgr0", "ssgs0"
#: TCP settings of every host of an impaired (lossy) radio, as a vehicle on such a radio
#: would run them. Zenoh's links carry a few KB/s, and with 30 % loss a segment lost 4
#: times in a row otherwise stalls its link for 15 s and more (each retransmission timeout
#: doubling the last), past any lease, and a TLS handshake past its 10 s limit:
#: - ``tcp_thin_linear_timeouts``: linear, not doubling, timeouts for streams with few
#:   segments in flight (Linux's thin-stream mode);
#: - ``tcp_rto_max_ms`` (Linux 6.15+; 1000 is its floor): no timeout above 1 s at all,
#:   whatever is in flight: handshakes and backlogged links too;
#: - ``tcp_retries2``: TCP's give-up, modelled on that ceiling, would come after ~13 s
#:   without an acknowledgement (15 retries) and reset a connection in a fade the lease
#:   outlives; at 100 it comes after ~100 s, so Zenoh's lease decides, not TCP;
#: - ``tcp_orphan_retries``: the same for a closed socket still sending its last bytes
#:   (8 retries by default: ~8 s at the ceiling, and a transfer's tail was lost).
#: A key the kernel lacks is skipped (:meth:`Fabric.describe` lists what was set).
RADIO_SYSCTLS = {"net.ipv4.tcp_thin_linear_timeouts": "1", "net.ipv4.tcp_rto_max_ms": "1000",
                 "net.ipv4.tcp_retries2": "100", "net.ipv4.tcp_orphan_retries": "100"}
RADIO_BR, SIM_BR = "ssgbr", "ssgbs"
#: MTU of the sim network (what stands for on-board wiring carries whole camera frames in
#: few segments, as loopback does; 65535 is the largest a veth takes)
SIM_MTU = 65535
ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4


def radio_sysctls() -> dict[str, str]:
    """The :data:`RADIO_SYSCTLS` this kernel has (``/proc/sys`` lists them; both are
    per network namespace, so the host's listing holds for every namespace)."""
    return {k: v for k, v in RADIO_SYSCTLS.items()
            if Path("/proc/sys", *k.split(".")).exists()}


class NetnsError(RuntimeError):
    """A namespace command failed; the message has the command and its error."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    cmd = ["ip", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    if check and r.returncode != 0:
        raise NetnsError(f"{' '.join(cmd)}: {r.stderr.strip() or r.returncode}")
    return r


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be made here (None: they can): no ``ip`` tool, not
    root, or the kernel refuses a namespace or a veth pair (checked for real)."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"{PREFIX}probe{os.getpid()}"
    try:
        _ip("netns", "add", probe)
        _ip("-n", probe, "link", "add", "ssgpa", "type", "veth", "peer", "name", "ssgpb")
        _ip("-n", probe, "link", "add", "ssgpbr", "type", "bridge")
        return None
    except (NetnsError, OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot make a network namespace with a veth pair and a bridge: {exc}"
    finally:
        _ip("netns", "del", probe, check=False)


def netem_available() -> bool:
    """Whether the kernel has the ``netem`` qdisc (probed in a throw-away namespace)."""
    probe = f"{PREFIX}nq{os.getpid()}"
    try:
        _ip("netns", "add", probe)
        _ip("-n", probe, "link", "add", "ssgqa", "type", "veth", "peer", "name", "ssgqb")
        r = subprocess.run(["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev", "ssgqa",
                            "root", "netem", "delay", "1ms"], capture_output=True, timeout=20)
        return r.returncode == 0
    except (NetnsError, OSError, subprocess.TimeoutExpired):
        return False
    finally:
        _ip("netns", "del", probe, check=False)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale() -> list[str]:
    """Delete every ``ssg*`` namespace whose fabric owner is no longer running (or that
    has no owner record: a leftover of a killed run); returns the names deleted."""
    owners: dict[str, int] = {}
    if STATE_DIR.is_dir():
        for f in STATE_DIR.glob("*.json"):
            try:
                owners[f.stem] = int(json.loads(f.read_text())["pid"])
            except (OSError, ValueError, KeyError):
                continue
    gone = []
    r = _ip("netns", "list", check=False)
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        if not name.startswith(PREFIX):
            continue
        tag = next((t for t in owners if name.startswith(f"{PREFIX}{t}")), None)
        if tag is not None and _alive(owners[tag]):
            continue
        if name.startswith(f"{PREFIX}probe") or name.startswith(f"{PREFIX}nq"):
            pid_s = name.removeprefix(f"{PREFIX}probe").removeprefix(f"{PREFIX}nq")
            if pid_s.isdigit() and _alive(int(pid_s)):
                continue
        _ip("netns", "del", name, check=False)
        gone.append(name)
    for tag, pid in owners.items():
        if not _alive(pid):
            with contextlib.suppress(OSError):
                (STATE_DIR / f"{tag}.json").unlink()
    return gone


_TAGS = itertools.count()


def _new_tag() -> str:
    """A 5-character tag unique among this machine's running fabrics (pid + counter)."""
    return f"{os.getpid() % 1000:03d}{next(_TAGS) % 100:02d}"


@dataclass(frozen=True)
class NetHost:
    """One namespace: the host's ``name``, its radio ``address`` and ``sim_address``."""

    name: str
    netns: str
    address: str
    sim_address: str


@dataclass
class Fabric:
    """The namespaces, links and bridges of one run (module docstring).

    ``hosts``: ``(host name, radio address)`` in order; ``prefix_len``: of the radio
    network; ``loss`` (0..1) and ``delay_ms``: impairment of every radio link."""

    hosts: Sequence[tuple[str, str]]
    prefix_len: int = 24
    loss: float = 0.0
    delay_ms: float = 0.0
    seed: int = 1
    log_dir: Path | None = None
    tag: str = field(default_factory=lambda: _new_tag())
    net: dict[str, NetHost] = field(default_factory=dict)
    impairment: str = "none"  # none | netem | userspace
    #: the :data:`RADIO_SYSCTLS` set on every host (those this kernel has)
    sysctls: dict[str, str] = field(default_factory=dict)
    _switch: subprocess.Popen[bytes] | None = None
    _made: list[str] = field(default_factory=list)

    @property
    def bridge_ns(self) -> str:
        return f"{PREFIX}{self.tag}b"

    def ns_of(self, host: str) -> str:
        """The namespace of host ``host``."""
        return self.net[host].netns

    def exec_prefix(self, host: str) -> list[str]:
        """``ip netns exec <ns>``: run a command on host ``host``."""
        return ["ip", "netns", "exec", self.ns_of(host)]

    def up(self) -> Fabric:
        """Make the namespaces, links, bridges and addresses (and the link emulator when
        impaired); on any failure everything made so far is removed and
        :class:`NetnsError` raised."""
        STATE_DIR.mkdir(parents=True, exist_ok=True)
        (STATE_DIR / f"{self.tag}.json").write_text(json.dumps({"pid": os.getpid()}))
        sim_net = ipaddress.ip_network(SIM_SUBNET)
        try:
            br = self.bridge_ns
            self._add_ns(br)
            for name in (RADIO_BR, SIM_BR):
                _ip("-n", br, "link", "add", name, "type", "bridge")
                _ip("-n", br, "link", "set", name, "up")
            userspace = (self.loss > 0 or self.delay_ms > 0) and not netem_available()
            self.impairment = ("userspace" if userspace else "netem") if (
                self.loss > 0 or self.delay_ms > 0) else "none"
            self.sysctls = radio_sysctls() if self.impairment != "none" else {}
            for k, (name, addr) in enumerate(self.hosts):
                ns = f"{PREFIX}{self.tag}h{k}"
                self._add_ns(ns)
                sim_addr = str(sim_net.network_address + 1 + k)
                self.net[name] = NetHost(name, ns, addr, sim_addr)
                for inner, outer, bridge, a, plen in (
                        (RADIO_IF, f"ssgr{self.tag}{k}", RADIO_BR, addr, self.prefix_len),
                        (SIM_IF, f"ssgs{self.tag}{k}", SIM_BR, sim_addr, sim_net.prefixlen)):
                    _ip("-n", br, "link", "add", outer, "type", "veth", "peer", "name", inner,
                        "netns", ns)
                    if not (userspace and bridge == RADIO_BR):
                        _ip("-n", br, "link", "set", outer, "master", bridge)
                    if bridge == SIM_BR:  # on-board links: loopback-sized frames
                        _ip("-n", br, "link", "set", outer, "mtu", str(SIM_MTU))
                        _ip("-n", ns, "link", "set", inner, "mtu", str(SIM_MTU))
                    _ip("-n", br, "link", "set", outer, "up")
                    _ip("-n", ns, "addr", "add", f"{a}/{plen}", "dev", inner)
                    _ip("-n", ns, "link", "set", inner, "up")
                _ip("-n", ns, "link", "set", "lo", "up")
                if self.impairment != "none":
                    for key, value in self.sysctls.items():
                        subprocess.run([*self.exec_prefix(name), "sysctl", "-q", "-w",
                                        f"{key}={value}"], check=True, capture_output=True,
                                       timeout=20)
                if self.impairment == "netem":
                    args = ["delay", f"{self.delay_ms:g}ms"] if self.delay_ms > 0 else []
                    args += ["loss", f"{100 * self.loss:g}%"] if self.loss > 0 else []
                    subprocess.run([*self.exec_prefix(name), "tc", "qdisc", "add", "dev",
                                    RADIO_IF, "root", "netem", *args], check=True,
                                   capture_output=True, timeout=20)
            if userspace:
                self._start_switch()
        except BaseException:  # also Ctrl-C while the links are being made
            self.down()
            raise
        return self

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._made.append(ns)

    def _start_switch(self) -> None:
        ports = [f"ssgr{self.tag}{k}" for k in range(len(self.hosts))]
        for name, _ in self.hosts:
            subprocess.run([*self.exec_prefix(name), sys.executable, "-m", "deploy.netns",
                            "offloads-off", RADIO_IF], check=True, capture_output=True,
                           timeout=30, cwd=str(Path(__file__).resolve().parents[1]))
        for p in ports:
            _ip("-n", self.bridge_ns, "link", "set", p, "promisc", "on")
        log = (self.log_dir / "link_emulator.log") if self.log_dir else None
        stats = (self.log_dir / "link_emulator.json") if self.log_dir else None
        fh = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115
        root = str(Path(__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": root}
        self._switch = subprocess.Popen(
            ["ip", "netns", "exec", self.bridge_ns, sys.executable, "-m", "deploy.netns",
             "switch", "--ports", ",".join(ports), "--loss", str(self.loss),
             "--delay-ms", str(self.delay_ms), "--seed", str(self.seed),
             *(["--stats", str(stats)] if stats else [])],
            stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=root,
            start_new_session=True)
        if log:
            fh.close()  # type: ignore[union-attr]
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:  # ready once it reports its sockets bound
            if self._switch.poll() is not None:
                raise NetnsError(f"link emulator exited ({self._switch.returncode}); see {log}")
            if log is None or b"switch: up" in log.read_bytes():
                return
            time.sleep(0.05)
        raise NetnsError("link emulator did not start within 15 s")

    def set_link(self, host: str, up: bool) -> None:
        """Take host ``host``'s radio link down (partition) or up again, in its
        namespace (its sim link, MAVLink and camera, stays up)."""
        _ip("-n", self.ns_of(host), "link", "set", RADIO_IF, "up" if up else "down")

    def down(self) -> None:
        """Stop the link emulator and delete every namespace of this fabric (their veths
        and bridges go with them). Safe to call twice."""
        if self._switch is not None and self._switch.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self._switch.pid, 2)
            try:
                self._switch.wait(timeout=5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self._switch.pid, 9)
                self._switch.wait(timeout=5)
        for ns in reversed(self._made):
            _ip("netns", "del", ns, check=False)
        self._made.clear()
        with contextlib.suppress(OSError):
            (STATE_DIR / f"{self.tag}.json").unlink()

    def describe(self) -> dict[str, object]:
        """What the run report records: hosts, their namespaces and addresses, the
        impairment."""
        return {"bridge_netns": self.bridge_ns, "impairment": self.impairment,
                "loss": self.loss, "delay_ms": self.delay_ms, "sysctls": dict(self.sysctls),
                "hosts": {h.name: {"netns": h.netns, "address": h.address,
                                   "sim_address": h.sim_address} for h in self.net.values()}}

    def __enter__(self) -> Fabric:
        return self.up()

    def __exit__(self, *_exc: object) -> None:
        self.down()


# --------------------------------------------------------------------------- link emulator

#: legacy ethtool ioctls that switch one offload off: tx checksum, scatter-gather, TSO,
#: GSO, GRO (``linux/ethtool.h``)
_OFFLOADS = {"tx-checksum": 0x17, "sg": 0x19, "tso": 0x1F, "gso": 0x24, "gro": 0x2C}
SIOCETHTOOL = 0x8946


def offloads_off(ifname: str) -> None:
    """Turn off checksum and segmentation offloads of ``ifname`` (in this process's
    namespace), as ``ethtool -K IF tx off sg off tso off gso off gro off`` would (there is
    no ethtool binary here): frames a packet socket captures on a veth otherwise carry
    unfinished checksums and 64 KB GSO segments, which the link emulator cannot forward."""
    import array
    import fcntl
    import struct

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for name, cmd in _OFFLOADS.items():
            buf = array.array("I", [cmd, 0])
            addr, _ = buf.buffer_info()
            ifr = struct.pack("16sP", ifname.encode(), addr)
            try:
                fcntl.ioctl(s.fileno(), SIOCETHTOOL, ifr)
            except OSError as exc:
                raise NetnsError(f"{ifname}: cannot turn {name} offload off: {exc}") from None



@dataclass
class SwitchStats:
    """Frames seen by the link emulator: ``forwarded`` (delivered copies), ``dropped``
    (lost on purpose), ``errors`` (a send that failed: the receiver's link was down)."""

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    errors: int = 0


def switch_main(ports: Sequence[str], loss: float, delay_ms: float, seed: int,
                stats_path: Path | None, duration_s: float | None = None) -> SwitchStats:
    """A learning Ethernet switch over the interfaces ``ports`` (run inside the bridge
    namespace): each frame goes to the port its destination MAC was last seen on (every
    other port when unknown or broadcast), each copy dropped with probability ``loss`` and
    sent ``delay_ms`` after it arrived. Runs until SIGINT/SIGTERM (or ``duration_s``)."""
    import signal

    rng = random.Random(seed)
    socks: dict[str, socket.socket] = {}
    for p in ports:
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        s.bind((p, 0))
        s.setblocking(False)
        socks[p] = s
    by_fd = {s.fileno(): p for p, s in socks.items()}
    macs: dict[bytes, str] = {}
    queue: list[tuple[float, int, str, bytes]] = []
    st = SwitchStats()
    seq = 0
    stop = False

    def on_signal(_s: int, _f: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    delay = max(0.0, delay_ms) / 1000.0
    print(f"switch: up on {', '.join(ports)}, loss {loss:g}, delay {delay_ms:g} ms",
          flush=True)
    t_end = None if duration_s is None else time.monotonic() + duration_s
    while not stop and (t_end is None or time.monotonic() < t_end):
        now = time.monotonic()
        timeout = 0.2 if not queue else max(0.0, min(0.2, queue[0][0] - now))
        try:
            ready, _, _ = select.select(list(by_fd), [], [], timeout)
        except InterruptedError:
            continue
        now = time.monotonic()
        for fd in ready:
            port = by_fd[fd]
            for _ in range(64):
                try:
                    frame, addr = socks[port].recvfrom(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if addr[2] == PACKET_OUTGOING or len(frame) < 14:
                    continue
                st.received += 1
                dst, src = frame[:6], frame[6:12]
                macs[src] = port
                outs = [macs[dst]] if dst in macs and not dst[0] & 1 else \
                    [p for p in ports if p != port]
                for out in outs:
                    if out == port:
                        continue
                    if loss > 0 and rng.random() < loss:
                        st.dropped += 1
                        continue
                    seq += 1
                    heapq.heappush(queue, (now + delay, seq, out, frame))
        while queue and queue[0][0] <= time.monotonic():
            _, _, out, frame = heapq.heappop(queue)
            try:
                socks[out].send(frame)
                st.forwarded += 1
            except OSError:
                st.errors += 1
    for s in socks.values():
        s.close()
    if stats_path is not None:
        with contextlib.suppress(OSError):
            Path(stats_path).write_text(json.dumps(st.__dict__))
    print(f"switch: stopped {st.__dict__}", flush=True)
    return st


def main(argv: list[str] | None = None) -> int:
    """``python -m deploy.netns switch --ports A,B --loss P --delay-ms MS`` (the link
    emulator, started by :class:`Fabric`) or ``python -m deploy.netns clean``."""
    ap = argparse.ArgumentParser(prog="python -m deploy.netns")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sw = sub.add_parser("switch")
    sw.add_argument("--ports", required=True)
    sw.add_argument("--loss", type=float, default=0.0)
    sw.add_argument("--delay-ms", type=float, default=0.0)
    sw.add_argument("--seed", type=int, default=1)
    sw.add_argument("--stats", type=Path, default=None)
    sub.add_parser("clean")
    off = sub.add_parser("offloads-off")
    off.add_argument("ifname")
    args = ap.parse_args(argv)
    if args.cmd == "offloads-off":
        offloads_off(args.ifname)
        return 0
    if args.cmd == "clean":
        print("\n".join(clean_stale()) or "nothing stale")
        return 0
    switch_main(args.ports.split(","), args.loss, args.delay_ms, args.seed, args.stats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
