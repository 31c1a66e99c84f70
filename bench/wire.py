"""Wire benchmark: the profiler's wire-byte estimate against a loopback packet capture.

Three real Zenoh peers on loopback (multicast scouting off, shared memory off): a
publisher ``uav0``, its neighbour ``uav1`` (subscribed to the exact keys, as agents are)
and the bandwidth profiler (``deploy.bandwidth.LinkProfiler`` on a ``@v1/**`` subscriber).
``tcpdump`` (installed with apt-get if missing) captures the uav0 <-> uav1 TCP connection.
For each link setting of ``bench/featurelink.py`` (its real encoded FeatureFrame size), the
publisher sends feature frames through the budget planner plus an agent report (the
status stream, ``protocol.messages.AgentReport``) at 2 Hz;
we compare the profiler's estimate of uav0 -> uav1 wire bytes with the captured IP bytes
in that direction (target within +-10 %), and check the captured peak 1 s window against
the 5 KB/s link budget.

Also fuzzes every decoder with random and mutated messages (more cases than the tests).

    .venv/bin/python bench/wire.py [--quick] [--secure] [--json out.json]

``--secure``: every peer runs mutual TLS with its own access control (a fresh key set of a
two-vehicle fleet); the model then counts TLS records (``protocol.budget.tls_bytes``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

# one BLAS thread per process (set before numpy loads): on 2 shared cores OpenBLAS' thread
# pool turns a 90x800 matrix product from 0.1 ms into ~20 ms of spinning
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from agent.link_budget import agent_link_budget
from agent.vision.features import link_frame_bytes
from bench.featurelink import DEFAULT, SETTINGS
from deploy.bandwidth import LinkProfiler
from deploy.keys import make_key_set
from protocol import coord
from protocol.budget import LOOPBACK_MSS, FeatureRatePlanner, LinkBudget, wire_bytes
from protocol.errors import DecodeError
from protocol.feature_frame import FeatureFrame
from protocol.keys import FleetKeys
from protocol.messages import AgentPhase, AgentReport, decode
from protocol.mission import Mission, parse_mission
from protocol.security import load_profile, profiler_subscriptions
from protocol.transport import ZenohTransport
from protocol.zenoh_config import ZenohSettings

KEYS = FleetKeys.for_fleet("wirebench")
#: seconds from a link's first packet counted as its opening (TLS handshake, Zenoh open and
#: the declarations of every subscriber and token), reported apart from the steady state
OPENING_S = 5.0
BUDGET = 5000.0
STATUS_HZ = 2.0


def _status(sender: int, seq: int, phase: AgentPhase = AgentPhase.FORMATION) -> AgentReport:
    """A status message as an agent in formation sends it (two neighbour entries)."""
    return AgentReport(sender, seq, 10**12 + seq * 500_000, phase, (), 20.0, 1, 0.25, 0.0,
                       False, "", 0.5, ((1, 120, 900, 512, -330, 120),
                                        (2, 130, 880, -400, 250, -80)),
                       tx_bps=2400.0, rx_bps=2400.0, velocity_cmps=(30, -12), slot=sender)


def ensure_tcpdump() -> str:
    """Path of tcpdump, installing the Debian package if needed."""
    path = shutil.which("tcpdump")
    if path:
        return path
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "update", "-qq"], check=False, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    subprocess.run(["apt-get", "install", "-y", "-qq", "tcpdump"], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = shutil.which("tcpdump")
    if not path:
        raise RuntimeError("tcpdump could not be installed")
    return path


def start_capture(tcpdump: str, pcap: Path, bpf: str, snaplen: int = 128
                  ) -> subprocess.Popen[bytes]:
    """tcpdump on loopback writing the packets matching ``bpf`` to ``pcap``, once it has
    had a second to start."""
    proc = subprocess.Popen([tcpdump, "-i", "lo", "-s", str(snaplen), "-U", "-w", str(pcap),
                             bpf], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(1.0)
    return proc


def stop_capture(proc: subprocess.Popen[bytes]) -> None:
    """Stop a :func:`start_capture` (SIGINT flushes the file; killed if it hangs)."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for the peers' explicit endpoints)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def read_pcap(path: Path) -> list[tuple[float, int, int, int]]:
    """``[(t_s, ip_total_len, src_port, dst_port)]`` of the IPv4/TCP packets in a pcap."""
    data = path.read_bytes()
    if len(data) < 24:
        return []
    magic = struct.unpack("<I", data[:4])[0]
    endian = "<" if magic in (0xA1B2C3D4, 0xA1B23C4D) else ">"
    nano = magic in (0xA1B23C4D, 0x4D3CB2A1)
    linktype = struct.unpack(endian + "I", data[20:24])[0]
    l2 = {1: 14, 113: 16, 276: 20, 0: 4, 12: 0, 101: 0}.get(linktype)
    if l2 is None:
        raise ValueError(f"unsupported pcap link type {linktype}")
    out = []
    off = 24
    while off + 16 <= len(data):
        sec, frac, incl, _orig = struct.unpack(endian + "IIII", data[off:off + 16])
        pkt = data[off + 16: off + 16 + incl]
        off += 16 + incl
        ip = pkt[l2:]
        if len(ip) < 20 or ip[0] >> 4 != 4 or ip[9] != 6:
            continue
        ihl = (ip[0] & 0x0F) * 4
        total = struct.unpack(">H", ip[2:4])[0]
        if len(ip) < ihl + 4:
            continue
        sport, dport = struct.unpack(">HH", ip[ihl:ihl + 4])
        out.append((sec + frac * (1e-9 if nano else 1e-6), total, sport, dport))
    return out


