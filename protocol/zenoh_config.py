"""Zenoh session configuration with zenoh-python's usual flags.

Every process accepts ``--mode --connect --listen --config --cfg KEY:VALUE`` (the same
flags as zenoh-python's examples) plus our defaults for budgeted links: multicast
scouting off (explicit endpoints on loopback), and **shared memory off** (on one host SHM
would carry large payloads outside TCP and hide them from the link budget).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import zenoh

#: how long a client's ``zenoh.open`` keeps trying to reach its router (ms)
CLIENT_CONNECT_TIMEOUT_MS = 60_000


#: the Zenoh link lease every launched process runs with (ms; Zenoh's default is 10 000):
#: a process that stops running loses its links, and with them its liveliness tokens, this
#: long after (``deploy.faults.lease_flags``); keep-alives go out 4 times per lease. A
#: longer lease raises Zenoh's stall and handshake limits with it (:func:`radio_limits`)
LINK_LEASE_MS = 2000

#: how a peer re-dials a connect endpoint that does not answer (Zenoh's ``connect/retry``):
#: the launcher's earlier process dials the later ones (``deploy.multihost.dial_order``),
#: which come up within seconds, so it retries briskly (first after 250 ms, then at most
#: every 1 s) instead of Zenoh's default backing off to 4 s
PEER_RETRY = '{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}'


#: Zenoh's own limits (ms) that a link stalled in TCP's retransmissions can outlast: how
#: long a reliable message waits on a blocked link before its sender closes the session
#: (``transport/link/tx/queue/congestion_control/block/wait_before_close``), and how long
#: opening or accepting a session, and a TLS handshake, may take
#: (``transport/unicast/open_timeout``/``accept_timeout``, a TLS listener's
#: ``tls_handshake_timeout_ms``)
WAIT_BEFORE_CLOSE_MS = 5000
HANDSHAKE_TIMEOUT_MS = 10_000


def radio_limits(lease_ms: float) -> dict[str, int]:
    """What a link lease longer than Zenoh's 5 s ``wait_before_close`` (a lossy radio's,
    ``swarmsight launch --lease-ms``) raises with it (ms): ``wait_before_close`` to the
    lease, else a sender whose reliable message waits on a stalled link closes the session
    itself before the lease runs out (the campaign's 30 % loss runs lost a vehicle that way,
    2.5 s after takeoff, with a 10 s lease); and the handshake limits to twice the lease,
    since at 30 % loss a TLS handshake takes 5 s in the median and past 10 s in one of
    eight (``bench/radio.py``), and an aborted handshake starts again from nothing. Empty
    for a shorter lease (Zenoh's defaults stand)."""
    if lease_ms <= WAIT_BEFORE_CLOSE_MS:
        return {}
    return {"wait_before_close": int(lease_ms),
            "handshake": max(HANDSHAKE_TIMEOUT_MS, int(2 * lease_ms))}


def _with_handshake_timeout(endpoint: str, ms: int) -> str:
    """A ``tls/`` listen endpoint with its TLS handshake limit ``ms`` in its config part
    (``#k=v;...``), unless it sets one; other endpoints unchanged."""
    if not endpoint.startswith("tls/") or "tls_handshake_timeout_ms" in endpoint:
        return endpoint
    sep = ";" if "#" in endpoint else "#"
    return f"{endpoint}{sep}tls_handshake_timeout_ms={ms}"


@dataclass(frozen=True)
class ZenohSettings:
    """What a session is opened with. ``cfg`` holds extra ``(key, json5 value)`` pairs."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False
    shared_memory: bool = False
    #: Zenoh's gossip scouting and its autoconnect (off: only the explicit endpoints, one
    #: session per pair of a launched mesh, and no gossip message on every link each time
    #: any other session opens: ~190 B per link per session, measured)
    gossip_autoconnect: bool = False
    cfg: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    #: secure mode: ``config_file`` is the process's config of a key set (mutual TLS and
    #: access control, ``protocol.security``) and every endpoint must be ``tls/``
    secure: bool = False

    def with_endpoints(
        self, listen: Sequence[str] = (), connect: Sequence[str] = ()
    ) -> ZenohSettings:
        """Copy with default endpoints, each used only if none of its kind was given (a
        process started by hand dials its defaults; the launcher gives every child its
        whole mesh, and an appended default would open a second session to a process
        that already dials this one)."""
        if self.secure:
            listen, connect = [_tls(e) for e in listen], [_tls(e) for e in connect]
        return ZenohSettings(
            mode=self.mode,
            connect=self.connect or tuple(dict.fromkeys(connect)),
            listen=self.listen or tuple(listen),
            config_file=self.config_file,
            multicast_scouting=self.multicast_scouting,
            shared_memory=self.shared_memory,
            gossip_autoconnect=self.gossip_autoconnect,
            cfg=self.cfg,
            secure=self.secure,
        )

    def secured(self, config_file: str) -> ZenohSettings:
        """Copy in secure mode with the key set's process config ``config_file``: every
        endpoint (given or added later) is rewritten ``tcp/`` -> ``tls/``."""
        return replace(self, config_file=str(config_file), secure=True,
                       connect=tuple(_tls(e) for e in self.connect),
                       listen=tuple(_tls(e) for e in self.listen))


def _tls(endpoint: str) -> str:
    """``tcp/...`` -> ``tls/...``; ``tls/`` kept; any other scheme refused (ValueError)."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise ValueError(f"secure mode runs only over tls/: cannot secure endpoint "
                         f"{endpoint!r}")
    return f"tls/{rest}"


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add zenoh-python's standard flags to ``parser``."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", "-m", choices=["peer", "client", "router"], default=None,
                   help="zenoh session mode (default: from mission, else peer)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7450")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")
    g.add_argument("--config", "-c", default=None, metavar="FILE", help="zenoh JSON5 config file")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="extra zenoh config entry, value in JSON5, e.g. "
                        "'transport/link/tx/lease:3000' (repeatable)")
    g.add_argument("--multicast-scouting", action="store_true",
                   help="enable multicast scouting (off by default)")


