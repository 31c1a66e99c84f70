"""Multicast scouting and shared memory are off in every Zenoh config the project builds.

Multicast scouting would send traffic to a multicast group outside the machine; shared
memory would carry payloads outside TCP on one host and hide them from the link budget
(``protocol.zenoh_config``). The configs checked are the ones processes really open: each
launched child's own flags (parsed with the flags every process CLI declares) through
``apply_security`` and ``build_config``, secure (a fresh key set) and insecure; every
role's ``<role>.json5`` of a key set; and the bundled missions' network sections."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from deploy.keys import launch_security, make_key_set
from deploy.launch import LaunchOptions, effective_mission, plan
from protocol.keys import FleetKeys
from protocol.mission import load_mission
from protocol.security import (
    GROUND,
    PROFILER,
    SIM,
    add_security_arguments,
    apply_security,
    fleet_role_names,
    vehicle_role,
)
from protocol.zenoh_config import (
    ZenohSettings,
    add_zenoh_arguments,
    build_config,
    open_session,
    radio_limits,
    settings_from_args,
)

MISSIONS = Path(__file__).resolve().parents[2] / "deploy" / "missions"


def _off(conf: zenoh.Config, where: str, *, built: bool = True) -> None:
    """Multicast scouting and SHM off; in a config a process opens (``built``), gossip
    and its autoconnect off too (the launcher's explicit mesh dials each pair once)."""
    multicast = json.loads(conf.get_json("scouting/multicast/enabled"))
    shm = json.loads(conf.get_json("transport/shared_memory/enabled"))
    assert multicast is False, f"{where}: multicast scouting is {multicast}"
    assert shm is False, f"{where}: shared memory is {shm}"
    if built:
        auto = json.loads(conf.get_json("scouting/gossip/autoconnect"))
        assert auto == {"router": [], "peer": []}, f"{where}: gossip autoconnect {auto}"
        assert json.loads(conf.get_json("scouting/gossip/enabled")) is False, where


def _role(kind: str, vid: int | None) -> str:
    return {"sim": SIM, "ground": GROUND, "profiler": PROFILER}.get(kind) or \
        vehicle_role(int(vid or 0))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser()
    add_zenoh_arguments(ap)
    add_security_arguments(ap)
    return ap


@pytest.mark.parametrize("insecure", [False, True], ids=["secure", "insecure"])
@pytest.mark.parametrize("name", ["triangle3", "grid9"])
def test_every_launched_process_opens_without_multicast_or_shm(
        tmp_path: Path, name: str, insecure: bool) -> None:
    """The launcher's plan of a bundled mission: each child's session config, built from
    its own argv the way its CLI builds it, has multicast scouting and SHM off."""
    opts = LaunchOptions(mission=name, out=tmp_path)
    m = effective_mission(opts)
    kids = plan(m, opts, tmp_path / "mission.yaml", tmp_path)
    flags, security, keys_dir = launch_security(m, tmp_path, None, insecure)
    assert security == ("insecure" if insecure else "mtls")
    assert {c.role for c in kids} == {"sim", "ground", "agent", "profiler"}
    for c in kids:
        sub = c.argv.index("deploy.cli") + 2  # the process's own flags
        args, _ = _parser().parse_known_args(c.argv[sub:] + flags)
        settings, sec = apply_security(settings_from_args(args, m.network.mode), m,
                                       _role(c.role, c.vehicle_id), args.keys, args.insecure,
                                       log=lambda _s: None)
        assert sec == security
        _off(build_config(settings.with_endpoints(listen=["tcp/127.0.0.1:7999"])), c.name)
    if keys_dir is not None:
        for role in fleet_role_names(m):
            _off(zenoh.Config.from_file(str(keys_dir / f"{role}.json5")), f"{role}.json5",
                 built=False)


def test_defaults_and_bundled_missions_keep_them_off(tmp_path: Path) -> None:
    """The library defaults, a secured copy and every bundled mission's network section."""
    _off(build_config(ZenohSettings()), "ZenohSettings()")
    m = load_mission(MISSIONS / "triangle3.yaml")
    ks = make_key_set(m, tmp_path / "keys")
    cfg = ks.path / f"{GROUND}.json5"
    _off(build_config(ZenohSettings(listen=("tcp/127.0.0.1:7001",)).secured(str(cfg))),
         "secured")
    for f in sorted(MISSIONS.glob("*.yaml")):
        assert load_mission(f).network.multicast_scouting is False, f.name
    # opting in is explicit, and only multicast: SHM has no switch at all
    assert json.loads(build_config(ZenohSettings(multicast_scouting=True)).get_json(
        "scouting/multicast/enabled")) is True


def test_a_lossy_radios_lease_raises_zenohs_limits_and_tls_sessions_still_open(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    """A lease over 5 s (``--lease-ms`` of a lossy radio) raises Zenoh's stall limit to the
    lease and its handshake limits to twice the lease, on the TLS listeners of the key
    set's config too (``radio_limits``); a default lease leaves Zenoh's defaults. A ground
    and a vehicle so configured still open a mutual-TLS session and carry data."""
    m = load_mission(MISSIONS / "triangle3.yaml")
    keys = make_key_set(m, tmp_path / "keys").path
    lease = (("transport/link/tx/lease", "10000"),)
    pg, pv = free_port(), free_port()
    ground = ZenohSettings(listen=(f"tcp/127.0.0.1:{pg}",), cfg=lease).secured(
        str(keys / f"{GROUND}.json5"))
    vehicle = ZenohSettings(connect=(f"tcp/127.0.0.1:{pg}",), listen=(f"tcp/127.0.0.1:{pv}",),
                            cfg=lease).secured(str(keys / f"{vehicle_role(0)}.json5"))

    def got(conf: zenoh.Config, key: str) -> object:
        return json.loads(conf.get_json(key))

    conf = build_config(ground)
    assert got(conf, "listen/endpoints") == [f"tls/127.0.0.1:{pg}#tls_handshake_timeout_ms=20000"]
    assert got(conf, "transport/unicast/open_timeout") == 20000
    assert got(conf, "transport/unicast/accept_timeout") == 20000
    assert got(conf, "transport/link/tx/queue/congestion_control/block/wait_before_close") \
        == 10_000_000  # µs
    # the key set's own listeners, when none is given, get the limit too
    by_file = build_config(ZenohSettings(cfg=lease).secured(str(keys / f"{GROUND}.json5")))
    eps = got(by_file, "listen/endpoints")
    assert eps and all("#tls_handshake_timeout_ms=20000" in e for e in eps), eps
    assert radio_limits(2000) == {} and radio_limits(30_000)["handshake"] == 60_000
    default = build_config(ZenohSettings(listen=("tls/127.0.0.1:7001",)))
    assert got(default, "listen/endpoints") == ["tls/127.0.0.1:7001"]
    assert got(default, "transport/unicast/open_timeout") == 10000
    assert got(default, "transport/link/tx/queue/congestion_control/block/wait_before_close") \
        == 5_000_000
    k = FleetKeys.for_fleet(m.fleet)
    seen: list[bytes] = []
    with open_session(ground) as sg, open_session(vehicle) as sv:
        sv.declare_subscriber(k.ground_status, lambda s: seen.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 20
        while not seen and time.monotonic() < deadline:
            sg.put(k.ground_status, b"gs")
            time.sleep(0.1)
    assert seen and seen[0] == b"gs"