def _frame(n: int, dim_kind: str, seq: int, rng: np.random.Generator, dim: int = 32
           ) -> FeatureFrame:
    if dim_kind == "sift_u8":
        dim = 128
    elif dim_kind == "orb":
        dim = 32
    dt = np.int8 if dim_kind.startswith("rootsift_pca") else np.uint8
    lo, hi = {"rootsift_pca_i4": (-8, 8), "rootsift_pca_b3": (-4, 4)}.get(
        dim_kind, (np.iinfo(dt).min, np.iinfo(dt).max + 1))
    packed = dim_kind == "rootsift_pca_b3"  # as agent.vision.features.make_feature_frame
    kp = rng.uniform(0, 239, (n, 2))
    if packed:  # Rice-coded y: ascending y
        kp = kp[np.argsort(kp[:, 1])]
    return FeatureFrame(
        sender=0, sequence=seq, stamp_us=10**12 + seq * 500_000, camera_id=0,
        intrinsics=(160.0, 160.0, 160.0, 120.0), width=320, height=240, mount_pitch_deg=90.0,
        altitude_m=20.0, roll_rad=0.01, pitch_rad=0.02, descriptor_kind=dim_kind,
        basis_id=123 if dim_kind.startswith("rootsift_pca") else 0,
        keypoints_q=FeatureFrame.quantize_keypoints(kp, 4 if packed else 8),
        descriptors=rng.integers(lo, hi, (n, dim), dtype=dt), packed_keypoints=packed,
        delta_y=packed)


def _peak_window(times: np.ndarray, sizes: np.ndarray, window: float = 1.0) -> int:
    """Largest byte sum of packets (``times`` s ascending, ``sizes`` B) in any window."""
    return _peak_window_at(times, sizes, window)[0]


def _peak_window_at(times: np.ndarray, sizes: np.ndarray, window: float = 1.0
                    ) -> tuple[int, float]:
    """(largest byte sum in any window, time of the window's last packet)."""
    best, at = 0, float("nan")
    j = 0
    s = 0
    for i in range(len(times)):
        s += int(sizes[i])
        while times[j] <= times[i] - window:
            s -= int(sizes[j])
            j += 1
        if s > best:
            best, at = s, float(times[i])
    return best, at


def bench_mission() -> Mission:
    """The two-vehicle mission of fleet ``wirebench`` (uav0 and uav1 neighbours) whose key
    set the secure runs use."""
    return parse_mission({
        "name": "wirebench", "fleet": KEYS.fleet,
        "formation": {"shape": [[0, 0], [5, 0]], "graph": "complete"},
        "vehicles": [{"id": 0}, {"id": 1}]})


