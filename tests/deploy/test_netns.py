"""Across hosts over network namespaces (issue 13): two vehicles' real transports and a
router, each in its own namespace, exchange feature frames within the link budget (real
bytes on the veth), the router's access control drops a rogue vehicle's put on another
vehicle's key, and a partition of one vehicle's radio link stops its traffic until the
link returns. Skipped, naming the reason, where namespaces cannot be made
(:func:`deploy.netns.netns_unavailable`, like the GL probe)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from deploy.hosts import spread_host_map
from deploy.keys import make_key_set
from deploy.netns import Fabric, clean_stale, netns_unavailable, radio_sysctls
from protocol.mission import load_mission
from protocol.security import count_refusals

ROOT = Path(__file__).resolve().parents[2]
NODE = str(Path(__file__).with_name("netns_node.py"))
REASON = netns_unavailable()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no network namespaces: {REASON}")


@pytest.fixture()
def fleet(tmp_path: Path) -> Iterator[tuple[object, object, Path, Fabric]]:
    """triangle3 in the router topology over namespaces: base (router) + uav0..uav2."""
    clean_stale()
    m = load_mission("triangle3")
    hm = spread_host_map(m, "router", subnet="10.213.7.0/24").check(m)
    keys = make_key_set(m, tmp_path / "keys", host_map=hm).path
    fab = Fabric([(h.name, h.address) for h in hm.hosts], prefix_len=hm.prefix_len,
                 log_dir=tmp_path)
    fab.up()
    try:
        yield m, hm, keys, fab
    finally:
        fab.down()


def _env() -> dict[str, str]:
    import os
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def _router(fab: Fabric, keys: Path, ep: str, log: Path) -> subprocess.Popen[bytes]:
    fh = open(log, "wb")  # noqa: SIM115
    p = subprocess.Popen([*fab.exec_prefix("base"), sys.executable, "-m", "deploy.cli",
                          "router", "--mission", "triangle3", "--keys", str(keys),
                          "--listen", ep, "--interval", "0"], stdout=fh,
                         stderr=subprocess.STDOUT, env=_env(), cwd=str(ROOT))
    fh.close()
    deadline = time.monotonic() + 30
    while b"listening on" not in log.read_bytes():
        assert p.poll() is None, log.read_text()
        assert time.monotonic() < deadline, "router did not start"
        time.sleep(0.05)
    return p


def _node(fab: Fabric, host: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*fab.exec_prefix(host), sys.executable, NODE, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(), cwd=str(ROOT))


def _tx_bytes(fab: Fabric, host: str) -> int:
    out = subprocess.run([*fab.exec_prefix(host), "cat",
                          "/sys/class/net/ssgr0/statistics/tx_bytes"],
                         capture_output=True, text=True, check=True)
    return int(out.stdout)


def _stop(p: subprocess.Popen[bytes]) -> None:
    p.send_signal(2)
    try:
        p.wait(timeout=15)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def test_two_vehicles_and_a_router_across_namespaces(fleet, tmp_path: Path) -> None:
    m, hm, keys, fab = fleet
    router_ep = hm.endpoint(m, "router")
    log = tmp_path / "router.log"
    router = _router(fab, keys, router_ep, log)
    try:
        tx0 = {h: _tx_bytes(fab, h) for h in ("uav0", "uav1")}
        seconds = 8.0
        common = ["--keys", str(keys), "--connect", router_ep, "--seconds", str(seconds)]
        a = _node(fab, "uav0", "--vehicle", "0", "--listen-to", "1", "--listen-to", "2",
                  *common)
        b = _node(fab, "uav1", "--vehicle", "1", "--listen-to", "0", "--spoof", "2", *common)
        outs = [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1])
                for p in (a, b)]
        tx = {h: _tx_bytes(fab, h) - tx0[h] for h in ("uav0", "uav1")}
    finally:
        _stop(router)
    got0, got1 = outs[0]["got"], outs[1]["got"]
    # features cross the router both ways (the first ~1 s goes to connecting)
    assert len(got0["1"]) >= 8 and len(got1["0"]) >= 8, outs
    # the rogue's put on vehicle 2's key is dropped by the router, and logged there
    assert got0["2"] == [], outs
    assert count_refusals(log.read_text()).messages > 0
    # real bytes on the honest vehicle's radio uplink (TLS, Zenoh, TCP/IP, the handshake,
    # ACKs) stay within the 5 KB/s link budget (through a router a vehicle's uplink
    # carries each of its streams once, whatever the number of subscribers)
    assert outs[0]["sent_bytes"] / seconds > 2000
    assert tx["uav0"] / seconds < m.link.budget_bytes_per_s, tx


def test_partition_stops_a_vehicles_traffic_until_the_link_returns(fleet, tmp_path: Path
                                                                   ) -> None:
    m, hm, keys, fab = fleet
    router_ep = hm.endpoint(m, "router")
    router = _router(fab, keys, router_ep, tmp_path / "router.log")
    try:
        common = ["--keys", str(keys), "--connect", router_ep, "--seconds", "24"]
        a = _node(fab, "uav0", "--vehicle", "0", "--listen-to", "1", *common)
        b = _node(fab, "uav1", "--vehicle", "1", "--listen-to", "0", *common)
        time.sleep(7.0)
        fab.set_link("uav1", up=False)
        cut = time.time()
        time.sleep(5.0)
        fab.set_link("uav1", up=True)
        back = time.time()
        outs = [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1])
                for p in (a, b)]
    finally:
        _stop(router)
    got = outs[0]["got"]["1"]
    before = [t for t in got if t < cut]
    during = [t for t in got if cut + 0.5 < t < back]
    after = [t for t in got if t > back]
    assert len(before) >= 4, got
    assert during == [], got
    assert len(after) >= 3, got  # traffic resumes once the link is back (no restart)


def test_lossy_slow_links_drop_and_delay_every_frame(tmp_path: Path) -> None:
    """The fault campaign's "30 % loss and 200 ms latency on all links": each frame is
    dropped with p = 0.3 and delayed 200 ms per hop (kernel netem where present, else the
    user-space link emulator). A TCP transfer between two hosts still completes (TCP
    retransmits), its connect takes at least one 400 ms round trip, and the emulator's count
    of dropped frames matches the loss."""
    clean_stale()
    with Fabric([("a", "10.213.6.1"), ("b", "10.213.6.2")], loss=0.3, delay_ms=200.0,
                log_dir=tmp_path) as fab:
        srv = subprocess.Popen([*fab.exec_prefix("b"), sys.executable, "-c", (
            "import socket\n"
            "s = socket.socket(); s.bind(('10.213.6.2', 9000)); s.listen(); s.settimeout(120)\n"
            "c, _ = s.accept(); n = 0\n"
            "while (d := c.recv(65536)):\n    n += len(d)\n"
            "print(n)\n")], stdout=subprocess.PIPE, text=True)
        cli = subprocess.run([*fab.exec_prefix("a"), sys.executable, "-c", (
            "import socket, time\n"
            "for _ in range(100):\n"
            "    t = time.monotonic()\n"
            "    try:\n"
            "        s = socket.create_connection(('10.213.6.2', 9000), timeout=30); break\n"
            "    except OSError:\n        time.sleep(0.2)\n"
            "print(round(time.monotonic() - t, 3)); s.sendall(b'x' * 50_000); s.close()\n")],
            capture_output=True, text=True, timeout=180)
        got = srv.communicate(timeout=180)[0]
        impairment = fab.impairment
        # every host of a lossy radio runs TCP's thin-stream timeouts and, where the kernel
        # has it, a 1 s ceiling on retransmission timeouts (deploy.netns.RADIO_SYSCTLS)
        want = radio_sysctls()
        assert "net.ipv4.tcp_thin_linear_timeouts" in want
        assert fab.describe()["sysctls"] == want
        for key, value in want.items():
            got_v = [subprocess.run([*fab.exec_prefix(h), "sysctl", "-n", key],
                                    capture_output=True, text=True,
                                    timeout=20).stdout.strip() for h in ("a", "b")]
            assert got_v == [value, value], (key, got_v)
    assert int(got) == 50_000, (got, cli.stderr)
    assert float(cli.stdout) >= 0.4, cli.stdout
    if impairment == "userspace":
        st = json.loads((tmp_path / "link_emulator.json").read_text())
        offered = st["forwarded"] + st["dropped"] + st["errors"]
        assert offered > 50 and 0.15 < st["dropped"] / offered < 0.45, st
