"""``swarmsight launch MISSION``: the simulator, ground station, one agent per vehicle and the
bandwidth profiler, each a separate process; ``swarmsight demo`` launches ``triangle3``.

Every child is a plain subprocess (``python -m deploy.cli <command> ...``; never a fork of
a process holding a Zenoh session) in its own session/process group, with stdout+stderr in
``DIR/logs/<name>.log``. The launcher writes the effective mission to ``DIR/mission.yaml``
(speed factor and test options applied) so every child reads the same file, gives each
Zenoh peer its own loopback endpoint and the full list of the others (a full mesh with
multicast scouting off), shows the ground station's progress lines, and on Ctrl-C, on
failure or at the end stops every child (SIGTERM to its group, SIGKILL after a grace period).
At the end it writes ``DIR/report.json`` and plots (``deploy.report``); the exit code is 0
only if the mission succeeded (ground saw convergence, report confirms it, no collision).

Secure by default (``deploy.keys.launch_security``): every child gets ``--keys DIR`` (the
``--keys`` key set, else the mission's ``security.keys``, else a fresh set made in
``DIR/keys``) and so runs mutual TLS with its own access control; ``--insecure`` runs plain
TCP and says so in the log and the report. ``DIR/processes.json`` records every child's
exit and whether it died, so the report of a run in which a process died marks it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any

import psutil
import yaml

from deploy.faults import LEASE_MS, FaultInjector, FaultSpec, lease_flags, parse_fault
from deploy.hosts import (
    Host,
    HostMap,
    HostMapError,
    default_host_map,
    host_map_for,
    spread_host_map,
)
from deploy.keys import launch_security
from deploy.multihost import HostRun, dial_order, loopback_map
from deploy.multihost import zenoh_flags as host_zenoh_flags
from deploy.netns import NetnsError, clean_stale, netns_unavailable
from deploy.progress import Progress
from deploy.recording import DEFAULT_DASHBOARD_PORT, record_run
from deploy.report import write_report
from protocol.mission import EXIT_BAD_MISSION, Mission, MissionError, load_mission, parse_mission
from protocol.security import SecurityError
from sim_bridge.frames import arbitrary_settings, parse_clock_step

#: --arbitrary-frames: spawn heading spread (+- deg) when any camera looks forward
FORWARD_SPAWN_SPREAD_DEG = 30.0


@dataclass
class Child:
    """One launched process."""

    name: str
    argv: list[str]
    role: str  # sim | ground | agent | profiler
    vehicle_id: int | None = None
    proc: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None
    expected_exit: bool = False  # killed on purpose (fault injection)
    started_s: float = 0.0
    died: bool = False  # exited on its own while the run went on


@dataclass
class LaunchOptions:
    """What the launcher was asked to do (CLI flags, also used by bench/missions.py)."""

    mission: str = "triangle3"
    out: Path = field(default_factory=lambda: Path("runs") / time.strftime("%Y%m%d-%H%M%S"))
    speed: float | None = None
    headless: bool = False
    timeout_s: float | None = None
    kill_agent: int | None = None  # kill -9 this agent ...
    kill_at_s: float = 40.0  # ... this many seconds after the formation phase started
    drop_features: float = 0.0  # receive-side message loss on every feature stream
    drift: bool = False  # simulated vehicles report drifting, offset horizontal positions
    profiler: bool = True
    quiet: bool = False
    port_offset: int = 0  # shift every Zenoh and MAVLink port (several swarms on one host)
    agent_args: tuple[str, ...] = ()
    keys: Path | None = None  # key set (swarmsight keys); None: the mission's, else fresh
    insecure: bool = False  # plain TCP, no certificates, no access control
    dashboard: bool = True  # the ground serves the browser dashboard on 127.0.0.1 ...
    dashboard_port: int | None = None  # ... on this port (None: 8600 + port_offset)
    foxglove_port: int | None = None  # the ground serves live Foxglove channels (None: off)
    record: bool = True  # write DIR/run.mcap at the end (deploy.recording)
    faults: tuple[FaultSpec, ...] = ()  # --fault KIND[:TARGET]@AT_S[+FOR_S] (deploy.faults)
    # across hosts (issue 13; deploy.hosts, deploy.multihost, deploy.netns)
    hosts: str | None = None  # host map file (None: one host, or one per vehicle w/ netns)
    topology: str = "mesh"  # mesh | router, for the derived host map of --netns
    netns: bool = False  # every host in its own network namespace
    partition: int | None = None  # fault: this vehicle's radio link down ...
    partition_at_s: float = 10.0  # ... this many simulated s after formation started ...
    partition_for_s: float = 10.0  # ... for this many simulated s
    link_loss: float = 0.0  # loss probability on every radio link (needs netns)
    link_delay_ms: float = 0.0  # one-way delay on every radio link (needs netns)
    #: Zenoh link lease of every process (ms): a process that stops running loses its
    #: liveliness token this long after; a lossy radio needs more than its longest stall
    lease_ms: int = LEASE_MS
    # issue 19: arbitrary local frames, spawn headings and vehicle clocks drawn from seed
    arbitrary_frames: bool = False
    seed: int | None = None  # the run's seed (None: drawn at launch, recorded)
    clock_steps: tuple[str, ...] = ()  # fault: "ID:AT_S:STEP_S" vehicle clock steps

    def dashboard_url(self) -> str | None:
        """The dashboard's URL (None when it is off)."""
        if not self.dashboard:
            return None
        return f"http://127.0.0.1:{self.ground_view_args()[1]}/"

    def ground_view_args(self) -> list[str]:
        """The ground's ``--dashboard PORT`` / ``--foxglove PORT`` flags."""
        out = []
        if self.dashboard:
            port = self.dashboard_port
            out += ["--dashboard", str(DEFAULT_DASHBOARD_PORT + self.port_offset
                                       if port is None else port)]
        if self.foxglove_port is not None:
            out += ["--foxglove", str(self.foxglove_port)]
        return out


