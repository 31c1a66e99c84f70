"""The lossy radio's TCP stalls, with and without the radio's TCP settings.

``python bench/radio.py --json OUT.json [--loss 0.3] [--delay-ms 200] [--stream-s 90]
[--handshakes 20] [--rto-max-ms MS ...] [--quick]``

Zenoh's links are TCP (TLS on top in secure mode). On a radio that drops 30 % of the
frames each way, a segment lost several times in a row stalls its link for as long as the
retransmission timeouts add up; the stall, not the loss, is what closes sessions (a link
lease runs out) and aborts handshakes (their 10 s limits). This benchmark measures those
stalls on the same impaired fabric (:class:`deploy.netns.Fabric`, two hosts) for three TCP
settings side by side, in the same run (one fabric each, at once):

- ``default``: the kernel's defaults (doubling timeouts, up to 120 s);
- ``thin``: ``tcp_thin_linear_timeouts=1`` only;
- ``radio``: every :data:`deploy.netns.RADIO_SYSCTLS` this kernel has (what the launcher
  sets on an impaired fabric);
- ``radio_rtoMS`` per ``--rto-max-ms MS``: the same with another retransmission ceiling.

Per setting, two loads stand for a Zenoh link:

- a **stream**: 300 B every 100 ms (3 KB/s, a feature link's rate) over one connection for
  ``--stream-s`` seconds; the receiver's gaps between arrivals (and ``messages``: how
  many arrived within 60 s after the last was sent, of 10 per second) give the stalls
  (``gap_max_s``, ``gap_p99_s``, ``gaps_over_lease_s``: gaps longer than the 10 s lease of a
  lossy radio, ``stalled_frac``: share of the time inside gaps over 2.5 s, the keep-alive
  period) and how late the messages came (``latency_s``: med, p90, max; the payload
  carries its send time);
- **handshakes**: connect, then a TLS 1.3-sized exchange (300 B up, 4 KB down, 1.5 KB up,
  100 B down) on a fresh connection, ``--handshakes`` times (``handshake_s``: med, p90,
  max; ``over_10s``: how many would have hit Zenoh's 10 s open/TLS-handshake limits;
  ``failed``: given up after 60 s).

JSON: ``{"loss", "delay_ms", "settings": {name: {"sysctls", "stream": {...},
"handshake_s": {...}}}, "ratios": {"gap_max_default_over_radio", ...}}``. Needs root and
network namespaces (the fabric's own; nothing else on the machine is touched).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.netns import (  # noqa: E402
    Fabric,
    clean_stale,
    netns_unavailable,
    radio_sysctls,
)

#: what each setting writes on both hosts (the kernel's defaults for ``default``)
DEFAULTS = {"net.ipv4.tcp_thin_linear_timeouts": "0", "net.ipv4.tcp_rto_max_ms": "120000",
            "net.ipv4.tcp_retries2": "15", "net.ipv4.tcp_orphan_retries": "0"}
PORT = 9100

#: a handshake still unfinished after this long is given up and counted as failed (s)
GIVE_UP_S = 60.0

SERVER = r"""
import json, socket, struct, sys, threading, time
mode, addr, port, span = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((addr, port)); s.listen()
if mode == "stream":  # until the sender closes, or span s after the connection opened
    c, _ = s.accept(); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    end = time.monotonic() + span
    buf, stamps = b"", []
    try:
        while (left := end - time.monotonic()) > 0:
            c.settimeout(left)
            d = c.recv(65536)
            if not d:
                break
            buf += d
            while len(buf) >= 300:
                sent = struct.unpack("d", buf[:8])[0]  # CLOCK_MONOTONIC: one machine
                buf = buf[300:]; stamps.append((time.monotonic(), sent))
    except OSError:
        pass
    print(json.dumps(stamps), flush=True)
else:  # answer every connection in its own thread until killed
    def serve(c):
        c.settimeout(120)
        def need(k):
            got = 0
            while got < k:
                d = c.recv(65536)
                if not d: raise OSError("closed")
                got += len(d)
        try:
            need(300); c.sendall(b"s" * 4000); need(1500); c.sendall(b"f" * 100)
            c.recv(1)  # the client closes first
        except OSError:
            pass
        c.close()
    while True:
        c, _ = s.accept(); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=serve, args=(c,), daemon=True).start()
