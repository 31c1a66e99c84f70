"""``swarmsight bandwidth``: attach to a running swarm as a Zenoh peer and profile link use.

The profiler subscribes to the fleet's versioned key space (``swarmsight/<fleet>/@v1/**``,
explicitly: a plain ``swarmsight/**`` never matches the verbatim ``@v1`` chunk) and, per
*directed link* (publisher -> each subscriber) and per message type, reports payload
bytes/s, estimated wire bytes/s (:func:`protocol.budget.wire_bytes`), messages/s, the p95
message size and budget violations (1 s windows whose estimated wire bytes exceed the
mission's ``link.budget_bytes_per_s``).

Who subscribes to what is taken from the mission: a vehicle's inter-agent streams
(``uav/<j>/features|status|coord``) go to its sensing-graph neighbours; ``uav/<j>/ack`` goes
to the ground station. (Zenoh does not announce remote subscribers to a passive peer.)

Mission vs foreign traffic: a message counts on a link only if it is the mission's own
(:func:`is_mission_message`: a key of a mission vehicle or the ground, and a payload that
decodes strictly with the sender the key names); anything else (a peer outside the fleet
publishing on fleet keys, mutated copies, unknown vehicle ids) is reported apart under
``"foreign"`` and never enters the link figures. In secure mode (``--keys``) only fleet
certificates can deliver at all; the wire model then counts TLS records.

From any host (``--hosts FILE``, issue 13): the endpoints come from the host map — its
``profiler`` entry, else a client of the router (router topology) or a peer connecting to
every process (mesh). Through a router the profiler is a client like the others and sees
every stream once (the router forwards it); the per-link figures still come from the
mission's graph, so they read the same as in a mesh.

Live: a table every ``--interval`` seconds. At the end: JSON (``--json``) and a PNG plot
(``--png``) of estimated wire bytes/s per link over time with the budget line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from protocol import coord
from protocol.budget import DEFAULT_MSS, LOOPBACK_MSS, wire_bytes
from protocol.errors import DecodeError
from protocol.feature_frame import FeatureFrame
from protocol.keys import FleetKeys
from protocol.messages import (
    GROUND_SENDER,
    Ack,
    AgentReport,
    Command,
    GroundStatus,
    LeadVelocity,
    Steer,
)
from protocol.mission import EXIT_BAD_MISSION, Mission, load_mission_or_report
from protocol.security import (
    PROFILER,
    add_security_arguments,
    process_settings,
    profiler_subscriptions,
)
from protocol.transport import ZenohTransport
from protocol.zenoh_config import add_zenoh_arguments

STREAM_TYPES = ("features", "status", "coord", "ack", "cmd", "lead", "steer", "other")


def stream_of(key: str, keys: FleetKeys) -> tuple[str, str] | None:
    """(publisher name, stream) of a key: ``("uav3", "features")``, ``("ground", "cmd")``;
    None for keys that are not link traffic (simulation, liveliness)."""
    if not key.startswith(keys.prefix + "/"):
        return None
    rest = key[len(keys.prefix) + 1:]
    if rest.startswith(("sim/", "alive/")):
        return None
    parsed = FleetKeys.parse_uav_key(key)
    if parsed is not None:
        vid, stream = parsed
        return f"uav{vid}", stream if stream in STREAM_TYPES else "other"
    if key == keys.command:
        return "ground", "cmd"
    if key == keys.steer:  # leader-follower: the operator's steering, to the leader only
        return "ground", "steer"
    if rest.startswith("ground/"):
        return "ground", "other"
    return None


def _sender_of(stream: str, payload: bytes, key: str, keys: FleetKeys) -> int | None:
    """The sender a payload names (ground: :data:`GROUND_SENDER`), or None when it does
    not decode strictly; raises nothing."""
    try:
        if stream == "features":
            return FeatureFrame.decode(payload).sender
        if stream == "status":
            return AgentReport.decode(payload).sender
        if stream == "ack":
            return Ack.decode(payload).sender
        if stream == "lead":
            return LeadVelocity.decode(payload).sender
        if key == keys.steer:
            return Steer.decode(payload).sender
        if stream == "coord":
            coord.decode(payload)
            parsed = FleetKeys.parse_uav_key(key)
            return parsed[0] if parsed else None  # sender index is a slot, not an id
        if key == keys.command:
            return Command.decode(payload).sender
        if key == keys.ground_status:
            GroundStatus.decode(payload)
            return GROUND_SENDER
    except DecodeError:
        return None
    return None


def is_mission_message(keys: FleetKeys, vehicle_ids: Collection[int], key: str,
                       payload: bytes) -> bool:
    """Whether a message on ``key`` is the mission's own traffic: the key belongs to a
    mission vehicle (or the ground) and ``payload`` decodes strictly with the sender the
    key names. Mutated copies, unknown ids and other keys are foreign."""
    who = stream_of(key, keys)
    if who is None:
        return False
    pub, stream = who
    sender = _sender_of(stream, payload, key, keys)
    if pub == "ground":
        return sender == GROUND_SENDER
    vid = int(pub[3:])
    return vid in vehicle_ids and sender == vid


def mission_subscribers(mission: Mission) -> Callable[[str, str], list[str]]:
    """``subscribers(publisher, stream) -> [subscriber names]`` from the mission's graph."""
    ids = [v.id for v in mission.vehicles]

    def subs(pub: str, stream: str) -> list[str]:
        if pub == "ground":
            if stream == "steer":
                return [f"uav{mission.formation.leader}"]
            return [f"uav{i}" for i in ids]
        vid = int(pub[3:])
        if stream == "ack":
            return ["ground"]
        return [f"uav{j}" for j in mission.formation.neighbours(vid)]

    return subs