def effective_mission(opts: LaunchOptions) -> Mission:
    """The mission file with the launcher's overrides applied."""
    m = load_mission(opts.mission)
    d = m.to_dict()
    if opts.speed is not None:
        d["sim"]["speed_factor"] = float(opts.speed)
    if opts.drift:
        d["sim"]["position_drift_mps"] = 0.5
        d["sim"]["position_offset_m"] = [250.0, -130.0]
    if opts.arbitrary_frames:
        # forward cameras see each other only while they look roughly the same way: their
        # spawn headings spread +-30 deg (downward cameras: anywhere on the circle)
        down = all(v.camera.effective_pitch_deg >= 60.0 for v in m.vehicles)
        d["sim"].update(arbitrary_settings(len(d["vehicles"]), opts.seed or 0,
                                           180.0 if down else FORWARD_SPAWN_SPREAD_DEG))
    if opts.clock_steps:
        try:
            steps = [parse_clock_step(s) for s in opts.clock_steps]
        except ValueError as exc:
            raise MissionError(str(exc)) from None
        d["sim"]["faults"] = [*d["sim"]["faults"], *steps]
    if opts.port_offset:
        off = int(opts.port_offset)
        host, port = d["network"]["listen_base"].rsplit(":", 1)
        d["network"]["listen_base"] = f"{host}:{int(port) + off}"
        d["sim"]["mavlink_port_base"] = int(d["sim"]["mavlink_port_base"]) + off
        if d["sim"]["gcs_mavlink"]:  # the GCS port moves with the others (issue 17)
            gcs_host, gcs_port = d["sim"]["gcs_mavlink"].rsplit(":", 1)
            d["sim"]["gcs_mavlink"] = f"{gcs_host}:{int(gcs_port) + off}"
        for v in d["vehicles"]:
            scheme_host, vport = v["mavlink"].rsplit(":", 1)
            if v["mavlink"].startswith(("udpin://", "udpout://", "tcpin://", "tcpout://")):
                v["mavlink"] = f"{scheme_host}:{int(vport) + off}"
    return parse_mission(d, source=m.source)


def _endpoints(m: Mission) -> dict[str, str]:
    net = m.network
    eps = {f"agent{v.id}": net.vehicle_endpoint(v.id) for v in m.vehicles}
    eps["ground"] = net.ground_endpoint
    eps["profiler"] = net.profiler_endpoint
    eps["sim"] = net.sim_endpoint
    return eps