"""

CLIENT = r"""
import json, socket, struct, sys, time
mode, addr, arg, port, give_up = (sys.argv[1], sys.argv[2], float(sys.argv[3]),
                                  int(sys.argv[4]), float(sys.argv[5]))
def connect(timeout):
    c = socket.create_connection((addr, port), timeout=timeout)
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1); return c
if mode == "stream":  # one connection, however long its handshake takes (the server
    for _ in range(600):  # accepts one): until the server listens, then the kernel's retries
        try:
            c = connect(None); break
        except OSError:
            time.sleep(0.1)
    c.settimeout(None)
    t_end = time.monotonic() + arg; nxt = time.monotonic()
    try:  # a send blocked in a stall can outlast the receiver's span: it then resets
        while nxt < t_end:
            c.sendall(struct.pack("d", time.monotonic()) + b"x" * 292)
            nxt += 0.1; time.sleep(max(0.0, nxt - time.monotonic()))
    except OSError:
        pass
    c.close()
else:
    time.sleep(1.0)  # the server is up
    out = []
    for _ in range(int(arg)):
        t = time.monotonic(); c = None
        try:
            c = connect(give_up)
            def need(k):
                got = 0
                while got < k:
                    c.settimeout(max(0.01, give_up - (time.monotonic() - t)))
                    d = c.recv(65536)
                    if not d: raise OSError("closed")
                    got += len(d)
            c.sendall(b"h" * 300); need(4000); c.sendall(b"c" * 1500); need(100)
            out.append(time.monotonic() - t)
        except OSError:
            out.append(None)  # given up (or refused): a failed handshake
        if c is not None:
            c.close()
    print(json.dumps(out), flush=True)