def settings_from_args(args: argparse.Namespace, default_mode: str = "peer") -> ZenohSettings:
    """Build :class:`ZenohSettings` from parsed flags (see :func:`add_zenoh_arguments`)."""
    cfg = []
    for item in args.cfg:
        if ":" not in item:
            raise ValueError(f"--cfg expects KEY:VALUE, got {item!r}")
        key, value = item.split(":", 1)
        cfg.append((key, value))
    return ZenohSettings(
        mode=args.mode or default_mode,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        config_file=args.config,
        multicast_scouting=bool(getattr(args, "multicast_scouting", False)),
        cfg=tuple(cfg),
    )


def link_lease_s(settings: ZenohSettings) -> float | None:
    """The link lease (s) that a ``transport/link/tx/lease`` ``cfg`` entry sets (the
    launcher's ``--lease-ms``), or None when none does. A process judging its peers'
    silence waits at least this long: on a lossy radio whose stalls the lease was raised
    for, a shorter silence is the link's, not a hung peer's."""
    for key, value in reversed(settings.cfg):
        if key.strip("/") == "transport/link/tx/lease":
            try:
                ms = float(value)
            except ValueError:
                return None
            return ms / 1000.0 if ms > 0 else None
    return None


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` for ``settings``. In secure mode every endpoint must be ``tls/``
    (ValueError otherwise) and a ``--cfg`` entry may not touch the TLS or access-control
    settings of the key set."""
    if settings.secure:
        for e in (*settings.connect, *settings.listen):
            _tls(e)
            if not e.startswith("tls/"):
                raise ValueError(f"secure mode: endpoint {e!r} is not tls/")
        for key, _ in settings.cfg:
            if key.strip("/").startswith(("access_control", "transport/link/tls")):
                raise ValueError(f"secure mode: --cfg may not change {key!r} (the key "
                                 f"set's config fixes it)")
    conf = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(settings.shared_memory))
    if not settings.gossip_autoconnect:
        # the launcher dials every pair once; gossip would open a second session per pair
        # (a second TLS handshake and set of declarations on each vehicle link), and its
        # messages cross every link whenever any session opens: both off
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("scouting/gossip/autoconnect", '{"router": [], "peer": []}')
    if settings.mode == "peer":
        conf.insert_json5("connect/retry", PEER_RETRY)
    if settings.mode == "client":
        # a client's default is one connection attempt, then zenoh.open fails: wait for the
        # router instead (started later, or behind a lossy radio), retrying (issue 13)
        conf.insert_json5("connect/timeout_ms", str(CLIENT_CONNECT_TIMEOUT_MS))
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    lease_s = link_lease_s(settings)
    limits = radio_limits(1000.0 * lease_s) if lease_s is not None else {}
    if limits:  # before --cfg: an explicit entry still wins
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                          str(1000 * limits["wait_before_close"]))  # µs
        conf.insert_json5("transport/unicast/open_timeout", str(limits["handshake"]))
        conf.insert_json5("transport/unicast/accept_timeout", str(limits["handshake"]))
    for key, value in settings.cfg:
        conf.insert_json5(key, value)
    if limits:  # the listeners given here or by the config file (a key set's)
        eps = json.loads(conf.get_json("listen/endpoints"))
        ms = limits["handshake"]
        eps = ({k: [_with_handshake_timeout(e, ms) for e in v] for k, v in eps.items()}
               if isinstance(eps, dict) else [_with_handshake_timeout(e, ms) for e in eps])
        conf.insert_json5("listen/endpoints", json.dumps(eps))
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session; use as ``with open_session(s) as session:`` (always closed)."""
    return zenoh.open(build_config(settings))