def zenoh_flags(m: Mission, name: str, names: list[str]) -> list[str]:
    """``--mode/--listen/--connect`` flags of process ``name`` in a full mesh of ``names``
    (in start order). Each pair is dialled once (``deploy.multihost.dial_order``: by the
    process started earlier, the simulator by everyone): two sessions per pair (each end
    dialling the other) would each pay the TLS handshake and the declarations on the
    vehicle links (measured: ~5 KB in the first second of a pair's link instead of ~3 KB,
    `bench/wire.py --mission`)."""
    eps = _endpoints(m)
    flags = ["--mode", m.network.mode, "--listen", eps[name]]
    for other in dial_order(name, names):
        flags += ["--connect", eps[other]]
    for e in m.network.connect:
        flags += ["--connect", e]
    return flags


def plan(m: Mission, opts: LaunchOptions, mission_file: Path, out: Path,
         hosts: HostRun | None = None) -> list[Child]:
    """The processes to start, in start order (``hosts``: spread over a host map)."""
    py = [sys.executable, "-m", "deploy.cli"]
    names = ["sim"] + (["profiler"] if opts.profiler else []) + ["ground"] + \
        [f"agent{v.id}" for v in m.vehicles]  # the start order
    mf = str(mission_file)
    kids = []

    def flags_of(m: Mission, name: str, names: list[str]) -> list[str]:
        return zenoh_flags(m, name, names) + lease_flags(opts.lease_ms)  # every child

    if hosts is not None:
        hm = hosts.host_map
        if hm.topology == "router":
            names.append("router")
            kids.append(Child("router", [*py, "router", "--mission", mf, "--interval", "0",
                                         *host_zenoh_flags(m, hm, "router", names,
                                                           hosts.netns)], "router"))

        def flags_of(m: Mission, name: str, names: list[str]) -> list[str]:
            return host_zenoh_flags(m, hm, name, names, hosts.netns) + \
                lease_flags(opts.lease_ms)
    kids += [Child("sim", [*py, "sim", "--mission", mf, "--out", str(out),
                         *flags_of(m, "sim", names)], "sim")]
    if opts.profiler:
        kids.append(Child("profiler", [*py, "bandwidth", "--mission", mf,
                                       "--json", str(out / "bandwidth.json"),
                                       "--png", str(out / "bandwidth_links.png"), "--quiet",
                                       *flags_of(m, "profiler", names)], "profiler"))
    # a healed partition resumes the formation (issue 13), and so does a vehicle whose
    # session a lossy radio dropped and reopened within the failsafe time
    rejoin = ["--rejoin", str(m.flight.ground_lost_land_s)] if (
        opts.partition is not None or opts.link_loss > 0) else []
    kids.append(Child("ground", [*py, "ground", "--mission", mf, "--out", str(out),
                                 *opts.ground_view_args(), *rejoin,
                                 *flags_of(m, "ground", names)], "ground"))
    for v in m.vehicles:
        extra = list(opts.agent_args)
        if opts.drop_features > 0:
            extra += ["--drop-features", str(opts.drop_features)]
        kids.append(Child(f"agent{v.id}", [*py, "agent", "--mission", mf, "--vehicle-id",
                                           str(v.id), "--out", str(out), *extra,
                                           *flags_of(m, f"agent{v.id}", names)],
                          "agent", v.id))
    return kids


#: the hosts of a launcher before ``run`` has read its mission
PLACEHOLDER_HOSTS = HostMap(hosts=(Host(name="local", address="127.0.0.1", runs=("ground",)),))