@dataclass
class _LinkStats:
    messages: int = 0
    payload: int = 0
    wire: int = 0
    sizes: list[int] = field(default_factory=list)


class LinkProfiler:
    """Pure accounting core: feed ``observe(t_s, key, payload_len)``; read ``report()``.

    budget_bytes_per_s: per directed link, estimated wire bytes; mss: TCP segment size of
    the modelled link (1448 for a real radio/Ethernet link, 65483 on loopback); tls: count
    TLS records (secure mode); vehicle_ids: the mission's vehicles (with a payload given to
    :meth:`observe`, messages that are not the mission's own go to ``foreign``).
    """

    def __init__(self, keys: FleetKeys, subscribers: Callable[[str, str], list[str]], *,
                 budget_bytes_per_s: float = 5000.0, mss: int = DEFAULT_MSS,
                 window_s: float = 1.0, tls: bool = True,
                 vehicle_ids: Collection[int] | None = None) -> None:
        self.keys = keys
        self.subscribers = subscribers
        self.budget = float(budget_bytes_per_s)
        self.mss = int(mss)
        self.tls = bool(tls)
        self.vehicle_ids = None if vehicle_ids is None else frozenset(vehicle_ids)
        #: traffic that is not the mission's own: messages, payload and wire bytes, per key
        self.foreign: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])
        self.window_s = float(window_s)
        self._lock = threading.Lock()
        self.t0: float | None = None
        self.t_last: float | None = None
        self.stats: dict[tuple[str, str, str], _LinkStats] = defaultdict(_LinkStats)
        self._window: dict[tuple[str, str], deque[tuple[float, int]]] = defaultdict(deque)
        self._win_sum: dict[tuple[str, str], int] = defaultdict(int)
        self.violations: dict[tuple[str, str], int] = defaultdict(int)
        self.peak: dict[tuple[str, str], int] = defaultdict(int)
        self.series: dict[tuple[str, str], list[tuple[float, int]]] = defaultdict(list)
        self.ignored = 0

    def observe(self, t_s: float, key: str, payload_len: int,
                payload: bytes | None = None) -> None:
        """One message on ``key`` of ``payload_len`` bytes seen at ``t_s`` (seconds);
        with ``payload`` (and ``vehicle_ids``) foreign traffic is kept apart."""
        who = stream_of(key, self.keys)
        if who is None:
            self.ignored += 1
            return
        pub, stream = who
        w = wire_bytes(payload_len, mss=self.mss, tls=self.tls)
        if payload is not None and self.vehicle_ids is not None and \
                not is_mission_message(self.keys, self.vehicle_ids, key, payload):
            with self._lock:
                f = self.foreign[key]
                f[0] += 1
                f[1] += payload_len
                f[2] += w
            return
        with self._lock:
            self.t0 = t_s if self.t0 is None else min(self.t0, t_s)
            self.t_last = t_s if self.t_last is None else max(self.t_last, t_s)
            for sub in self.subscribers(pub, stream):
                st = self.stats[(pub, sub, stream)]
                st.messages += 1
                st.payload += payload_len
                st.wire += w
                st.sizes.append(payload_len)
                link = (pub, sub)
                win = self._window[link]
                win.append((t_s, w))
                self._win_sum[link] += w
                while win and win[0][0] <= t_s - self.window_s + 1e-6:  # (t - 1 s, t]
                    self._win_sum[link] -= win.popleft()[1]
                s = self._win_sum[link]
                self.peak[link] = max(self.peak[link], s)
                if s > self.budget:
                    self.violations[link] += 1
                self.series[link].append((t_s, s))

    def duration(self, now_s: float | None = None) -> float:
        """Seconds from the first message to the last one (or to ``now_s``)."""
        if self.t0 is None:
            return 0.0
        end = now_s if now_s is not None else (self.t_last or self.t0)
        return max(end - self.t0, 1e-9)

    def report(self, now_s: float | None = None, duration_s: float | None = None
               ) -> dict[str, Any]:
        """``{"links": {"uav0->uav1": {"total": {...}, "features": {...}}}, ...}``; rates
        over ``duration_s`` (default: first to last message, or to ``now_s``)."""
        with self._lock:
            dur = duration_s if duration_s is not None else self.duration(now_s)
            links: dict[str, Any] = {}
            for (pub, sub, stream), st in sorted(self.stats.items()):
                name = f"{pub}->{sub}"
                entry = links.setdefault(name, {"streams": {}})
                entry["streams"][stream] = {
                    "messages": st.messages,
                    "messages_per_s": round(st.messages / dur, 3),
                    "payload_bytes_per_s": round(st.payload / dur, 1),
                    "wire_bytes_per_s": round(st.wire / dur, 1),
                    "p95_message_bytes": int(np.percentile(st.sizes, 95)) if st.sizes else 0,
                }
            for name, entry in links.items():
                pub, sub = name.split("->")
                ss = entry["streams"].values()
                entry["total"] = {
                    "messages_per_s": round(sum(s["messages_per_s"] for s in ss), 3),
                    "payload_bytes_per_s": round(sum(s["payload_bytes_per_s"] for s in ss), 1),
                    "wire_bytes_per_s": round(sum(s["wire_bytes_per_s"] for s in ss), 1),
                    "peak_wire_bytes_1s": self.peak[(pub, sub)],
                    "budget_violations": self.violations[(pub, sub)],
                }
            top = sorted(self.foreign.items(), key=lambda kv: -kv[1][0])
            foreign = {
                "messages": sum(v[0] for v in self.foreign.values()),
                "payload_bytes": sum(v[1] for v in self.foreign.values()),
                "wire_bytes_per_s": round(sum(v[2] for v in self.foreign.values()) / dur, 1),
                "keys": {k: v[0] for k, v in top[:20]},
            }
            return {"budget_bytes_per_s": self.budget, "mss": self.mss, "tls": self.tls,
                    "duration_s": round(dur, 3), "links": links,
                    "ignored_messages": self.ignored, "foreign": foreign}

    def table(self, now_s: float | None = None) -> str:
        """The report as a text table: one row per link and stream, plus link totals."""
        rep = self.report(now_s)
        lines = [f"{'link':<16} {'stream':<9} {'msg/s':>7} {'payload B/s':>12} "
                 f"{'wire B/s':>9} {'p95 B':>6} {'viol':>5}"]
        for name, entry in rep["links"].items():
            for stream, s in entry["streams"].items():
                lines.append(f"{name:<16} {stream:<9} {s['messages_per_s']:7.2f} "
                             f"{s['payload_bytes_per_s']:12.1f} {s['wire_bytes_per_s']:9.1f} "
                             f"{s['p95_message_bytes']:6d}")
            t = entry["total"]
            lines.append(f"{name:<16} {'TOTAL':<9} {t['messages_per_s']:7.2f} "
                         f"{t['payload_bytes_per_s']:12.1f} {t['wire_bytes_per_s']:9.1f} "
                         f"{'':6} {t['budget_violations']:5d}")
        return "\n".join(lines)

    def plot(self, path: Path) -> None:
        """PNG: sliding 1 s estimated wire bytes per link over time, budget dashed."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(9, 4.5))
        t0 = self.t0 or 0.0
        for (pub, sub), pts in sorted(self.series.items()):
            if pts:
                arr = np.array(pts, dtype=float)
                ax.step(arr[:, 0] - t0, arr[:, 1], where="post", label=f"{pub}->{sub}", lw=1)
        ax.axhline(self.budget, color="k", ls="--", lw=1, label="budget")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("estimated wire bytes in last 1 s")
        ax.set_title("per-link bandwidth (sliding 1 s window)")
        ax.legend(fontsize=7, ncol=3, loc="upper right")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


class ProfilerSession:
    """A Zenoh peer feeding a :class:`LinkProfiler` from ``<prefix>/**`` (thin I/O shell)."""

    def __init__(self, transport: ZenohTransport, profiler: LinkProfiler) -> None:
        self.profiler = profiler
        self._transport = transport
        self._subs = [transport.session.declare_subscriber(ke, self._on_sample)
                      for ke in profiler_subscriptions(profiler.keys)]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        self.profiler.observe(time.monotonic(), str(sample.key_expr), len(data), data)

    def close(self) -> None:
        """Stop listening."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass


def main(argv: list[str] | None = None) -> int:
    """Attach to a swarm and profile its links."""
    ap = argparse.ArgumentParser(prog="swarmsight bandwidth", description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", default="triangle3", help="mission file or bundled name")
    ap.add_argument("--duration", type=float, default=0.0, help="seconds (0: until Ctrl-C)")
    ap.add_argument("--interval", type=float, default=2.0, help="live table period (s)")
    ap.add_argument("--json", type=Path, default=None, help="write the final report here")
    ap.add_argument("--png", type=Path, default=None, help="write the plot here")
    ap.add_argument("--mss", type=int, default=DEFAULT_MSS,
                    help=f"modelled TCP MSS ({DEFAULT_MSS} radio link, {LOOPBACK_MSS} loopback)")
    ap.add_argument("--quiet", action="store_true", help="no live table")
    ap.add_argument("--hosts", default=None, metavar="FILE",
                    help="host map (deploy.hosts): attach from any host, as its `profiler` "
                         "entry says or, without one, to the router / every peer")
    add_zenoh_arguments(ap)
    add_security_arguments(ap)
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight bandwidth")
    if mission is None:
        return EXIT_BAD_MISSION
    net = mission.network
    listen, connect = ([net.profiler_endpoint], [net.vehicle_endpoint(v.id) for v in
                                                 mission.vehicles] + [net.ground_endpoint])
    if args.hosts:  # issue 13: defaults from the host map, through a router too
        from deploy.hosts import HostMapError, load_host_map
        try:
            hm = load_host_map(args.hosts, mission)
        except HostMapError as exc:
            print(f"swarmsight bandwidth: {exc}", file=sys.stderr)
            return EXIT_BAD_MISSION
        args.mode = args.mode or hm.mode_of(PROFILER)
        here = hm.host_of(PROFILER) is not None
        listen = [hm.endpoint(mission, PROFILER)] if here and hm.listens(PROFILER) else []
        connect = (hm.connect_of(mission, PROFILER) if here or hm.topology == "router" else
                   [hm.endpoint(mission, p) for p in hm.processes()])
    got = process_settings(args, mission, PROFILER, "swarmsight bandwidth", listen=listen,
                           connect=connect)
    if got is None:
        return 2
    settings, security = got
    keys = FleetKeys.for_fleet(mission.fleet)
    prof = LinkProfiler(keys, mission_subscribers(mission),
                        budget_bytes_per_s=mission.link.budget_bytes_per_s, mss=args.mss,
                        tls=security == "mtls", vehicle_ids=[v.id for v in mission.vehicles])
    t_start = time.monotonic()
    with ZenohTransport(settings) as transport:
        transport.declare_token(keys.alive_profiler)
        session = ProfilerSession(transport, prof)
        try:
            next_print = t_start + args.interval
            while args.duration <= 0 or time.monotonic() - t_start < args.duration:
                time.sleep(0.1)
                if not args.quiet and time.monotonic() >= next_print:
                    next_print += args.interval
                    print(f"--- {time.monotonic() - t_start:6.1f} s")
                    print(prof.table(time.monotonic()), flush=True)
        except KeyboardInterrupt:
            pass
        finally:
            session.close()
    dur = time.monotonic() - t_start
    report = prof.report(duration_s=dur)
    report["mission"] = mission.name
    report["security"] = security
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    if args.png:
        args.png.parent.mkdir(parents=True, exist_ok=True)
        prof.plot(args.png)
    if not args.quiet:
        print(prof.table())
    worst = max((e["total"]["budget_violations"] for e in report["links"].values()), default=0)
    print(json.dumps({"links": len(report["links"]), "budget_violations": worst,
                      "duration_s": round(dur, 1)}))
    return 0 if not math.isnan(dur) else 1
