"""The agent's vision link: own frames out to the neighbours, neighbour frames in, neighbour
fixes out; and the explicit interface through which it talks to its host.

Own frame: extract RootSIFT, send the budgeted, grid-spread, PCA-compressed subset to the
neighbours (``protocol.budget.FeatureRatePlanner`` keeps every 1 s window inside the
stream's share of the link budget). Neighbour frames: match against the own frame closest in
capture time, estimate the neighbour's metric position in this agent's level frame
(``agent.vision.neighbour_pose``), hand a :class:`agent.types.NeighbourFix` to the host.

The link touches nothing of its host but a :class:`VisionPort`: the transport and keys to
publish and subscribe the feature streams, the camera (frames in), the fix sink (fixes
out), the :class:`LinkCounters` and :class:`VisionStats` it adds to, and the providers it
reads (clock, altitude, current neighbours, link work sharing). The shell
(``agent.shell.AgentShell.vision_port``) builds it; the link can therefore later run in a
process of its own behind the same interface.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agent.camera import Camera
from agent.types import NeighbourFix
from agent.vision.features import (
    DEFAULT_B3_DIM,
    DEFAULT_DESCRIPTOR,
    DEFAULT_FEATURES_PER_FRAME,
    ExtractorOptions,
    FeatureSet,
    extract,
    link_feature_bytes,
    link_frame_bytes,
    load_basis,
    make_feature_frame,
)
from agent.vision.match import match_frame
from agent.vision.neighbour_pose import ViewInfo, estimate_neighbour
from protocol.budget import FeatureRatePlanner, wire_bytes
from protocol.camera import Frame
from protocol.errors import RejectCounter
from protocol.feature_frame import FeatureFrame
from protocol.keys import FleetKeys
from protocol.messages import decode_counted
from protocol.mission import Mission
from protocol.transport import FaultSpec, Inbox, Transport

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


class VisionStats:
    """Counters (``frames``, ``sent``, ``skipped``, ``received``, ``fixes``, ``no_pose``,
    ``fail_<reason>``, ...) and stage timings (``*_ms``: exponential averages of wall
    milliseconds) of the vision link, recorded in the agent's status log. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, float] = {"frames": 0, "sent": 0, "skipped": 0,
                                          "received": 0, "fixes": 0, "no_pose": 0}

    def add(self, name: str, n: float = 1) -> None:
        """Add ``n`` to counter ``name`` (created at 0)."""
        with self._lock:
            self._values[name] = self._values.get(name, 0) + n

    def set(self, name: str, value: float) -> None:
        """Set ``name`` to ``value``."""
        with self._lock:
            self._values[name] = value

    def average(self, name: str, value: float) -> None:
        """Fold ``value`` into the exponential average ``name`` (weight 0.1; 1 dp)."""
        with self._lock:
            old = self._values.get(name)
            self._values[name] = round(value if old is None else 0.9 * old + 0.1 * value, 1)

    def snapshot(self) -> dict[str, float]:
        """A copy of every value."""
        with self._lock:
            return dict(self._values)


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
    start; ``drop_features``: receive-side loss injected on them (fault injection).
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


# --------------------------------------------------------------------------- the link


@dataclass
class _OwnFrame:
    t_s: float  # host clock when the frame was taken (its stamp in simulation)
    stamp_us: int  # camera (sim) clock
    features: FeatureSet
    projected: np.ndarray  # (N, D) float32 descriptors in the PCA space (for matching)
    frame: Frame
    altitude_m: float