class Launcher:
    """Starts, watches and stops the children of one run."""

    def __init__(self, opts: LaunchOptions) -> None:
        self.opts = opts
        self.out = Path(opts.out)
        self.logs = self.out / "logs"
        self.children: list[Child] = []
        self.t0 = time.monotonic()
        self._stopping = False
        self.failure = ""
        #: latest CPU seconds per child name: ``{"self": s, "children": s}`` (psutil)
        self.cpu_s: dict[str, dict[str, float]] = {}
        self.progress = Progress(self.out)
        self.security = "insecure"  # mtls | insecure (set by run)
        self.faults: FaultInjector | None = None  # --fault (deploy.faults)
        self.hosts = HostRun(PLACEHOLDER_HOSTS)  # set by run

    def say(self, text: str) -> None:
        """Print a progress line (unless quiet)."""
        if not self.opts.quiet:
            self.progress.say(f"[launch {time.monotonic() - self.t0:7.1f}s] {text}")

    # ---------------------------------------------------------------- processes
    def start(self, child: Child) -> None:
        """Start ``child`` in its own session, output to ``DIR/logs/<name>.log``."""
        child.log_path = self.logs / f"{child.name}.log"
        fh = open(child.log_path, "wb")  # noqa: SIM115 (kept by the child)
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env.setdefault("MPLBACKEND", "Agg")
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                    else "")
        child.proc = subprocess.Popen(child.argv, stdout=fh, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, env=env,
                                      start_new_session=True, cwd=root,
                                      preexec_fn=_default_signals)
        fh.close()
        child.started_s = time.monotonic()
        self.say(f"started {child.name} (pid {child.proc.pid})")

    def signal_child(self, child: Child, sig: int) -> None:
        """Send ``sig`` to the process group of ``child`` (if it still runs)."""
        if child.proc is None or child.proc.poll() is not None:
            return
        try:
            os.killpg(child.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop_all(self, grace_s: float = 8.0, order: tuple[str, ...] = ("agent", "ground",
                                                                       "profiler", "sim",
                                                                       "router")
                 ) -> None:
        """SIGINT every child (agents first, the simulator last so its record is
        complete; every child treats SIGINT as "finish and write your records"), SIGTERM
        after ``grace_s``, SIGKILL after another 3 s."""
        self._stopping = True
        for role in order:
            group = [c for c in self.children if c.role == role]
            for c in group:
                self.signal_child(c, signal.SIGINT)
            for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 3.0)):
                deadline = time.monotonic() + wait_s
                for c in group:
                    if c.proc is None or c.proc.poll() is not None:
                        continue
                    try:
                        c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        self.say(f"{c.name} did not stop: {signal.Signals(sig).name}")
                        self.signal_child(c, sig)
            for c in group:
                if c.proc is not None:
                    try:
                        c.proc.wait(timeout=3.0)
                    except subprocess.TimeoutExpired:
                        self.say(f"{c.name} (pid {c.proc.pid}) could not be stopped")

    def _sample_cpu(self) -> None:
        """CPU seconds (user + system) of every child and its own children (an agent's
        mavsdk_server), kept as the latest totals per child name (psutil)."""
        cpu = self.cpu_s
        for c in self.children:
            if c.proc is None or c.proc.poll() is not None:
                continue
            try:
                root = psutil.Process(c.proc.pid)
                ct = root.cpu_times()
                own = ct.user + ct.system
                sub = 0.0
                for pr in root.children(recursive=True):
                    ct = pr.cpu_times()
                    sub += ct.user + ct.system
                cpu[c.name] = {"self": round(own, 1), "children": round(sub, 1)}
            except (psutil.Error, OSError):
                continue

    def child(self, name: str) -> Child:
        """The child called ``name``."""
        return next(c for c in self.children if c.name == name)

    # ---------------------------------------------------------------- run
    def run(self) -> int:
        """Start every child, watch the run, stop them all, write the report; returns the
        exit code (0: mission succeeded, 130: interrupted)."""
        opts = self.opts
        self.logs.mkdir(parents=True, exist_ok=True)
        m = effective_mission(opts)
        try:
            self.hosts = self._host_run(m)
        except (HostMapError, NetnsError) as exc:
            self.say(f"hosts: {exc}")
            return EXIT_BAD_MISSION
        if self.hosts.netns:
            d = m.to_dict()
            self.hosts.mission_overrides(d)
            m = parse_mission(d, source=m.source)
        mission_file = self.out / "mission.yaml"
        mission_file.write_text(yaml.safe_dump(m.to_dict(), sort_keys=False))
        speed = m.sim.speed_factor
        timeout = opts.timeout_s or (m.flight.mission_timeout_s + 120.0) / speed
        spread = self.hosts.netns or self.hosts.host_map != default_host_map(m)
        self.children = plan(m, opts, mission_file, self.out, self.hosts if spread else None)
        # security (deploy.keys): the same --keys DIR / --insecure for every child
        try:
            sec_flags, security, keys_dir = launch_security(
                m, self.out, opts.keys, opts.insecure, host_map=self.hosts.host_map,
                extra_hosts=self.hosts.extra_addresses())
        except SecurityError as exc:
            self.say(f"security: {exc}")
            return EXIT_BAD_MISSION
        for c in self.children:
            c.argv += sec_flags
        self.security = security
        self.say(f"security: {security}" + (f" (key set {keys_dir})" if keys_dir else
                                            ": plain TCP, no certificates, no access control"))
        (self.out / "launch.json").write_text(json.dumps({
            "security": security, "keys": str(keys_dir) if keys_dir else None,
            "mission": m.name, "speed_factor": speed, "timeout_s": timeout,
            "kill_agent": opts.kill_agent, "kill_at_s": opts.kill_at_s,
            "drop_features": opts.drop_features, "drift": opts.drift,
            "faults": [f.text() for f in opts.faults],
            "arbitrary_frames": opts.arbitrary_frames, "seed": opts.seed,
            "clock_steps": list(opts.clock_steps),
            "children": {c.name: c.argv for c in self.children}}, indent=2))
        self.say(f"mission {m.name}: {m.n} vehicles, speed factor {speed:g}, run folder "
                 f"{self.out}")
        if opts.dashboard_url():
            self.say(f"dashboard: {opts.dashboard_url()}")

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            raise KeyboardInterrupt

        old = signal.signal(signal.SIGTERM, on_signal)
        # a lost terminal (SIGHUP) stops the run as Ctrl-C does: the children run in their
        # own sessions and would not see it
        old_hup = signal.signal(signal.SIGHUP, on_signal)
        signal.signal(signal.SIGINT, signal.default_int_handler)  # even when started with &
        ground_rc: int | None = None
        interrupted = False
        if opts.faults:
            self.faults = FaultInjector(list(opts.faults), self.out, speed)
            self.faults.write()
        try:
            if self.hosts.netns:
                self.say(f"netns: removed stale {clean_stale() or 'none'}")
                self.hosts.up(self.logs)
                for c in self.children:  # each child on its host: ip netns exec <ns>
                    c.argv = self.hosts.prefix(c.name) + c.argv
                self.say(f"netns: {len(self.hosts.host_map.hosts)} hosts "
                         f"({self.hosts.host_map.topology}), impairment "
                         f"{self.hosts.fabric.impairment if self.hosts.fabric else 'none'}"
                         f"; the ground's dashboard is served inside namespace "
                         f"{self.hosts.prefix('ground')[-1]}")
            self.hosts.write(self.out, [c.name for c in self.children])
            for c in self.children:
                self.start(c)
                if c.role == "sim":
                    time.sleep(1.0)
            ground_rc = self._watch(timeout)
        except KeyboardInterrupt:
            interrupted = True
            self.failure = self.failure or "interrupted"
            self.say("interrupted: stopping every child")
        except NetnsError as exc:  # the namespaces could not be made (removed again)
            self.failure = f"netns: {exc}"
            self.say(self.failure)
        finally:
            # a second Ctrl-C (or a signal forwarded by a wrapper) must not abandon children
            old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            signal.signal(signal.SIGHUP, signal.SIG_IGN)
            try:
                if self.faults is not None:
                    self.faults.release(self)  # SIGCONT what a fault stopped
                self.stop_all()
            finally:
                self.hosts.write(self.out, [c.name for c in self.children])
                self.hosts.down()
                signal.signal(signal.SIGINT, old_int)
                signal.signal(signal.SIGTERM, old)
                signal.signal(signal.SIGHUP, old_hup)
        return self._finish(m, ground_rc, interrupted)

    def _host_run(self, m: Mission) -> HostRun:
        """The hosts of this run (``--hosts``, ``--netns``, the partition and link faults)."""
        o = self.opts
        if o.netns and (reason := netns_unavailable()) is not None:
            raise NetnsError(f"--netns: {reason}")
        if not o.netns and (o.partition is not None or o.link_loss or o.link_delay_ms):
            raise NetnsError("--partition, --link-loss and --link-delay-ms need --netns")
        if not 0.0 <= o.link_loss < 1.0 or o.link_delay_ms < 0:
            raise NetnsError(f"--link-loss must be in [0, 1) and --link-delay-ms >= 0, got "
                             f"{o.link_loss:g} and {o.link_delay_ms:g}")
        if o.partition is not None and o.partition not in [v.id for v in m.vehicles]:
            raise NetnsError(f"--partition {o.partition}: the mission has no such vehicle")
        if o.hosts:
            hm = host_map_for(m, o.hosts)
        elif o.netns:
            hm = spread_host_map(m, "router" if o.topology == "router" else "mesh").check(m)
        else:
            hm = default_host_map(m) if o.topology != "router" else \
                loopback_map(spread_host_map(m, "router"), m).check(m)
        if not o.netns:
            hm = loopback_map(hm, m)
        return HostRun(hm, netns=o.netns, loss=o.link_loss, delay_ms=o.link_delay_ms,
                       partition=o.partition, partition_at_s=o.partition_at_s,
                       partition_for_s=o.partition_for_s)

    def _ground_progress(self, pos: int) -> int:
        """Print new progress lines of the ground log; returns the new file offset."""
        g = self.child("ground")
        if g.log_path is None or not g.log_path.exists():
            return pos
        with open(g.log_path, "rb") as fh:
            fh.seek(pos)
            data = fh.read()
        if not data:
            return pos
        cut = data.rfind(b"\n") + 1
        for line in data[:cut].decode(errors="replace").splitlines():
            if line.startswith("[ground") and not self.opts.quiet:
                self.progress.line(line)
        return pos + cut

    def _formation_started_s(self) -> float | None:
        rec = self.out / "ground.jsonl"
        if not rec.exists():
            return None
        with open(rec) as fh:
            for line in fh:
                if '"mission takeoff -> formation' in line:
                    return time.monotonic()
        return None

    def _watch(self, timeout: float) -> int | None:
        ground = self.child("ground")
        deadline = time.monotonic() + timeout
        pos = 0
        formation_seen: float | None = None
        killed = False
        last_cpu = 0.0
        while True:
            time.sleep(0.25)
            pos = self._ground_progress(pos)
            self.hosts.tick(self._formation_started_s, effective_speed(self.out), self.say)
            if time.monotonic() - last_cpu >= 5.0:
                last_cpu = time.monotonic()
                self._sample_cpu()
            if self.faults is not None:
                end = self.faults.tick(self)
                if end:
                    self.say(end)
                    return None
            if ground.proc is not None and ground.proc.poll() is not None and \
                    not ground.expected_exit:
                rc = ground.proc.returncode
                self.say(f"ground station finished (exit {rc})")
                return rc
            for c in self.children:
                if c is ground or c.proc is None or c.expected_exit:
                    continue
                if c.proc.poll() is not None:
                    if c.role == "agent" and c.proc.returncode == 0:
                        c.expected_exit = True  # "mission over: exiting" (before a ground
                        continue  # slow to close its session, e.g. to a hung peer)
                    c.died = True
                    self.failure = f"{c.name} exited unexpectedly (exit {c.proc.returncode}); " \
                                   f"see {c.log_path}"
                    self.say(self.failure)
                    if c.role != "profiler":
                        return None
                    c.expected_exit = True
            if self.opts.kill_agent is not None and not killed:
                if formation_seen is None:
                    formation_seen = self._formation_started_s()
                elif time.monotonic() - formation_seen >= self.opts.kill_at_s / max(
                        1e-3, effective_speed(self.out)):
                    victim = self.child(f"agent{self.opts.kill_agent}")
                    victim.expected_exit = True
                    self.signal_child(victim, signal.SIGKILL)
                    killed = True
                    pid = victim.proc.pid if victim.proc is not None else "?"
                    self.say(f"fault: kill -9 {victim.name} (pid {pid})")
                    (self.out / "fault.json").write_text(json.dumps(
                        {"kill": self.opts.kill_agent, "wall": time.time()}))
            if time.monotonic() > deadline:
                self.failure = f"launcher timeout after {timeout:.0f} s"
                self.say(self.failure)
                return None

    def _finish(self, m: Mission, ground_rc: int | None, interrupted: bool) -> int:
        report: dict[str, Any] = {}
        write_process_exits(self.out, self.children)
        try:
            report = write_report(self.out, m)
        except Exception as exc:  # the run is over; say why there is no report
            self.say(f"report failed: {type(exc).__name__}: {exc}")
            self.failure = self.failure or f"report failed: {exc}"
        cpu = self.cpu_s
        if report and cpu:
            # wall seconds of the run, and CPU seconds per child (sampled every 5 s)
            report["cpu_s"] = cpu
            report["cpu_total_s"] = round(sum(v["self"] + v["children"] for v in cpu.values()),
                                          1)
            try:
                (self.out / "report.json").write_text(json.dumps(report, indent=2))
            except OSError:
                pass
        if self.opts.record:
            record_run(self.out, m, self.say)
        ok = (not interrupted and ground_rc == 0 and bool(report.get("converged"))
              and report.get("collisions", 1) == 0)
        if report:
            keys = ("converged", "convergence_time_s", "final_formation_error",
                    "min_separation_m", "collisions", "max_link_wire_kbps", "real_time_factor",
                    "estimate_error_med", "security", "refused_messages_total", "died")
            self.say("report: " + ", ".join(f"{k}={report.get(k)}" for k in keys))
        self.say(f"mission {'SUCCEEDED' if ok else 'FAILED'}"
                 + ("" if ok else f" ({self.failure or 'see report.json'})")
                 + f"; run folder {self.out}")
        if interrupted:
            return 130
        return 0 if ok else 1


