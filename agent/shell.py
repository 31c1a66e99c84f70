"""The agent's asyncio shell: wires camera -> vision link -> core -> autopilot, and the
core to the swarm over the transport.

:class:`AgentShell` runs the control loop on asyncio at ``flight.control_rate_hz``. Each
tick it gathers the core's inputs (ground commands and status, liveliness, the neighbours'
status reports, the fixes from the vision link), steps the pure :class:`agent.core.AgentCore`
and applies its output (setpoint to the autopilot; acks, status and coordination messages
to the transport). The vision work (``agent.vision_link``: feature extraction, matching,
relative pose) runs behind a :class:`agent.vision_link.VisionPort`: a thin pump thread here
keeps its networking, the compute runs in a worker process of its own
(``agent.vision_worker``; ``vision_process = False`` runs it on the pump thread), so the
control loop never waits for it and never shares a GIL with it. While a crashed worker
restarts, the core sees ``vision_ready`` False and holds. Every external input is decoded
strictly; rejects are counted and reported in status.

CPU accounting: thread CPU seconds per stage (``core``: fusion and control;
``autopilot``: the MAVSDK link, its Python side and native threads; ``shell``: the rest of
the tick; ``transport``: Zenoh's threads, camera frames included; ``vision_pump`` and the
worker's ``extract``, ``encode``, ``match``, ``estimate``, ``vision_other``) are summed
since start and written with every status record (``cpu``).

Collaborators are typed by protocol: ``protocol.transport.Transport``,
``agent.autopilot.Autopilot``, ``agent.camera.Camera``.

Link work sharing: each sensing link's pose is estimated at one end while that end keeps
reporting fresh estimates of the other; the other end inverts it (:meth:`use_reciprocal`)
and estimates itself only when the primary's estimates stop (:meth:`estimates_link`).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from agent.autopilot import Autopilot
from agent.camera import Camera
from agent.clock_sync import ClockSync, due
from agent.command_gate import CommandGate, GateConfig
from agent.control.heading import consensus_for
from agent.control.switching import SwitchingController
from agent.controller import GainsController
from agent.core import AgentCore, CoreConfig
from agent.cpu_stages import thread_cpu_groups
from agent.link_budget import agent_link_budget
from agent.status import build_report, second_hand_fixes
from agent.types import Ack, AgentInputs, Command, FormationController, NeighbourFix
from agent.vision_jobs import EngineConfig, StageCpu
from agent.vision_link import LinkCounters, VisionExecutor, VisionLink, VisionPort, VisionStats
from agent.vision_worker import ProcessVision
from protocol import coord
from protocol.coord import CoordMessage
from protocol.errors import RejectCounter
from protocol.geometry import rot2
from protocol.keys import FleetKeys
from protocol.messages import (
    YAW_UNKNOWN_MRAD,
    AgentPhase,
    AgentReport,
    GainsReply,
    GroundStatus,
    LeadVelocity,
    MissionPhase,
    Steer,
    decode_counted,
)
from protocol.messages import Ack as AckMessage
from protocol.messages import Command as CommandMessage
from protocol.mission import Mission
from protocol.records import JsonlWriter
from protocol.transport import Inbox, Presence, Received, Transport

#: what the ground's gains reply hands the controller factory: (gains file, active ids)
GainsOffer = tuple[bytes, tuple[int, ...]]


def _wall_us(monotonic_s: float) -> int:
    """Wall-clock microseconds of an instant given on ``time.monotonic()``."""
    return int((time.time() - (time.monotonic() - monotonic_s)) * 1e6)


class AgentShell:
    """One vehicle's agent process around its pure core (module docstring).

    ``clock_us``: the simulator clock (µs) when flying in simulation: every time the core
    sees is then simulated seconds, consistent with frame stamps at any speed factor.
    ``out_dir``: where ``agent<id>.jsonl`` (events, estimates, status) is appended.
    """

    #: use a neighbour's estimate of us (inverted) when our own estimate of it is older (s)
    RECIPROCAL_AFTER_S = 1.0
    #: the backup end of a link estimates itself when the primary's newest estimate of it
    #: is older than this (s)
    SHARE_STALE_S = 2.0

    def __init__(self, mission: Mission, vehicle_id: int, transport: Transport,
                 autopilot: Autopilot, camera: Camera | None, out_dir: Path | None = None,
                 log: Callable[[str], None] | None = None,
                 clock_us: Callable[[], int | None] | None = None) -> None:
        self.mission = mission
        self.vid = int(vehicle_id)
        self.keys = FleetKeys.for_fleet(mission.fleet)
        self.transport = transport
        self.autopilot = autopilot
        self.camera = camera
        self.flight = mission.flight
        #: the ground counts as gone after this long without its status (s, the agent's
        #: clock): 3, or the link lease on a lossy radio (``agent.cli``)
        self.ground_status_s = 3.0
        self.rejects = RejectCounter()
        #: identity, sequence and freshness of ground commands (agent.command_gate)
        self.command_gate = CommandGate(GateConfig(window_s=mission.security.command_window_s))
        self._print = log or (lambda s: print(s, flush=True))
        self._t0 = time.monotonic()
        self._clock_us = clock_us
        self.sim_time = clock_us is not None
        #: neighbours' clock offsets and the team clock, from the status exchange
        self.clock_sync = ClockSync(self.vid)
        self._clock_steps: dict[int, int] = {}  # steps per neighbour as of the last tick
        #: clock seconds per wall second (the simulator clock's rate; None: nominal speed)
        self.clock_rate: Callable[[], float] | None = None
        shape = np.asarray(mission.formation.shape, float)
        self.core: AgentCore[GainsOffer] = AgentCore(
            self.vid, shape, CoreConfig(flight=mission.flight, leader=mission.formation.leader,
                                        heading=consensus_for(mission, self.vid)),
            controller_factory=self._make_controller)
        self.graph_neighbours = mission.formation.neighbours(self.vid)
        self._fix_lock = threading.Lock()
        self._fixes: list[NeighbourFix] = []
        self._stop = threading.Event()
        self._ground_phase = ""
        self._ground_active: tuple[int, ...] = ()
        self._gains_wanted = True
        self._gains_fetching = False
        self._last_ground_status = -1e9
        self._ack_seq = 0
        self._status_seq = 0
        self._vision_stats = VisionStats()
        self.link_counters = LinkCounters(self.now)
        #: one budget for everything sent to the neighbours (features, status, coordination)
        self.link_budget = agent_link_budget(mission)
        #: coordination messages waiting for link tokens, oldest first
        self._coord_out: deque[bytes] = deque(maxlen=32)
        self._record: JsonlWriter | None = None
        if out_dir is not None:  # one write per line: a kill -9 leaves whole lines only
            self._record = JsonlWriter(Path(out_dir) / f"agent{self.vid}.jsonl")
        self.drop_features = 0.0  # receive-side loss injected on the feature streams
        self.vision_ready = False
        #: run the vision engine in a worker process (else on the pump thread)
        self.vision_process = True
        self.cpu = StageCpu()
        self._main_tid: int | None = None
        self._pump_tid: int | None = None
        #: the vision pump, once the vision thread made it
        self.vision_link: VisionLink | None = None
        #: the link made by open_inputs (its feature subscriptions declared with the rest),
        #: started by the vision thread; or why it could not be made
        self._new_link: VisionLink | Exception | None = None
        #: control ticks run, and those that started more than one period late
        self.ticks = 0
        self.ticks_late = 0
        self.exit_code = 0
        self._close: list[tuple[int, float, float]] = []
        self._nb_vel: list[tuple[int, float, float, float]] = []
        self._nb_alt: list[tuple[int, float, float]] = []  # 3-D formations
        self._vision_fix_s: dict[int, float] = {}  # newest own vision fix stamp per neighbour
        self._last_recip: dict[int, tuple[int, int, int]] = {}
        self._recip_seen_s: dict[int, float] = {}  # newest estimate of us by each neighbour
        #: link work sharing on (module docstring)
        self.share_links = True
        # inputs, opened by open_inputs()
        self._presence: Presence | None = None
        self._ground_presence: Presence | None = None
        self._cmd_inbox: Inbox | None = None
        self._gstatus_inbox: Inbox | None = None
        self._coord_inbox: Inbox | None = None
        self._nb_status: dict[int, Inbox] = {}
        # leader-follower (agent.control.leader): the operator's steering (leader only,
        # gated like commands) and the neighbours' feed-forwards
        self.leader = mission.formation.leader
        self.steer_gate = CommandGate(GateConfig(window_s=mission.security.command_window_s))
        self._steer_inbox: Inbox | None = None
        self._lead_inboxes: dict[int, Inbox] = {}
        self._lead_seq = 0
        self._last_lead_pub = -1e9

    # ---------------------------------------------------------------- clock and logging
    def now(self) -> float:
        """Seconds: simulated time in simulation, else monotonic since start."""
        if self._clock_us is not None:
            t = self._clock_us()
            if t is not None:
                return t * 1e-6
        return time.monotonic() - self._t0

    def _clock_at_us(self, monotonic_s: float) -> int:
        """This agent's clock (µs) at an instant given on ``time.monotonic()``."""
        speed = float(self.mission.sim.speed_factor or 1.0) if self.sim_time else 1.0
        if self.clock_rate is not None:
            speed = self.clock_rate()
        return int(self.now() * 1e6 - (time.monotonic() - monotonic_s) * speed * 1e6)

    def log(self, text: str) -> None:
        """Print one event line and record it."""
        self._print(f"[agent{self.vid} {self.now():7.1f}s] {text}")
        self.record("event", text=text)

    def record(self, kind: str, **data: object) -> None:
        """Append one ``kind`` record with ``data`` to the run log (if there is one)."""
        if self._record is not None:
            self._record.write({"t": round(self.now(), 3), "wall": time.time(),
                                "kind": kind, **data})

    @property
    def vision_stats(self) -> dict[str, float]:
        """A copy of the vision link's counters and timings."""
        return self._vision_stats.snapshot()

    @property
    def ground_phase(self) -> str:
        """The ground's mission phase from its newest status ("" before one)."""
        return self._ground_phase

    @property
    def ground_active(self) -> tuple[int, ...]:
        """The vehicles the ground's current gains were designed for."""
        return self._ground_active

    # ---------------------------------------------------------------- gains
    def _make_controller(self, gains: GainsOffer) -> FormationController:
        text, active = gains
        sw = self.mission.formation.switching
        if sw is not None and len(active) == self.mission.n:  # agent.control.switching
            return SwitchingController(text, active, self.vid, self.flight, sw)
        return GainsController(text, active, self.vid, self.flight,
                               gridlock=self.flight.gridlock)

    def _fetch_gains(self) -> None:
        """Query the ground's gains queryable (blocking; runs on a worker thread)."""
        try:
            for reply in self.transport.query(self.keys.gains(self.vid), timeout_s=3.0):
                gr: GainsReply | None = decode_counted(reply.payload, "gains", self.rejects,
                                                       GainsReply.decode)
                if gr is None:
                    continue
                if gr.vehicle_id != self.vid:
                    self.rejects.add("gains", "vehicle")
                    continue
                err = self.core.set_gains((gr.gains, gr.active), gr.gains_version)
                ctrl = self.core.controller
                if err or ctrl is None:
                    self.log(f"gains v{gr.gains_version} refused: {err}")
                else:
                    self.log(f"gains v{gr.gains_version} installed: slot {ctrl.slot}, "
                             f"neighbours {list(ctrl.neighbours)}")
                    self._gains_wanted = False
                break
        except Exception as exc:  # ground not up yet, session closing, ...
            self.record("gains_fetch_failed", error=f"{type(exc).__name__}: {exc}")
        finally:
            self._gains_fetching = False

    # ---------------------------------------------------------------- inputs
    def open_inputs(self) -> None:
        """Presence token and watchers, ground command and status subscriptions, and the
        publishers of this vehicle's own streams, all at once (the agent's CLI calls this
        right after the session opens; :meth:`run` does if nobody has)."""
        if self._presence is not None:
            return
        tr, k = self.transport, self.keys
        tr.declare_publishers([k.features(self.vid), k.status(self.vid), k.coord(self.vid),
                               k.ack(self.vid),
                               *((k.lead(self.vid),) if self.leader is not None else ())])
        tr.declare_token(k.alive_uav(self.vid))
        self._presence = tr.watch_presence(k.alive_uav_all)
        self._ground_presence = tr.watch_presence(k.alive_ground)
        self._cmd_inbox = tr.subscribe(k.command, maxsize=64)
        self._gstatus_inbox = tr.subscribe(k.ground_status, maxsize=16)
        self._nb_status = {j: tr.subscribe(k.status(j), maxsize=4)
                           for j in self.graph_neighbours}
        self._coord_inbox = tr.subscribe(k.uav_all("coord"), maxsize=256)
        if self.leader is not None:
            if self.leader == self.vid:
                self._steer_inbox = tr.subscribe(k.steer, maxsize=64)
            self._lead_inboxes = {j: tr.subscribe(k.lead(j), maxsize=16)
                                  for j in self.graph_neighbours}
        if self.camera is not None:
            try:  # subscribes the neighbours' feature streams; started by the vision thread
                self._new_link = VisionLink(
                    self.vision_port(), self.vision_executor if self.vision_process else None)
            except Exception as exc:  # reported by the vision thread (exit 3)
                self._new_link = exc

    def poll_commands(self) -> tuple[Command, ...]:
        """The ground commands received since the last call that are for this vehicle."""
        out = []
        items = self._cmd_inbox.drain() if self._cmd_inbox is not None else []
        for item in items:
            msg: CommandMessage | None = decode_counted(item.payload, "cmd", self.rejects,
                                                        CommandMessage.decode)
            if msg is None:
                continue
            if msg.target not in (-1, self.vid):
                continue
            verdict = self.command_gate.check(msg.sender, msg.sequence, msg.stamp_us,
                                              _wall_us(item.recv_time_s))
            if not verdict.passes:
                self.rejects.add("cmd", verdict.value)
                self.record("cmd_refused", seq=msg.sequence, command=msg.command,
                            reason=verdict.value)
                continue
            epoch = int(msg.args.get("epoch", 0))
            out.append(Command(epoch, msg.sequence, msg.command,
                               int(msg.args.get("gains_version", 0))))
        return tuple(out)

    # ---------------------------------------------------------------- leader-follower
    def poll_steer(self) -> tuple[tuple[float, float, float, float, float], ...]:
        """The operator's steering commands for this vehicle received since the last call
        (leader only): decoded strictly, for this target, through the command gate
        (identity, order, freshness); ``(t_s, forward, right, yaw_rate_dps, valid_s)``."""
        out = []
        items = self._steer_inbox.drain() if self._steer_inbox is not None else []
        for item in items:
            msg: Steer | None = decode_counted(item.payload, "steer", self.rejects, Steer.decode)
            if msg is None:
                continue
            if msg.target != self.vid:
                self.rejects.add("steer", "target")
                continue
            verdict = self.steer_gate.check(msg.sender, msg.sequence, msg.stamp_us,
                                            _wall_us(item.recv_time_s))
            if verdict.value != "accept":
                if not verdict.passes:
                    self.rejects.add("steer", verdict.value)
                continue
            t = self.now()
            out.append((t, msg.forward_mps, msg.right_mps, msg.yaw_rate_dps, msg.valid_s))
            self.record("steer", f=round(msg.forward_mps, 3), r=round(msg.right_mps, 3),
                        w=round(msg.yaw_rate_dps, 3), valid=round(msg.valid_s, 3))
        return tuple(out)

    def poll_lead(self) -> tuple[tuple[int, float, float, float, float, int], ...]:
        """The neighbours' feed-forwards received since the last call (newest per
        neighbour; the sender must be the vehicle on the key)."""
        out = []
        t = self.now()
        for j, inbox in self._lead_inboxes.items():
            items = inbox.drain()
            if not items:
                continue
            msg: LeadVelocity | None = decode_counted(items[-1].payload, "lead", self.rejects,
                                                      LeadVelocity.decode)
            if msg is None:
                continue
            if msg.sender != j:
                self.rejects.add("lead", "sender")
                continue
            out.append((j, t, msg.forward_mps, msg.right_mps, msg.yaw_rate_dps, msg.hops))
        return tuple(out)

    def _publish_lead(self, t: float, lead: tuple[float, float, float, int] | None) -> None:
        """Share this agent's feed-forward (at most 4 per simulated second)."""
        if lead is None or not due(t, self._last_lead_pub, 0.25):
            return
        self._last_lead_pub = t
        self._lead_seq += 1
        lim = 49.0
        f, r = (max(-lim, min(lim, float(x))) for x in lead[:2])
        w = max(-359.0, min(359.0, float(lead[2])))
        msg = LeadVelocity(self.vid, self._lead_seq, int(time.time() * 1e6), f, r, w,
                           min(255, int(lead[3])))
        data = msg.encode()
        self.transport.publish(self.keys.lead(self.vid), data)
        self.link_counters.count_tx(len(data))
        self.record("lead", f=round(f, 3), r=round(r, 3), w=round(w, 3), hops=msg.hops,
                    src=self.core.lead.source if self.core.lead is not None else None)

    def poll_ground_status(self) -> None:
        """Take in the ground's status messages received since the last call (mission phase,
        active set; a new gains version triggers a gains fetch)."""
        items = self._gstatus_inbox.drain() if self._gstatus_inbox is not None else []
        for item in items:
            st: GroundStatus | None = decode_counted(item.payload, "ground_status",
                                                     self.rejects, GroundStatus.decode)
            if st is None:
                continue
            self.command_gate.observe_ground_clock(st.epoch, st.stamp_us,
                                                   _wall_us(item.recv_time_s))
            self.steer_gate.observe_ground_clock(st.epoch, st.stamp_us,
                                                 _wall_us(item.recv_time_s))
            self._last_ground_status = self.now()
            self._ground_phase = st.phase
            self._ground_active = st.active
            if st.gains_version != self.core.gains_version and self.vid in st.active:
                self._gains_wanted = True

    def _alive(self) -> frozenset[int]:
        ids = set()
        keys = self._presence.alive() if self._presence is not None else set()
        for key in keys:
            vid = FleetKeys.parse_trailing_id(key)
            if vid is not None:
                ids.add(vid)
        return frozenset(ids)

    def neighbours_now(self) -> tuple[int, ...]:
        """Current sensing neighbours: the controller's (gridlock swaps change them), else
        the mission graph's."""
        ctrl = self.core.controller
        return tuple(ctrl.neighbours) if ctrl is not None else tuple(self.graph_neighbours)

    def _ensure_status_subscriptions(self) -> None:
        """Follow slot swaps: subscribe to the status of a vehicle that became a neighbour,
        unsubscribe from one that is no longer a neighbour."""
        now = set(self.neighbours_now())
        for j in now:
            if j not in self._nb_status:
                self._nb_status[j] = self.transport.subscribe(self.keys.status(j), maxsize=4)
        for j in [j for j in self._nb_status if j not in now]:
            self.transport.unsubscribe(self._nb_status.pop(j))

    def decode_coord(self, items: list[Received]) -> tuple[CoordMessage, ...]:
        """Decoded coordination messages of other vehicles from received ``items``; the
        sender index must be the vehicle on the key (coordinator index k is vehicle
        ``active[k]`` of the gains). Empty unless the controller resolves gridlock."""
        ctrl = self.core.controller
        if not items or ctrl is None or not ctrl.resolves_gridlock:
            return ()
        active = ctrl.active
        out = []
        for it in items:
            msg: CoordMessage | None = decode_counted(it.payload, "coord", self.rejects,
                                                      coord.decode)
            if msg is None:
                continue
            parsed = FleetKeys.parse_uav_key(it.key)
            if parsed is None:
                self.rejects.add("coord", "key")
                continue
            vid = parsed[0]
            if not 0 <= msg.sender < len(active) or active[msg.sender] != vid:
                self.rejects.add("coord", "sender")
                continue
            if vid != self.vid:
                out.append(msg)
        return tuple(out)

    def _clock_resync(self) -> frozenset[int]:
        """Neighbours whose clock offset estimate restarted since the last tick (a clock
        step on either side: ``agent.clock_sync``), for the core to start their tracks
        again (``AgentInputs.resync``)."""
        steps = self.clock_sync.steps_by_peer()
        out = frozenset(j for j, n in steps.items() if n != self._clock_steps.get(j, 0))
        self._clock_steps = steps
        return out

    def _coord_messages(self) -> tuple[CoordMessage, ...]:
        items = self._coord_inbox.drain() if self._coord_inbox is not None else []
        return self.decode_coord(items)

    def _publish_coord(self, msgs: tuple[CoordMessage, ...]) -> None:
        """Queue ``msgs`` and send, in order, what the link budget lets through now (the
        rest waits for the next tick; the queue keeps the newest 32)."""
        self._coord_out.extend(coord.encode(m) for m in msgs)
        while self._coord_out:
            data = self._coord_out[0]
            if not self.link_budget.try_send(time.monotonic(), "coord", len(data)):
                break
            self._coord_out.popleft()
            self.transport.publish(self.keys.coord(self.vid), data)
            self.link_counters.count_tx(len(data))

    # ---------------------------------------------------------------- neighbours' status
    def use_reciprocal(self, j: int, stamp_s: float, x_cm: int, y_cm: int, yaw_mrad: int,
                       q_pm: int) -> None:
        """Neighbour j's estimate of us (from its status: level-frame cm, relative yaw mrad,
        quality ‰), inverted into our frame as a fix of j at ``stamp_s``: the two images
        give the same relative pose to both ends, and pose estimation often succeeds only
        one way (forward cameras: the one behind sees what the one ahead sees). With
        ``psi = yaw_us - yaw_j`` as j measured it, j is at ``-rot2(-psi) p_us^j`` here. Used
        only while our own vision estimate of j is older than :attr:`RECIPROCAL_AFTER_S`;
        the same estimate repeated in the next status is fused once."""
        if yaw_mrad == YAW_UNKNOWN_MRAD or j not in self.neighbours_now():
            return
        with self._fix_lock:
            own = self._vision_fix_s.get(j)
        if own is not None and stamp_s - own < self.RECIPROCAL_AFTER_S:
            return
        key = (x_cm, y_cm, yaw_mrad)
        if self._last_recip.get(j) == key:
            return  # the same estimate repeated in the next status: fuse it once
        self._last_recip[j] = key
        self._recip_seen_s[j] = stamp_s
        psi = yaw_mrad * 1e-3
        # invert with the filtered relative yaw when there is one (the raw one still goes
        # into the filter with the fix)
        filtered = self.core.filtered_relative_yaw(j, stamp_s)
        psi_inv = -filtered if math.isfinite(filtered) else psi
        p = -(rot2(-psi_inv) @ np.array([x_cm, y_cm], float)) * 0.01
        self.push_fix(NeighbourFix(j, (float(p[0]), float(p[1])), stamp_s, q_pm * 1e-3 * 0.8,
                                   -psi))
        self._vision_stats.add("reciprocal")

    def note_estimate_of_us(self, j: int, stamp_s: float) -> None:
        """Neighbour j reported an estimate of this agent taken at ``stamp_s`` (our clock):
        j is the end estimating this link (:meth:`estimates_link`)."""
        self._recip_seen_s[j] = max(self._recip_seen_s.get(j, -1e9), stamp_s)

    def estimates_link(self, j: int) -> bool:
        """Whether this agent runs the pose estimate for neighbour j now (link work
        sharing; see ``share_links``)."""
        if not self.share_links or self.vid < j:
            return True
        seen = self._recip_seen_s.get(j)
        return seen is None or self.now() - seen > self.SHARE_STALE_S

    def _take_neighbour_velocities(self) -> tuple[tuple[int, float, float, float], ...]:
        out, self._nb_vel = tuple(self._nb_vel), []
        return out

    def _take_neighbour_altitudes(self) -> tuple[tuple[int, float, float], ...]:
        out, self._nb_alt = tuple(self._nb_alt), []
        return out

    def _take_close_calls(self) -> tuple[tuple[int, float, float], ...]:
        out, self._close = tuple(self._close), []
        return out

    def _second_hop_inputs(self) -> tuple[NeighbourFix, ...]:
        """Read the neighbours' status reports: their velocities, their estimates of us
        (close calls, reciprocal fixes, link sharing) and agents seen by a neighbour but
        not by us, placed from neighbour j's report of its own estimates (its level frame)
        through our estimate of j and of j's relative yaw."""
        out = []
        now = self.now()
        for j, inbox in self._nb_status.items():
            items = inbox.drain()
            if not items:
                continue
            rep: AgentReport | None = decode_counted(items[-1].payload, "status",
                                                     self.rejects, AgentReport.decode)
            if rep is None:
                continue
            if rep.sender != j:
                self.rejects.add("status", "sender")
                continue
            if rep.clock is not None:
                self.clock_sync.incoming(j, rep.sequence, rep.clock[0], rep.clock[2],
                                         rep.clock[1], self._clock_at_us(items[-1].recv_time_s))
            # status published every 0.5 s: its velocity is on average ~0.25 s old
            self._nb_vel.append((j, rep.velocity_cmps[0] * 0.01, rep.velocity_cmps[1] * 0.01,
                                 now - 0.25))
            self._nb_alt.append((j, float(rep.altitude_m), now - 0.25))
            for k, age_ms, q_pm, x_cm, y_cm, yaw_mrad in rep.neighbours:
                if k == self.vid and age_ms <= 2000 and yaw_mrad != YAW_UNKNOWN_MRAD:
                    self.note_estimate_of_us(j, now - age_ms * 1e-3)
                if k == self.vid:
                    stamp = now - age_ms * 1e-3
                    self._close.append((j, math.hypot(x_cm, y_cm) * 0.01, stamp))
                    self.use_reciprocal(j, stamp, x_cm, y_cm, yaw_mrad, q_pm)
            # our own neighbours too: the core uses those it has no estimate of
            out += second_hand_fixes(self.core, j, rep.neighbours, now, {self.vid},
                                     self.flight.estimate_max_age_s)
        return tuple(out)

    # ---------------------------------------------------------------- outputs
    def _publish_status(self) -> bool:
        """Send the status if the link budget has room now; False: try again next tick."""
        rep = build_report(
            self.core.snapshot(), self._status_seq + 1, int(time.time() * 1e6),
            tx_bps=self.link_counters.tx_bps(), rx_bps=self.link_counters.rx_bps(),
            rejects=self.rejects.total)
        now_us = int(self.now() * 1e6)
        rep = replace(rep, clock=(now_us, self.clock_sync.team_ms, self.clock_sync.outgoing(
            self._status_seq + 1, now_us, self._nb_status)))
        data = rep.encode()
        if not self.link_budget.try_send(time.monotonic(), "status", len(data)):
            self.clock_sync.cancel_last()  # not sent: no echo may refer to it
            return False
        self._status_seq += 1
        self.transport.publish(self.keys.status(self.vid), data)
        self.link_counters.count_tx(len(data))
        return True

    def _publish_acks(self, acks: tuple[Ack, ...]) -> None:
        for a in acks:
            self._ack_seq += 1
            msg = AckMessage(self.vid, self._ack_seq, int(time.time() * 1e6), a.seq, a.ok,
                             a.reason)
            self.transport.publish(self.keys.ack(self.vid), msg.encode())

    # ---------------------------------------------------------------- vision thread
    def vision_port(self) -> VisionPort:
        """The interface the vision link gets to this shell (``agent.vision_link``)."""
        return VisionPort(
            mission=self.mission, vehicle_id=self.vid, keys=self.keys,
            transport=self.transport, camera=self.camera, rejects=self.rejects,
            counters=self.link_counters, stats=self._vision_stats, clock=self.now,
            sim_time=self.sim_time, altitude_m=lambda: self.autopilot.telemetry().altitude_m,
            neighbours_now=self.neighbours_now, estimates_link=self.estimates_link,
            on_fix=self._on_vision_fix, record=self.record,
            to_own_clock_us=self.clock_sync.to_own_us,
            initial_neighbours=tuple(self.graph_neighbours),
            drop_features=float(self.drop_features), cpu=self.cpu, log=self.log,
            link_budget=self.link_budget)

    def vision_executor(self, cfg: EngineConfig) -> VisionExecutor:
        """The vision worker process of this agent (``agent.vision_worker``)."""
        return ProcessVision(cfg, self._vision_stats, self.cpu)

    def cpu_table(self) -> dict[str, float]:
        """CPU seconds per stage since start (module docstring), rounded to ms."""
        out = self.cpu.snapshot()
        named = {}
        if self._main_tid is not None:
            named[self._main_tid] = "main"
        if self._pump_tid is not None:
            named[self._pump_tid] = "pump"
        groups = thread_cpu_groups(named)
        # the main thread outside the measured tick parts runs the asyncio loop: MAVSDK's
        # telemetry tasks; native threads other than Zenoh's are MAVSDK's
        ticked = sum(out.get(k, 0.0) for k in ("core", "autopilot", "shell"))
        out["autopilot"] = out.get("autopilot", 0.0) + max(0.0, groups.get("main", 0.0) - ticked) \
            + groups.get("native_other", 0.0)
        out["transport"] = groups.get("transport", 0.0)
        out["process"] = time.process_time()
        return {k: round(v, 3) for k, v in sorted(out.items())}

    def _on_vision_fix(self, fix: NeighbourFix) -> None:
        """A fix from the own vision: newest own stamp of that neighbour, then the core."""
        with self._fix_lock:
            j = fix.vehicle_id
            self._vision_fix_s[j] = max(self._vision_fix_s.get(j, -1e9), fix.stamp_s)
        self.push_fix(fix)

    def _vision_loop(self) -> None:
        self._pump_tid = threading.get_native_id()
        try:
            made, self._new_link = self._new_link, None
            if isinstance(made, Exception):
                raise made
            link = made or VisionLink(self.vision_port(),
                                      self.vision_executor if self.vision_process else None)
            link.start()
        except Exception as exc:  # cannot see: cannot fly formation; end the agent loudly
            self.log(f"vision pipeline failed to start: {type(exc).__name__}: {exc}")
            self.exit_code = 3
            self._stop.set()
            return
        self.vision_link = link
        try:
            while not self._stop.is_set():
                try:
                    link.step(wait_s=link.idle_wait_s)
                except Exception as exc:  # keep the agent flying; the failure is logged
                    self.log(f"vision step failed: {type(exc).__name__}: {exc}")
                    self._stop.wait(0.02)
                self.vision_ready = link.up
                if link.failed_starts >= link.MAX_FAILED_STARTS:
                    self.log("vision pipeline failed to start: worker never became ready")
                    self.exit_code = 3
                    self._stop.set()
        finally:
            link.stop()

    def push_fix(self, fix: NeighbourFix) -> None:
        """Queue a neighbour fix for the core's next tick (any thread)."""
        with self._fix_lock:
            self._fixes.append(fix)

    def take_fixes(self) -> tuple[NeighbourFix, ...]:
        """The fixes queued since the last call, oldest first."""
        with self._fix_lock:
            out, self._fixes = tuple(self._fixes), []
        return out

    # ---------------------------------------------------------------- main loop
    async def run(self, max_runtime_s: float | None = None) -> int:
        """Connect, run the control loop until the mission is over, :meth:`stop` or
        ``max_runtime_s``; returns the exit code (3: the vision pipeline failed)."""
        self.open_inputs()
        self.log(f"connecting to the autopilot on {self.autopilot.url}")
        while not self._stop.is_set():
            try:
                await self.autopilot.connect(timeout_s=10.0)
                break
            except TimeoutError as exc:
                self.log(f"{exc}; retrying")
        vision = threading.Thread(target=self._vision_loop, name="vision", daemon=True)
        if self.camera is not None:
            vision.start()
        period = 1.0 / self.flight.control_rate_hz
        speed = float(self.mission.sim.speed_factor or 1.0)
        if self.sim_time and speed > 0:
            period /= speed  # the control rate is in simulated time (slowed sim: fewer ticks)
        next_tick = time.monotonic()
        last_status = -1e9
        landed_done_since: float | None = None
        self._main_tid = threading.get_native_id()
        cpu = self.cpu
        try:
            while not self._stop.is_set():
                next_tick += period
                tick0 = time.thread_time()
                self.ticks += 1
                if time.monotonic() - (next_tick - period) > period:
                    self.ticks_late += 1
                before = cpu.snapshot()
                t = self.now()
                self.poll_ground_status()
                if self._gains_wanted and not self._gains_fetching:
                    self._gains_fetching = True
                    threading.Thread(target=self._fetch_gains, daemon=True).start()
                ground_alive = self._ground_presence is not None and \
                    bool(self._ground_presence.alive()) and \
                    t - self._last_ground_status < self.ground_status_s
                with cpu.measure("autopilot"):
                    tel = self.autopilot.telemetry()
                inp = AgentInputs(t_s=t, telemetry=tel,
                                  fixes=self.take_fixes(), alive=self._alive(),
                                  ground_alive=ground_alive, commands=self.poll_commands(),
                                  ground_phase=self._ground_phase,
                                  vision_ready=self.vision_ready or self.camera is None,
                                  second_hop=self._second_hop_inputs(),
                                  close_calls=self._take_close_calls(),
                                  neighbour_velocities=self._take_neighbour_velocities(),
                                  neighbour_altitudes=self._take_neighbour_altitudes(),
                                  coord=self._coord_messages(),
                                  team_clock_offset_s=self.clock_sync.team_offset_us * 1e-6,
                                  resync=self._clock_resync(),
                                  steer=self.poll_steer(), lead=self.poll_lead())
                with cpu.measure("core"):
                    out = self.core.step(inp)
                for e in out.events:
                    self.log(e)
                for fx in self.core.accepted:
                    self.record("est", j=fx.vehicle_id, stamp_us=round(fx.stamp_s * 1e6),
                                x=round(fx.position_m[0], 3), y=round(fx.position_m[1], 3))
                self._publish_acks(out.acks)
                if out.coord or self._coord_out:
                    self._publish_coord(out.coord)
                self._publish_lead(t, out.lead)
                self._ensure_status_subscriptions()
                a0 = time.thread_time()
                await self.autopilot.apply(out.setpoint)
                cpu.add("autopilot", time.thread_time() - a0)
                if due(t, last_status, 0.5) and self._publish_status():
                    last_status = t
                    snap = self.core.snapshot()
                    self.record("status", phase=snap.phase, failsafes=list(snap.failsafes),
                                err=None if math.isnan(snap.local_error) else snap.local_error,
                                alt=snap.altitude_m, vision=self.vision_stats,
                                outliers=self.core.outliers_total,
                                law_waits=self.core.law_waits_total, slot=snap.slot,
                                clock_ms=self.clock_sync.snapshot(),
                                team_ms=self.clock_sync.team_ms,
                                rejects=self.rejects.snapshot(), cpu=self.cpu_table(),
                                loop={"ticks": self.ticks, "late": self.ticks_late}, sp=[
                                    str(out.setpoint.mode), round(out.setpoint.forward_mps, 3),
                                    round(out.setpoint.right_mps, 3),
                                    round(out.setpoint.down_mps, 3)])
                if self.core.phase == AgentPhase.LANDED and self._ground_phase in (
                        MissionPhase.DONE, MissionPhase.ABORTED):
                    landed_done_since = landed_done_since or t
                    if t - landed_done_since > 2.0:
                        self.log("mission over: exiting")
                        break
                if max_runtime_s is not None and t > max_runtime_s:
                    break
                snap_cpu = self.cpu.snapshot()
                cpu.add("shell", max(0.0, time.thread_time() - tick0 - sum(
                    snap_cpu.get(k, 0.0) - before.get(k, 0.0) for k in ("core", "autopilot"))))
                await asyncio.sleep(max(0.0, next_tick - time.monotonic()))
                if time.monotonic() - next_tick > 1.0:
                    next_tick = time.monotonic()  # fell far behind: do not burst
        finally:
            self.stop()
            if vision.is_alive():
                vision.join(timeout=3.0)
            await self.autopilot.close()
            if self._record is not None:
                self._record.close()
                self._record = None
        return self.exit_code

    def stop(self) -> None:
        """Ask the control loop (and the vision thread) to end."""
        self._stop.set()
        if self.vision_link is not None:
            self.vision_link.wake()
