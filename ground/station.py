"""The ground station: a pure mission state machine and the Zenoh shell around it.

:class:`MissionCore` is pure (time passed in): it watches which agents are alive and what
their reports say, issues mission commands (takeoff, start, hold, land, abort) and resends
each until every participating agent acknowledged it, decides convergence from the agents'
own estimates (the ground station has no ground truth), and asks for a gain redesign when a
participant is lost in flight.

Convergence criterion. With ``GroundConfig.shape`` set (the shell sets it from the mission),
the ground assembles the team's formation from the agents' reported relative estimates
(:func:`team_formation_error`: headings from the reported relative yaws, positions by least
squares over every reported edge) and applies the *same* similarity-aligned error and
threshold the report applies to the truth; converged when its median over the hold window
is below the threshold while every participant flies formation with the current gains.
Without a shape (or without enough estimates) it falls back to each agent's own local error
figure (every agent's median below the threshold), which is stricter: a neighbourhood is
smaller than the team, so the same estimate noise is a larger fraction of it.

:class:`GroundStation` is the shell: Zenoh session, liveliness, the gains queryable on
``FleetKeys.gains(id)``, command publisher, report/ack subscribers, the run record
``ground.jsonl`` and a live text status line.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from deploy.mission import Mission
from protocol.errors import DecodeError, RejectCounter
from protocol.keys import FleetKeys
from protocol.messages import (
    GROUND_SENDER,
    check_bytes,
    check_int,
    check_str,
    pack_message,
    unpack_envelope,
)

# --------------------------------------------------------------------------- wire (ground)

TYPE_GROUND_STATUS = 21
TYPE_GAINS_REPLY = 22
MAX_GAINS_BYTES = 256 * 1024


@dataclass(frozen=True)
class GroundStatus:
    """Ground heartbeat (2 Hz): mission phase, run ``epoch``, current ``gains_version`` and
    the ``active`` vehicles (those the current gains were designed for)."""

    epoch: int
    sequence: int
    stamp_us: int
    phase: str
    gains_version: int
    active: tuple[int, ...]

    def encode(self) -> bytes:
        return pack_message(TYPE_GROUND_STATUS, [
            int(self.epoch), int(self.sequence), int(self.stamp_us), self.phase,
            int(self.gains_version), [int(i) for i in self.active]])

    @classmethod
    def decode(cls, data: Any) -> GroundStatus:
        """Strict decode; raises :class:`DecodeError` only."""
        try:
            f = unpack_envelope(data, TYPE_GROUND_STATUS, 6, max_bytes=2048)
            if type(f[5]) is not list or len(f[5]) > 256:
                raise DecodeError("schema", "active must be a list of <= 256 ids")
            return cls(
                epoch=check_int(f[0], "epoch", 0, 2**53),
                sequence=check_int(f[1], "sequence", 0, 2**32 - 1),
                stamp_us=check_int(f[2], "stamp_us", 0, 2**63 - 1),
                phase=check_str(f[3], "phase", 32, tuple(p.value for p in MissionPhase)),
                gains_version=check_int(f[4], "gains_version", 0, 2**31),
                active=tuple(check_int(v, "active id", 0, 65535) for v in f[5]),
            )
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError("internal", f"{type(exc).__name__}: {exc}") from None


@dataclass(frozen=True)
class GainsReply:
    """Reply of the gains queryable: ``gains`` is the gains file (ground.gains format) for
    the ``active`` vehicles, version-stamped; ``vehicle_id`` is the asker."""

    vehicle_id: int
    gains_version: int
    active: tuple[int, ...]
    gains: bytes

    def encode(self) -> bytes:
        return pack_message(TYPE_GAINS_REPLY, [
            int(self.vehicle_id), int(self.gains_version), [int(i) for i in self.active],
            bytes(self.gains)])

    @classmethod
    def decode(cls, data: Any) -> GainsReply:
        try:
            f = unpack_envelope(data, TYPE_GAINS_REPLY, 4, max_bytes=MAX_GAINS_BYTES + 4096)
            if type(f[2]) is not list or len(f[2]) > 256:
                raise DecodeError("schema", "active must be a list of <= 256 ids")
            return cls(
                vehicle_id=check_int(f[0], "vehicle_id", 0, 65535),
                gains_version=check_int(f[1], "gains_version", 1, 2**31),
                active=tuple(check_int(v, "active id", 0, 65535) for v in f[2]),
                gains=check_bytes(f[3], "gains", max_len=MAX_GAINS_BYTES),
            )
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError("internal", f"{type(exc).__name__}: {exc}") from None


# --------------------------------------------------------------------------- pure core


class MissionPhase(StrEnum):
    WAIT_AGENTS = "wait_agents"  # until every vehicle is alive, ready and has the gains
    TAKEOFF = "takeoff"  # takeoff commanded; until every vehicle hovers at altitude
    FORMATION = "formation"  # start commanded; until converged (agents' own errors)
    HOLD = "hold"  # converged: hold for a while
    LANDING = "landing"  # land commanded; until every vehicle is down
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True)
class AgentView:
    """What the ground knows about one agent (from its reports)."""

    phase: str
    local_error: float
    failsafes: tuple[str, ...] = ()
    gains_version: int = 0
    altitude_m: float = float("nan")
    seen_s: float = 0.0
    #: the agent's estimates ``(id, age_s, quality, x_m, y_m, relative_yaw_rad)`` in its
    #: level frame (x forward, y right); relative yaw NaN when unknown
    neighbours: tuple[tuple[int, float, float, float, float, float], ...] = ()
    slot: int = -1  # formation slot the agent flies (gridlock swaps change it); -1 unknown


def team_formation_error(views: Mapping[int, AgentView], shape: np.ndarray,
                         ids: tuple[int, ...], max_age_s: float = 3.0) -> float:
    """The team's similarity-aligned formation error estimated from the agents' relative
    estimates only (no positions, no truth). NaN when the estimates do not connect ``ids``.

    Headings: ``yaw_j - yaw_i`` per reported edge (relative yaw), least squares on a tree
    start (``ids[0]`` at 0). Positions: ``p_j - p_i = R(yaw_i) q_ij`` (level -> a common
    NED-like frame) for every reported ``q_ij`` fresher than ``max_age_s``, weighted by
    its quality, least squares with ``p[ids[0]] = 0``. The error is then
    ``ground.report.formation_error`` of the positions (as ENU x-y) against ``shape`` rows
    ``ids`` -- the figure the report computes from the truth.
    """
    from ground.report import formation_error

    ids = tuple(ids)
    idx = {v: k for k, v in enumerate(ids)}
    n = len(ids)
    if n < 3:
        return float("nan")
    edges = []  # (i, j, q(2,), psi, w)
    for i in ids:
        v = views.get(i)
        if v is None:
            continue
        for j, age, qual, x, y, psi in v.neighbours:
            if j in idx and j != i and age <= max_age_s and math.isfinite(x) and \
                    math.isfinite(y):
                edges.append((idx[i], idx[j], np.array([x, y], float), psi, max(qual, 0.05)))
    # headings: BFS tree over edges with a relative yaw, then one least-squares polish
    yaw = np.full(n, np.nan)
    yaw[0] = 0.0
    yaw_edges = [(a, b, psi, w) for a, b, _, psi, w in edges if math.isfinite(psi)]
    for _ in range(n):
        for a, b, psi, _w in yaw_edges:
            if math.isfinite(yaw[a]) and not math.isfinite(yaw[b]):
                yaw[b] = yaw[a] + psi
            elif math.isfinite(yaw[b]) and not math.isfinite(yaw[a]):
                yaw[a] = yaw[b] - psi
    if not np.all(np.isfinite(yaw)):
        return float("nan")
    if len(yaw_edges) >= n - 1:
        A = np.zeros((len(yaw_edges) + 1, n))
        r = np.zeros(len(yaw_edges) + 1)
        for k, (a, b, psi, w) in enumerate(yaw_edges):
            A[k, a], A[k, b] = -w, w
            r[k] = w * math.remainder(psi - (yaw[b] - yaw[a]), 2 * math.pi)
        A[-1, 0] = 1.0
        yaw = yaw + np.linalg.lstsq(A, r, rcond=None)[0]
    # positions
    if len(edges) < n - 1:
        return float("nan")
    A = np.zeros((2 * len(edges) + 2, 2 * n))
    r = np.zeros(2 * len(edges) + 2)
    for k, (a, b, q, _psi, w) in enumerate(edges):
        c, s_ = math.cos(yaw[a]), math.sin(yaw[a])
        d = np.array([c * q[0] - s_ * q[1], s_ * q[0] + c * q[1]])
        for ax in (0, 1):
            A[2 * k + ax, 2 * b + ax], A[2 * k + ax, 2 * a + ax] = w, -w
            r[2 * k + ax] = w * d[ax]
    A[-2, 0] = A[-1, 1] = 1.0
    sol, _, rank, _ = np.linalg.lstsq(A, r, rcond=None)
    if rank < 2 * n:
        return float("nan")
    p_ned = sol.reshape(n, 2)
    xy_enu = p_ned[:, ::-1]  # (north, east) -> (east, north)
    return float(formation_error(xy_enu, np.asarray(shape, float)[list(ids), :2]))


@dataclass(frozen=True)
class OutCommand:
    seq: int
    name: str
    target: int = -1


@dataclass
class _Pending:
    cmd: OutCommand
    waiting: set[int]
    sent_s: float
    first_s: float
    acks: dict[int, tuple[bool, str]] = field(default_factory=dict)


@dataclass(frozen=True)
class GroundOutput:
    commands: tuple[OutCommand, ...] = ()
    events: tuple[str, ...] = ()
    redesign_for: tuple[int, ...] | None = None  # ask the shell for gains for these ids


@dataclass
class GroundConfig:
    converge_error: float = 0.05
    converge_hold_s: float = 3.0
    hold_after_converged_s: float = 5.0
    formation_timeout_s: float = 120.0
    takeoff_timeout_s: float = 90.0
    landing_timeout_s: float = 90.0
    resend_s: float = 1.0
    ack_timeout_s: float = 15.0
    report_timeout_s: float = 5.0
    auto_start: bool = True
    reform_on_loss: bool = False  # redesign gains for the rest (>= 3) instead of holding
    #: desired formation ``(n, 2)``: enables the team criterion (module docstring)
    shape: Any = None
    estimate_max_age_s: float = 5.0  # reported estimates older than this (s) are not used


class MissionCore:
    """Mission state machine of the ground station (pure: time passed in)."""

    def __init__(self, n: int, config: GroundConfig | None = None) -> None:
        self.n = int(n)
        self.cfg = config or GroundConfig()
        self.phase = MissionPhase.WAIT_AGENTS
        self.active: tuple[int, ...] = tuple(range(self.n))
        self.gains_version = 0
        self.seq = 0
        self.pending: list[_Pending] = []
        self.converged = False
        self.converged_at_s: float | None = None
        self.altitude_at_s: float | None = None
        self.success = False
        self.result = ""
        self.lost: set[int] = set()
        self._phase_since = 0.0
        self._below_since: float | None = None
        self._err_hist: dict[int, list[tuple[float, float]]] = {}
        self._team_hist: list[tuple[float, float]] = []
        self.team_error = float("nan")  # the team criterion's latest figure
        self._start_requested = self.cfg.auto_start
        self._redesign_pending = False
        self._t = 0.0

    # ---------------------------------------------------------------- gains
    def gains_ready(self, version: int, active: tuple[int, ...]) -> list[str]:
        """The shell designed (or loaded) gains ``version`` for ``active``."""
        self.gains_version = int(version)
        self.active = tuple(sorted(active))
        self._redesign_pending = False
        ev = [f"gains v{version} ready for {list(self.active)}"]
        return ev

    def gains_failed(self, reason: str) -> list[str]:
        self._redesign_pending = False
        return [f"gain redesign failed: {reason}; agents keep holding"]

    # ---------------------------------------------------------------- helpers
    def _goto(self, phase: MissionPhase, t: float, events: list[str], why: str = "") -> None:
        if phase != self.phase:
            events.append(f"mission {self.phase.value} -> {phase.value}"
                          + (f" ({why})" if why else ""))
            self.phase = phase
            self._phase_since = t

    def _issue(self, name: str, t: float, out: list[OutCommand], alive: frozenset[int]) -> None:
        self.seq += 1
        cmd = OutCommand(self.seq, name)
        waiting = {i for i in self.active if i in alive}
        # a newer command supersedes older pending ones
        self.pending = [p for p in self.pending if p.cmd.name == "ping"]
        self.pending.append(_Pending(cmd, waiting, t, t))
        out.append(cmd)

    def _all(self, views: Mapping[int, AgentView], pred: Any) -> bool:
        ids = [i for i in self.active if i not in self.lost]
        return bool(ids) and all(i in views and pred(views[i]) for i in ids)

    # ---------------------------------------------------------------- tick
    def step(self, t: float, alive: frozenset[int], views: Mapping[int, AgentView],
             acks: tuple[tuple[int, int, bool, str], ...] = (),
             operator: tuple[str, ...] = ()) -> GroundOutput:
        """One tick. ``acks``: (vehicle, command seq, ok, reason); ``operator``: commands
        typed by the operator (start, hold, land, abort)."""
        self._t = t
        events: list[str] = []
        out: list[OutCommand] = []
        redesign: tuple[int, ...] | None = None

        # acks
        for vid, seq, ok, reason in acks:
            for p in self.pending:
                if p.cmd.seq == seq and vid in p.waiting:
                    p.waiting.discard(vid)
                    p.acks[vid] = (ok, reason)
                    events.append(f"ack {p.cmd.name} #{seq} from {vid}: "
                                  f"{'ok' if ok else 'refused'}" + (f" ({reason})" if reason
                                                                     else ""))
        # resend / expire
        keep = []
        for p in self.pending:
            p.waiting &= set(alive)
            if not p.waiting:
                continue
            if t - p.first_s > self.cfg.ack_timeout_s:
                events.append(f"command {p.cmd.name} #{p.cmd.seq}: no ack from "
                              f"{sorted(p.waiting)}")
                continue
            if t - p.sent_s >= self.cfg.resend_s:
                p.sent_s = t
                out.append(p.cmd)
            keep.append(p)
        self.pending = keep

        airborne = self.phase in (MissionPhase.TAKEOFF, MissionPhase.FORMATION,
                                  MissionPhase.HOLD)
        # participants lost
        hold_for_loss = False
        for i in self.active:
            if i not in alive and i not in self.lost and self.phase != MissionPhase.WAIT_AGENTS:
                self.lost.add(i)
                events.append(f"vehicle {i} lost")
                rest = tuple(j for j in self.active if j not in self.lost)
                if airborne and self.cfg.reform_on_loss and len(rest) >= 3:
                    redesign = rest
                    self._redesign_pending = True
                elif airborne:
                    hold_for_loss = True

        # operator
        for op in operator:
            op = op.strip().lower()
            if op == "start":
                self._start_requested = True
                events.append("operator: start")
            elif op == "hold" and self.phase == MissionPhase.FORMATION:
                self._issue("hold", t, out, alive)
                self._goto(MissionPhase.HOLD, t, events, "operator hold")
                self.result = "held by operator"
            elif op == "land" and self.phase not in (MissionPhase.DONE, MissionPhase.ABORTED):
                self._issue("land", t, out, alive)
                self._goto(MissionPhase.LANDING, t, events, "operator land")
                self.result = self.result or "landed by operator"
            elif op == "abort":
                self._issue("abort", t, out, alive)
                self.result = "aborted by operator"
                self._goto(MissionPhase.ABORTED if self.phase == MissionPhase.WAIT_AGENTS
                           else MissionPhase.LANDING, t, events, "operator abort")
            elif op:
                events.append(f"operator: unknown command {op!r} (start, hold, land, abort)")

        if hold_for_loss and self.phase in (MissionPhase.TAKEOFF, MissionPhase.FORMATION):
            # no re-formation: everybody holds where it is (the lost vehicle's autopilot
            # holds too), then the mission lands
            self._issue("hold", t, out, alive)
            self.result = f"vehicle {sorted(self.lost)} lost: held, then landed"
            self._goto(MissionPhase.HOLD, t, events, "vehicle lost")
        ph = self.phase
        cfg = self.cfg
        if ph == MissionPhase.WAIT_AGENTS:
            ready = (len(alive & set(range(self.n))) == self.n and self.gains_version > 0
                     and self._all(views, lambda v: v.phase == "ready"
                                   and v.gains_version == self.gains_version))
            if ready and self._start_requested:
                self._issue("takeoff", t, out, alive)
                self._goto(MissionPhase.TAKEOFF, t, events, "all agents ready")
        elif ph == MissionPhase.TAKEOFF:
            if self._all(views, lambda v: v.phase in ("hover", "formation")):
                self.altitude_at_s = t
                self._issue("start", t, out, alive)
                self._goto(MissionPhase.FORMATION, t, events, "all at altitude")
            elif t - self._phase_since > cfg.takeoff_timeout_s:
                self._issue("land", t, out, alive)
                self.result = "takeoff timeout"
                self._goto(MissionPhase.LANDING, t, events, "takeoff timeout")
        elif ph == MissionPhase.FORMATION:
            if self._redesign_pending:
                self._below_since = None
            elif redesign is None and self._needs_restart(views):
                # new gains are out: agents that hover after a loss start again
                self._issue("start", t, out, alive)
                events.append(f"restart formation with gains v{self.gains_version}")
            # Each agent's own error figure is noisy (it comes from its vision estimates):
            # converged when, for every participant, the median of the figures it reported
            # over the last converge_hold_s is below the threshold (>= 2 reports, all in
            # formation with the current gains).
            hold = cfg.converge_hold_s
            for i, v in views.items():
                hist = self._err_hist.setdefault(i, [])
                if not hist or hist[-1][0] != v.seen_s:
                    ok_v = v.phase == "formation" and v.gains_version == self.gains_version
                    hist.append((v.seen_s, v.local_error if ok_v else math.inf))
                while hist and hist[0][0] < t - hold:
                    hist.pop(0)

            def settled(i: int) -> bool:
                errs = [e for ts, e in self._err_hist.get(i, []) if ts >= t - hold]
                if len(errs) < 2 or t - views[i].seen_s > cfg.report_timeout_s:
                    return False
                errs = [e if math.isfinite(e) else math.inf for e in errs]
                return float(np.median(errs)) <= cfg.converge_error

            ids = [i for i in self.active if i not in self.lost]
            started = t - self._phase_since >= hold
            team_ok = self._team_settled(t, views, ids)
            if (not self._redesign_pending and ids and started
                    and (team_ok if team_ok is not None else
                         all(i in views and settled(i) for i in ids))):
                self.converged = True
                self.converged_at_s = t - hold
                self._issue("hold", t, out, alive)
                self._goto(MissionPhase.HOLD, t, events, "converged")
            if self.phase == MissionPhase.FORMATION and \
                    t - self._phase_since > cfg.formation_timeout_s:
                self._issue("land", t, out, alive)
                self.result = "formation timeout"
                self._goto(MissionPhase.LANDING, t, events, "formation timeout")
        elif ph == MissionPhase.HOLD:
            if t - self._phase_since >= cfg.hold_after_converged_s:
                self._issue("land", t, out, alive)
                self._goto(MissionPhase.LANDING, t, events, "hold done")
        elif ph == MissionPhase.LANDING:
            down = all(i not in alive or (i in views and views[i].phase in ("landed", "ready"))
                       for i in self.active)
            if down or t - self._phase_since > cfg.landing_timeout_s:
                self.success = self.converged and not self.result.startswith(
                    ("aborted", "vehicle"))
                if not self.result:
                    self.result = "converged" if self.converged else "not converged"
                self._goto(MissionPhase.DONE, t, events,
                           "all landed" if down else "landing timeout")
        return GroundOutput(tuple(out), tuple(events), redesign)

    def _team_settled(self, t: float, views: Mapping[int, AgentView], ids: list[int]
                      ) -> bool | None:
        """Team criterion (module docstring): None when it does not apply (no shape, or the
        estimates do not connect the team), else whether it is met at ``t``."""
        cfg = self.cfg
        if cfg.shape is None or len(ids) < 3:
            return None
        hist = self._team_hist
        flying = all(i in views and views[i].phase == "formation"
                     and views[i].gains_version == self.gains_version
                     and t - views[i].seen_s <= cfg.report_timeout_s for i in ids)
        # the slot each agent reports it flies (gridlock swaps permute them): its shape row
        shape = np.array(cfg.shape, float)
        act = self.active
        for i in ids:
            s_i = views[i].slot if i in views else -1
            if 0 <= s_i < len(act) and 0 <= i < len(shape):
                shape[i] = np.asarray(cfg.shape, float)[act[s_i]]
        e = team_formation_error(views, shape, tuple(ids), cfg.estimate_max_age_s)
        self.team_error = e
        hist.append((t, e if flying and math.isfinite(e) else math.inf))
        while hist and hist[0][0] < t - cfg.converge_hold_s:
            hist.pop(0)
        if not math.isfinite(e) and not flying:
            return False
        if not math.isfinite(e):
            return None
        if len(hist) < 2 or hist[-1][0] - hist[0][0] < 0.5 * cfg.converge_hold_s:
            return False
        return bool(flying and float(np.median([h[1] for h in hist])) <= cfg.converge_error)

    def _needs_restart(self, views: Mapping[int, AgentView]) -> bool:
        """After a redesign, agents hover until told to start again with the new gains."""
        if self.gains_version <= 1 or any(p.cmd.name == "start" for p in self.pending):
            return False
        ids = [i for i in self.active if i not in self.lost]
        return any(i in views and views[i].phase == "hover"
                   and views[i].gains_version == self.gains_version for i in ids)

    @property
    def finished(self) -> bool:
        return self.phase in (MissionPhase.DONE, MissionPhase.ABORTED)


# --------------------------------------------------------------------------- shell


def _now_us() -> int:
    return int(time.time() * 1e6)


class GroundStation:
    """The Zenoh shell of the ground station for one mission.

    ``gains_provider(active) -> bytes`` designs (or loads from cache) the gains file for
    the given vehicle ids; ``out_dir`` receives ``ground.jsonl``.
    """

    def __init__(self, mission: Mission, session: Any, gains_provider: Any,
                 out_dir: Path | None = None, config: GroundConfig | None = None,
                 live: bool = True) -> None:
        from agent.runtime import AgentReport  # the agents' report codec

        self._report_cls = AgentReport
        self.mission = mission
        self.keys = FleetKeys.for_fleet(mission.fleet)
        self.session = session
        self.core = MissionCore(mission.n, config)
        self.epoch = int(time.time() * 1000)
        self._gains_provider = gains_provider
        self._gains: bytes | None = None
        self._lock = threading.Lock()
        self._inbox: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=10000)
        self.rejects = RejectCounter()
        self.views: dict[int, AgentView] = {}
        self.reports: dict[int, Any] = {}
        self.alive: set[int] = set()
        self._live = live
        self._status_seq = 0
        self._t0 = time.monotonic()
        self.out_dir = Path(out_dir) if out_dir else None
        self._record = None
        if self.out_dir:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self._record = open(self.out_dir / "ground.jsonl", "a", buffering=1)  # noqa: SIM115
        self._decls: list[Any] = []
        self._operator: queue.Queue[str] = queue.Queue()

    # ---------------------------------------------------------------- recording
    def log(self, kind: str, **data: Any) -> None:
        rec = {"t": round(time.monotonic() - self._t0, 3), "wall": round(time.time(), 3),
               "kind": kind, **data}
        if self._record:
            self._record.write(json.dumps(rec, default=str) + "\n")

    def say(self, text: str) -> None:
        self.log("event", text=text)
        print(f"[ground {time.monotonic() - self._t0:7.1f}s] {text}", flush=True)

    # ---------------------------------------------------------------- zenoh callbacks
    def _on_report(self, sample: Any) -> None:
        self._put(("report", (str(sample.key_expr), sample.payload.to_bytes())))

    def _on_ack(self, sample: Any) -> None:
        self._put(("ack", sample.payload.to_bytes()))

    def _on_alive(self, sample: Any) -> None:
        self._put(("alive", (str(sample.key_expr), str(sample.kind))))

    def _put(self, item: tuple[str, Any]) -> None:
        try:
            self._inbox.put_nowait(item)
        except queue.Full:
            self.rejects.add("inbox", "full")

    def _on_gains_query(self, query: Any) -> None:
        key = str(query.key_expr)
        try:
            vid = int(key.rsplit("/", 1)[1])
        except ValueError:
            self.rejects.add("gains_query", "key")
            return
        with self._lock:
            gains, version, active = self._gains, self.core.gains_version, self.core.active
        if gains is None or vid not in active:
            query.reply_err(b"no gains for this vehicle")
            return
        reply = GainsReply(vid, version, active, gains).encode()
        query.reply(self.keys.gains(vid), reply)
        self._put(("gains_served", (vid, version)))

    # ---------------------------------------------------------------- setup
    def open(self) -> None:
        s, k = self.session, self.keys
        self._token = s.liveliness().declare_token(k.alive_ground)
        self._cmd_pub = s.declare_publisher(k.command)
        self._status_pub = s.declare_publisher(k.ground_status)
        self._decls += [
            s.declare_subscriber(f"{k.prefix}/uav/*/status", self._on_report),
            s.declare_subscriber(f"{k.prefix}/uav/*/ack", self._on_ack),
            s.liveliness().declare_subscriber(k.alive_uav_all, self._on_alive, history=True),
            s.declare_queryable(k.gains_all, self._on_gains_query),
        ]
        self.design(tuple(range(self.mission.n)))

    def design(self, active: tuple[int, ...]) -> bool:
        """Design (or load) gains for ``active`` and publish them as a new version."""
        t0 = time.monotonic()
        try:
            gains = self._gains_provider(active)
        except Exception as exc:  # gain design errors name the problem; report, keep going
            for e in self.core.gains_failed(str(exc)):
                self.say(e)
            return False
        with self._lock:
            self._gains = gains
            ev = self.core.gains_ready(self.core.gains_version + 1, active)
        for e in ev:
            self.say(f"{e} ({len(gains)} B, {time.monotonic() - t0:.2f} s)")
        return True

    def close(self) -> None:
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # already closed with the session
                pass
        self._decls.clear()
        if self._record:
            self._record.close()
            self._record = None

    def operator(self, command: str) -> None:
        self._operator.put(command)

    # ---------------------------------------------------------------- loop
    def _drain(self, t: float) -> list[tuple[int, int, bool, str]]:
        from protocol.messages import Ack as AckMsg

        acks = []
        while True:
            try:
                kind, item = self._inbox.get_nowait()
            except queue.Empty:
                break
            if kind == "report":
                key, data = item
                try:
                    rep = self._report_cls.decode(data)
                except DecodeError as exc:
                    self.rejects.add("status", exc.reason)
                    continue
                parsed = FleetKeys.parse_uav_key(key)
                if parsed is None or parsed[0] != rep.sender:
                    self.rejects.add("status", "sender")
                    continue
                self.reports[rep.sender] = rep
                nbs = tuple((k, age * 1e-3, q * 1e-3, x * 0.01, y * 0.01,
                             yaw * 1e-3 if yaw != 32767 else float("nan"))
                            for k, age, q, x, y, yaw in rep.neighbours)
                self.views[rep.sender] = AgentView(
                    rep.phase, rep.local_error, rep.failsafes, rep.gains_version,
                    rep.altitude_m, t, nbs, rep.slot)
                self.log("report", **rep.to_record())
            elif kind == "ack":
                try:
                    a = AckMsg.decode(item)
                except DecodeError as exc:
                    self.rejects.add("ack", exc.reason)
                    continue
                acks.append((a.sender, a.command_sequence, a.ok, a.reason))
            elif kind == "alive":
                key, sk = item
                try:
                    vid = int(key.rsplit("/", 1)[1])
                except ValueError:
                    continue
                if "PUT" in sk.upper():
                    self.alive.add(vid)
                    self.say(f"vehicle {vid} alive")
                else:
                    self.alive.discard(vid)
                    self.say(f"vehicle {vid} liveliness lost")
            elif kind == "gains_served":
                self.log("gains_served", vehicle=item[0], version=item[1])
        return acks

    def _send(self, cmd: OutCommand) -> None:
        from protocol.messages import Command as CmdMsg

        msg = CmdMsg(sender=GROUND_SENDER, sequence=cmd.seq, stamp_us=_now_us(),
                     command=cmd.name, target=cmd.target,
                     args={"epoch": float(self.epoch % 2**24),
                           "gains_version": float(self.core.gains_version)})
        self._cmd_pub.put(msg.encode())
        self.log("command", seq=cmd.seq, name=cmd.name)

    def _publish_status(self) -> None:
        self._status_seq += 1
        st = GroundStatus(self.epoch % 2**24, self._status_seq, _now_us(), self.core.phase.value,
                          self.core.gains_version, self.core.active)
        self._status_pub.put(st.encode())

    def status_line(self) -> str:
        parts = [f"{self.core.phase.value:<11}"]
        if math.isfinite(self.core.team_error):
            parts.append(f"team e={self.core.team_error:.3f}")
        for i in range(self.mission.n):
            v = self.views.get(i)
            if i not in self.alive:
                parts.append(f"{i}:--")
                continue
            if v is None:
                parts.append(f"{i}:?")
                continue
            err = f"{v.local_error:.3f}" if math.isfinite(v.local_error) else "-"
            fs = ("!" + ",".join(v.failsafes)) if v.failsafes else ""
            parts.append(f"{i}:{v.phase[:4]} {v.altitude_m:4.1f}m e={err}{fs}")
        return " | ".join(parts)

    def run(self, timeout_s: float, tick_s: float = 0.1) -> bool:
        """Run the mission to the end (or ``timeout_s``); returns the core's success."""
        last_status = last_line = 0.0
        deadline = time.monotonic() + timeout_s
        while not self.core.finished:
            now = time.monotonic()
            t = now - self._t0
            if now > deadline:
                self.say("ground timeout: landing")
                self.core.step(t, frozenset(self.alive), self.views, (), ("land",))
                self.core.result = "ground timeout"
                break
            acks = self._drain(t)
            ops = []
            while not self._operator.empty():
                ops.append(self._operator.get_nowait())
            with self._lock:
                out = self.core.step(t, frozenset(self.alive), self.views, tuple(acks), tuple(ops))
            for e in out.events:
                self.say(e)
            for c in out.commands:
                self._send(c)
            if out.redesign_for is not None:
                self.say(f"redesigning gains for {list(out.redesign_for)}")
                self.design(out.redesign_for)
            if now - last_status >= 0.5:
                last_status = now
                self._publish_status()
                if self.core.phase == MissionPhase.FORMATION and \
                        math.isfinite(self.core.team_error):
                    self.log("team", err=round(self.core.team_error, 4))
            if self._live and now - last_line >= 2.0:
                last_line = now
                print(f"[ground {t:7.1f}s] {self.status_line()}", file=sys.stdout, flush=True)
            time.sleep(tick_s)
        # a few more status beats so agents see the final phase
        for _ in range(3):
            self._publish_status()
            time.sleep(0.1)
        self.log("result", success=self.core.success, converged=self.core.converged,
                 result=self.core.result, converged_at=self.core.converged_at_s,
                 altitude_at=self.core.altitude_at_s, rejects=self.rejects.snapshot())
        self.say(f"mission {self.core.phase.value}: {self.core.result} "
                 f"(success={self.core.success})")
        return self.core.success