def write_process_exits(out: Path, children: list[Child]) -> None:
    """``DIR/processes.json``: per child its exit code and whether it died (exited before
    the launcher stopped it and not killed on purpose), for the report."""
    exits = {}
    for c in children:
        rc = c.proc.returncode if c.proc is not None else None
        died = c.proc is not None and c.died
        exits[c.name] = {"exit": rc, "died": died, "killed_on_purpose": c.expected_exit
                         and c.role == "agent"}
    try:
        (out / "processes.json").write_text(json.dumps(exits, indent=2))
    except OSError:
        pass


def _default_signals() -> None:
    """In the child before exec: default SIGINT/SIGTERM dispositions. A launcher started in
    the background has SIGINT ignored, and an ignored signal survives exec: the children
    would then never see the SIGINT that asks them to finish and write their records."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def effective_speed(out: Path) -> float:
    """The speed factor the run in ``out`` was launched with (``launch.json``; default 1)."""
    try:
        return float(json.loads((out / "launch.json").read_text())["speed_factor"])
    except (OSError, ValueError, KeyError):
        return 1.0


def _parser(prog: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="run folder (default runs/<time>)")
    ap.add_argument("--speed", type=float, default=None,
                    help="simulation speed factor (default: the mission's sim.speed_factor)")
    ap.add_argument("--headless", action="store_true", help="no windows (always true here)")
    ap.add_argument("--timeout", type=float, default=None, help="wall-clock limit, seconds")
    ap.add_argument("--kill-agent", type=int, default=None, metavar="ID",
                    help="fault: kill -9 this agent --kill-at seconds into the formation")
    ap.add_argument("--kill-at", type=float, default=40.0, metavar="S")
    ap.add_argument("--drop-features", type=float, default=0.0, metavar="P",
                    help="fault: drop this fraction of feature messages on every link")
    ap.add_argument("--drift", action="store_true",
                    help="simulated vehicles report drifting, offset horizontal positions")
    ap.add_argument("--fault", action="append", default=[], metavar="KIND[:TARGET]@AT_S[+FOR_S]",
                    help="fault injection (repeatable; deploy.faults): agent_kill, agent_hang, "
                         "vision_crash, ground_kill, ground_restart, sim_stall, profiler_kill, "
                         "mavlink_cut, camera_freeze, features_lost, AT_S simulated seconds "
                         "after the formation phase started, undone FOR_S later; e.g. "
                         "agent_hang:1@10+5")
    ap.add_argument("--no-profiler", action="store_true", help="do not start the profiler")
    ap.add_argument("--port-offset", type=int, default=0, metavar="N",
                    help="shift every Zenoh and MAVLink port by N (run several swarms)")
    ap.add_argument("--no-dashboard", action="store_true",
                    help="do not serve the browser dashboard (default: on, 127.0.0.1)")
    ap.add_argument("--dashboard-port", type=int, default=None, metavar="PORT",
                    help="dashboard port (default 8600 + the port offset)")
    ap.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None,
                    metavar="PORT", help="the ground also serves live Foxglove channels")
    ap.add_argument("--no-record", action="store_true", help="do not write run.mcap")
    ap.add_argument("--keys", type=Path, default=None, metavar="DIR",
                    help="key set made by `swarmsight keys` (default: the mission's "
                         "security.keys, else a fresh set in the run folder)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP without certificates or access control (not secure)")
    g = ap.add_argument_group("across hosts (deploy.hosts, deploy.netns)")
    g.add_argument("--hosts", default=None, metavar="FILE",
                   help="host map: which host runs what, addresses, Zenoh topology")
    g.add_argument("--topology", choices=["mesh", "router"], default="mesh",
                   help="Zenoh topology when no --hosts is given (router: all clients of "
                        "a router)")
    g.add_argument("--netns", action="store_true",
                   help="every host in its own network namespace (root; removed at exit)")
    g.add_argument("--partition", type=int, default=None, metavar="VEHICLE",
                   help="fault (--netns): take this vehicle's radio link down ...")
    g.add_argument("--partition-at", type=float, default=10.0, metavar="S",
                   help="... S simulated seconds after the formation phase started ...")
    g.add_argument("--partition-for", type=float, default=10.0, metavar="S",
                   help="... for S simulated seconds")
    g.add_argument("--link-loss", type=float, default=0.0, metavar="P",
                   help="fault (--netns): drop this fraction of frames on every radio link")
    g.add_argument("--link-delay-ms", type=float, default=0.0, metavar="MS",
                   help="fault (--netns): delay every radio link by MS milliseconds")
    g.add_argument("--lease-ms", type=int, default=LEASE_MS, metavar="MS",
                   help=f"Zenoh link lease of every process (default {LEASE_MS}: a hung "
                        "process loses its tokens within it; a lossy radio needs longer)")
    ap.add_argument("--arbitrary-frames", action="store_true",
                    help="every vehicle with its own local frame yaw, spawn heading and clock "
                         "(offset, drift), drawn from --seed (issue 19)")
    ap.add_argument("--seed", type=int, default=None, metavar="N",
                    help="the run's seed for --arbitrary-frames (default: a fresh one)")
    ap.add_argument("--clock-step", action="append", default=[], metavar="ID:AT_S:STEP_S",
                    help="fault: vehicle ID's clock jumps by STEP_S s at sim time AT_S")
    ap.add_argument("--quiet", action="store_true")
    return ap


def _options(args: argparse.Namespace, mission: str) -> LaunchOptions:
    opts = LaunchOptions(mission=mission, speed=args.speed, headless=args.headless,
                         timeout_s=args.timeout, kill_agent=args.kill_agent,
                         kill_at_s=args.kill_at, drop_features=args.drop_features,
                         drift=args.drift, profiler=not args.no_profiler, quiet=args.quiet,
                         port_offset=args.port_offset, dashboard=not args.no_dashboard,
                         dashboard_port=args.dashboard_port, foxglove_port=args.foxglove,
                         record=not args.no_record, keys=args.keys, insecure=args.insecure,
                         faults=tuple(parse_fault(f) for f in args.fault),
                         hosts=args.hosts, topology=args.topology, netns=args.netns,
                         partition=args.partition, partition_at_s=args.partition_at,
                         partition_for_s=args.partition_for, link_loss=args.link_loss,
                         link_delay_ms=args.link_delay_ms, lease_ms=args.lease_ms,
                         arbitrary_frames=args.arbitrary_frames, seed=args.seed,
                         clock_steps=tuple(args.clock_step))
    if args.out is not None:
        opts = replace(opts, out=args.out)
    return opts


def launch(opts: LaunchOptions) -> int:
    """Run one mission; returns the exit code (0 = mission succeeded)."""
    if opts.seed is None:
        opts = replace(opts, seed=int.from_bytes(os.urandom(3), "little"))
    try:
        m = effective_mission(opts)
        for f in opts.faults:
            parse_fault(f.text(), m.n)  # a target outside the team
    except (MissionError, ValueError) as exc:
        print(f"swarmsight launch: invalid mission: {exc}", file=sys.stderr)
        return EXIT_BAD_MISSION
    return Launcher(opts).run()


def main(argv: list[str] | None = None) -> int:
    """``swarmsight launch MISSION [--out DIR] [--speed F] [--headless]``."""
    ap = _parser("swarmsight launch")
    ap.add_argument("mission", help="mission file or bundled mission name (triangle3, grid9)")
    args = ap.parse_args(argv)
    try:
        opts = _options(args, args.mission)
    except ValueError as exc:  # a bad --fault
        ap.error(str(exc))
    return launch(opts)


def demo_main(argv: list[str] | None = None) -> int:
    """``swarmsight demo``: the default mission (triangle3) in simulation."""
    ap = _parser("swarmsight demo")
    ap.add_argument("mission", nargs="?", default="triangle3")
    args = ap.parse_args(argv)
    if args.out is None:
        args.out = Path("runs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        opts = _options(args, args.mission)
    except ValueError as exc:  # a bad --fault
        ap.error(str(exc))
    return launch(opts)


if __name__ == "__main__":
    sys.exit(main())
