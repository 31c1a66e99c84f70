"""``swarmsight deploy MISSION --out DIR [--hosts FILE]``: one installation bundle per host.

``DIR/<host>/`` holds everything that host needs, with every path pointing at its
installation folder (``--install-dir``, default ``/opt/swarmsight/<host>``):

- ``mission.yaml`` and ``hosts.yaml`` (the mission and the host map, ``deploy.hosts``);
- ``keys/``: the fleet CA certificate and, for each process of the host, its certificate,
  private key (0600) and complete Zenoh config (mutual TLS, its access control, its
  endpoints) — taken from ``--keys DIR`` (a key set made with the same host map) or from a
  fresh key set whose CA key is discarded (none with ``--insecure``);
- ``units/swarmsight-<process>.service``: a systemd unit per process — ``router``, ``sim``,
  ``ground``, ``profiler``, ``agent-<id>`` (the agent with ``--mavlink``, the URL of the
  local PX4: the mission's, e.g. ``udpin://0.0.0.0:14540`` where PX4 sends on the companion
  computer, or ``serial:///dev/ttyACM0:921600``) — ordered after the network and the
  host's router; ``commands.json``: the same command lines in start order;
- ``sysctl.d/90-swarmsight-radio.conf``: the TCP settings of a host on a lossy radio
  (``deploy.netns.RADIO_SYSCTLS``, what the campaign's impaired fabrics run; each line
  ``-``-prefixed, so a kernel without one of them skips it);
- ``README.md``: installation and the fleet's start-up order (router, simulator, ground,
  profiler, then the vehicles).

Copying ``DIR/<host>/`` to the install folder of that host and enabling its units is the
whole installation. :func:`check_unit` parses a unit (sections, keys, an absolute
``ExecStart``); tests also run ``systemd-analyze verify`` where it exists.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from deploy.hosts import (
    GROUND,
    PROFILER,
    ROUTER,
    SIM,
    VEHICLE_PREFIX,
    HostMap,
    HostMapError,
    host_map_for,
)
from deploy.keys import make_key_set
from deploy.netns import RADIO_SYSCTLS
from protocol.mission import EXIT_BAD_MISSION, Mission, load_mission_or_report
from protocol.security import CA_CERT, SecurityError, fleet_roles, load_profile, process_config

#: start order of the processes of a fleet (across hosts and on one host)
START_ORDER = (ROUTER, SIM, GROUND, PROFILER)
DEFAULT_INSTALL = "/opt/swarmsight/{host}"


def _rank(process: str) -> tuple[int, int]:
    if process in START_ORDER:
        return START_ORDER.index(process), 0
    return len(START_ORDER), int(process[len(VEHICLE_PREFIX):])


def unit_name(process: str) -> str:
    """``vehicle-3`` -> ``swarmsight-agent-3``; others ``swarmsight-<process>``."""
    if process.startswith(VEHICLE_PREFIX):
        return f"swarmsight-agent-{process[len(VEHICLE_PREFIX):]}"
    return f"swarmsight-{process}"


@dataclass(frozen=True)
class HostBundle:
    """One host's bundle: its folder, processes (start order) and command lines."""

    host: str
    path: Path
    processes: tuple[str, ...]
    commands: dict[str, list[str]]


def process_command(mission: Mission, hm: HostMap, process: str, inst: Path,
                    python: str, secure: bool) -> list[str]:
    """The command line of ``process`` installed at ``inst`` (host map endpoints, the
    mission's MAVLink URL for an agent, ``--keys inst/keys`` or ``--insecure``)."""
    mf = str(inst / "mission.yaml")
    base = [python, "-m", "deploy.cli"]
    if process == ROUTER:
        cmd = [*base, "router", "--mission", mf, "--hosts", str(inst / "hosts.yaml")]
    elif process == SIM:
        cmd = [*base, "sim", "--mission", mf, "--out", str(inst / "run")]
    elif process == GROUND:
        cmd = [*base, "ground", "--mission", mf, "--out", str(inst / "run")]
    elif process == PROFILER:
        cmd = [*base, "bandwidth", "--mission", mf, "--json", str(inst / "run" /
                                                                   "bandwidth.json"),
               "--quiet"]
    else:
        vid = int(process[len(VEHICLE_PREFIX):])
        cmd = [*base, "agent", "--mission", mf, "--vehicle-id", str(vid),
               "--mavlink", mission.vehicle(vid).mavlink, "--out", str(inst / "run")]
    cmd += ["--mode", hm.mode_of(process)]
    if hm.listens(process):
        cmd += ["--listen", hm.endpoint(mission, process)]
    for e in hm.connect_of(mission, process):
        cmd += ["--connect", e]
    return cmd + (["--keys", str(inst / "keys")] if secure else ["--insecure"])


