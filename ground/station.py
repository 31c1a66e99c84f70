"""The ground station's Zenoh shell around the pure mission core
(``ground.mission_core.MissionCore``).

:class:`GroundStation` holds the Zenoh session and does the I/O: its liveliness token, the
gains queryable on ``FleetKeys.gains(id)`` (answering with a
``protocol.messages.GainsReply``), the command publisher (``protocol.messages.Command``)
and ground heartbeat (``protocol.messages.GroundStatus``), the agents' report and ack
subscribers, the agents' liveliness, the run record ``ground.jsonl`` and a live text status
line. Zenoh callbacks only queue what arrived; the mission loop decodes and feeds it to the
core, so the core is only touched from one thread (the gains queryable reads it under a
lock).
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import zenoh

from ground.mission_core import (
    AgentView,
    GroundConfig,
    MissionCore,
    OutCommand,
    team_formation_error,
)
from ground.steering import MANUAL_HOLD_S, SteerSource
from protocol.errors import RejectCounter
from protocol.keys import FleetKeys
from protocol.messages import (
    GROUND_SENDER,
    YAW_UNKNOWN_MRAD,
    Ack,
    AgentPhase,
    AgentReport,
    Command,
    CommandName,
    GainsReply,
    GroundStatus,
    MissionPhase,
    Steer,
    decode_counted,
)
from protocol.mission import Mission
from protocol.records import JsonlWriter

__all__ = ["GainsProvider", "GroundStation", "StationObserver", "team_formation_error"]

#: ``provider(active) -> gains file bytes`` (``protocol.gains_file``) for the vehicle ids
#: ``active``: designs the gains (or loads them from a cache); raises when it cannot
GainsProvider = Callable[[tuple[int, ...]], bytes]


class StationObserver(Protocol):
    """Sees what the station sees (the dashboard, the live Foxglove server): called from
    the mission loop's thread; ``t`` is the station's mission clock (s)."""

    def on_report(self, record: dict[str, object], view: AgentView, t: float) -> None: ...

    def on_command(self, seq: int, name: str, t: float) -> None: ...

    def on_ack(self, vehicle: int, seq: int, ok: bool, reason: str, t: float) -> None: ...

    def on_event(self, text: str, t: float) -> None: ...

    def on_status(self, phase: str, team_error: float, alive: frozenset[int], t: float
                  ) -> None: ...


class _Declaration(Protocol):
    """A Zenoh declaration (subscriber, queryable) the shell undeclares on close."""

    def undeclare(self) -> None: ...


# what the Zenoh callbacks queue for the mission loop


@dataclass(frozen=True)
class _ReportIn:
    key: str
    data: bytes


@dataclass(frozen=True)
class _AckIn:
    data: bytes


@dataclass(frozen=True)
class _AliveIn:
    key: str
    alive: bool  # token declared (True) or gone (False)


@dataclass(frozen=True)
class _GainsServed:
    vehicle_id: int
    version: int


_Inbound = _ReportIn | _AckIn | _AliveIn | _GainsServed


#: command sequence numbers on the wire follow the wall clock: SEQ_PER_S per second since
#: SEQ_ORIGIN_S (2024-01-01 UTC), so a restarted ground continues above every number the
#: previous run used (agents refuse numbers older than the last they acted on) unless it
#: sent more than SEQ_PER_S new commands per second on average; u32 lasts until 2057
SEQ_ORIGIN_S = 1_704_067_200
SEQ_PER_S = 4


def clock_sequence(wall_s: float) -> int:
    """The smallest command sequence number the ground may use at wall time ``wall_s``."""
    return max(1, int((wall_s - SEQ_ORIGIN_S) * SEQ_PER_S))


def _now_us() -> int:
    """Wall-clock microseconds (message stamps)."""
    return int(time.time() * 1e6)


class GroundStation:
    """The Zenoh shell of the ground station for one mission.

    ``session``: an open Zenoh session (the caller closes it); ``gains_provider``: see
    :data:`GainsProvider`; ``out_dir`` receives ``ground.jsonl``; ``live``: print a status
    line every 2 s. :meth:`open` declares everything and designs the first gains,
    :meth:`run` flies the mission, :meth:`close` undeclares.
    """

    def __init__(self, mission: Mission, session: zenoh.Session,
                 gains_provider: GainsProvider, out_dir: Path | None = None,
                 config: GroundConfig | None = None, live: bool = True) -> None:
        self.mission = mission
        self.keys = FleetKeys.for_fleet(mission.fleet)
        self.session = session
        self.core = MissionCore(mission.n, config)
        self.epoch = int(time.time() * 1000)
        self._gains_provider = gains_provider
        self._gains: bytes | None = None
        self._lock = threading.Lock()
        self._inbox: queue.Queue[_Inbound] = queue.Queue(maxsize=10000)
        self.rejects = RejectCounter()
        self.views: dict[int, AgentView] = {}
        self.reports: dict[int, AgentReport] = {}
        self.alive: set[int] = set()
        self._live = live
        self._status_seq = 0
        self._t0 = time.monotonic()
        self.out_dir = Path(out_dir) if out_dir else None
        self._record: JsonlWriter | None = None
        if self.out_dir:  # one write per line: a kill -9 leaves whole lines only
            self._record = JsonlWriter(self.out_dir / "ground.jsonl")
        self._decls: list[_Declaration] = []
        self._token: zenoh.LivelinessToken | None = None
        self._cmd_pub: zenoh.Publisher | None = None
        self._status_pub: zenoh.Publisher | None = None
        self._operator: queue.Queue[str] = queue.Queue()
        #: dashboards and live views; an observer's error is counted, never fatal
        self.observers: list[StationObserver] = []
        # the core numbers commands 1, 2, ...; the wire numbers follow the clock
        self._wire_seq: dict[int, int] = {}
        self._core_seq: dict[int, int] = {}
        self._last_wire_seq = 0
        # leader-follower (ground.steering): the operator's steering of the leader
        self.leader = mission.formation.leader
        self.steer_source = SteerSource(tuple(mission.formation.steer),
                                        float(mission.sim.speed_factor or 1.0))
        self._steer_pub: zenoh.Publisher | None = None
        self._steer_seq = 0
        self._last_steer = -1e9
        self._steered = False

    def _notify(self, method: str, *args: object) -> None:
        for obs in self.observers:
            try:
                getattr(obs, method)(*args)
            except Exception as exc:  # a view must never stop the mission
                self.rejects.add("observer", type(exc).__name__)

    # ---------------------------------------------------------------- recording
    def log(self, kind: str, **data: object) -> None:
        """Append one record to ``ground.jsonl`` (monotonic ``t`` and ``wall`` seconds)."""
        rec = {"t": round(time.monotonic() - self._t0, 3), "wall": round(time.time(), 3),
               "kind": kind, **data}
        if self._record:
            self._record.write(rec, default=str)

    def say(self, text: str) -> None:
        """Log an event and print it."""
        self.log("event", text=text)
        self._notify("on_event", text, time.monotonic() - self._t0)
        print(f"[ground {time.monotonic() - self._t0:7.1f}s] {text}", flush=True)

    # ---------------------------------------------------------------- zenoh callbacks
    def _on_report(self, sample: zenoh.Sample) -> None:
        self._put(_ReportIn(str(sample.key_expr), sample.payload.to_bytes()))

    def _on_ack(self, sample: zenoh.Sample) -> None:
        self._put(_AckIn(sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._put(_AliveIn(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def _put(self, item: _Inbound) -> None:
        try:
            self._inbox.put_nowait(item)
        except queue.Full:
            self.rejects.add("inbox", "full")

    def _on_gains_query(self, query: zenoh.Query) -> None:
        vid = FleetKeys.parse_trailing_id(str(query.key_expr))
        if vid is None:
            self.rejects.add("gains_query", "key")
            return
        with self._lock:
            gains, version, active = self._gains, self.core.gains_version, self.core.active
        if gains is None or vid not in active:
            query.reply_err(b"no gains for this vehicle")
            return
        reply = GainsReply(vid, version, active, gains).encode()
        query.reply(self.keys.gains(vid), reply)
        self._put(_GainsServed(vid, version))

    # ---------------------------------------------------------------- setup
    def open(self) -> None:
        """Declare the token, publishers, subscribers and the gains queryable, then design
        the gains for the whole team."""
        s, k = self.session, self.keys
        self._token = s.liveliness().declare_token(k.alive_ground)
        self._cmd_pub = s.declare_publisher(k.command)
        self._status_pub = s.declare_publisher(k.ground_status)
        if self.leader is not None:
            self._steer_pub = s.declare_publisher(k.steer)
        self._decls += [
            s.declare_subscriber(k.uav_all("status"), self._on_report),
            s.declare_subscriber(k.uav_all("ack"), self._on_ack),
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
        """Undeclare everything and close the run record (idempotent)."""
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # already closed with the session
                pass
        self._decls.clear()
        if self._record:
            self._record.close()
            self._record = None

    def steer(self, forward_mps: float, right_mps: float, yaw_rate_dps: float,
              hold_s: float = MANUAL_HOLD_S) -> None:
        """A manual steering command for the leader (dashboard, keyboard): flown for
        ``hold_s`` seconds unless repeated (any thread)."""
        self.steer_source.manual(time.monotonic() - self._t0, forward_mps, right_mps,
                                 yaw_rate_dps, hold_s)

    def send_steer(self, t: float) -> None:
        """Leader-follower: send the operator's command to the leader (5 per second while
        there is one, and one zero command when it ends), only while the formation flies."""
        if self._steer_pub is None or self.leader is None or t - self._last_steer < 0.2:
            return
        cmd = self.steer_source.command(t, self.core.steering_since
                                        if self.core.steering else None) \
            if self.core.phase == MissionPhase.FORMATION else None
        if cmd is None:
            if not self._steered:
                return
            cmd, self._steered = (0.0, 0.0, 0.0), False
        else:
            self._steered = True
        self._last_steer = t
        self._steer_seq = max(self._steer_seq + 1, clock_sequence(time.time()))
        msg = Steer(GROUND_SENDER, self._steer_seq, _now_us(), self.leader, *cmd, valid_s=1.0)
        self._steer_pub.put(msg.encode())
        self.log("steer", f=round(cmd[0], 3), r=round(cmd[1], 3), w=round(cmd[2], 3))

    def operator(self, command: str) -> None:
        """Queue an operator command (start, hold, land, abort) for the next tick."""
        self._operator.put(command)

    # ---------------------------------------------------------------- loop
    def poll_inputs(self, t: float) -> list[tuple[int, int, bool, str]]:
        """Handle everything the callbacks queued (at core time ``t``): decode reports
        into :class:`AgentView` s, acks into ``(vehicle, seq, ok, reason)``, presence into
        :attr:`alive`. Returns the acks for the core's next step."""
        acks = []
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, _ReportIn):
                rep: AgentReport | None = decode_counted(item.data, "status", self.rejects,
                                                         AgentReport.decode)
                if rep is None:
                    continue
                parsed = FleetKeys.parse_uav_key(item.key)
                if parsed is None or parsed[0] != rep.sender:
                    self.rejects.add("status", "sender")
                    continue
                self.reports[rep.sender] = rep
                self.views[rep.sender] = view_of(rep, t)
                self.log("report", **rep.to_record())
                self._notify("on_report", rep.to_record(), self.views[rep.sender], t)
            elif isinstance(item, _AckIn):
                a: Ack | None = decode_counted(item.data, "ack", self.rejects, Ack.decode)
                if a is None:
                    continue
                core_seq = self._core_seq.get(a.command_sequence)
                if core_seq is None:
                    self.rejects.add("ack", "unknown_command")
                    continue
                acks.append((a.sender, core_seq, a.ok, a.reason))
                self._notify("on_ack", a.sender, core_seq, a.ok, a.reason, t)
            elif isinstance(item, _AliveIn):
                vid = FleetKeys.parse_trailing_id(item.key)
                if vid is None:
                    continue
                if item.alive:
                    self.alive.add(vid)
                    self.say(f"vehicle {vid} alive")
                else:
                    self.alive.discard(vid)
                    self.say(f"vehicle {vid} liveliness lost")
            else:
                self.log("gains_served", vehicle=item.vehicle_id, version=item.version)
        return acks

    def wire_sequence(self, core_seq: int) -> int:
        """The wire sequence number of the core's command ``core_seq`` (assigned on first
        send from the clock, :func:`clock_sequence`; resends keep it)."""
        wire = self._wire_seq.get(core_seq)
        if wire is None:
            wire = max(self._last_wire_seq + 1, clock_sequence(time.time()))
            self._last_wire_seq = wire
            self._wire_seq[core_seq] = wire
            self._core_seq[wire] = core_seq
        return wire

    def send_command(self, cmd: OutCommand) -> None:
        """Publish ``cmd`` with its wire sequence number (:meth:`wire_sequence`), the time
        of this transmission (``stamp_us``, ground wall clock: agents refuse copies older
        than the mission's ``security.command_window_s``), the run epoch and the current
        gains version as arguments."""
        if self._cmd_pub is None:
            raise RuntimeError("GroundStation.open() must be called before sending commands")
        msg = Command(sender=GROUND_SENDER, sequence=self.wire_sequence(cmd.seq),
                      stamp_us=_now_us(),
                      command=str(cmd.name), target=cmd.target,
                      args={"epoch": float(self.epoch % 2**24),
                            "gains_version": float(self.core.gains_version)})
        self._cmd_pub.put(msg.encode())
        self.log("command", seq=cmd.seq, wire_seq=msg.sequence, name=str(cmd.name))
        self._notify("on_command", cmd.seq, str(cmd.name), time.monotonic() - self._t0)

    def publish_status(self) -> None:
        """Publish one ground heartbeat."""
        if self._status_pub is None:
            raise RuntimeError("GroundStation.open() must be called before publishing status")
        self._status_seq += 1
        st = GroundStatus(self.epoch % 2**24, self._status_seq, _now_us(), self.core.phase.value,
                          self.core.gains_version, self.core.active)
        self._status_pub.put(st.encode())

    def status_line(self) -> str:
        """One line: mission phase, team error, and per vehicle phase, altitude, error."""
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
                self.core.step(t, frozenset(self.alive), self.views, (), (CommandName.LAND,))
                self.core.result = "ground timeout"
                break
            acks = self.poll_inputs(t)
            ops = []
            while not self._operator.empty():
                ops.append(self._operator.get_nowait())
            with self._lock:
                out = self.core.step(t, frozenset(self.alive), self.views, tuple(acks), tuple(ops))
            for e in out.events:
                self.say(e)
            for c in out.commands:
                self.send_command(c)
            self.send_steer(t)
            self._notify("on_status", self.core.phase.value, self.core.team_error,
                         frozenset(self.alive), t)
            if out.redesign_for is not None:
                self.say(f"redesigning gains for {list(out.redesign_for)}")
                self.design(out.redesign_for)
            if now - last_status >= 0.5:
                last_status = now
                self.publish_status()
                if self.core.phase == MissionPhase.FORMATION and \
                        math.isfinite(self.core.team_error):
                    self.log("team", err=round(self.core.team_error, 4))
            if self._live and now - last_line >= 2.0:
                last_line = now
                print(f"[ground {t:7.1f}s] {self.status_line()}", file=sys.stdout, flush=True)
            time.sleep(tick_s)
        # a few more status beats so agents see the final phase
        for _ in range(3):
            self.publish_status()
            time.sleep(0.1)
        self._notify("on_status", self.core.phase.value, self.core.team_error,
                     frozenset(self.alive), time.monotonic() - self._t0)
        self.log("result", success=self.core.success, converged=self.core.converged,
                 result=self.core.result, converged_at=self.core.converged_at_s,
                 altitude_at=self.core.altitude_at_s, rejects=self.rejects.snapshot(),
                 steer_since=self.core.steering_since, steer_done=self.core.steer_done_at,
                 reconverged_at=self.core.reconverged_at_s)
        self.say(f"mission {self.core.phase.value}: {self.core.result} "
                 f"(success={self.core.success})")
        return self.core.success


def view_of(report: AgentReport, seen_s: float) -> AgentView:
    """The core's view of an agent from its report (wire units -> s, m, rad)."""
    nbs = tuple((k, age * 1e-3, q * 1e-3, x * 0.01, y * 0.01,
                 yaw * 1e-3 if yaw != YAW_UNKNOWN_MRAD else float("nan"))
                for k, age, q, x, y, yaw in report.neighbours)
    return AgentView(AgentPhase(report.phase), report.local_error, report.failsafes,
                     report.gains_version, report.altitude_m, seen_s, nbs, report.slot)