def _settings_for(role: str, keys_dir: Path | None, listen: str, connect: tuple[str, ...]
                  ) -> ZenohSettings:
    """Plain TCP settings, or the key set's process config of ``role`` over tls/."""
    s = ZenohSettings(listen=(listen,), connect=connect)
    if keys_dir is None:
        return s
    return s.secured(str(load_profile(keys_dir, role).config_file))


def run_link(tcpdump: str, descriptor: str, features: int, rate_hz: float, seconds: float,
             seed: int = 0, dim: int = 32, default: bool = False,
             keys_dir: Path | None = None) -> dict[str, Any]:
    """One capture run; returns estimate vs capture figures. ``keys_dir``: a key set of
    :func:`bench_mission` (mutual TLS + access control; the model counts TLS records)."""
    p_sub, p_prof, p_pub = free_port(), free_port(), free_port()
    sub_ep, prof_ep = f"tcp/127.0.0.1:{p_sub}", f"tcp/127.0.0.1:{p_prof}"
    tls = keys_dir is not None
    rng = np.random.default_rng(seed)
    pub = ZenohTransport(_settings_for("vehicle-0", keys_dir, f"tcp/127.0.0.1:{p_pub}",
                                       (sub_ep, prof_ep)))
    sub = prof_t = None
    proc = None
    try:
        sub = ZenohTransport(_settings_for("vehicle-1", keys_dir, sub_ep, ()))
        prof_t = ZenohTransport(_settings_for("profiler", keys_dir, prof_ep, ()))
        prof = LinkProfiler(KEYS, lambda p, s: ["uav1"] if p == "uav0" else [],
                            budget_bytes_per_s=BUDGET, mss=LOOPBACK_MSS, tls=tls)
        prof_subs = [prof_t.session.declare_subscriber(
            ke, lambda s: prof.observe(time.monotonic(), str(s.key_expr), len(s.payload)))
            for ke in profiler_subscriptions(KEYS)]
        kf, ks = KEYS.features(0), KEYS.status(0)
        in_f, in_s = sub.subscribe(kf, maxsize=1000), sub.subscribe(ks, maxsize=1000)
        t_wait = time.monotonic()
        while not (pub.has_subscribers(kf) and pub.has_subscribers(ks)):
            if time.monotonic() - t_wait > 10:
                raise RuntimeError("subscribers not matched")
            time.sleep(0.05)
        time.sleep(0.5)
        with tempfile.TemporaryDirectory() as td:
            pcap = Path(td) / "cap.pcap"
            proc = start_capture(tcpdump, pcap, f"tcp port {p_sub}")
            header = len(_frame(0, descriptor, 0, rng, dim).encode())
            full = len(_frame(features, descriptor, 0, rng, dim).encode())
            # bytes per feature (fractional for bit-packed forms; includes the few bytes of
            # msgpack length growth, so slightly conservative)
            fb = max(1.0, (full - header) / max(features, 1))
            # the feature stream gets the link budget less room for the 2 Hz status stream
            stream_budget = BUDGET - STATUS_HZ * wire_bytes(len(_status(0, 2**31).encode()),
                                                            tls=tls)
            planner = FeatureRatePlanner(budget_bytes_per_s=stream_budget, header_bytes=header,
                                         feature_bytes=fb, target_rate_hz=rate_hz,
                                         max_features=features, min_features=min(20, features),
                                         mss=LOOPBACK_MSS, tls=tls, frame_bytes=(
                                             (lambda k: link_frame_bytes(header, k, 320, 240,
                                                                         descriptor, dim))
                                             if descriptor == "rootsift_pca_b3" else None))
            t0 = time.monotonic()
            seq = 0
            next_f = t0
            next_s = t0 + 0.25
            sent_f = sent_s = 0
            while time.monotonic() - t0 < seconds:
                now = time.monotonic()
                if now >= next_f:
                    next_f += 1.0 / rate_hz
                    wait = planner.wait_s(now - t0)
                    if 0 < wait < 0.1:  # tokens come back within a few ms: wait, not drop
                        time.sleep(wait + 1e-4)
                        now = time.monotonic()
                    n = planner.features_now(now - t0, features)
                    if n:
                        data = _frame(n, descriptor, seq, rng, dim).encode()
                        if planner.commit(now - t0, len(data)):
                            pub.publish(kf, data)
                            sent_f += 1
                    seq += 1
                if now >= next_s:
                    next_s += 1.0 / STATUS_HZ
                    pub.publish(ks, _status(0, seq).encode())
                    sent_s += 1
                time.sleep(0.005)
            time.sleep(1.0)  # let the last messages and their ACKs be captured
            stop_capture(proc)
            proc = None
            pkts = read_pcap(pcap)
        for ps in prof_subs:
            ps.undeclare()
        # the uav0 -> uav1 connection is the one that carries the most bytes into uav1's
        # port (gossip may also connect the profiler to uav1: keep-alives only)
        into: dict[int, int] = {}
        for _, n, sp, dp in pkts:
            if dp == p_sub:
                into[sp] = into.get(sp, 0) + n
        link_port = max(into, key=lambda k: into[k]) if into else -1
        fwd = [(t, n) for t, n, sp, dp in pkts if dp == p_sub and sp == link_port]
        rev = [(t, n) for t, n, sp, dp in pkts if sp == p_sub and dp == link_port]
        cap_fwd = sum(n for _, n in fwd)
        cap_rev = sum(n for _, n in rev)
        rep = prof.report()
        link = rep["links"].get("uav0->uav1", {"total": {"wire_bytes_per_s": 0.0},
                                               "streams": {}})
        est_fwd = sum(s["messages"] for s in link["streams"].values()) and sum(
            s["wire_bytes_per_s"] for s in link["streams"].values()) * rep["duration_s"]
        tf = np.array([t for t, _ in fwd])
        sf = np.array([n for _, n in fwd])
        received = in_f.received + in_s.received
        return {
            "descriptor": descriptor, "features": features, "rate_hz": rate_hz,
            "seconds": seconds, "frames_sent": sent_f,
            "frames_per_s": round(sent_f / seconds, 3), "status_sent": sent_s,
            "feature_stream_budget": stream_budget,
            "received": received,
            "frame_payload_bytes": len(_frame(features, descriptor, 0, rng, dim).encode()),
            "estimated_fwd_bytes": int(round(est_fwd)), "captured_fwd_bytes": int(cap_fwd),
            "captured_fwd_packets": len(fwd), "captured_rev_bytes": int(cap_rev),
            "connections_into_uav1": len(into),
            "estimate_error_pct": round(100.0 * (est_fwd - cap_fwd) / max(cap_fwd, 1), 2),
            "captured_peak_1s_bytes": _peak_window(tf, sf) if len(tf) else 0,
            "profiler_peak_1s_bytes": link["total"].get("peak_wire_bytes_1s", 0),
            "budget_bytes_per_s": BUDGET, "security": "mtls" if tls else "insecure",
        }
    finally:
        if proc is not None:
            proc.kill()
        for t in (prof_t, sub, pub):
            if t is not None:
                t.close()


