"""The launcher's fault injection: ``swarmsight launch --fault KIND[:TARGET]@AT_S[+FOR_S]``.

One flag (repeatable) for every fault of the failure table (README "Failure table"):

=================  ========  ============================================================
``KIND``           target    what is done at ``AT_S`` (and undone ``FOR_S`` later)
=================  ========  ============================================================
``agent_kill``     agent id  SIGKILL of the agent's process group (agent, mavsdk_server,
                             vision worker)
``agent_hang``     agent id  SIGSTOP of its process group; SIGCONT after ``FOR_S`` if given
``vision_crash``   agent id  SIGKILL of the agent's vision worker process only (the agent
                             restarts it)
``ground_kill``    -         SIGKILL of the ground station
``ground_restart`` -         SIGKILL of the ground station, started again with the same
                             arguments ``FOR_S`` later (default 2 s)
``sim_stall``      -         SIGSTOP of the simulator; SIGCONT after ``FOR_S`` (default 5 s)
``profiler_kill``  -         SIGKILL of the bandwidth profiler
``mavlink_cut``    vehicle   the simulator stops its MAVLink endpoint (``cut_link``),
                             restored after ``FOR_S`` if given
``camera_freeze``  vehicle   its camera repeats the last frame (``freeze_camera``)
``features_lost``  vehicle   its camera delivers nothing, so its neighbours lose its
                             features (``drop_camera``)
=================  ========  ============================================================

``AT_S`` is **simulated seconds after the formation phase started** (as ``--kill-at``:
the launcher sees the ground's ``takeoff -> formation`` record and follows the simulator's
clock in ``DIR/truth.jsonl``); ``FOR_S`` is simulated seconds too (wall seconds =
``FOR_S`` / speed factor for the process faults, since a stalled simulator has no clock).
:class:`FaultInjector` applies the process kinds from the launcher's watch loop and hands
the simulator-side kinds to the simulator as ``sim_control`` messages appended to
``DIR/sim_control.jsonl`` (the simulator applies them on arrival and undoes them after
``duration_s`` on its own clock). A target left out is vehicle 0. What was done, when
(simulated and wall seconds) and to which pid is written to ``DIR/faults.json``
(``deploy.report`` copies it into ``report.json`` as ``faults``).

Every launched process also gets a short Zenoh link lease (:data:`LEASE_MS`), so a hung
process -- alive but not running -- loses its liveliness token within the lease: that is
how the ground detects a hung agent (``ground.station``) and an agent a hung ground.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import psutil

from deploy.progress import tail_records
from protocol.zenoh_config import LINK_LEASE_MS

#: kinds applied by the launcher to processes / by the simulator (``sim.faults``)
PROCESS_KINDS = ("agent_kill", "agent_hang", "vision_crash", "ground_kill", "ground_restart",
                 "sim_stall", "profiler_kill")
SIM_KINDS = {"mavlink_cut": "cut_link", "camera_freeze": "freeze_camera",
             "features_lost": "drop_camera"}
KINDS = PROCESS_KINDS + tuple(SIM_KINDS)
TARGETED = frozenset({"agent_kill", "agent_hang", "vision_crash", *SIM_KINDS})
DEFAULT_FOR_S = {"ground_restart": 2.0, "sim_stall": 5.0}
#: Zenoh link lease of every launched process (ms; ``protocol.zenoh_config``)
LEASE_MS = LINK_LEASE_MS
_SPEC = re.compile(r"^(?P<kind>[a-z_]+)(?::(?P<target>\d+))?@(?P<at>[0-9.]+)"
                   r"(?:\+(?P<for>[0-9.]+))?$")


@dataclass(frozen=True)
class FaultSpec:
    """One fault: ``kind`` (module table), ``target`` vehicle id (None: untargeted),
    ``at_s`` simulated seconds after the formation phase started, ``for_s`` simulated
    seconds until it is undone (None: never)."""

    kind: str
    target: int | None
    at_s: float
    for_s: float | None = None

    def text(self) -> str:
        """Back to the ``--fault`` form."""
        tgt = f":{self.target}" if self.target is not None else ""
        dur = f"+{self.for_s:g}" if self.for_s is not None else ""
        return f"{self.kind}{tgt}@{self.at_s:g}{dur}"


def parse_fault(text: str, n_vehicles: int | None = None) -> FaultSpec:
    """``KIND[:TARGET]@AT_S[+FOR_S]`` -> :class:`FaultSpec`; ValueError naming the problem
    (unknown kind, target out of ``0..n_vehicles-1``, a target on an untargeted kind)."""
    m = _SPEC.match(text.strip())
    if m is None:
        raise ValueError(f"--fault {text!r}: expected KIND[:TARGET]@AT_S[+FOR_S], e.g. "
                         f"agent_hang:1@40+10")
    kind = m["kind"]
    if kind not in KINDS:
        raise ValueError(f"--fault {text!r}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    target = int(m["target"]) if m["target"] is not None else None
    if target is not None and kind not in TARGETED:
        raise ValueError(f"--fault {text!r}: {kind} takes no target")
    if target is None and kind in TARGETED:
        target = 0
    if target is not None and n_vehicles is not None and not 0 <= target < n_vehicles:
        raise ValueError(f"--fault {text!r}: target must be a vehicle id in "
                         f"0..{n_vehicles - 1}")
    try:
        at = float(m["at"])
        dur = float(m["for"]) if m["for"] is not None else DEFAULT_FOR_S.get(kind)
    except ValueError:
        raise ValueError(f"--fault {text!r}: times must be numbers of seconds") from None
    if dur is not None and dur <= 0:
        raise ValueError(f"--fault {text!r}: FOR_S must be > 0")
    return FaultSpec(kind, target, at, dur)


def sim_control_message(f: FaultSpec) -> dict[str, Any]:
    """The ``sim_control`` message (``sim_bridge.simulator``) of a simulator-side fault."""
    e: dict[str, Any] = {"kind": SIM_KINDS[f.kind], "vehicle": int(f.target or 0)}
    if f.for_s is not None:
        e["duration_s"] = f.for_s
    return e


def formation_started(out: Path) -> bool:
    """The ground recorded the start of the formation phase (``DIR/ground.jsonl``)."""
    try:
        with open(out / "ground.jsonl", "rb") as fh:
            return any(b'"mission takeoff -> formation' in ln for ln in fh)
    except OSError:
        return False


def lease_flags(lease_ms: int = LEASE_MS) -> list[str]:
    """The ``--cfg`` flag every launched Zenoh process gets: its link lease (ms; default
    :data:`LEASE_MS`, longer on lossy radios: ``swarmsight launch --lease-ms``). A lease
    over 5 s raises Zenoh's stall and handshake limits with it in every process
    (``protocol.zenoh_config.radio_limits``), also in one started by hand with the same
    ``--cfg``."""
    return ["--cfg", f"transport/link/tx/lease:{int(lease_ms)}"]


def sim_time_s(out: Path) -> float | None:
    """The simulator's clock (s) as of its newest truth record in ``out``."""
    for rec in reversed(tail_records(out / "truth.jsonl", 16384)):
        t = rec.get("t")
        if isinstance(t, (int, float)):
            return float(t)
    return None


