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
import tempfile
import time
from pathlib import Path
from typing import Any

# one BLAS thread per process (set before numpy loads): on 2 shared cores OpenBLAS' thread
# pool turns a 90x800 matrix product from 0.1 ms into ~20 ms of spinning
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from agent.vision.features import link_frame_bytes
from bench.featurelink import DEFAULT, SETTINGS
from deploy.bandwidth import LinkProfiler
from deploy.keys import make_key_set
from protocol.budget import LOOPBACK_MSS, FeatureRatePlanner, wire_bytes
from protocol.errors import DecodeError
from protocol.feature_frame import FeatureFrame
from protocol.keys import FleetKeys
from protocol.messages import AgentPhase, AgentReport, decode
from protocol.mission import Mission, parse_mission
from protocol.security import load_profile, profiler_subscriptions
from protocol.transport import ZenohTransport
from protocol.zenoh_config import ZenohSettings

KEYS = FleetKeys.for_fleet("wirebench")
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
    best = 0
    j = 0
    s = 0
    for i in range(len(times)):
        s += int(sizes[i])
        while times[j] <= times[i] - window:
            s -= int(sizes[j])
            j += 1
        best = max(best, s)
    return best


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
            proc = subprocess.Popen([tcpdump, "-i", "lo", "-s", "128", "-U", "-w", str(pcap),
                                     f"tcp port {p_sub}"], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE)
            time.sleep(1.0)  # let the capture start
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
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)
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
    args = ap.parse_args(argv)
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
    fz = fuzz(200_000 if args.quick else args.fuzz)

    print(f"fuzz: {fz}")
    out = {
        "runs": runs,
        "max_abs_estimate_error_pct": max(abs(r["estimate_error_pct"]) for r in runs),
        "max_captured_peak_1s_bytes": max(r["captured_peak_1s_bytes"] for r in runs),
        "all_within_budget": all(r["captured_peak_1s_bytes"] <= BUDGET for r in runs),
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
    ok = out["max_abs_estimate_error_pct"] <= 10.0 and fz["escaped"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