def _bid(sender: int, rnd: int) -> bytes:
    """A gridlock bid of ``sender`` naming its one partner (as agents send each round)."""
    partner = 1 - sender
    return coord.encode(coord.SwapBid(sender=sender, round=rnd, epoch=1, slot=sender,
                                      entries=((partner, -1.25, 26.0),)))


def _agent_sender(t: ZenohTransport, vid: int, budget: LinkBudget, seconds: float,
                  stop: threading.Event, counts: dict[str, int], seed: int,
                  greedy: bool = False) -> None:
    """Send as an agent in formation does, every stream through one :class:`LinkBudget`:
    default-setting feature frames at the camera rate (frames that do not fit are skipped),
    a status every 0.5 s (held back until it fits) and a burst of three coordination
    messages each second (a gridlock round), queued until they fit. ``greedy``: frames of
    up to 2000 features at 4 Hz, so the feature stream always wants more than its share."""
    rng = np.random.default_rng(seed)
    st = SETTINGS[DEFAULT]
    header = len(_frame(0, st.descriptor, 0, rng, st.dim).encode())
    rate_hz, max_n = (4.0, 2000) if greedy else (st.rate_hz, st.features)
    planner = FeatureRatePlanner(
        link=budget, header_bytes=header, feature_bytes=5.625, target_rate_hz=rate_hz,
        max_features=max_n, min_features=20,
        frame_bytes=lambda k: link_frame_bytes(header, k, 320, 240, st.descriptor, st.dim))
    kf, ks, kc = KEYS.features(vid), KEYS.status(vid), KEYS.coord(vid)
    t0 = time.monotonic()
    next_f, next_s, next_c = t0, t0 + 0.1, t0 + 0.3
    seq = rnd = 0
    coord_q: list[bytes] = []
    while not stop.is_set() and time.monotonic() - t0 < seconds:
        now = time.monotonic()
        if now >= next_f:
            next_f += 1.0 / rate_hz
            wait = planner.wait_s(now)
            if 0 < wait < 0.1:
                time.sleep(wait + 1e-4)
                now = time.monotonic()
            n = planner.features_now(now, max_n)
            seq += 1
            data = _frame(n, st.descriptor, seq, rng, st.dim).encode() if n else b""
            if n and planner.commit(now, len(data)):
                f = FeatureFrame.decode(data)
                t.publish(kf, FeatureFrame(**{**f.__dict__, "sender": vid}).encode())
                counts["features"] += 1
            else:
                counts["frames_skipped"] += 1
        if now >= next_s:
            data = _status(vid, seq).encode()
            if budget.try_send(now, "status", len(data)):
                t.publish(ks, data)
                counts["status"] += 1
                next_s += 0.5
        if now >= next_c:
            next_c += 1.0
            rnd += 1
            coord_q += [_bid(vid, rnd)] * 3
        while coord_q and budget.try_send(now, "coord", len(coord_q[0])):
            t.publish(kc, coord_q.pop(0))
            counts["coord"] += 1
        time.sleep(0.005)