def agent_phase(out: Path, vid: int) -> str | None:
    """Agent ``vid``'s phase in its newest status record (``DIR/agent<vid>.jsonl``)."""
    for rec in reversed(tail_records(out / f"agent{vid}.jsonl")):
        if rec.get("kind") == "status":
            ph = rec.get("phase")
            return str(ph) if ph is not None else None
    return None


class ChildLike(Protocol):
    """What the injector uses of ``deploy.launch.Child``."""

    name: str
    role: str
    vehicle_id: int | None
    proc: Any
    log_path: Path | None
    expected_exit: bool
    died: bool


class LauncherLike(Protocol):
    """What the injector uses of ``deploy.launch.Launcher``."""

    children: list[Any]
    out: Path

    def say(self, text: str) -> None: ...
    def signal_child(self, child: Any, sig: int) -> None: ...
    def start(self, child: Any) -> None: ...


@dataclass
class _Applied:
    spec: FaultSpec
    applied_sim_s: float | None = None
    applied_wall: float | None = None
    pid: int | None = None
    undone_wall: float | None = None
    detail: str = ""


@dataclass
class FaultInjector:
    """Applies the faults of ``specs`` when the simulator's clock reaches them (``at_s``
    after the formation phase started), undoes them after ``for_s``, and decides when a run
    whose ground is gone is over (:meth:`tick`). ``speed``: the run's speed factor
    (simulated / wall seconds). ``formation_sim_s``: the simulator's clock when the
    formation phase started (None until seen)."""

    specs: list[FaultSpec]
    out: Path
    speed: float = 1.0
    _todo: list[_Applied] = field(default_factory=list)
    _done: list[_Applied] = field(default_factory=list)
    _undo: list[tuple[float, _Applied, Callable[[], None]]] = field(default_factory=list)
    _stopped: list[Any] = field(default_factory=list)
    _ground_gone_since: float | None = None
    formation_sim_s: float | None = None

    def __post_init__(self) -> None:
        self._todo = [_Applied(s) for s in sorted(self.specs, key=lambda s: s.at_s)]

    # ---------------------------------------------------------------- watch loop
    def tick(self, launcher: LauncherLike) -> str | None:
        """Apply what is due; returns a reason to end the run (the ground was killed and
        every agent is down or gone), else None."""
        now = time.monotonic()
        for due in [u for u in self._undo if u[0] <= now]:
            self._undo.remove(due)
            due[2]()
            due[1].undone_wall = time.time()
        if self._todo and self.formation_sim_s is None and formation_started(self.out):
            self.formation_sim_s = sim_time_s(self.out)
            if self.formation_sim_s is not None:
                launcher.say(f"faults: formation started at sim {self.formation_sim_s:.1f} s")
        if self._todo and self.formation_sim_s is not None:
            t = sim_time_s(self.out)
            while self._todo and t is not None and \
                    t >= self.formation_sim_s + self._todo[0].spec.at_s:
                a = self._todo.pop(0)
                self._apply(launcher, a, t)
                self._done.append(a)
                self.write()
        return self._ground_gone(launcher)

    def _apply(self, launcher: LauncherLike, a: _Applied, t_sim: float) -> None:
        s = a.spec
        a.applied_sim_s, a.applied_wall = t_sim, time.time()
        wall_for = None if s.for_s is None else s.for_s / max(1e-3, self.speed)
        if s.kind in SIM_KINDS:
            msg = sim_control_message(s)
            with open(self.out / "sim_control.jsonl", "a") as fh:
                fh.write(json.dumps(msg) + "\n")
            a.detail = f"simulator: {msg}"
            launcher.say(f"fault {s.text()} at sim {t_sim:.1f} s: {a.detail}")
            return
        if s.kind in ("agent_kill", "agent_hang", "vision_crash"):
            c = _find(launcher, f"agent{s.target}")
        elif s.kind in ("ground_kill", "ground_restart"):
            c = _find(launcher, "ground")
        elif s.kind == "sim_stall":
            c = _find(launcher, "sim")
        else:
            c = _find(launcher, "profiler")
        if c is None or c.proc is None or c.proc.poll() is not None:
            a.detail = "target not running"
            launcher.say(f"fault {s.text()}: target not running")
            return
        a.pid = c.proc.pid
        if s.kind in ("agent_kill", "ground_kill", "profiler_kill", "ground_restart"):
            c.expected_exit = True
            launcher.signal_child(c, signal.SIGKILL)
            a.detail = f"kill -9 {c.name} (pid {c.proc.pid})"
            if s.kind == "agent_kill":
                _mark_killed(self.out, int(s.target or 0))
            if s.kind == "ground_restart":
                def restart(c: Any = c) -> None:
                    _wait(c.proc)
                    if c.log_path is not None and c.log_path.exists():
                        c.log_path.rename(c.log_path.with_suffix(f".{int(time.time())}.log"))
                    c.expected_exit = False
                    launcher.start(c)
                    launcher.say(f"fault: {c.name} started again (pid {c.proc.pid})")
                self._undo.append((time.monotonic() + (wall_for or 0.0), a, restart))
        elif s.kind in ("agent_hang", "sim_stall"):
            launcher.signal_child(c, signal.SIGSTOP)
            self._stopped.append(c)
            a.detail = f"SIGSTOP {c.name} (pid {c.proc.pid})"
            if s.kind == "agent_hang" and wall_for is None:
                _mark_killed(self.out, int(s.target or 0))  # gone for the rest of the run
            if wall_for is not None:
                def cont(c: Any = c) -> None:
                    launcher.signal_child(c, signal.SIGCONT)
                    if c in self._stopped:
                        self._stopped.remove(c)
                    launcher.say(f"fault: SIGCONT {c.name}")
                self._undo.append((time.monotonic() + wall_for, a, cont))
        elif s.kind == "vision_crash":
            pids = vision_worker_pids(c.proc.pid)
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
            a.pid = pids[0] if pids else None
            a.detail = (f"kill -9 vision worker of {c.name} (pid {pids})" if pids
                        else f"no vision worker found under {c.name}")
        launcher.say(f"fault {s.text()} at sim {t_sim:.1f} s: {a.detail}")

    def _ground_gone(self, launcher: LauncherLike) -> str | None:
        """The ground was killed for good: the run is over once every agent is down
        (landed / not started) or gone, for 2 s."""
        if not any(a.spec.kind == "ground_kill" and a.pid is not None for a in self._done):
            return None
        agents = [c for c in launcher.children if c.role == "agent"]
        down = all(c.proc is None or c.proc.poll() is not None or c in self._stopped
                   or agent_phase(self.out, int(c.vehicle_id)) in ("landed", "ready", "boot")
                   for c in agents)
        now = time.monotonic()
        if not down:
            self._ground_gone_since = None
            return None
        self._ground_gone_since = self._ground_gone_since or now
        if now - self._ground_gone_since >= 2.0:
            why = "ground killed: every vehicle landed on its own failsafe"
            for a in self._done:
                if a.spec.kind == "ground_kill":
                    a.detail += f"; run ended: {why}"
            self.write()
            return why
        return None

    def release(self, launcher: LauncherLike) -> None:
        """SIGCONT every process still stopped (before the launcher stops them all)."""
        for c in list(self._stopped):
            launcher.signal_child(c, signal.SIGCONT)
        self._stopped.clear()
        self.write()

    def write(self) -> None:
        """``DIR/faults.json``: every fault, when it was applied (sim and wall seconds),
        to which pid, when undone."""
        rows = []
        for a in self._done + self._todo:
            d = asdict(a.spec)
            d.update(text=a.spec.text(), formation_sim_s=self.formation_sim_s,
                 applied_sim_s=a.applied_sim_s,
                     applied_wall=a.applied_wall, pid=a.pid, undone_wall=a.undone_wall,
                     detail=a.detail or "not reached")
            rows.append(d)
        try:
            (self.out / "faults.json").write_text(json.dumps(rows, indent=2))
        except OSError:
            pass


def _find(launcher: LauncherLike, name: str) -> Any:
    return next((c for c in launcher.children if c.name == name), None)


def _wait(proc: Any, timeout_s: float = 5.0) -> None:
    try:
        proc.wait(timeout=timeout_s)
    except Exception:  # still there after SIGKILL: start anyway, the port may be busy
        pass


def _mark_killed(out: Path, vid: int) -> None:
    """``DIR/fault.json`` as ``--kill-agent`` writes it: the report leaves the vehicle out of
    the formation figures (``deploy.report``)."""
    try:
        (out / "fault.json").write_text(json.dumps({"kill": vid, "wall": time.time()}))
    except OSError:
        pass


def vision_worker_pids(agent_pid: int) -> list[int]:
    """Pids of the vision worker processes under ``agent_pid`` (``multiprocessing`` spawn
    children; not mavsdk_server or the resource tracker)."""
    out = []
    try:
        for p in psutil.Process(agent_pid).children(recursive=True):
            try:
                cmd = " ".join(p.cmdline())
            except (psutil.Error, OSError):
                continue
            if "spawn_main" in cmd:
                out.append(p.pid)
    except (psutil.Error, OSError):
        return []
    return out