"""


def _rank(sorted_xs: list[float], q: float) -> float:
    """The nearest-rank ``q`` quantile of a sorted, non-empty list."""
    return sorted_xs[max(0, math.ceil(q * len(sorted_xs)) - 1)]


def _stats(xs: list[float]) -> dict[str, float | int | None]:
    if not xs:
        return {"n": 0, "med": None, "p90": None, "max": None}
    s = sorted(xs)
    return {"n": len(s), "med": round(statistics.median(s), 3),
            "p90": round(_rank(s, 0.9), 3), "max": round(s[-1], 3)}


def stream_figures(arrivals: list[list[float]], lease_s: float = 10.0,
                   keepalive_s: float = 2.5, sent: int = 0) -> dict[str, Any]:
    """A 10 Hz stream's ``[arrival, send]`` times (s, one monotonic clock): how long and how
    often it stalled (gaps between arrivals) and how late its messages came (latency);
    ``sent``: messages the sender was due to send (``delivered`` is the share that came)."""
    stamps = [a for a, _ in arrivals]
    lat = sorted(a - s for a, s in arrivals)
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else 0.0
    long = [g for g in gaps if g > keepalive_s]
    s = sorted(gaps)
    return {"messages": len(stamps),
            "delivered": round(len(stamps) / sent, 3) if sent else None,
            "gap_max_s": round(max(gaps), 3) if gaps else None,
            "gap_p99_s": round(_rank(s, 0.99), 3) if s else None,
            "gaps_over_keepalive": len(long),
            "gaps_over_lease_s": sum(g > lease_s for g in gaps),
            "stalled_frac": round(sum(long) / span, 4) if span > 0 else None,
            "latency_s": {"med": round(statistics.median(lat), 3),
                          "p90": round(_rank(lat, 0.9), 3), "max": round(lat[-1], 3)}
            if lat else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--loss", type=float, default=0.3)
    ap.add_argument("--delay-ms", type=float, default=200.0)
    ap.add_argument("--stream-s", type=float, default=90.0)
    ap.add_argument("--handshakes", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="30 s stream, 8 handshakes")
    ap.add_argument("--rto-max-ms", type=int, action="append", default=[], metavar="MS",
                    help="also the radio's settings with this tcp_rto_max_ms (repeatable)")
    args = ap.parse_args()
    if args.quick:
        args.stream_s, args.handshakes = 30.0, 8
    why = netns_unavailable()
    if why:
        print(json.dumps({"skipped": why}))
        return 0
    clean_stale()
    radio = radio_sysctls()  # the launcher's, those this kernel has
    settings = {
        "default": {k: DEFAULTS[k] for k in radio},
        "thin": {k: (v if "thin" in k else DEFAULTS[k]) for k, v in radio.items()},
        "radio": radio,
    }
    rto = "net.ipv4.tcp_rto_max_ms"
    for ms in args.rto_max_ms if rto in radio else []:  # other ceilings, to compare
        settings[f"radio_rto{ms}"] = {**settings["radio"], rto: str(ms)}
    fabrics: dict[str, Fabric] = {}
    procs: dict[str, list[subprocess.Popen[str]]] = {}
    out: dict[str, Any] = {"loss": args.loss, "delay_ms": args.delay_ms,
                           "stream_s": args.stream_s, "settings": {}}
    try:
        for k, name in enumerate(settings):
            net = f"10.213.{17 + k}"
            fab = Fabric([("a", f"{net}.1"), ("b", f"{net}.2")], loss=args.loss,
                         delay_ms=args.delay_ms, seed=7 + k).up()
            fabrics[name] = fab
            for key, value in settings[name].items():
                for h in ("a", "b"):
                    subprocess.run([*fab.exec_prefix(h), "sysctl", "-q", "-w",
                                    f"{key}={value}"], check=True, capture_output=True,
                                   timeout=20)
        for mode, arg in (("stream", args.stream_s), ("hs", float(args.handshakes))):
            for k, (name, fab) in enumerate(fabrics.items()):
                b = f"10.213.{17 + k}.2"
                srv = subprocess.Popen([*fab.exec_prefix("b"), sys.executable, "-c", SERVER,
                                        mode, b, str(PORT), f"{args.stream_s + GIVE_UP_S:g}"],
                                       stdout=subprocess.PIPE, text=True)
                cli = subprocess.Popen([*fab.exec_prefix("a"), sys.executable, "-c", CLIENT,
                                        mode, b, f"{arg:g}", str(PORT), f"{GIVE_UP_S:g}"],
                                       stdout=subprocess.PIPE, text=True)
                procs[name] = [srv, cli]
            for name, (srv, cli) in procs.items():
                c_out = cli.communicate(timeout=3600)[0]
                if mode == "stream":
                    s_out = srv.communicate(timeout=GIVE_UP_S + 600)[0]  # by its span
                else:
                    srv.kill()
                    srv.wait()
                res = out["settings"].setdefault(name, {"sysctls": settings[name]})
                if mode == "stream":
                    res["stream"] = stream_figures(json.loads(s_out or "[]"),
                                                   sent=int(round(10 * args.stream_s)))
                else:
                    hs = json.loads(c_out or "[]")
                    done = [h for h in hs if h is not None]
                    res["handshake_s"] = {**_stats(done), "failed": len(hs) - len(done),
                                          "over_10s": len(hs) - sum(h <= 10 for h in done)}
            procs.clear()
    finally:
        for ps in procs.values():
            for p in ps:
                p.kill()
        for fab in fabrics.values():
            fab.down()
    st = out["settings"]

    def ratio(a: float | None, b: float | None) -> float | None:
        return round(a / b, 2) if a is not None and b else None

    out["ratios"] = {
        "gap_max_default_over_radio": ratio(st["default"]["stream"]["gap_max_s"],
                                            st["radio"]["stream"]["gap_max_s"]),
        "gap_max_thin_over_radio": ratio(st["thin"]["stream"]["gap_max_s"],
                                         st["radio"]["stream"]["gap_max_s"]),
        "handshake_p90_default_over_radio": ratio(st["default"]["handshake_s"]["p90"],
                                                  st["radio"]["handshake_s"]["p90"]),
    }
    args.json.write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