class VisionLink:
    """The agent's vision loop (runs on the shell's vision thread; module docstring)."""

    #: share of the per-link budget given to the feature stream (status, acks and
    #: coordination messages use the rest); after the planner's 0.1 s jitter guard it
    #: carries the benchmarked default, 225 features at 2 Hz
    FEATURE_SHARE = 0.55
    #: at most one pose estimate per neighbour in this many seconds (CPU)
    MIN_NEIGHBOUR_INTERVAL_S = 0.4

    def __init__(self, port: VisionPort) -> None:
        self.port = port
        m = port.mission
        self.vehicle = m.vehicle(port.vehicle_id)
        self.basis = load_basis()
        # 500 own features: matching and pose cost grow with it; 300+ survive on these views
        self.options = ExtractorOptions(max_features=500)
        self._last_nb: dict[int, float] = {}
        #: newest unprocessed feature frame per neighbour (held while rate-limited)
        self._pending: dict[int, bytes] = {}
        cam = self.vehicle.camera
        probe = self._encode_probe()
        self.planner = FeatureRatePlanner(
            budget_bytes_per_s=m.link.budget_bytes_per_s * self.FEATURE_SHARE,
            # the benchmarked default setting: 1/4-px keypoints (y Rice-coded) + 8 PCA dims
            # at 3 bits per feature (bench/featurelink.py `sift_pca8x3b_225_2hz`); the frame
            # size bound covers the variable-length keypoint code
            header_bytes=probe, feature_bytes=link_feature_bytes(cam.width, cam.height),
            frame_bytes=lambda n: link_frame_bytes(probe, n, cam.width, cam.height),
            target_rate_hz=cam.rate_hz, max_features=DEFAULT_FEATURES_PER_FRAME,
            min_features=20)
        self.own: deque[_OwnFrame] = deque(maxlen=6)
        self.seq = 0
        self.seed = 1000 * port.vehicle_id
        drop = port.drop_features
        self._faults = FaultSpec(drop_prob=drop) if drop > 0 else None
        self._dropped_gone = 0  # fault drops counted by inboxes since unsubscribed
        self.inboxes: dict[int, Inbox] = {
            j: port.transport.subscribe(port.keys.features(j), maxsize=4, faults=self._faults)
            for j in port.initial_neighbours}

    def warm_up(self) -> None:
        """Run the relative-pose estimator once on a synthetic two-view problem so that its
        compiled kernels are loaded (or compiled) on the ground, not in the first second
        of formation flight."""
        rng = np.random.default_rng(7)
        cam = self.vehicle.camera
        K = cam.intrinsics()
        mount = cam.effective_pitch_deg
        alt = self.port.mission.flight.altitude_m
        a = ViewInfo(K, 0.01, -0.01, mount, alt, 1)
        b = ViewInfo(K, -0.01, 0.02, mount, alt, 1)
        # ground points seen by both cameras (camera i at the origin, j 5 m to its right)
        R_i = a.R_H_cam()
        R_j = b.R_H_cam()
        pts_h = np.column_stack([rng.uniform(-12, 12, 150), rng.uniform(-12, 12, 150),
                                 np.full(150, alt) + rng.uniform(-1.5, 1.5, 150)])
        if mount < 45:  # forward camera: points ahead
            pts_h[:, 0] += 60.0
            pts_h[:, 2] = alt
        c_j = np.array([0.0, 5.0, 0.0])

        def project(R: np.ndarray, c: np.ndarray) -> np.ndarray:
            xc = (pts_h - c) @ R  # camera coordinates
            uv = xc @ K.T
            return uv[:, :2] / uv[:, 2:3]

        x_i, x_j = project(R_i, np.zeros(3)), project(R_j, c_j)
        for seed in range(2):
            estimate_neighbour(x_i, x_j, a, b, seed=seed)

    def _timing(self, name: str, t0: float) -> None:
        """Exponential average of a stage's wall time (ms) in the vision stats."""
        self.port.stats.average(name, (time.perf_counter() - t0) * 1e3)

    def _encode_probe(self) -> int:
        """Encoded size of a zero-feature frame (the planner's header cost)."""
        f = FeatureFrame(sender=self.port.vehicle_id, sequence=2**31, stamp_us=2**50,
                         camera_id=0, intrinsics=(160.0, 160.0, 160.0, 120.0), width=320,
                         height=240, mount_pitch_deg=90.0, altitude_m=20.0, roll_rad=0.01,
                         pitch_rad=0.01, descriptor_kind=DEFAULT_DESCRIPTOR,
                         basis_id=self.basis.basis_id,
                         keypoints_q=np.zeros((0, 2), np.uint16),
                         descriptors=np.zeros((0, DEFAULT_B3_DIM), np.int8),
                         packed_keypoints=True, delta_y=True)
        return len(f.encode())

    def step(self) -> bool:
        """One pass; True if it did any work."""
        port = self.port
        busy = False
        cam = port.camera
        frame = cam.latest() if cam is not None else None
        if frame is not None:
            self._own_frame(frame)
            busy = True
        port.stats.set("dropped_fault", self._dropped_gone + sum(
            ib.dropped_fault for ib in self.inboxes.values()))
        current = port.neighbours_now()
        for j in current:  # a slot swap made j a neighbour: start receiving its features
            if j not in self.inboxes:
                self.inboxes[j] = port.transport.subscribe(
                    port.keys.features(j), maxsize=4, faults=self._faults)
        for j, inbox in list(self.inboxes.items()):
            if j not in current:  # no longer a neighbour (slot swap): stop the stream
                port.transport.unsubscribe(inbox)
                self._dropped_gone += inbox.dropped_fault
                del self.inboxes[j]
                self._pending.pop(j, None)
                continue
            items = inbox.drain()
            now = port.clock()
            if items:
                port.stats.add("received", len(items))
                for it in items:
                    port.counters.count_rx(len(it.payload))
                # the older pending frame is superseded too
                superseded = len(items) - (0 if j in self._pending else 1)
                port.stats.add("superseded", superseded)
                self._pending[j] = items[-1].payload
            if j not in self._pending:
                continue
            if now - self._last_nb.get(j, -1e9) < self.MIN_NEIGHBOUR_INTERVAL_S:
                continue  # the newest frame waits for its turn instead of being lost
            if not port.estimates_link(j):
                self._pending.pop(j)  # the other end estimates this link: no work here
                port.stats.add("shared")
                continue
            self._last_nb[j] = now
            t0 = time.perf_counter()
            self._neighbour_frame(j, self._pending.pop(j))
            self._timing("pose_ms", t0)
            busy = True
        return busy

    def _own_frame(self, frame: Frame) -> None:
        port = self.port
        t = port.clock()
        alt = port.altitude_m()
        t0 = time.perf_counter()
        feats = extract(frame.image, self.options)
        self._timing("extract_ms", t0)
        port.stats.add("frames")
        projected = self.basis.project(feats.descriptors) if feats.n else \
            np.zeros((0, self.basis.dim), np.float32)
        t_cap = frame.stamp_us * 1e-6 if port.sim_time else t
        self.own.append(_OwnFrame(t_cap, int(frame.stamp_us), feats, projected, frame, alt))
        if not math.isfinite(alt) or alt < 2.0 or feats.n == 0:
            return  # on the ground: nothing worth sending
        now = time.monotonic()
        n = self.planner.features_now(now, feats.n)
        if n == 0:
            port.stats.add("skipped")
            return
        self.seq += 1
        msg = make_feature_frame(
            feats, n, sender=port.vehicle_id, sequence=self.seq, stamp_us=int(frame.stamp_us),
            K=np.asarray(frame.K, float), mount_pitch_deg=float(frame.mount_pitch_deg),
            altitude_m=float(alt), roll_rad=float(frame.roll_rad),
            pitch_rad=float(frame.pitch_rad), camera_id=int(frame.camera_id), basis=self.basis)
        data = msg.encode()
        if not self.planner.commit(now, len(data)):
            port.stats.add("skipped")
            return
        port.transport.publish(port.keys.features(port.vehicle_id), data)
        port.stats.add("sent")
        port.counters.count_tx(len(data))

    def _neighbour_frame(self, j: int, payload: bytes) -> None:
        port = self.port
        fr: FeatureFrame | None = decode_counted(payload, "features", port.rejects,
                                                 FeatureFrame.decode)
        if fr is None:
            return
        if fr.sender != j:
            port.rejects.add("features", "sender")
            return
        if not self.own:
            return
        own = min(self.own, key=lambda o: abs(o.stamp_us - fr.stamp_us))
        if abs(own.stamp_us - fr.stamp_us) > 600_000:
            port.stats.add("no_pose")
            return
        fix = self._estimate(j, fr, own)
        if fix is None:
            port.stats.add("no_pose")
            return
        port.stats.add("fixes")
        port.on_fix(fix)
        port.record("fix", j=j, stamp_us=own.stamp_us, nb_stamp_us=fr.stamp_us,
                    x=round(fix.position_m[0], 3), y=round(fix.position_m[1], 3),
                    q=round(fix.quality, 3))

    def _estimate(self, j: int, fr: FeatureFrame, own: _OwnFrame) -> NeighbourFix | None:
        """Match and estimate; None when there is no trustworthy pose."""
        x_own, x_nb, _ = match_frame(fr, own.features, self.basis, own_projected=own.projected)
        if len(x_own) < 8:
            return None
        f = own.frame
        mine = ViewInfo(K=np.asarray(f.K, float), roll_rad=float(f.roll_rad),
                        pitch_rad=float(f.pitch_rad), mount_pitch_deg=float(f.mount_pitch_deg),
                        altitude_m=float(own.altitude_m), stamp_us=int(own.stamp_us))
        self.seed += 1
        est = estimate_neighbour(x_own, x_nb, mine, ViewInfo.from_feature_frame(fr),
                                 seed=self.seed)
        if not est.ok:
            self.port.stats.add(f"fail_{est.reason}")
            return None
        pos = np.asarray(est.position_m, float)[:2]
        if not np.all(np.isfinite(pos)):
            return None
        return NeighbourFix(j, (float(pos[0]), float(pos[1])), own.t_s, float(est.quality),
                            float(est.relative_yaw_rad))
