"""The agent's vision link: own frames out to the neighbours, neighbour frames in, neighbour
fixes out; and the explicit interface through which it talks to its host.

Vision works from :attr:`VisionLink.WORKING_ALTITUDE_FRACTION` of the flight altitude up
(not during take-off and climb). Own frame: extract RootSIFT, send the budgeted,
grid-spread, PCA-compressed subset to the neighbours (``protocol.budget.FeatureRatePlanner``
spends from the agent's one per-link budget, ``agent.link_budget``, shared with its status
and coordination messages: no 1 s window of all of them exceeds the link budget); with the
mission's ``link.feature_wire: delta`` as keyframes and tracked deltas
(``agent.vision.tracking``; the engine is told which keyframe the budget let out).
Neighbour frames: decoded on arrival by one ``protocol.feature_delta.FeatureReassembler``
per neighbour (deltas rebuilt against the keyframes kept; a delta of an unknown keyframe is
dropped and counted as ``features/no_keyframe``), matched against the own frame closest in
capture time, the neighbour's metric position estimated in this agent's level frame
(``agent.vision.neighbour_pose``) and handed as a :class:`agent.types.NeighbourFix` to the
host.

The link touches nothing of its host but a :class:`VisionPort`: the transport and keys to
publish and subscribe the feature streams, the camera (frames in), the fix sink (fixes
out), the :class:`LinkCounters`, :class:`VisionStats` and :class:`StageCpu` it adds to, and
the providers it reads (clock, altitude, current neighbours, link work sharing). The shell
(``agent.shell.AgentShell.vision_port``) builds it.

Split: :class:`VisionLink` is the pump (transport, budget planner, latest-value slots: the
newest own frame and the newest feature frame per neighbour, one job in flight); the
compute is ``agent.vision_engine.VisionEngine``, run by an executor: inline
(:class:`InlineVision`) or in a worker process per agent
(``agent.vision_worker.ProcessVision``, the agent's default), which never touches the
network. A dead worker is restarted; :attr:`VisionLink.up` is False meanwhile and the
agent holds.

The pump is event-driven: it sleeps until a source says something is there (the camera
when it is an :class:`agent.camera.NotifyingCamera`, the feature inboxes' listeners, the
worker's pipe while a job is in flight) or a rate-limited neighbour frame's turn comes,
instead of polling at 50 Hz (:attr:`VisionLink.idle_wait_s`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np

from agent.camera import Camera, FrozenFrameCheck, NotifyingCamera
from agent.clock_sync import due
from agent.link_budget import agent_link_budget
from agent.types import NeighbourFix
from agent.vision.delta_plan import delta_planner
from agent.vision.features import (
    DEFAULT_B3_DIM,
    DEFAULT_DESCRIPTOR,
    DEFAULT_FEATURES_PER_FRAME,
    link_feature_bytes,
    link_frame_bytes,
    load_basis,
)
from agent.vision_jobs import (
    EngineConfig,
    FrameJob,
    FrameResult,
    NeighbourJob,
    StageCpu,
    VisionStats,
)
from agent.vision_worker import WorkerReport
from protocol.budget import FeatureRatePlanner, LinkBudget, wire_bytes
from protocol.camera import Frame
from protocol.errors import RejectCounter
from protocol.feature_delta import FeatureReassembler
from protocol.feature_frame import FeatureFrame
from protocol.keys import FleetKeys
from protocol.messages import decode_counted
from protocol.mission import Mission
from protocol.transport import FaultSpec, Inbox, Transport

if TYPE_CHECKING:
    from agent.vision_engine import VisionEngine

# --------------------------------------------------------------------------- the interface


class LinkCounters:
    """Estimated wire bytes (``protocol.budget.wire_bytes``) this agent sent and received on
    the inter-agent streams, over the last ``window_s`` seconds of ``clock`` (host seconds).
    Thread-safe: the vision thread and the control loop both count."""

    def __init__(self, clock: Callable[[], float], window_s: float = 1.0) -> None:
        self._clock = clock
        self._window_s = float(window_s)
        self._lock = threading.Lock()
        self._tx: deque[tuple[float, int]] = deque()
        self._rx: deque[tuple[float, int]] = deque()

    def count_tx(self, payload_len: int) -> None:
        """One message of ``payload_len`` payload bytes sent."""
        self._count(self._tx, payload_len)

    def count_rx(self, payload_len: int) -> None:
        """One message of ``payload_len`` payload bytes received."""
        self._count(self._rx, payload_len)

    def tx_bps(self) -> float:
        """Wire bytes sent in the last window (bytes/s for the default 1 s window)."""
        return self._window_sum(self._tx)

    def rx_bps(self) -> float:
        """Wire bytes received in the last window (bytes/s for the default 1 s window)."""
        return self._window_sum(self._rx)

    def _count(self, win: deque[tuple[float, int]], payload_len: int) -> None:
        item = (self._clock(), wire_bytes(payload_len))
        with self._lock:
            win.append(item)

    def _window_sum(self, win: deque[tuple[float, int]]) -> float:
        now = self._clock()
        with self._lock:
            while win and win[0][0] < now - self._window_s:
                win.popleft()
            return float(sum(b for _, b in win))


class EventRecorder(Protocol):
    """Writes one record of ``kind`` with ``data`` fields to the host's run log."""

    def __call__(self, kind: str, **data: object) -> None: ...