def unit_text(mission: Mission, hm: HostMap, process: str, inst: Path, cmd: Sequence[str]
              ) -> str:
    """The systemd unit of ``process`` (``Restart=on-failure``; SIGINT asks a process to
    finish and write its records; after the network and the host's router)."""
    host = hm.host_of(process)
    after = ["network-online.target"]
    if process != ROUTER and host is not None and ROUTER in host.runs:
        after.append(f"{unit_name(ROUTER)}.service")
    if process.startswith(VEHICLE_PREFIX) or process in (GROUND, PROFILER):
        if host is not None and SIM in host.runs:
            after.append(f"{unit_name(SIM)}.service")
    return "\n".join([
        "[Unit]",
        f"Description=swarmsight {process} of fleet {mission.fleet} (mission {mission.name})",
        "Wants=network-online.target",
        f"After={' '.join(after)}",
        "",
        "[Service]",
        "Type=simple",
        f"WorkingDirectory={inst}",
        "Environment=PYTHONUNBUFFERED=1 MPLBACKEND=Agg",
        f"ExecStart={shlex.join(cmd)}",
        "KillSignal=SIGINT",
        "TimeoutStopSec=20",
        "Restart=on-failure",
        "RestartSec=3",
        "",
        "[Install]",
        "WantedBy=multi-user.target",
        "",
    ])


def check_unit(text: str) -> dict[str, dict[str, str]]:
    """Parse a unit file: ``{section: {key: value}}``. ValueError unless it has
    ``[Unit]``, ``[Service]`` with an absolute ``ExecStart`` and ``[Install]``."""
    out: dict[str, dict[str, str]] = {}
    sec = None
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            sec = line[1:-1]
            out.setdefault(sec, {})
            continue
        if sec is None or "=" not in line:
            raise ValueError(f"line {n}: {raw!r} is neither a section nor KEY=VALUE")
        k, v = line.split("=", 1)
        out[sec][k.strip()] = v.strip()
    for sec in ("Unit", "Service", "Install"):
        if sec not in out:
            raise ValueError(f"no [{sec}] section")
    exe = out["Service"].get("ExecStart", "")
    if not exe or not shlex.split(exe)[0].startswith("/"):
        raise ValueError(f"ExecStart must start with an absolute path, got {exe!r}")
    return out


RADIO_CONF = "90-swarmsight-radio.conf"


def radio_conf_text() -> str:
    """``/etc/sysctl.d/`` lines of :data:`deploy.netns.RADIO_SYSCTLS` (``-``: a key the
    kernel lacks is skipped, ``tcp_rto_max_ms`` needs Linux 6.15)."""
    return "".join(["# swarmsight: TCP on a lossy radio (linear retransmission timeouts, "
                    "none above 1 s)\n"] + [f"-{k} = {v}\n" for k, v in RADIO_SYSCTLS.items()])


def _readme(mission: Mission, hm: HostMap, host: str, procs: Sequence[str], inst: Path
            ) -> str:
    order = [p for p in sorted(hm.processes(), key=_rank)]
    lines = [f"# swarmsight: host `{host}` of fleet `{mission.fleet}` (mission "
             f"`{mission.name}`)", "",
             f"Runs: {', '.join(procs)}. Topology: {hm.topology}.", "",
             "## Install", "", "```",
             f"sudo mkdir -p {inst} && sudo cp -r ./* {inst}/",
             f"sudo chmod 700 {inst}/keys && sudo chmod 600 {inst}/keys/*.key",
             f"sudo cp {inst}/units/*.service /etc/systemd/system/",
             "sudo systemctl daemon-reload",
             *(f"sudo systemctl enable --now {unit_name(p)}.service" for p in procs),
             "```", "",
             "On a lossy radio also install its TCP settings (linear retransmission "
             "timeouts at most 1 s apart, so a lost segment stalls a link for seconds, "
             "not the tens of seconds that close Zenoh sessions):", "", "```",
             f"sudo cp {inst}/sysctl.d/{RADIO_CONF} /etc/sysctl.d/ && sudo sysctl --system",
             "```", "",
             "swarmsight must be installed for the interpreter the units name "
             "(`ExecStart`); `commands.json` has the same command lines to run by hand.", "",
             "## Start-up order of the fleet", ""]
    for k, p in enumerate(order, 1):
        h = hm.host_of(p)
        lines.append(f"{k}. `{p}` on `{h.name if h else '?'}`"
                     + (" (this host)" if p in procs else ""))
    lines += ["", "The router (if any) first, then the simulator (if any), the ground "
              "station, the profiler, and the vehicles; a process started early waits and "
              "reconnects (Zenoh retries its endpoints), so the order saves time, it is not "
              "required for correctness. Stop with `systemctl stop` (SIGINT: every process "
              "finishes and writes its records).", ""]
    return "\n".join(lines)


