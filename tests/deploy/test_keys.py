"""``swarmsight keys``: the files of a key set, their modes, and what each process's
access control allows (the rules themselves; tests/security runs them over TLS)."""

from __future__ import annotations

import json
import stat
from pathlib import Path
from typing import Any

import pytest

from deploy.keys import launch_security, main, make_key_set
from protocol.keys import FleetKeys
from protocol.mission import load_mission, parse_mission
from protocol.security import SecurityError, fleet_roles, load_profile
from protocol.zenoh_config import ZenohSettings, build_config

MISSION = load_mission("grid9")
K = FleetKeys.for_fleet(MISSION.fleet)


def _allowed(conf: dict[str, Any], peer: str, flow: str, message: str) -> set[str]:
    acl = conf["access_control"]
    ids = {r for p in acl["policies"] if peer in p["subjects"] for r in p["rules"]}
    return {ke for r in acl["rules"] if r["id"] in ids and flow in r["flows"]
            and message in r["messages"] for ke in r["key_exprs"]}


@pytest.fixture(scope="module")
def keyset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_key_set(MISSION, tmp_path_factory.mktemp("k") / "grid9").path


def test_files_modes_and_absolute_paths(keyset: Path) -> None:
    roles = ["ground", "sim", "profiler", *(f"vehicle-{i}" for i in range(9))]
    assert json.loads((keyset / "fleet.json").read_text())["roles"] == roles
    assert not (keyset / "ca.key").exists()  # the CA key is not kept by default
    for role in roles:
        key = keyset / f"{role}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
        conf = json.loads((keyset / f"{role}.json5").read_text())
        tls = conf["transport"]["link"]["tls"]
        assert tls["enable_mtls"] and Path(tls["listen_private_key"]) == key
        assert all(Path(tls[k]).is_absolute() for k in ("root_ca_certificate",
                                                         "connect_certificate"))
        assert all(e.startswith("tls/") for e in conf["listen"]["endpoints"]
                   + conf["connect"]["endpoints"])
        assert conf["access_control"]["default_permission"] == "deny"
        assert conf["transport"]["shared_memory"]["enabled"] is False
        load_profile(keyset, role, MISSION.fleet)  # passes its own checks
        build_config(ZenohSettings(config_file=str(keyset / f"{role}.json5"), secure=True))


def test_vehicle_rules_own_keys_and_neighbours_only(keyset: Path) -> None:
    v4 = json.loads((keyset / "vehicle-4.json5").read_text())
    nbs = MISSION.formation.neighbours(4)
    for j in range(9):
        if j == 4:
            continue
        peer = f"vehicle-{j}"
        out = _allowed(v4, peer, "egress", "put")
        assert all(k.startswith(f"{K.prefix}/uav/4/") for k in out)  # only its own keys
        inn = _allowed(v4, peer, "ingress", "put")
        assert all(k.startswith(f"{K.prefix}/uav/{j}/") for k in inn)
        assert (K.features(j) in inn) == (j in nbs)  # features of neighbours only
        assert K.command not in inn
    assert _allowed(v4, "ground", "ingress", "put") == {K.command, K.ground_status}
    # replies: its own gains, and the ground's liveliness token (history query)
    assert _allowed(v4, "ground", "ingress", "reply") == {K.gains(4), K.alive_ground}
    assert _allowed(v4, "ground", "egress", "query") == {K.gains(4)}
    assert _allowed(v4, "sim", "ingress", "put") == {K.sim_camera(4, 0), K.sim_clock}
    assert _allowed(v4, "profiler", "ingress", "put") == set()
    # the ground takes commands from nobody; the sim's keys come only from the sim
    g = json.loads((keyset / "ground.json5").read_text())
    for peer in ["sim", "profiler", *(f"vehicle-{i}" for i in range(9))]:
        assert K.command not in _allowed(g, peer, "ingress", "put")
    prof = json.loads((keyset / "profiler.json5").read_text())
    for peer in ["ground", "sim", *(f"vehicle-{i}" for i in range(9))]:
        assert _allowed(prof, peer, "egress", "put") == set()  # the profiler only listens
        assert not any("/sim/" in k for k in _allowed(prof, peer, "ingress", "put"))


def test_gridlock_missions_let_vehicles_follow_slot_swaps() -> None:
    d = MISSION.to_dict()
    d["flight"]["gridlock"] = True
    specs = fleet_roles(parse_mission(d))
    assert set(specs["vehicle-4"].subs) >= {K.features(j) for j in range(9) if j != 4}


def test_cli_and_launcher_key_sets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["triangle3", "--out", str(tmp_path / "t3")]) == 0
    assert "vehicle-2" in capsys.readouterr().out
    flags, mode, d = launch_security(load_mission("triangle3"), tmp_path / "run")
    assert mode == "mtls" and d == (tmp_path / "run" / "keys").resolve()
    assert flags == ["--keys", str(d)]
    assert launch_security(load_mission("triangle3"), tmp_path, insecure=True)[1] == "insecure"
    # a key set of another fleet, or a private key others can read, is refused up front
    with pytest.raises(SecurityError, match="fleet"):
        load_profile(tmp_path / "t3", "ground", "otherfleet")
    (tmp_path / "t3" / "ground.key").chmod(0o644)
    with pytest.raises(SecurityError, match="readable by others"):
        load_profile(tmp_path / "t3", "ground", "demo")


def test_secure_settings_refuse_plain_endpoints(keyset: Path) -> None:
    s = ZenohSettings(listen=("tcp/127.0.0.1:7450",)).secured(str(keyset / "ground.json5"))
    assert s.listen == ("tls/127.0.0.1:7450",)
    assert s.with_endpoints(connect=["tcp/127.0.0.1:7451"]).connect == ("tls/127.0.0.1:7451",)
    with pytest.raises(ValueError, match="tls"):
        ZenohSettings(listen=("udp/127.0.0.1:7450",)).secured(str(keyset / "ground.json5"))
    bad = ZenohSettings(config_file=str(keyset / "ground.json5"), secure=True,
                        cfg=(("access_control/enabled", "false"),))
    with pytest.raises(ValueError, match="may not change"):
        build_config(bad)