@dataclass(frozen=True)
class VisionPort:
    """Everything the vision link uses of its host.

    ``clock``: host seconds (simulated seconds in simulation, the time base of fix stamps);
    ``sim_time``: whether frame stamps are on that clock (then the own frame's capture time
    is its stamp); ``altitude_m``: the newest altitude above ground (m, NaN unknown);
    ``neighbours_now``: the current sensing neighbours (slot swaps change them);
    ``estimates_link(j)``: whether this end runs the pose estimate of neighbour ``j`` now;
    ``on_fix``: where fixes go; ``initial_neighbours``: the feature streams subscribed at
    start; ``drop_features``: receive-side loss injected on them (fault injection);
    ``cpu``: where CPU seconds per stage go; ``log``: one event line for the host's log
    (worker restarts; default: a record of kind "event"); ``link_budget``: the host's one
    per-link budget shared with its status and coordination streams (default: a budget of
    the vision link's own, :func:`agent.link_budget.agent_link_budget`);
    ``to_own_clock_us(j, stamp)``: a capture stamp on neighbour j's clock on this vehicle's
    (``agent.clock_sync``).
    """

    mission: Mission
    vehicle_id: int
    keys: FleetKeys
    transport: Transport
    camera: Camera | None
    rejects: RejectCounter
    counters: LinkCounters
    stats: VisionStats
    clock: Callable[[], float]
    sim_time: bool
    altitude_m: Callable[[], float]
    neighbours_now: Callable[[], tuple[int, ...]]
    estimates_link: Callable[[int], bool]
    on_fix: Callable[[NeighbourFix], None]
    record: EventRecorder
    initial_neighbours: tuple[int, ...]
    drop_features: float = 0.0
    cpu: StageCpu = field(default_factory=StageCpu)
    log: Callable[[str], None] | None = None
    link_budget: LinkBudget | None = None
    to_own_clock_us: Callable[[int, int], int] = lambda _j, stamp: stamp




def encode_probe_bytes(vehicle_id: int, basis_id: int) -> int:
    """Encoded size (bytes) of a zero-feature frame of the default link setting (the budget
    planner's header cost)."""
    f = FeatureFrame(sender=vehicle_id, sequence=2**31, stamp_us=2**50,
                     camera_id=0, intrinsics=(160.0, 160.0, 160.0, 120.0), width=320,
                     height=240, mount_pitch_deg=90.0, altitude_m=20.0, roll_rad=0.01,
                     pitch_rad=0.01, descriptor_kind=DEFAULT_DESCRIPTOR,
                     basis_id=basis_id, keypoints_q=np.zeros((0, 2), np.uint16),
                     descriptors=np.zeros((0, DEFAULT_B3_DIM), np.int8),
                     packed_keypoints=True, delta_y=True)
    return len(f.encode())


def feature_planner(link: LinkBudget, header_bytes: int, width: int, height: int,
                    rate_hz: float) -> FeatureRatePlanner:
    """The full form's frame planner on ``link`` (the benchmarked default setting: 1/4-px
    keypoints, y Rice-coded, + 8 PCA dims at 3 bits per feature, bench/featurelink.py
    `sift_pca8x3b_225_2hz`; the frame size bound covers the variable-length keypoint
    code); ``header_bytes``: :func:`encode_probe_bytes`; camera ``width`` x ``height`` px
    at ``rate_hz``. The delta form's planner (``agent.vision.delta_plan.delta_planner``)
    plans over it."""
    return FeatureRatePlanner(
        link=link, header_bytes=header_bytes, feature_bytes=link_feature_bytes(width, height),
        frame_bytes=lambda n: link_frame_bytes(header_bytes, n, width, height),
        target_rate_hz=rate_hz, max_features=DEFAULT_FEATURES_PER_FRAME, min_features=20)