def run_agents_link(tcpdump: str, seconds: float, keys_dir: Path | None = None,
                    greedy: bool = False) -> dict[str, Any]:
    """Two real peers ``uav0``/``uav1``, each sending every vehicle-link stream through the
    agent's own budget (``agent.link_budget.agent_link_budget``) to the other; the loopback
    capture of their connection gives the bytes that crossed it in each direction (all of
    them: data, TCP ACKs, keep-alives, TLS records). Returns per direction the captured
    total and peak 1 s window against the link budget. ``greedy``: the feature streams
    always want more than their share (:func:`_agent_sender`)."""
    mission = bench_mission()
    tls = keys_dir is not None
    ports = (free_port(), free_port())
    eps = tuple(f"tcp/127.0.0.1:{p}" for p in ports)
    peers: list[ZenohTransport] = []
    proc = None
    stop = threading.Event()
    try:
        peers.append(ZenohTransport(_settings_for("vehicle-1", keys_dir, eps[1], ())))
        peers.append(ZenohTransport(_settings_for("vehicle-0", keys_dir, eps[0], (eps[1],))))
        peers.reverse()  # peers[i] is uav i
        inboxes = [peers[1 - i].subscribe(k, maxsize=1000) for i in (0, 1)
                   for k in (KEYS.features(i), KEYS.status(i), KEYS.coord(i))]
        t_wait = time.monotonic()
        while not all(peers[i].has_subscribers(k) for i in (0, 1)
                      for k in (KEYS.features(i), KEYS.status(i), KEYS.coord(i))):
            if time.monotonic() - t_wait > 10:
                raise RuntimeError("subscribers not matched")
            time.sleep(0.05)
        with tempfile.TemporaryDirectory() as td:
            pcap = Path(td) / "cap.pcap"
            proc = start_capture(tcpdump, pcap, f"tcp port {ports[0]} or tcp port {ports[1]}")
            budgets = [agent_link_budget(mission, tls=tls) for _ in (0, 1)]
            counts: list[dict[str, int]] = [defaultdict(int) for _ in (0, 1)]
            threads = [threading.Thread(target=_agent_sender, daemon=True, args=(
                peers[i], i, budgets[i], seconds, stop, counts[i], 10 + i, greedy))
                for i in (0, 1)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(seconds + 30)
            time.sleep(1.0)  # the last messages and their ACKs
            stop_capture(proc)
            proc = None
            pkts = read_pcap(pcap)
        # the uav0 <-> uav1 connection: the busiest pair of (port, listening port)
        conns: dict[tuple[int, int], int] = defaultdict(int)
        for _, n, sp, dp in pkts:
            if dp in ports:
                conns[(sp, dp)] += n
            elif sp in ports:
                conns[(dp, sp)] += n
        (eph, listen), _ = max(conns.items(), key=lambda kv: kv[1])
        # the side that dialled is the one that does not own the listening port
        dialer = 1 - ports.index(listen)
        out: dict[str, Any] = {"seconds": seconds, "greedy": greedy,
                               "security": "mtls" if tls else "insecure",
                               "budget_bytes_per_s": float(mission.link.budget_bytes_per_s),
                               "links": {}}
        for src in (0, 1):
            fwd = (eph, listen) if src == dialer else (listen, eph)
            sel = [(tt, n) for tt, n, sp, dp in pkts if (sp, dp) == fwd]
            tf = np.array([tt for tt, _ in sel])
            sf = np.array([n for _, n in sel])
            b = budgets[src]
            out["links"][f"uav{src}->uav{1 - src}"] = {
                "captured_bytes": int(sf.sum()) if len(sf) else 0,
                "captured_bytes_per_s": round(float(sf.sum()) / seconds, 1) if len(sf) else 0,
                "captured_peak_1s_bytes": _peak_window(tf, sf) if len(tf) else 0,
                "sent": dict(counts[src]),
                "model_sent_bytes": dict(b.sent_bytes), "refused": dict(b.refused),
                "feature_share_bytes_per_s": round(b.feature_bytes_per_s, 1),
                "control_reserve_bytes_per_s": round(b.control_bytes_per_s, 1),
                "overhead_bytes_per_s": round(b.overhead_bytes_per_s, 1),
            }
        out["received"] = sum(ib.received for ib in inboxes)
        out["max_captured_peak_1s_bytes"] = max(
            v["captured_peak_1s_bytes"] for v in out["links"].values())
        out["within_budget"] = out["max_captured_peak_1s_bytes"] <= out["budget_bytes_per_s"]
        return out
    finally:
        stop.set()
        if proc is not None:
            proc.kill()
        for t in peers:
            t.close()


def _socket_owners() -> dict[int, int]:
    """``{local TCP port: pid}`` of the established loopback sockets (``ss -tnpH``)."""
    res = subprocess.run(["ss", "-tnpH", "state", "established"], capture_output=True,
                         text=True, check=False)
    out: dict[int, int] = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) < 4 or "pid=" not in line:
            continue
        try:
            port = int(parts[2].rsplit(":", 1)[1])
            pid = int(line.split("pid=", 1)[1].split(",", 1)[0])
        except (IndexError, ValueError):
            continue
        out[port] = pid
    return out


