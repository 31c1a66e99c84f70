"""``swarmsight deploy`` (issue 13): one bundle per host of a host map — round trip of the
files (host map, mission, keys with install paths, units that parse and pass
``systemd-analyze verify`` where it exists), and the bundles' own commands started inside
network namespaces bring the fleet up (the ground hears every vehicle through the
router)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from deploy.bundle import RADIO_CONF, check_unit, unit_name, write_bundles
from deploy.hosts import HostMapError, load_host_map, parse_host_map, spread_host_map
from deploy.multihost import sim_address
from deploy.netns import RADIO_SYSCTLS, Fabric, clean_stale, netns_unavailable
from protocol.mission import load_mission, parse_mission
from protocol.security import load_profile

ROOT = Path(__file__).resolve().parents[2]


def test_bundle_round_trip(tmp_path: Path) -> None:
    m = load_mission("triangle3")
    hm = spread_host_map(m, "router", subnet="192.168.50.0/24").check(m)
    bundles = write_bundles(m, hm, tmp_path / "out", python=sys.executable,
                            install_dir=str(tmp_path / "inst" / "{host}"))
    assert [b.host for b in bundles] == ["base", "uav0", "uav1", "uav2"]
    base = bundles[0]
    assert base.processes == ("router", "sim", "ground", "profiler")
    for b in bundles:
        d = b.path
        assert load_host_map(d / "hosts.yaml", m) == hm.model_copy(
            update={"source": str(d / "hosts.yaml")})
        assert parse_mission(yaml.safe_load((d / "mission.yaml").read_text())).to_dict() \
            == m.to_dict()
        cmds = json.loads((d / "commands.json").read_text())
        assert cmds["order"] == list(b.processes)
        # the lossy radio's TCP settings, as sysctl.d lines the README installs
        conf_lines = (d / "sysctl.d" / RADIO_CONF).read_text().splitlines()
        assert {ln.lstrip("-").split(" = ")[0]: ln.split(" = ")[1] for ln in conf_lines
                if not ln.startswith("#")} == RADIO_SYSCTLS
        assert f"sysctl.d/{RADIO_CONF} /etc/sysctl.d/" in (d / "README.md").read_text()
        for p in b.processes:
            unit = check_unit((d / "units" / f"{unit_name(p)}.service").read_text())
            assert unit["Service"]["KillSignal"] == "SIGINT"
            assert (d / "keys" / f"{p}.key").stat().st_mode & 0o077 == 0
            conf = json.loads((d / "keys" / f"{p}.json5").read_text())
            inst = tmp_path / "inst" / b.host / "keys"
            assert conf["transport"]["link"]["tls"]["root_ca_certificate"] == \
                str(inst / "ca.pem")
            if p == "router":
                assert conf["mode"] == "router"
                assert conf["listen"]["endpoints"] == ["tls/192.168.50.1:7553"]
            else:
                assert conf["mode"] == "client"
                assert conf["connect"]["endpoints"] == ["tls/192.168.50.1:7553"]
                assert [s["id"] for s in conf["access_control"]["subjects"]] == ["router"]
        # a vehicle's bundle holds only its own private key
        if b.host.startswith("uav"):
            assert sorted(x.name for x in (d / "keys").glob("*.key")) == \
                [f"vehicle-{b.host[3:]}.key"]
    agent = json.loads((tmp_path / "out" / "uav1" / "commands.json").read_text())
    cmd = agent["commands"]["vehicle-1"]
    assert cmd[cmd.index("--mavlink") + 1] == "udpin://0.0.0.0:14541"  # the local PX4
    if shutil.which("systemd-analyze"):
        units = sorted((tmp_path / "out").glob("*/units/*.service"))
        for b in bundles:
            (tmp_path / "inst" / b.host).mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["systemd-analyze", "verify", *map(str, units)],
                           capture_output=True, text=True)
        bad = [ln for ln in (r.stdout + r.stderr).splitlines()
               if "swarmsight-" in ln and ".service" in ln]
        assert not bad, r.stdout + r.stderr


def test_host_map_errors_name_the_problem() -> None:
    m = load_mission("triangle3")
    with pytest.raises(HostMapError, match="no host runs vehicle-2"):
        parse_host_map({"hosts": [{"name": "a", "address": "10.0.0.1",
                                   "runs": ["ground", "vehicle-0", "vehicle-1"]}]}).check(m)
    with pytest.raises(HostMapError, match="more than one host"):
        parse_host_map({"hosts": [{"name": "a", "address": "x", "runs": ["ground"]},
                                  {"name": "b", "address": "y", "runs": ["ground"]}]})
    with pytest.raises(HostMapError, match="needs a host that runs the router"):
        parse_host_map({"topology": "router", "hosts": [
            {"name": "a", "address": "x", "runs": ["ground", "vehicle-0", "vehicle-1",
                                                   "vehicle-2"]}]}).check(m)
    with pytest.raises(HostMapError, match="unknown process"):
        parse_host_map({"hosts": [{"name": "a", "address": "x", "runs": ["gcs"]}]})


def test_bundled_host_map_fits_its_mission() -> None:
    m = load_mission("triangle3")
    hm = load_host_map("triangle3-hosts", m)
    assert hm.topology == "router" and len(hm.hosts) == 4


REASON = netns_unavailable()


@pytest.mark.slow
@pytest.mark.skipif(REASON is not None, reason=f"no network namespaces: {REASON}")
def test_bundle_commands_start_the_fleet_in_namespaces(tmp_path: Path) -> None:
    clean_stale()
    m = load_mission("triangle3")
    hm = spread_host_map(m, "router", subnet="10.213.8.0/24").check(m)
    # simulated autopilots: each agent sends MAVLink to the simulator's sim-network address
    d = m.to_dict()
    for v in d["vehicles"]:
        v["mavlink"] = f"udpout://{sim_address(hm)}:{14540 + v['id'] + 600}"
    m = parse_mission(d)
    out = tmp_path / "bundles"
    bundles = write_bundles(m, hm, out, python=sys.executable,
                            install_dir=str(out / "{host}"))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen[bytes]] = []
    with Fabric([(h.name, h.address) for h in hm.hosts], prefix_len=hm.prefix_len) as fab:
        try:
            logs = {}
            for b in bundles:  # the router host first, then the vehicles (README order)
                for p in b.processes:
                    cmd = json.loads((b.path / "commands.json").read_text())["commands"][p]
                    if p == "ground":
                        cmd += ["--no-auto-start", "--quiet"]
                    logs[p] = b.path / f"{p}.log"
                    fh = open(logs[p], "wb")  # noqa: SIM115
                    procs.append(subprocess.Popen([*fab.exec_prefix(b.host), *cmd],
                                                  stdout=fh, stderr=subprocess.STDOUT,
                                                  env=env, cwd=str(b.path),
                                                  start_new_session=True))
                    fh.close()
            for p in ("vehicle-0", "vehicle-1", "vehicle-2"):
                load_profile(out / f"uav{p[-1]}" / "keys", p, m.fleet)
            deadline = time.monotonic() + 240
            want = [f"vehicle {i} alive" for i in range(3)]
            while True:
                text = logs["ground"].read_text(errors="replace")
                agents_up = all("autopilot connected" in logs[f"vehicle-{i}"].read_text(
                    errors="replace") for i in range(3))
                if all(w in text for w in want) and agents_up:
                    break
                dead = [p for p in procs if p.poll() is not None]
                assert not dead, {k: v.read_text()[-800:] for k, v in logs.items()}
                assert time.monotonic() < deadline, {k: v.read_text()[-800:]
                                                     for k, v in logs.items()}
                time.sleep(0.5)
        finally:
            for p in reversed(procs):
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGINT)
            for p in procs:
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