# --------------------------------------------------------------------------- executors


class VisionExecutor(Protocol):
    """Where the :class:`agent.vision_engine.VisionEngine` runs: inline
    (:class:`InlineVision`) or in a worker process (``agent.vision_worker.ProcessVision``).
    At most one job is in flight."""

    @property
    def ready(self) -> bool:
        """Warmed up and able to take jobs."""
        ...

    @property
    def idle(self) -> bool:
        """Ready with no job in flight."""
        ...

    @property
    def restarts(self) -> int:
        """Restarts so far."""
        ...

    @property
    def pid(self) -> int | None:
        """The worker's process id (None inline)."""
        ...

    def start(self) -> None:
        """Start (and, inline, warm up)."""
        ...

    def restart(self) -> None:
        """Start afresh after a failure."""
        ...

    def stop(self, timeout_s: float = 3.0) -> None:
        """End."""
        ...

    def submit(self, job: FrameJob | NeighbourJob) -> None:
        """Hand over one job (only when :attr:`idle`)."""
        ...

    def poll(self, timeout_s: float) -> WorkerReport:
        """Results and state changes since the last call, waiting up to ``timeout_s``."""
        ...


class InlineVision:
    """The engine on the calling thread: :meth:`submit` runs the job at once and
    :meth:`poll` hands back its result (tests, and ``--vision thread``)."""

    def __init__(self, cfg: EngineConfig, stats: VisionStats, cpu: StageCpu) -> None:
        self.cfg, self.stats, self.cpu = cfg, stats, cpu
        self.engine: VisionEngine | None = None
        self._report = WorkerReport()
        self._started = False
        self.restarts = 0

    @property
    def pid(self) -> int | None:
        """No process of its own."""
        return None

    @property
    def ready(self) -> bool:
        """Always ready once started."""
        return self._started

    @property
    def idle(self) -> bool:
        """Nothing runs behind the caller's back: idle once started."""
        return self._started

    def start(self) -> None:
        """Warm the engine up (on this thread)."""
        # the engine loads OpenCV and the compiled kernels: only where it runs
        from agent.vision_engine import start_engine  # noqa: PLC0415

        self.engine, self._report.ready_s = start_engine(self.cfg, self.stats, self.cpu)
        self._started = True

    def restart(self) -> None:
        """Nothing to restart inline: start again."""
        self.restarts += 1
        self.start()

    def stop(self, timeout_s: float = 3.0) -> None:
        """Nothing to end."""
        self._started = False

    def submit(self, job: FrameJob | NeighbourJob) -> None:
        """Run ``job`` now; its result comes with the next :meth:`poll`."""
        if self.engine is None:
            raise RuntimeError("inline vision is not started")
        try:
            res = (self.engine.own_frame(job) if isinstance(job, FrameJob)
                   else self.engine.neighbour_frame(job))
            self._report.results.append(res)
        except Exception as exc:  # the same contract as the worker: logged, not fatal
            self._report.errors.append(f"{type(exc).__name__}: {exc}")

    def poll(self, timeout_s: float) -> WorkerReport:
        """What the last jobs produced; sleeps ``timeout_s`` when there is nothing."""
        rep, self._report = self._report, WorkerReport()
        if not rep.results and not rep.errors and rep.ready_s is None and timeout_s > 0:
            time.sleep(timeout_s)
        return rep


# --------------------------------------------------------------------------- the pump