def _process_name(pid: int) -> str | None:
    """The launcher's child name of ``pid`` (``agent<i>``, ``ground``, ``sim``,
    ``profiler``) from its command line, None if it is not one."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    args = [a.decode(errors="replace") for a in argv]
    if "deploy.cli" not in args:
        return None
    sub = args[args.index("deploy.cli") + 1] if len(args) > args.index("deploy.cli") + 1 else ""
    if sub == "agent" and "--vehicle-id" in args:
        return f"agent{args[args.index('--vehicle-id') + 1]}"
    return {"ground": "ground", "sim": "sim", "bandwidth": "profiler"}.get(sub)


def run_mission_links(tcpdump: str, mission: str, speed: float | None, port_offset: int,
                      out: Path, keep_pcap: bool = False) -> dict[str, Any]:
    """Fly ``mission`` with ``swarmsight launch`` (secure default) while capturing loopback,
    and measure every directed vehicle link as it really crossed: all bytes of every TCP
    connection between the two agents' processes (data, ACKs, keep-alives, TLS records),
    peak 1 s window and mean, against the mission's link budget. Connection ends are
    attributed to processes by their listening ports and, for the dialling end, by
    sampling ``ss`` while the run flies."""
    from deploy.launch import LaunchOptions, effective_mission

    m = effective_mission(LaunchOptions(mission=mission, port_offset=port_offset))
    net = m.network
    listen = {int(net.vehicle_endpoint(v.id).rsplit(":", 1)[1]): f"agent{v.id}"
              for v in m.vehicles}
    for name, ep in (("ground", net.ground_endpoint), ("profiler", net.profiler_endpoint),
                     ("sim", net.sim_endpoint)):
        listen[int(ep.rsplit(":", 1)[1])] = name
    lo, hi = min(listen), max(listen)
    out.mkdir(parents=True, exist_ok=True)
    pcap = out / "links.pcap"
    cap = start_capture(tcpdump, pcap, f"tcp portrange {lo}-{hi}", snaplen=96)
    owners: dict[int, str] = {}
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(1.0):
            for port, pid in _socket_owners().items():
                name = _process_name(pid)
                if name is not None and port not in listen:
                    owners[port] = name

    sampler = threading.Thread(target=sample, daemon=True)
    cmd = [sys.executable, "-m", "deploy.cli", "launch", mission, "--out", str(out / "run"),
           "--port-offset", str(port_offset), "--no-dashboard", "--no-record", "--quiet"]
    if speed is not None:
        cmd += ["--speed", str(speed)]
    sampler.start()
    t0 = time.monotonic()
    try:
        rc = subprocess.run(cmd, check=False).returncode
    finally:
        stop.set()
        sampler.join(5)
        time.sleep(0.5)
        stop_capture(cap)
    wall = time.monotonic() - t0
    pkts = read_pcap(pcap)
    per: dict[str, list[tuple[float, int]]] = defaultdict(list)
    conns: dict[str, set[tuple[int, int]]] = defaultdict(set)
    unknown = 0
    for t, n, sp, dp in pkts:
        src = listen.get(sp) or owners.get(sp)
        dst = listen.get(dp) or owners.get(dp)
        if src is None or dst is None or src == dst:  # a reused port seen by ss: unknown
            unknown += n
            continue
        if src.startswith("agent") and dst.startswith("agent"):
            per[f"uav{src[5:]}->uav{dst[5:]}"].append((t, n))
            conns[f"uav{src[5:]}->uav{dst[5:]}"].add((min(sp, dp), max(sp, dp)))
    budget = float(m.link.budget_bytes_per_s)
    links = {}
    for name, sel in sorted(per.items()):
        tf = np.array([t for t, _ in sel])
        sf = np.array([n for _, n in sel])
        span = max(float(tf[-1] - tf[0]), 1.0)
        pk, at = _peak_window_at(tf, sf)
        late = tf >= tf[0] + OPENING_S
        links[name] = {"captured_bytes": int(sf.sum()), "connections": len(conns[name]),
                       "captured_bytes_per_s": round(float(sf.sum()) / span, 1),
                       "captured_peak_1s_bytes": pk,
                       "peak_at_s": round(at - float(tf[0]), 2),
                       "opening_bytes": int(sf[~late].sum()),
                       "peak_1s_after_opening_bytes": _peak_window(tf[late], sf[late])}
    peak = max((v["captured_peak_1s_bytes"] for v in links.values()), default=0)
    report = out / "run" / "report.json"
    rep = json.loads(report.read_text()) if report.exists() else {}
    if not keep_pcap:
        pcap.unlink(missing_ok=True)
    return {"mission": mission, "speed": speed, "launch_rc": rc, "wall_s": round(wall, 1),
            "links": links, "vehicle_links": len(links),
            "max_captured_peak_1s_bytes": peak, "budget_bytes_per_s": budget,
            "within_budget": bool(links) and peak <= budget,
            "max_peak_1s_after_opening_bytes": max(
                (v["peak_1s_after_opening_bytes"] for v in links.values()), default=0),
            "unattributed_bytes": unknown, "converged": rep.get("converged"),
            "profiler_max_link_wire_kbps": rep.get("max_link_wire_kbps")}


def fuzz(cases: int, seed: int = 99) -> dict[str, Any]:
    """Random bytes and mutated valid messages through :func:`protocol.messages.decode`."""
    rng = np.random.default_rng(seed)
    seeds = [_frame(n, k, 1, rng, 16).encode() for n, k in
             ((60, "rootsift_pca_i8"), (0, "rootsift_pca_i8"), (30, "orb"), (10, "sift_u8"),
              (90, "rootsift_pca_i4"), (195, "rootsift_pca_b3"))]
    seeds.append(_status(1, 2, AgentPhase.HOVER).encode())
    escaped = rejected = accepted = 0
    t0 = time.process_time()
    for k in range(cases):
        if k % 3 == 0:
            data = rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
        else:
            b = bytearray(seeds[k % len(seeds)])
            for _ in range(int(rng.integers(1, 5))):
                pos = int(rng.integers(0, len(b)))
                op = int(rng.integers(0, 3))
                if op == 0:
                    b[pos] = int(rng.integers(0, 256))
                elif op == 1:
                    b.insert(pos, int(rng.integers(0, 256)))
                elif len(b) > 1:
                    del b[pos]
            data = bytes(b)
        try:
            decode(data)
            accepted += 1
        except DecodeError:
            rejected += 1
        except Exception:
            escaped += 1
    dt = time.process_time() - t0
    return {"cases": cases, "escaped": escaped, "rejected": rejected, "accepted": accepted,
            "us_per_case": round(dt / cases * 1e6, 2)}


def _print_run(name: str, n: int, r: float, res: dict[str, Any]) -> None:
    print(f"{name:22s} n={n:3d} {r:.1f} Hz: estimate {res['estimated_fwd_bytes']:7d} B, "
          f"captured {res['captured_fwd_bytes']:7d} B ({res['estimate_error_pct']:+.1f} %), "
          f"captured peak 1 s {res['captured_peak_1s_bytes']} B", flush=True)


def _settings() -> list[tuple[str, str, int, float, int]]:
    """(name, descriptor, features, rate, dim) of every bench/featurelink.py setting."""
    names = [DEFAULT] + [n for n in SETTINGS if n != DEFAULT]
    return [(n, SETTINGS[n].descriptor, SETTINGS[n].features, SETTINGS[n].rate_hz,
             SETTINGS[n].dim) for n in names]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fuzz", type=int, default=1_000_000)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--secure", action="store_true",
                    help="mutual TLS + access control (a fresh key set); the model counts TLS")
    ap.add_argument("--mission", default=None, metavar="NAME",
                    help="instead: fly this mission (secure default) and measure each of its "
                         "directed vehicle links from a loopback capture")
    ap.add_argument("--speed", type=float, default=None, help="with --mission: speed factor")
    ap.add_argument("--port-offset", type=int, default=2700, help="with --mission")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="with --mission: keep the run folder and links.pcap in DIR")
    args = ap.parse_args(argv)
    if args.mission:
        with tempfile.TemporaryDirectory() as td:
            res = run_mission_links(ensure_tcpdump(), args.mission, args.speed,
                                    args.port_offset, args.keep or Path(td),
                                    keep_pcap=args.keep is not None)
        text = json.dumps(res, indent=2)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(text + "\n")
        print(text)
        return 0 if res["within_budget"] and res["launch_rc"] == 0 else 1
    seconds = 4.0 if args.quick else args.seconds
    settings = _settings()[:2] if args.quick else _settings()
    tcpdump = ensure_tcpdump()
    runs = []
    with tempfile.TemporaryDirectory() as kd:
        keys_dir = make_key_set(bench_mission(), Path(kd) / "keys").path if args.secure \
            else None
        for i, (name, d, n, r, dim) in enumerate(settings):
            res = run_link(tcpdump, d, n, r, seconds, seed=i, dim=dim, default=i == 0,
                           keys_dir=keys_dir)
            res["setting"] = name
            runs.append(res)
            _print_run(name, n, r, res)
        agents = run_agents_link(tcpdump, 8.0 if args.quick else 20.0, keys_dir, greedy=True)
        print(f"agents' link, every stream, greedy frames: captured peak 1 s "
              f"{agents['max_captured_peak_1s_bytes']} B", flush=True)
    fz = fuzz(200_000 if args.quick else args.fuzz)

    print(f"fuzz: {fz}")
    out = {
        "runs": runs,
        "max_abs_estimate_error_pct": max(abs(r["estimate_error_pct"]) for r in runs),
        "max_captured_peak_1s_bytes": max(r["captured_peak_1s_bytes"] for r in runs),
        "all_within_budget": all(r["captured_peak_1s_bytes"] <= BUDGET for r in runs)
        and agents["within_budget"],
        "agents_link": agents,
        "budget_bytes_per_s": BUDGET,
        "security": "mtls" if args.secure else "insecure",
        "fuzz": fz,
    }
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    else:
        print(text)
    ok = out["max_abs_estimate_error_pct"] <= 10.0 and fz["escaped"] == 0 \
        and out["all_within_budget"]
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
