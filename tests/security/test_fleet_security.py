"""Fleet security with real Zenoh over mutual TLS on loopback, every peer its own process
(``tests/security/peer.py``): legit ground and vehicle 0 with the key set's configs (their
own access control), against peers without a certificate (on tcp/ and tls/), a peer that
holds vehicle 1's certificate but runs Zenoh without rules, and certificates from another
CA or expired ones. What each receiver refused is counted from its zenoh log lines
(``protocol.security.count_refusals``)."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization

from deploy.keys import _pem_cert, _pem_key, _write_private, make_key_set, make_leaf
from ground import cli as ground_cli
from protocol.keys import FleetKeys
from protocol.messages import GROUND_SENDER, Command
from protocol.mission import load_mission
from protocol.security import SecurityError, check_certificate, count_refusals

PEER = Path(__file__).with_name("peer.py")
MISSION = load_mission("triangle3")
K = FleetKeys.for_fleet(MISSION.fleet)
LAND = Command(GROUND_SENDER, 7, 1_000_000, "land").encode()


@dataclass
class Peer:
    proc: subprocess.Popen[str]
    out: Path

    def result(self) -> tuple[list[tuple[str, bytes]], str]:
        """(received (key, payload) pairs, zenoh log) after the peer ended."""
        log, _ = self.proc.communicate(timeout=60)
        assert self.proc.returncode == 0, log
        got = json.loads(self.out.read_text())["received"]
        return [(k, bytes.fromhex(h)) for k, h in got], log


def start_peer(tmp: Path, name: str, *args: str, duration: float = 5.0) -> Peer:
    out = tmp / f"{name}.json"
    proc = subprocess.Popen([sys.executable, str(PEER), "--out", str(out), "--duration",
                             str(duration), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    return Peer(proc, out)


@pytest.fixture(scope="module")
def keyset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_key_set(MISSION, tmp_path_factory.mktemp("keys") / "fleet", keep_ca_key=True).path


def legit(tmp: Path, keys: Path, free_port: Callable[[], int], duration: float = 6.0
          ) -> tuple[Peer, Peer, str, str]:
    """The ground (puts a land command and its status) and vehicle 0 (puts its status,
    subscribes to what its role needs), each with its own config of the key set."""
    pg, pv = free_port(), free_port()
    eg, ev = f"tls/127.0.0.1:{pg}", f"tls/127.0.0.1:{pv}"
    ground = start_peer(tmp, "ground", "--config", str(keys / "ground.json5"), "--listen", eg,
                        "--sub", K.uav_all("status"), "--put", f"{K.command}={LAND.hex()}",
                        "--put", f"{K.ground_status}={b'gs'.hex()}", duration=duration)
    v0 = start_peer(tmp, "v0", "--config", str(keys / "vehicle-0.json5"), "--listen", ev,
                    "--connect", eg, "--sub", K.command, "--sub", K.ground_status,
                    "--sub", K.status(1), "--sub", K.features(2), "--sub", K.uav_all("coord"),
                    "--sub", K.sim_clock, "--sub", K.sim_camera(0), "--put",
                    f"{K.status(0)}={b'v0'.hex()}", duration=duration)
    return ground, v0, eg, ev


def test_peer_without_certificate_learns_and_delivers_nothing(
        tmp_path: Path, keyset: Path, free_port: Callable[[], int]) -> None:
    ground, v0, eg, ev = legit(tmp_path, keyset, free_port)
    rogue_puts = ["--put", f"{K.status(0)}={b'rogue'.hex()}",
                  "--put", f"{K.command}={b'rogue'.hex()}"]
    no_cert = start_peer(tmp_path, "nocert", "--ca", str(keyset / "ca.pem"), "--connect", eg,
                         "--connect", ev, "--sub", f"{K.prefix}/**", *rogue_puts, duration=4)
    plain = start_peer(tmp_path, "plain", "--connect", eg.replace("tls/", "tcp/"),
                       "--connect", ev.replace("tls/", "tcp/"), "--sub", f"{K.prefix}/**",
                       *rogue_puts, duration=4)
    for rogue in (no_cert, plain):
        got, _ = rogue.result()
        assert [(k, p) for k, p in got if p != b"rogue"] == []  # only its own puts: no key
        # learned, no payload of the fleet
    g_got, g_log = ground.result()
    v_got, v_log = v0.result()
    assert all(p != b"rogue" for _, p in g_got + v_got)
    # the fleet itself works: the ground's command reached vehicle 0, and its status the ground
    assert (K.command, LAND) in v_got
    assert (K.status(0), b"v0") in g_got
    ref = count_refusals(g_log + v_log)
    assert ref.connections >= 2
    reasons = " ".join(ref.connection_reasons)
    assert "peer sent no certificates" in reasons
    assert "InvalidContentType" in reasons  # plain TCP at a tls/ listener


def test_vehicle1_certificate_without_rules_delivers_only_vehicle1_keys(
        tmp_path: Path, keyset: Path, free_port: Callable[[], int]) -> None:
    ground, v0, eg, ev = legit(tmp_path, keyset, free_port)
    rogue = start_peer(
        tmp_path, "rogue", "--cert", str(keyset / "vehicle-1.pem"),
        "--key", str(keyset / "vehicle-1.key"), "--ca", str(keyset / "ca.pem"),
        "--connect", eg, "--connect", ev, "--sub", f"{K.prefix}/**",
        "--put", f"{K.status(1)}={b'own'.hex()}",  # its own key: allowed
        "--put", f"{K.status(0)}={b'rogue'.hex()}", "--put", f"{K.features(2)}={b'rogue'.hex()}",
        "--put", f"{K.command}={LAND.hex()}", "--put", f"{K.ground_status}={b'rogue'.hex()}",
        "--put", f"{K.sim_clock}={b'rogue'.hex()}",
        "--put", f"{K.sim_camera(0)}={b'rogue'.hex()}", duration=4)
    r_got, _ = rogue.result()
    g_got, g_log = ground.result()
    v_got, v_log = v0.result()
    assert (K.status(1), b"own") in v_got and (K.status(1), b"own") in g_got
    from_rogue = [(k, p) for k, p in g_got + v_got if p == b"rogue"]
    assert from_rogue == []
    # vehicle 0 got land commands only from the ground: count them against the ground's
    # puts is not possible here, but none arrived before the ground's did and the ACL
    # refusals are counted at both receivers
    v_ref, g_ref = count_refusals(v_log), count_refusals(g_log)
    assert v_ref.messages >= 3  # ground/cmd, ground/status, sim clock/camera from vehicle-1
    assert g_ref.messages >= 1  # uav/0/status from vehicle-1
    # what vehicle-1's certificate may learn: what its role subscribes to, nothing of sim
    assert all(not k.startswith(f"{K.prefix}/sim/") for k, p in r_got if p != b"rogue")


def test_other_ca_and_expired_certificates_are_refused_with_the_reason(
        tmp_path: Path, keyset: Path, free_port: Callable[[], int]) -> None:
    other = make_key_set(MISSION, tmp_path / "other").path
    ca_key = serialization.load_pem_private_key((keyset / "ca.key").read_bytes(), None)
    from cryptography import x509

    ca_cert = x509.load_pem_x509_certificate((keyset / "ca.pem").read_bytes())
    now = dt.datetime.now(dt.UTC)
    key, cert = make_leaf(ca_key, ca_cert, "vehicle-1", ["127.0.0.1", "localhost"],  # type: ignore[arg-type]
                          now - dt.timedelta(days=10), now - dt.timedelta(days=1))
    (tmp_path / "expired.pem").write_bytes(_pem_cert(cert))
    _write_private(tmp_path / "expired.key", _pem_key(key))
    ground, v0, eg, ev = legit(tmp_path, keyset, free_port, duration=5)
    foreign = start_peer(tmp_path, "foreign", "--cert", str(other / "vehicle-1.pem"),
                         "--key", str(other / "vehicle-1.key"), "--ca", str(other / "ca.pem"),
                         "--connect", ev, "--put", f"{K.status(1)}={b'rogue'.hex()}", duration=3)
    expired = start_peer(tmp_path, "expired", "--cert", str(tmp_path / "expired.pem"),
                         "--key", str(tmp_path / "expired.key"), "--ca", str(keyset / "ca.pem"),
                         "--connect", ev, "--put", f"{K.status(1)}={b'rogue'.hex()}", duration=3)
    foreign.result()
    expired.result()
    ground.result()
    v_got, v_log = v0.result()
    assert all(p != b"rogue" for _, p in v_got)
    reasons = " ".join(count_refusals(v_log).connection_reasons)
    # another fleet's CA: our listener cannot verify the client (or the client us)
    assert "UnknownIssuer" in reasons or "UnknownCA" in reasons
    assert "expired" in reasons
    # the same certificates are refused before a session opens, naming the reason
    with pytest.raises(SecurityError, match="not issued by the fleet CA"):
        check_certificate(keyset / "ca.pem", other / "vehicle-1.pem", other / "vehicle-1.key",
                          "vehicle-1")
    with pytest.raises(SecurityError, match="expired"):
        check_certificate(keyset / "ca.pem", tmp_path / "expired.pem",
                          tmp_path / "expired.key", "vehicle-1")


def test_vehicle_certificate_cannot_run_the_ground(tmp_path: Path, keyset: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SecurityError, match="is for role 'vehicle-1', not 'ground'"):
        check_certificate(keyset / "ca.pem", keyset / "vehicle-1.pem", keyset / "vehicle-1.key",
                          "ground")
    # a key set whose ground files are vehicle 1's: the ground process refuses to start
    bad = tmp_path / "bad"
    bad.mkdir(mode=0o700)
    for f in keyset.iterdir():
        if f.is_file():
            (bad / f.name).write_bytes(f.read_bytes())
            (bad / f.name).chmod(0o600)
    (bad / "ground.pem").write_bytes((keyset / "vehicle-1.pem").read_bytes())
    (bad / "ground.key").write_bytes((keyset / "vehicle-1.key").read_bytes())
    rc = ground_cli.main(["--mission", "triangle3", "--keys", str(bad), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "a vehicle-1 certificate cannot run the ground process" in err