class VisionLink:
    """The agent's vision loop (runs on the shell's vision thread; module docstring): own
    frames and neighbour feature frames in through latest-value slots, one job at a time to
    the executor, feature frames and fixes out."""

    #: at most one pose estimate per neighbour in this many seconds (CPU)
    MIN_NEIGHBOUR_INTERVAL_S = 0.4
    #: workers that died before becoming ready, in a row, before the host gives up
    MAX_FAILED_STARTS = 3
    #: vision works (extracts, sends, estimates) only from this fraction of the flight
    #: altitude up: during take-off and climb the views change too fast to be of use and
    #: nobody uses the fixes (the core flies formation at altitude), so the CPU is saved
    WORKING_ALTITUDE_FRACTION = 0.75
    #: longest sleep of an idle pump whose sources all notify (s): slot swaps, the
    #: altitude and the stuck-worker check are looked at least this often
    IDLE_WAIT_S = 0.5
    #: the polling period when the camera cannot notify (s)
    POLL_WAIT_S = 0.02

    def __init__(self, port: VisionPort,
                 executor: Callable[[EngineConfig], VisionExecutor] | None = None) -> None:
        self.port = port
        m = port.mission
        self.vehicle = m.vehicle(port.vehicle_id)
        cam = self.vehicle.camera
        self.engine_config = EngineConfig(
            vehicle_id=port.vehicle_id,
            K=tuple(float(x) for x in np.asarray(cam.intrinsics(), float).ravel()),
            mount_pitch_deg=float(cam.effective_pitch_deg),
            flight_altitude_m=float(m.flight.altitude_m),
            mounts_deg=tuple(sorted({float(v.camera.effective_pitch_deg) for v in m.vehicles})),
            feature_wire=m.link.feature_wire)
        self.executor: VisionExecutor = (
            executor(self.engine_config) if executor is not None
            else InlineVision(self.engine_config, port.stats, port.cpu))
        #: the executor is warmed up and alive (False while a crashed worker restarts)
        self.up = False
        #: workers in a row that died before they became ready
        self.failed_starts = 0
        self._started = False
        self._last_nb: dict[int, float] = {}
        #: newest unprocessed feature frame per neighbour (held while rate-limited)
        self._pending: dict[int, FeatureFrame] = {}
        #: per neighbour, its feature stream's receiver: full frames as they are, deltas
        #: rebuilt against the keyframes kept (every payload goes through it on arrival, so
        #: a superseded keyframe is still kept)
        self.receivers: dict[int, FeatureReassembler] = {}
        #: the newest keyframe this agent published (delta wire form; 0: none)
        self.sent_keyframe_id = 0
        #: newest own frame not yet extracted: (frame, host time of capture, altitude)
        self._frame_slot: tuple[Frame, float, float] | None = None
        #: own frames that repeat the last one's pixels though the vehicle moved
        self.frozen_check = FrozenFrameCheck()
        probe = encode_probe_bytes(port.vehicle_id, load_basis().basis_id)
        #: the one per-link budget of features, status and coordination (the shell's)
        self.link_budget = port.link_budget or agent_link_budget(m)
        self.planner = feature_planner(self.link_budget, probe, cam.width, cam.height,
                                       cam.rate_hz)
        self.seq = 0
        #: the wire form of the own frames (mission ``link.feature_wire``)
        self.wire = m.link.feature_wire
        #: delta form: keyframe and delta sizes planned together over the full form's plan
        #: (the same budget; ``protocol.budget.DeltaRatePlanner``)
        self.delta_planner = delta_planner(self.planner, cam.width, cam.height) \
            if self.wire == "delta" else None
        #: altitude above ground (m) from which vision works (WORKING_ALTITUDE_FRACTION)
        self.working_altitude_m = max(2.0, self.WORKING_ALTITUDE_FRACTION * m.flight.altitude_m)
        drop = port.drop_features
        self._faults = FaultSpec(drop_prob=drop) if drop > 0 else None
        self._dropped_gone = 0  # fault drops counted by inboxes since unsubscribed
        #: set by every source with news (camera, inboxes) and by :meth:`wake`
        self._wake = threading.Event()
        source = port.camera
        self._camera_notifies = isinstance(source, NotifyingCamera)
        if isinstance(source, NotifyingCamera):
            source.set_listener(self._wake.set)
        self.inboxes: dict[int, Inbox] = {
            j: self._subscribe(j) for j in port.initial_neighbours}

    def _subscribe(self, j: int) -> Inbox:
        """Receive neighbour ``j``'s feature frames; each arrival wakes the pump."""
        inbox = self.port.transport.subscribe(self.port.keys.features(j), maxsize=4,
                                              faults=self._faults)
        inbox.set_listener(self._wake.set)
        return inbox

    @property
    def idle_wait_s(self) -> float:
        """How long the host may let :meth:`step` sleep when nothing is due: long
        (:attr:`IDLE_WAIT_S`: every source wakes it) when the camera notifies, else the
        polling period :attr:`POLL_WAIT_S`."""
        return self.IDLE_WAIT_S if self._camera_notifies else self.POLL_WAIT_S

    def wake(self) -> None:
        """End the current or next idle sleep of :meth:`step` at once (any thread)."""
        self._wake.set()

    def _log(self, text: str) -> None:
        if self.port.log is not None:
            self.port.log(text)
        else:
            self.port.record("event", text=text)

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the executor (inline: warm up now; a worker reports ready later).
        :meth:`step` starts it if nobody did."""
        self._started = True
        self.executor.start()
        self._collect(0.0)  # inline: ready now

    def warm_up(self) -> None:
        """Start the executor and wait until it is ready (at most 120 s)."""
        self.start()
        deadline = time.monotonic() + 120.0
        while not self.up and time.monotonic() < deadline:
            self._collect(0.05)
        if not self.up:
            raise RuntimeError("vision executor did not become ready")

    def stop(self) -> None:
        """End the executor."""
        self.executor.stop()

    # ---------------------------------------------------------------- one pass
    def step(self, wait_s: float = 0.0) -> bool:
        """Take in frames, hand out at most one job, collect results; then, with a job in
        flight (or the worker not ready yet), wait up to ``wait_s`` for the worker, else,
        when nothing came back, sleep up to ``wait_s`` until a source has news
        (:meth:`wake`) or a held neighbour frame's turn comes. True if any work was done
        or came back."""
        if not self._started:
            self.start()
        self._wake.clear()  # news from here on ends the sleep below
        with self.port.cpu.measure("vision_pump"):
            self._take_inputs()
        busy = self._dispatch()
        if not self.up or not self.executor.idle:
            return self._collect(wait_s) or busy
        if self._collect(0.0) or busy:
            return True
        turn_s = self._next_turn_s()
        self._wake.wait(min(wait_s, turn_s) if turn_s is not None else wait_s)
        return False

    def _next_turn_s(self) -> float | None:
        """Seconds (host clock) until the earliest held neighbour frame may be estimated
        (:attr:`MIN_NEIGHBOUR_INTERVAL_S`); None when none is held."""
        if not self._pending:
            return None
        now = self.port.clock()
        turn = min(self._last_nb.get(j, -1e9) for j in self._pending)
        if due(now, turn, self.MIN_NEIGHBOUR_INTERVAL_S):  # also after a backwards step
            return 0.001
        return max(0.001, turn + self.MIN_NEIGHBOUR_INTERVAL_S - now)

    def _take_inputs(self) -> None:
        port = self.port
        cam = port.camera
        frame = cam.latest() if cam is not None else None
        alt = port.altitude_m()
        working = math.isfinite(alt) and alt >= self.working_altitude_m
        if frame is not None and self.frozen_check.frozen(frame) and working:
            # a frozen camera's repeated view: neither extracted nor sent (matched against
            # live views it gives wrong fixes here and at the neighbours); the tracks coast
            # on, as with no frames (agent.fusion), until the camera is live again
            port.stats.add("frames_frozen")
        elif frame is not None and not working:
            port.stats.add("frames_idle")  # below the working altitude: not extracted
        elif frame is not None:
            if self._frame_slot is not None:
                port.stats.add("frames_superseded")
            t_cap = frame.stamp_us * 1e-6 if port.sim_time else port.clock()
            self._frame_slot = (frame, t_cap, alt)
        port.stats.set("dropped_fault", self._dropped_gone + sum(
            ib.dropped_fault for ib in self.inboxes.values()))
        current = port.neighbours_now()
        for j in current:  # a slot swap made j a neighbour: start receiving its features
            if j not in self.inboxes:
                self.inboxes[j] = self._subscribe(j)
        for j, inbox in list(self.inboxes.items()):
            if j not in current:  # no longer a neighbour (slot swap): stop the stream
                inbox.set_listener(None)
                port.transport.unsubscribe(inbox)
                self._dropped_gone += inbox.dropped_fault
                del self.inboxes[j]
                self._pending.pop(j, None)
                self.receivers.pop(j, None)
                continue
            items = inbox.drain()
            if items:
                port.stats.add("received", len(items))
                newest = None
                with port.cpu.measure("vision_pump"):
                    for it in items:
                        port.counters.count_rx(len(it.payload))
                        fr = self._decode(j, it.payload)
                        if fr is not None:
                            newest = fr
                if self.wire == "delta" or any(r.stats.deltas for r in self.receivers.values()):
                    # deltas rebuilt, and frames missed on the neighbours' chains
                    port.stats.set("deltas_in", sum(
                        r.stats.deltas for r in self.receivers.values()))
                    port.stats.set("chain_missed", sum(
                        r.stats.missed for r in self.receivers.values()))
                if newest is not None:
                    # the older pending frame is superseded too
                    port.stats.add("superseded", len(items) - (0 if j in self._pending else 1))
                    self._pending[j] = newest
            if not working and j in self._pending:
                self._pending.pop(j)  # no own frames to match against below it
                port.stats.add("idle_dropped")

    def _dispatch(self) -> bool:
        """Hand the executor the next job when it is idle: the own frame first, then the
        neighbour frame that waited longest for its turn."""
        ex, port = self.executor, self.port
        if not self.up or not ex.idle:
            return False
        if self._frame_slot is not None:
            frame, t_cap, alt = self._frame_slot
            self._frame_slot = None
            airborne = math.isfinite(alt) and alt >= 2.0
            now_s = time.monotonic()
            dp = self.delta_planner
            if dp is not None:  # a keyframe's features, or a delta's features and bytes
                ex.submit(FrameJob(frame, t_cap, alt, dp.keyframe_now(now_s) if airborne else 0,
                                   self.seq + 1,
                                   delta_features=dp.plan().delta_features if airborne else 0,
                                   previous_sequence=self.seq,
                                   sent_keyframe_id=self.sent_keyframe_id,
                                   delta_bytes=dp.delta_bytes_now(now_s) if airborne else 0))
                return True
            n = self.planner.features_now(now_s, DEFAULT_FEATURES_PER_FRAME) if airborne else 0
            ex.submit(FrameJob(frame, t_cap, alt, n, self.seq + 1))
            return True
        now = port.clock()
        for j in sorted(self._pending, key=lambda k: self._last_nb.get(k, -1e9)):
            if not due(now, self._last_nb.get(j, -1e9), self.MIN_NEIGHBOUR_INTERVAL_S):
                continue  # the newest frame waits for its turn instead of being lost
            if not port.estimates_link(j):
                self._pending.pop(j)  # the other end estimates this link: no work here
                port.stats.add("shared")
                continue
            self._last_nb[j] = now
            ex.submit(NeighbourJob(j, self._pending.pop(j)))
            return True
        return False

    def _decode(self, j: int, payload: bytes) -> FeatureFrame | None:
        """The feature set of neighbour ``j``'s payload: a full frame, or a delta rebuilt
        against its keyframe (None: rejected and counted, e.g. ``features/no_keyframe``
        for a delta whose keyframe was lost, ``features/sender`` for another sender's)."""
        rx = self.receivers.setdefault(j, FeatureReassembler(sender=j))
        fr: FeatureFrame | None = decode_counted(payload, "features", self.port.rejects,
                                                 rx.accept)
        if fr is not None:  # its capture stamp on our clock: pairing compares the two
            fr = replace(fr, stamp_us=max(0, self.port.to_own_clock_us(j, fr.stamp_us)))
        return fr

    def _collect(self, wait_s: float) -> bool:
        """Results of the executor; restarts a dead worker. True if anything came."""
        rep = self.executor.poll(wait_s)
        port = self.port
        with port.cpu.measure("vision_pump"):
            if rep.ready_s is not None:
                self.up = True
                self.failed_starts = 0
                self._log(f"vision ready (warm-up {rep.ready_s:.1f} s)")
            for text in rep.errors:
                self._log(f"vision step failed: {text}")
            for res in rep.results:
                if isinstance(res, FrameResult):
                    self._send(res)
                elif res.fix is not None:
                    fix = res.fix
                    port.on_fix(fix)
                    port.record("fix", j=res.j, stamp_us=res.own_stamp_us,
                                nb_stamp_us=res.nb_stamp_us, x=round(fix.position_m[0], 3),
                                y=round(fix.position_m[1], 3), q=round(fix.quality, 3))
            if rep.died is not None:
                if not self.up:
                    self.failed_starts += 1
                self.up = False
                port.stats.add("worker_restarts")
                self._log(f"vision worker failed ({rep.died}): restarting; holding meanwhile")
                self.executor.restart()
        return bool(rep.results or rep.errors or rep.ready_s is not None or rep.died)

    def _send(self, res: FrameResult) -> None:
        port = self.port
        if res.payload is None:
            return
        if not self.planner.commit(time.monotonic(), len(res.payload)):
            port.stats.add("skipped")
            return
        self.seq = res.sequence
        if res.keyframe_id:
            self.sent_keyframe_id = res.keyframe_id
        port.transport.publish(port.keys.features(port.vehicle_id), res.payload)
        port.stats.add("sent")
        port.counters.count_tx(len(res.payload))
