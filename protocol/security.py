"""Fleet security: process roles, what each role may say, and the Zenoh config that
enforces it (mutual TLS + ``access_control``), plus loading and checking a key set.

A **key set** (made by ``swarmsight keys MISSION --out DIR``, ``deploy.keys``) holds the
fleet CA certificate ``ca.pem`` and, per process role, a certificate ``<role>.pem`` whose
common name is the role, its private key ``<role>.key`` (mode 0600) and a complete Zenoh
config ``<role>.json5``. Roles: ``ground``, ``sim``, ``profiler`` and ``vehicle-<id>``, and
``router`` in a key set made for the router topology (``deploy.hosts``).

What each role says on the wire (:class:`RoleSpec`, built from the mission by
:func:`fleet_roles`): vehicle N puts only on ``uav/N/...``, subscribes to its neighbours'
features and status (every vehicle's when the mission resolves gridlock by slot swaps),
the ground's command and status, every vehicle's coordination messages and its own camera
and the sim clock, and queries only its own gains; in a leader-follower mission it also puts
its feed-forward on ``uav/N/lead`` and hears its neighbours', and only the leader hears the
operator's ``ground/steer``; only the ground puts commands, steering and status and answers
gains queries; only the simulator puts ``sim/...`` keys; the profiler only
subscribes. :func:`access_control` turns the specs into the ``access_control`` section of
one process: default deny; per peer subject (certificate common name) exactly the puts,
queries, replies and declarations that the two roles exchange, in both flows. In peer mode
every process enforces its own rules, so every process carries its own section.

Through a router (topology ``router``: every process a client of one router) each client
has a single peer, the router, and the rules move there (:func:`router_access_control`).
A Zenoh ACL is an interceptor on each *face* (one per connected session) of the instance
that carries it: ingress filters what arrives on a face, egress what leaves on one, with
the subject matched by the certificate common name of that face's remote end; a router
applies them to what it forwards as to anything else (``zenoh/src/net/routing/
interceptor/access_control.rs``; checked over namespaces in ``tests/deploy/
test_netns.py``: the router drops ``vehicle-1``'s put on ``uav/2/...``). So the router
carries, per role X, ingress: what X may put / query / reply / declare; egress: what
others put that X subscribes to (and their declarations) — the same pair rules as a mesh,
with "everyone but X" as the other side. A client's own section allows, with the subject
``router``, the union of what it exchanges with every role (:func:`client_access_control`):
the router is the one that tells senders apart.

What refusals look like (zenoh 1.10, checked on loopback): a denied message is dropped by
the receiver's (or sender's) ACL and logged at TRACE as ``Msg intercepted!`` by
``zenoh::net::routing::interceptor``; a refused TLS connection is logged at WARN by
``zenoh_link_tls`` with the reason (``invalid peer certificate: UnknownIssuer``,
``certificate expired``, ``peer sent no certificates``, ``InvalidContentType`` for plain
TCP). :data:`ZENOH_LOG_FILTER` enables exactly these lines and :func:`count_refusals`
counts them in a process log.

Own-certificate problems are caught before a session opens, with the reason named
(:func:`check_certificate`): a certificate not issued by the fleet CA, an expired or
not-yet-valid one, a key that does not belong to the certificate, or a certificate of
another role (a vehicle certificate used for the ground).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import re
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.keys import FleetKeys
from protocol.mission import Mission
from protocol.zenoh_config import ZenohSettings, settings_from_args

GROUND = "ground"
SIM = "sim"
PROFILER = "profiler"
#: the Zenoh router of the ``router`` topology (``deploy.router``, issue 13)
ROUTER = "router"
VEHICLE_PREFIX = "vehicle-"
#: file of a key set that names the fleet and roles it was made for
MANIFEST = "fleet.json"
CA_CERT = "ca.pem"

#: zenoh log directives (``RUST_LOG`` syntax) that print refused connections (WARN, with
#: the reason) and refused messages (one TRACE line each) and nothing per allowed message
ZENOH_LOG_FILTER = ("warn,zenoh::net::routing::interceptor=trace,"
                    "zenoh::net::routing::interceptor::access_control=off")

_INTERCEPTED = "Msg intercepted!"
_TLS_TARGET = "zenoh_link_tls"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class SecurityError(RuntimeError):
    """A key set, certificate or secure setting is unusable; the message names why."""


def vehicle_role(vehicle_id: int) -> str:
    """The role (certificate common name) of vehicle ``vehicle_id``: ``vehicle-<id>``."""
    return f"{VEHICLE_PREFIX}{int(vehicle_id)}"


def fleet_role_names(mission: Mission) -> tuple[str, ...]:
    """Every process role of ``mission``: ground, sim, profiler, then vehicle-<id>."""
    return (GROUND, SIM, PROFILER, *(vehicle_role(v.id) for v in mission.vehicles))


# --------------------------------------------------------------------------- roles


@dataclass(frozen=True)
class RoleSpec:
    """What one role says and listens to (full key expressions).

    ``puts``: concrete keys it publishes; ``subs``: key expressions it subscribes to;
    ``queries``: concrete keys it queries; ``queryables``: key expressions it answers;
    ``replies``: concrete keys it replies on; ``tokens``: its liveliness tokens;
    ``watches``: liveliness key expressions it subscribes to (with history).
    """

    name: str
    puts: tuple[str, ...] = ()
    subs: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    queryables: tuple[str, ...] = ()
    replies: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    watches: tuple[str, ...] = ()


def fleet_roles(mission: Mission) -> dict[str, RoleSpec]:
    """The :class:`RoleSpec` of every process of ``mission`` (module docstring)."""
    k = FleetKeys.for_fleet(mission.fleet)
    ids = [v.id for v in mission.vehicles]
    swaps = bool(mission.flight.gridlock)
    leader = mission.formation.leader
    specs = {
        GROUND: RoleSpec(
            GROUND, puts=(k.command, k.ground_status,
                          *((k.steer,) if leader is not None else ())),
            subs=(k.uav_all("status"), k.uav_all("ack")), queryables=(k.gains_all,),
            replies=tuple(k.gains(i) for i in ids), tokens=(k.alive_ground,),
            watches=(k.alive_uav_all,)),
        SIM: RoleSpec(
            SIM, puts=(*(k.sim_camera(i, 0) for i in ids), k.sim_clock), subs=(k.sim_control,),
            tokens=(k.alive_sim,)),
        PROFILER: RoleSpec(
            PROFILER, subs=(f"{k.prefix}/uav/**", f"{k.prefix}/ground/**"),
            tokens=(k.alive_profiler,)),
    }
    for i in ids:
        nbs = [j for j in ids if j != i] if swaps else list(mission.formation.neighbours(i))
        # leader-follower: the leader hears the operator; everyone shares feed-forward
        lead_puts = (k.lead(i),) if leader is not None else ()
        lead_subs = (*(k.lead(j) for j in nbs), *((k.steer,) if leader == i else ())) \
            if leader is not None else ()
        specs[vehicle_role(i)] = RoleSpec(
            vehicle_role(i),
            puts=(k.features(i), k.status(i), k.coord(i), k.ack(i), *lead_puts),
            subs=(k.command, k.ground_status, *(k.status(j) for j in nbs),
                  *(k.features(j) for j in nbs), k.uav_all("coord"), k.sim_camera(i, 0),
                  k.sim_clock, *lead_subs),
            queries=(k.gains(i),), tokens=(k.alive_uav(i),),
            watches=(k.alive_uav_all, k.alive_ground))
    return specs


def profiler_subscriptions(keys: FleetKeys) -> tuple[str, str]:
    """The key expressions the bandwidth profiler subscribes to: link traffic only
    (``uav/**`` and ``ground/**``; never the simulator's camera frames)."""
    return (f"{keys.prefix}/uav/**", f"{keys.prefix}/ground/**")


def _intersects(a: str, b: str) -> bool:
    """Whether key expressions ``a`` and ``b`` share a key (``*`` one chunk, ``**`` any)."""
    return _match(a.split("/"), b.split("/"))


def _match(a: list[str], b: list[str]) -> bool:
    if not a or not b:
        return (not a or a == ["**"]) and (not b or b == ["**"])
    # wildcards never match a verbatim chunk (``@v1``)
    if a[0] == "**":
        return _match(a[1:], b) or (not b[0].startswith("@") and _match(a, b[1:]))
    if b[0] == "**":
        return _match(a, b[1:]) or (not a[0].startswith("@") and _match(a[1:], b))
    if a[0] == b[0] or (a[0] == "*" and not b[0].startswith("@")) or \
            (b[0] == "*" and not a[0].startswith("@")):
        return _match(a[1:], b[1:])
    return False


def _meeting(keys: Iterable[str], exprs: Sequence[str]) -> list[str]:
    """The ``keys`` that some expression of ``exprs`` matches (order kept, no repeats)."""
    return list(dict.fromkeys(key for key in keys if any(_intersects(key, e) for e in exprs)))


def _pair_rules(me: RoleSpec, peer: RoleSpec) -> list[tuple[str, str, list[str]]]:
    """``(flow, message, key_exprs)`` that process ``me`` allows with ``peer``."""
    rules = [
        # data
        ("ingress", "put", _meeting(peer.puts, me.subs)),
        ("egress", "put", _meeting(me.puts, peer.subs)),
        ("ingress", "query", _meeting(peer.queries, me.queryables)),
        ("egress", "query", _meeting(me.queries, peer.queryables)),
        ("ingress", "reply", _meeting(peer.replies, me.queries)
         + _meeting(peer.tokens, me.watches)),
        ("egress", "reply", _meeting(me.replies, peer.queries)
         + _meeting(me.tokens, peer.watches)),
        # declarations: each side's own, in full (they carry interest, not data)
        ("ingress", "declare_subscriber", list(peer.subs)),
        ("egress", "declare_subscriber", list(me.subs)),
        ("ingress", "declare_queryable", list(peer.queryables)),
        ("egress", "declare_queryable", list(me.queryables)),
        ("ingress", "liveliness_token", list(peer.tokens)),
        ("egress", "liveliness_token", list(me.tokens)),
        ("ingress", "declare_liveliness_subscriber", list(peer.watches)),
        ("egress", "declare_liveliness_subscriber", list(me.watches)),
        ("ingress", "liveliness_query", list(peer.watches)),
        ("egress", "liveliness_query", list(me.watches)),
    ]
    return [r for r in rules if r[2]]


def access_control(role: str, specs: Mapping[str, RoleSpec]) -> dict[str, Any]:
    """The ``access_control`` section of process ``role``: enabled, default deny, one
    subject per other role (by certificate common name) with exactly the traffic the
    two roles exchange (:func:`_pair_rules`)."""
    if role not in specs:
        raise SecurityError(f"unknown role {role!r} (roles: {', '.join(specs)})")
    me = specs[role]
    return _section([(name, _pair_rules(me, peer)) for name, peer in specs.items()
                     if name != role])


def _others(role: str, specs: Mapping[str, RoleSpec]) -> RoleSpec:
    """One :class:`RoleSpec` that says everything every role but ``role`` says."""
    others = [s for n, s in specs.items() if n != role]

    def cat(attr: str) -> tuple[str, ...]:
        return tuple(dict.fromkeys(x for s in others for x in getattr(s, attr)))

    return RoleSpec(f"not-{role}", puts=cat("puts"), subs=cat("subs"), queries=cat("queries"),
                    queryables=cat("queryables"), replies=cat("replies"),
                    tokens=cat("tokens"), watches=cat("watches"))


def _section(pairs: Sequence[tuple[str, list[tuple[str, str, list[str]]]]]
             ) -> dict[str, Any]:
    """An ``access_control`` section from ``(subject, pair rules)``: default deny."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, pair in pairs:
        ids = []
        for flow, message, exprs in pair:
            rid = f"{name}:{flow}:{message}"
            rules.append({"id": rid, "messages": [message], "flows": [flow],
                          "permission": "allow", "key_exprs": exprs})
            ids.append(rid)
        subjects.append({"id": name, "cert_common_names": [name]})
        if ids:
            policies.append({"id": f"with:{name}", "rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_access_control(specs: Mapping[str, RoleSpec]) -> dict[str, Any]:
    """The router's ``access_control`` section: per role X (subject: certificate CN X)
    exactly what X says (ingress) and what the others say to X (egress) (module
    docstring)."""
    return _section([(name, _pair_rules(_others(name, specs), spec))
                     for name, spec in specs.items() if name != ROUTER])


def client_access_control(role: str, specs: Mapping[str, RoleSpec]) -> dict[str, Any]:
    """The ``access_control`` section of client ``role`` behind a router: one subject,
    ``router``, with everything ``role`` exchanges with any other role."""
    if role not in specs:
        raise SecurityError(f"unknown role {role!r} (roles: {', '.join(specs)})")
    return _section([(ROUTER, _pair_rules(specs[role], _others(role, specs)))])


# --------------------------------------------------------------------------- configs


def tls_section(ca: Path, cert: Path, key: Path) -> dict[str, Any]:
    """``transport/link/tls``: mutual TLS with the fleet CA, this process's certificate
    and key on both the listening and the connecting side (absolute paths)."""
    c, k = str(Path(cert).resolve()), str(Path(key).resolve())
    return {"root_ca_certificate": str(Path(ca).resolve()), "listen_certificate": c,
            "listen_private_key": k, "connect_certificate": c, "connect_private_key": k,
            "enable_mtls": True, "verify_name_on_connect": True,
            "close_link_on_expiration": True}


def secure_endpoint(endpoint: str) -> str:
    """``tcp/host:port`` -> ``tls/host:port`` (``tls/`` kept); anything else is refused."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise SecurityError(f"secure mode runs only over tls/: cannot secure endpoint "
                            f"{endpoint!r}")
    return f"tls/{rest}"


def process_config(role: str, specs: Mapping[str, RoleSpec], ca: Path, cert: Path, key: Path,
                   listen: Sequence[str], connect: Sequence[str], mode: str = "peer",
                   topology: str = "mesh") -> dict[str, Any]:
    """The complete Zenoh config of process ``role`` (written as ``<role>.json5``):
    ``mode``, tls-only ``listen``/``connect`` endpoints, multicast scouting and shared
    memory off, mutual TLS and its own ``access_control`` (``topology`` ``router``: the
    router's rules for ``role == "router"``, else a client's)."""
    if topology == "router":
        acl = (router_access_control({n: s for n, s in specs.items() if n != ROUTER})
               if role == ROUTER else client_access_control(role, specs))
    else:
        acl = access_control(role, specs)
    return {
        "mode": mode,
        "listen": {"endpoints": [secure_endpoint(e) for e in listen]},
        "connect": {"endpoints": [secure_endpoint(e) for e in connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False},
                      "link": {"tls": tls_section(ca, cert, key)}},
        "access_control": acl,
    }


# --------------------------------------------------------------------------- key sets


@dataclass(frozen=True)
class SecureProfile:
    """One process's view of a key set: its ``role`` and files (absolute paths)."""

    keys_dir: Path
    role: str
    config_file: Path
    ca: Path
    cert: Path
    key: Path


def load_profile(keys_dir: str | Path, role: str, fleet: str | None = None,
                 now: dt.datetime | None = None) -> SecureProfile:
    """The files of ``role`` in the key set ``keys_dir``, checked before use: the key set
    is for ``fleet`` (when given), the files exist, the private key is not readable by
    others, and the certificate passes :func:`check_certificate`. Raises
    :class:`SecurityError` naming the problem."""
    d = Path(keys_dir).resolve()
    if not d.is_dir():
        raise SecurityError(f"key set {d} not found (make one with `swarmsight keys MISSION "
                            f"--out {keys_dir}`)")
    man_path = d / MANIFEST
    if fleet is not None and man_path.exists():
        try:
            man = json.loads(man_path.read_text())
        except (OSError, ValueError) as exc:
            raise SecurityError(f"key set {d}: unreadable {MANIFEST}: {exc}") from None
        if man.get("fleet") != fleet:
            raise SecurityError(f"key set {d} was made for fleet {man.get('fleet')!r}, the "
                                f"mission flies fleet {fleet!r}")
        if role not in man.get("roles", []):
            raise SecurityError(f"key set {d} has no role {role!r} (roles: "
                                f"{', '.join(man.get('roles', []))})")
    prof = SecureProfile(d, role, d / f"{role}.json5", d / CA_CERT, d / f"{role}.pem",
                         d / f"{role}.key")
    for what, p in (("Zenoh config", prof.config_file), ("CA certificate", prof.ca),
                    ("certificate", prof.cert), ("private key", prof.key)):
        if not p.is_file():
            raise SecurityError(f"key set {d}: {what} of role {role!r} missing ({p})")
    mode = prof.key.stat().st_mode & 0o777
    if mode & 0o077:
        raise SecurityError(f"private key {prof.key} is readable by others (mode "
                            f"{mode:o}); chmod 600 it")
    check_certificate(prof.ca, prof.cert, prof.key, role, now=now)
    return prof


def check_certificate(ca: Path, cert: Path, key: Path, role: str,
                      now: dt.datetime | None = None) -> None:
    """Refuse a certificate this process must not use, naming the reason: not issued by
    the CA in ``ca`` (another fleet's), outside its validity period (expired or not yet
    valid), whose common name is not ``role`` (a vehicle certificate used for the
    ground, say), or whose private key ``key`` does not belong to it.
    Raises :class:`SecurityError`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    try:
        ca_cert = x509.load_pem_x509_certificate(Path(ca).read_bytes())
        leaf = x509.load_pem_x509_certificate(Path(cert).read_bytes())
        priv = serialization.load_pem_private_key(Path(key).read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise SecurityError(f"cannot read certificate files of role {role!r}: {exc}") from None

    def cn(c: x509.Certificate) -> str:
        attrs = c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        return str(attrs[0].value) if attrs else ""

    try:
        leaf.verify_directly_issued_by(ca_cert)
    except Exception as exc:  # InvalidSignature, or a key type that cannot have signed it
        issuer = leaf.issuer.get_attributes_for_oid(NameOID.COMMON_NAME)
        iname = str(issuer[0].value) if issuer else "?"
        raise SecurityError(
            f"certificate {cert} (CN {cn(leaf)!r}) was not issued by the fleet CA {ca} "
            f"(CN {cn(ca_cert)!r}): issued by {iname!r}; wrong CA "
            f"({type(exc).__name__})") from None
    t = now or dt.datetime.now(dt.UTC)
    for c, what in ((leaf, f"certificate {cert}"), (ca_cert, f"CA certificate {ca}")):
        if t > c.not_valid_after_utc:
            raise SecurityError(f"{what} expired on {c.not_valid_after_utc:%Y-%m-%d %H:%M} "
                                f"UTC; make a new key set with `swarmsight keys`")
        if t < c.not_valid_before_utc:
            raise SecurityError(f"{what} is not valid before "
                                f"{c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC (check the "
                                f"clock)")
    name = cn(leaf)
    if name != role:
        raise SecurityError(f"certificate {cert} is for role {name!r}, not {role!r}: a "
                            f"{name} certificate cannot run the {role} process")
    pub = getattr(priv, "public_key", None)
    if pub is None or pub().public_bytes(
            serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo) != \
            leaf.public_key().public_bytes(serialization.Encoding.DER,
                                           serialization.PublicFormat.SubjectPublicKeyInfo):
        raise SecurityError(f"private key {key} does not belong to certificate {cert}")


# --------------------------------------------------------------------------- process CLIs


def add_security_arguments(parser: argparse.ArgumentParser) -> None:
    """``--keys DIR`` and ``--insecure`` (every process CLI)."""
    g = parser.add_argument_group("security")
    g.add_argument("--keys", default=None, metavar="DIR",
                   help="key set made by `swarmsight keys` (default: the mission's "
                        "security.keys): mutual TLS + access control as this process's role")
    g.add_argument("--insecure", action="store_true",
                   help="plain TCP without certificates or access control")


def keys_dir_of(mission: Mission, keys: str | None = None) -> Path | None:
    """The key set folder: ``keys`` if given, else the mission's ``security.keys``
    (relative to the mission file), else None."""
    if keys:
        return Path(keys)
    return mission.keys_dir


def apply_security(settings: ZenohSettings, mission: Mission, role: str,
                   keys: str | None = None, insecure: bool = False,
                   log: Callable[[str], object] = print) -> tuple[ZenohSettings, str]:
    """The session settings of process ``role``: secured with its profile of the key set
    (``keys``, else the mission's), or plain when ``insecure`` (flag or mission) or when
    there is no key set (said loudly). Returns ``(settings, "mtls" | "insecure")``; raises
    :class:`SecurityError` for an unusable key set or certificate."""
    plain = insecure or (not keys and mission.security.insecure)
    d = None if plain else keys_dir_of(mission, keys)
    if d is None:
        why = "insecure requested" if plain else "no key set given (--keys DIR)"
        log(f"security: INSECURE ({why}): plain TCP, no certificates, no access control")
        return settings, "insecure"
    prof = load_profile(d, role, mission.fleet)
    init_zenoh_log()
    log(f"security: mutual TLS + access control as {role!r} (key set {prof.keys_dir})")
    try:
        return settings.secured(str(prof.config_file)), "mtls"
    except ValueError as exc:
        raise SecurityError(str(exc)) from None


def process_settings(args: argparse.Namespace, mission: Mission, role: str, prog: str, *,
                     default_mode: str | None = None, listen: Sequence[str] = (),
                     connect: Sequence[str] = ()) -> tuple[ZenohSettings, str] | None:
    """The Zenoh settings a process CLI opens its session with: zenoh-python's flags
    (``protocol.zenoh_config.add_zenoh_arguments``), secured for ``role`` by
    :func:`apply_security` from ``--keys/--insecure``, with the process's default
    ``listen``/``connect`` endpoints where the flags give none. Progress lines are printed
    as ``prog: ...``; an unusable key set is printed to stderr and gives ``None`` (the CLI
    exits with status 2)."""
    try:
        settings, security = apply_security(
            settings_from_args(args, default_mode=default_mode or mission.network.mode),
            mission, role, args.keys, args.insecure,
            log=lambda s: print(f"{prog}: {s}", flush=True))
    except SecurityError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
    return settings.with_endpoints(listen=listen, connect=connect), security


# --------------------------------------------------------------------------- logs


def init_zenoh_log() -> None:
    """Let zenoh print refused connections and refused messages (:data:`ZENOH_LOG_FILTER`,
    unless ``RUST_LOG`` says otherwise) on this process's stdout, once per process."""
    import zenoh

    try:
        zenoh.init_log_from_env_or(ZENOH_LOG_FILTER)
    except Exception:  # already initialised in this process
        pass


@dataclass(frozen=True)
class Refusals:
    """Refusals found in one process log: ``messages`` dropped by access control,
    ``connections`` refused by TLS, with the count per reason."""

    messages: int
    connections: int
    connection_reasons: dict[str, int]


def count_refusals(log_text: str) -> Refusals:
    """Count the refusal lines of zenoh in a process log (see :data:`ZENOH_LOG_FILTER`)."""
    messages = connections = 0
    reasons: dict[str, int] = {}
    for raw in log_text.splitlines():
        if _INTERCEPTED in raw:
            messages += 1
            continue
        if _TLS_TARGET not in raw or "WARN" not in raw:
            continue
        line = _ANSI.sub("", raw)
        tail = line.split(f"{_TLS_TARGET}::unicast:", 1)[-1].strip()
        reason = tail.split(". Hint:", 1)[0].strip()
        reason = re.sub(r"verification time .*", "", reason).strip().rstrip(":")
        connections += 1
        reasons[reason] = reasons.get(reason, 0) + 1
    return Refusals(messages, connections, reasons)
