"""A Zenoh peer for the security tests, run as its own process:

    python peer.py --out result.json [--config FILE.json5 | --cert PEM --key KEY --ca PEM]
                   [--listen EP] [--connect EP]... [--sub KE]... [--put KEY=HEX]...
                   [--queryable KE] [--duration S]

Subscribes to every ``--sub`` key expression, puts every ``--put`` payload (hex) every
0.1 s, optionally answers queries on ``--queryable`` with ``rogue``, and writes what it
received to ``--out`` as JSON ``{"received": [[key, hex], ...]}``. Zenoh's refusal lines
(``protocol.security.ZENOH_LOG_FILTER``) go to stdout. ``--cert/--key/--ca`` without
``--config``: TLS with that certificate and no access control at all (a rogue).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from protocol.security import init_zenoh_log, tls_section  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=None)
    ap.add_argument("--cert", default=None)
    ap.add_argument("--key", default=None)
    ap.add_argument("--ca", default=None)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--sub", action="append", default=[])
    ap.add_argument("--put", action="append", default=[])
    ap.add_argument("--queryable", default=None)
    ap.add_argument("--duration", type=float, default=4.0)
    args = ap.parse_args()
    init_zenoh_log()
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.cert and not args.config:
        conf.insert_json5("transport/link/tls", json.dumps(
            tls_section(Path(args.ca), Path(args.cert), Path(args.key))))
    elif args.ca and not args.config:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(args.ca))
    got: list[list[str]] = []
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        with lock:
            got.append([str(s.key_expr), s.payload.to_bytes().hex()])

    puts = [(p.split("=", 1)[0], bytes.fromhex(p.split("=", 1)[1])) for p in args.put]
    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(ke, on_sample) for ke in args.sub]
        qs = []
        if args.queryable:
            qs.append(session.declare_queryable(
                args.queryable, lambda q: q.reply(str(q.key_expr), b"rogue")))
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.duration:
            for key, data in puts:
                session.put(key, data)
            time.sleep(0.1)
        for d in [*subs, *qs]:
            d.undeclare()
    with lock:
        Path(args.out).write_text(json.dumps({"received": got}))
    print("peer done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
