"""``swarmsight keys MISSION --out DIR``: a fleet's certificates, private keys and per-process
Zenoh configs (``protocol.security`` says what they contain and enforce).

Made with the ``cryptography`` package (no openssl binary): an EC P-256 fleet CA
(``ca.pem``; its private key is discarded unless ``--keep-ca-key``, so nobody can issue
more certificates for this fleet) and per role (``ground``, ``sim``, ``profiler``,
``vehicle-<id>``) a leaf certificate whose common name is the role, valid for client and
server authentication, with subjectAltNames ``localhost``, ``127.0.0.1`` and every host of
the mission's endpoints and of the host map (``--hosts FILE``, ``deploy.hosts``; ``--host``
adds more: a vehicle's radio address). A host map with the router topology adds the role
``router`` and gives every other role a client's access control (``protocol.security``).
Private keys are
written with mode 0600 (created so, never readable by others in between). ``fleet.json``
names the fleet, mission and roles.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from deploy.hosts import HostMap, HostMapError, host_map_for
from protocol.mission import EXIT_BAD_MISSION, Mission, load_mission_or_report
from protocol.security import (
    CA_CERT,
    GROUND,
    MANIFEST,
    PROFILER,
    ROUTER,
    SIM,
    fleet_role_names,
    fleet_roles,
    keys_dir_of,
    load_profile,
    process_config,
    vehicle_role,
)

#: default validity of the certificates (days)
DEFAULT_DAYS = 30


@dataclass(frozen=True)
class KeySet:
    """What :func:`make_key_set` wrote: the folder and the roles."""

    path: Path
    roles: tuple[str, ...]


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600 from creation on."""
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(path, 0o600)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def make_ca(name: str, not_before: dt.datetime, not_after: dt.datetime
            ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed EC P-256 CA certificate with common name ``name``."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_leaf(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, role: str,
              hosts: Sequence[str], not_before: dt.datetime, not_after: dt.datetime
              ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A certificate for ``role`` (its common name) signed by the CA, usable as TLS client
    and server, with subjectAltNames for ``hosts`` (DNS names or IP addresses)."""
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before).not_valid_after(not_after)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                         crl_sign=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def endpoint_host(endpoint: str) -> str:
    """The host of ``proto/host:port`` (brackets of IPv6 removed)."""
    rest = endpoint.split("/", 1)[-1]
    return rest.rsplit(":", 1)[0].strip("[]")


def role_endpoints(mission: Mission) -> dict[str, str]:
    """The listen endpoint of every role (the mission's ``network`` section)."""
    net = mission.network
    eps = {GROUND: net.ground_endpoint, SIM: net.sim_endpoint, PROFILER: net.profiler_endpoint}
    for v in mission.vehicles:
        eps[vehicle_role(v.id)] = net.vehicle_endpoint(v.id)
    return eps


def make_key_set(mission: Mission, out: Path, *, days: float = DEFAULT_DAYS,
                 hosts: Sequence[str] = (), keep_ca_key: bool = False,
                 now: dt.datetime | None = None, host_map: HostMap | None = None) -> KeySet:
    """Write a fleet CA, one certificate + key + Zenoh config per role of ``mission`` and
    ``fleet.json`` into ``out`` (module docstring). ``days``: validity (negative: already
    expired, for tests); ``now``: the issue time (default: now); ``host_map``: where the
    processes run (default: one host, ``deploy.hosts.default_host_map``)."""
    hm = host_map_for(mission, None) if host_map is None else host_map.check(mission)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    t = now or dt.datetime.now(dt.UTC)
    nb = t - dt.timedelta(minutes=5) if days > 0 else t - dt.timedelta(days=-days + 1)
    na = t + dt.timedelta(days=days)
    # a CA name of its own: another key set's certificates then name an unknown issuer
    ca_key, ca_cert = make_ca(f"swarmsight fleet {mission.fleet} CA {secrets.token_hex(4)}",
                              nb, na)
    (out / CA_CERT).write_bytes(_pem_cert(ca_cert))
    if keep_ca_key:
        _write_private(out / "ca.key", _pem_key(ca_key))
    eps = role_endpoints(mission)
    roles = fleet_role_names(mission) + ((ROUTER,) if hm.topology == "router" else ())
    for role in roles:
        if hm.host_of(role) is not None:
            eps[role] = hm.endpoint(mission, role)
    all_hosts = ["localhost", "127.0.0.1", *(endpoint_host(e) for e in eps.values()),
                 *(endpoint_host(e) for e in mission.network.connect), *hm.addresses(),
                 *hosts]
    all_hosts = [h for h in all_hosts if h not in ("0.0.0.0", "::", "")]
    specs = fleet_roles(mission)
    for role in roles:
        key, cert = make_leaf(ca_key, ca_cert, role, all_hosts, nb, na)
        _write_private(out / f"{role}.key", _pem_key(key))
        (out / f"{role}.pem").write_bytes(_pem_cert(cert))
        if hm.topology == "router":
            listen = [eps[role]] if role == ROUTER else []
            others = [] if role == ROUTER else [eps[ROUTER]]
            mode = hm.mode_of(role)
        else:
            listen, mode = [eps[role]], mission.network.mode
            others = [eps[r] for r in roles if r != role] + list(mission.network.connect)
        conf = process_config(role, specs, out / CA_CERT, out / f"{role}.pem",
                              out / f"{role}.key", listen, others, mode, hm.topology)
        (out / f"{role}.json5").write_text(json.dumps(conf, indent=2) + "\n")
    (out / MANIFEST).write_text(json.dumps({
        "fleet": mission.fleet, "mission": mission.name, "roles": list(roles),
        "not_after": na.isoformat(timespec="seconds"), "hosts": all_hosts,
        "topology": hm.topology,
        "ca_key_kept": keep_ca_key}, indent=2) + "\n")
    return KeySet(out, roles)


def main(argv: list[str] | None = None) -> int:
    """``swarmsight keys MISSION --out DIR [--days N] [--host H]...``."""
    ap = argparse.ArgumentParser(prog="swarmsight keys", description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", help="mission file or bundled mission name")
    ap.add_argument("--out", type=Path, required=True, help="folder for the key set")
    ap.add_argument("--days", type=float, default=DEFAULT_DAYS,
                    help=f"certificate validity in days (default {DEFAULT_DAYS})")
    ap.add_argument("--host", action="append", default=[], metavar="HOST",
                    help="extra subjectAltName (a vehicle's address; repeatable)")
    ap.add_argument("--hosts", default=None, metavar="FILE",
                    help="host map (deploy.hosts): addresses and topology of the fleet")
    ap.add_argument("--keep-ca-key", action="store_true",
                    help="also write the CA private key (ca.key, 0600) to issue more later")
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight keys")
    if mission is None:
        return EXIT_BAD_MISSION
    if args.days == 0:
        print("swarmsight keys: --days must not be 0", file=sys.stderr)
        return 2
    try:
        hm = host_map_for(mission, args.hosts)
    except HostMapError as exc:
        print(f"swarmsight keys: {exc}", file=sys.stderr)
        return EXIT_BAD_MISSION
    ks = make_key_set(mission, args.out, days=args.days, hosts=args.host,
                      keep_ca_key=args.keep_ca_key, host_map=hm)
    print(f"swarmsight keys: fleet {mission.fleet!r}, {len(ks.roles)} roles "
          f"({', '.join(ks.roles)}) in {ks.path}; private keys are mode 0600 — copy each "
          f"vehicle only its own <role>.key/.pem/.json5 and ca.pem")
    return 0


if __name__ == "__main__":
    sys.exit(main())


def launch_security(mission: Mission, run_dir: Path, keys: Path | None = None,
                    insecure: bool = False, host_map: HostMap | None = None,
                    extra_hosts: Sequence[str] = ()) -> tuple[list[str], str, Path | None]:
    """How a launcher secures the processes of one run: ``(flags for every child,
    "mtls" | "insecure", key set folder)``. Secure by default: the key set ``keys``, else
    the mission's ``security.keys``, else a fresh set made in ``run_dir/keys``;
    ``insecure`` (or the mission's ``security.insecure`` without ``keys``) runs plain TCP.
    The key set is checked for every role first (a bad one fails here, naming why)."""
    if insecure or (keys is None and mission.security.insecure):
        return ["--insecure"], "insecure", None
    d = keys or keys_dir_of(mission)
    if d is None:
        d = make_key_set(mission, Path(run_dir) / "keys", host_map=host_map,
                         hosts=extra_hosts).path
    d = Path(d).resolve()
    router = host_map is not None and host_map.topology == "router"
    for role in fleet_role_names(mission) + ((ROUTER,) if router else ()):
        load_profile(d, role, mission.fleet)
    return ["--keys", str(d)], "mtls", d