def write_bundles(mission: Mission, hm: HostMap, out: Path, *, keys: Path | None = None,
                  insecure: bool = False, install_dir: str = DEFAULT_INSTALL,
                  python: str = "/usr/bin/python3") -> list[HostBundle]:
    """Write ``out/<host>/`` for every host of ``hm`` (module docstring); returns them.
    ``install_dir``: the install folder, ``{host}`` replaced by the host name."""
    hm = hm.check(mission)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    specs = fleet_roles(mission)
    tmp = None
    if not insecure and keys is None:
        tmp = Path(tempfile.mkdtemp(prefix="ssg-keys-"))
        keys = make_key_set(mission, tmp / "keys", host_map=hm).path
    bundles = []
    try:
        for h in hm.hosts:
            d = out / h.name
            if d.exists():
                shutil.rmtree(d)
            (d / "units").mkdir(parents=True)
            (d / "sysctl.d").mkdir()
            (d / "sysctl.d" / RADIO_CONF).write_text(radio_conf_text())
            inst = Path(install_dir.format(host=h.name))
            (d / "mission.yaml").write_text(yaml.safe_dump(mission.to_dict(), sort_keys=False))
            (d / "hosts.yaml").write_text(hm.to_yaml())
            procs = tuple(sorted(h.runs, key=_rank))
            if keys is not None:
                kd = d / "keys"
                kd.mkdir()
                os.chmod(kd, 0o700)
                shutil.copy(keys / CA_CERT, kd / CA_CERT)
                for p in procs:
                    prof = load_profile(keys, p, mission.fleet)
                    shutil.copy(prof.cert, kd / f"{p}.pem")
                    fd = os.open(kd / f"{p}.key", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                    with os.fdopen(fd, "wb") as fh:
                        fh.write(prof.key.read_bytes())
                    ik = inst / "keys"
                    conf = process_config(
                        p, specs, ik / CA_CERT, ik / f"{p}.pem", ik / f"{p}.key",
                        [hm.endpoint(mission, p)] if hm.listens(p) else [],
                        hm.connect_of(mission, p), hm.mode_of(p), hm.topology)
                    (kd / f"{p}.json5").write_text(json.dumps(conf, indent=2) + "\n")
                (kd / "fleet.json").write_text(json.dumps({
                    "fleet": mission.fleet, "mission": mission.name, "roles": list(procs),
                    "topology": hm.topology}, indent=2) + "\n")
            commands = {}
            for p in procs:
                cmd = process_command(mission, hm, p, inst, python, keys is not None)
                commands[p] = cmd
                (d / "units" / f"{unit_name(p)}.service").write_text(
                    unit_text(mission, hm, p, inst, cmd))
            (d / "commands.json").write_text(json.dumps(
                {"order": list(procs), "commands": commands}, indent=2) + "\n")
            (d / "README.md").write_text(_readme(mission, hm, h.name, procs, inst))
            bundles.append(HostBundle(h.name, d, procs, commands))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return bundles


def main(argv: list[str] | None = None) -> int:
    """``swarmsight deploy MISSION --out DIR [--hosts FILE] [--keys DIR | --insecure]``."""
    ap = argparse.ArgumentParser(prog="swarmsight deploy", description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", help="mission file or bundled mission name")
    ap.add_argument("--out", type=Path, required=True, help="folder for the bundles")
    ap.add_argument("--hosts", default=None, metavar="FILE",
                    help="host map (deploy.hosts; default: everything on one host)")
    ap.add_argument("--keys", type=Path, default=None, metavar="DIR",
                    help="key set made with `swarmsight keys MISSION --hosts FILE` "
                         "(default: a fresh one, CA key discarded)")
    ap.add_argument("--insecure", action="store_true", help="bundles without certificates")
    ap.add_argument("--install-dir", default=DEFAULT_INSTALL, metavar="PATH",
                    help=f"install folder on each host, {{host}} = host name "
                         f"(default {DEFAULT_INSTALL})")
    ap.add_argument("--python", default="/usr/bin/python3", metavar="EXE",
                    help="interpreter with swarmsight installed, absolute (units' ExecStart)")
    args = ap.parse_args(argv)
    mission = load_mission_or_report(args.mission, "swarmsight deploy")
    if mission is None:
        return EXIT_BAD_MISSION
    if not args.python.startswith("/"):
        print("swarmsight deploy: --python must be an absolute path", file=sys.stderr)
        return 2
    try:
        hm = host_map_for(mission, args.hosts)
        bundles = write_bundles(mission, hm, args.out, keys=args.keys, insecure=args.insecure,
                                install_dir=args.install_dir, python=args.python)
    except (HostMapError, SecurityError) as exc:
        print(f"swarmsight deploy: {exc}", file=sys.stderr)
        return EXIT_BAD_MISSION
    for b in bundles:
        print(f"swarmsight deploy: {b.path}/ — {', '.join(b.processes)}")
    print("swarmsight deploy: start order: router, sim, ground, profiler, vehicles "
          "(each bundle's README.md)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
