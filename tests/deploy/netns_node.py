"""A stand-in vehicle for the namespace tests (run as ``python tests/deploy/netns_node.py``
inside a namespace): opens the vehicle's real Zenoh transport with its key-set profile,
publishes feature frames on its own key at ``--rate`` Hz, listens to ``--listen-to``
vehicles' features, optionally also puts frames on another vehicle's key (``--spoof J``,
with its own access control switched off: a rogue holding a valid certificate), and
prints one JSON line: frames received per sender (with their arrival times, seconds since
start; wall-clock arrival times) and the payload bytes it sent."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

from bench.fuzz import feature_frame
from protocol.keys import FleetKeys
from protocol.security import load_profile, vehicle_role
from protocol.transport import ZenohTransport
from protocol.zenoh_config import ZenohSettings


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keys", required=True)
    ap.add_argument("--fleet", default="demo")
    ap.add_argument("--vehicle", type=int, required=True)
    ap.add_argument("--mode", default="client")
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--listen-to", type=int, action="append", default=[])
    ap.add_argument("--spoof", type=int, default=None)
    ap.add_argument("--rate", type=float, default=2.0)
    ap.add_argument("--features", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()
    prof = load_profile(args.keys, vehicle_role(args.vehicle), args.fleet)
    conf_file = prof.config_file
    if args.spoof is not None:  # a rogue: its own ACL off (the router's must hold)
        conf = json.loads(conf_file.read_text())
        conf["access_control"]["enabled"] = False
        tmp = Path(tempfile.mkdtemp()) / "rogue.json5"
        tmp.write_text(json.dumps(conf))
        conf_file = tmp
    settings = ZenohSettings(mode=args.mode, connect=tuple(args.connect),
                             listen=tuple(args.listen)).secured(str(conf_file))
    keys = FleetKeys.for_fleet(args.fleet)
    got: dict[int, list[float]] = {j: [] for j in args.listen_to}
    if args.spoof is not None:
        got.setdefault(args.spoof, [])
    sent = 0
    t0 = time.monotonic()
    with ZenohTransport(settings) as tr:
        inboxes = {j: tr.subscribe(keys.features(j)) for j in got}
        frame = feature_frame(args.features, args.vehicle)
        own = dataclasses.replace(frame, sender=args.vehicle)
        payload = own.encode()
        period = 1.0 / args.rate
        nxt = t0
        while time.monotonic() - t0 < args.seconds:
            now = time.monotonic()
            if now >= nxt:
                nxt += period
                tr.publish(keys.features(args.vehicle), payload)
                sent += len(payload)
                if args.spoof is not None:
                    tr.publish(keys.features(args.spoof), payload)
            for j, ib in inboxes.items():
                for _ in ib.drain():
                    got[j].append(round(time.time(), 3))
            time.sleep(0.02)
    print(json.dumps({"vehicle": args.vehicle, "payload_len": len(payload),
                      "sent_bytes": sent, "got": {str(j): t for j, t in got.items()}}),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
