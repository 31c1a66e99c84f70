"""The vision link's compute: own frames to encoded feature frames, neighbour feature frames
to neighbour fixes. No sockets, no transport, no host clock: jobs in, results out.

:class:`VisionEngine` runs wherever the host puts it: inline on the agent's vision thread
(``agent.vision_link.InlineVision``) or in a process of its own
(``agent.vision_worker.ProcessVision``); the pump in ``agent.vision_link.VisionLink`` keeps
the networking, the budget planner and the latest-value slots in either case. Its counters
and timings go to a :class:`VisionStats`, its CPU seconds per stage (``extract``,
``encode``, ``match``, ``estimate``: thread CPU time of the stage) to a :class:`StageCpu`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from agent.types import NeighbourFix
from agent.vision.features import (
    DEFAULT_B3_DIM,
    DEFAULT_DESCRIPTOR,
    ExtractorOptions,
    FeatureSet,
    extract,
    load_basis,
    make_feature_frame,
)
from agent.vision.match import match_frame
from agent.vision.neighbour_pose import ViewInfo, estimate_neighbour
from protocol.camera import Frame
from protocol.feature_frame import FeatureFrame

#: a neighbour frame is matched only against an own frame captured within this much (µs)
MAX_STAMP_GAP_US = 600_000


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

    @staticmethod
    def delta(new: dict[str, float], old: dict[str, float]) -> dict[str, float]:
        """What changed from snapshot ``old`` to ``new``: counters as increments, ``*_ms``
        averages as their new values (the form :meth:`merge` takes)."""
        out: dict[str, float] = {}
        for k, v in new.items():
            if k.endswith("_ms"):
                if old.get(k) != v:
                    out[k] = v
            elif v != old.get(k, 0):
                out[k] = v - old.get(k, 0)
        return out

    def merge(self, delta: dict[str, float]) -> None:
        """Apply a :meth:`delta` taken elsewhere (another process's stats)."""
        with self._lock:
            for k, v in delta.items():
                if k.endswith("_ms"):
                    self._values[k] = v
                else:
                    self._values[k] = self._values.get(k, 0) + v


class StageCpu:
    """CPU seconds spent per named stage (thread CPU time, ``time.thread_time``), summed
    since start. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._s: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` of CPU time to stage ``name``."""
        with self._lock:
            self._s[name] = self._s.get(name, 0.0) + seconds

    @contextmanager
    def measure(self, name: str) -> Iterator[None]:
        """Count the calling thread's CPU time inside the block as stage ``name``."""
        t0 = time.thread_time()
        try:
            yield
        finally:
            self.add(name, time.thread_time() - t0)

    def snapshot(self) -> dict[str, float]:
        """Seconds per stage (copy)."""
        with self._lock:
            return dict(self._s)


@dataclass(frozen=True)
class EngineConfig:
    """What the engine needs of the mission: this vehicle's id and camera (``K`` (3, 3) px
    row-major as 9 floats, ``mount_pitch_deg``), the flight altitude (m, for the warm-up
    problem) and the size of the own feature set kept for matching."""

    vehicle_id: int
    K: tuple[float, ...]
    mount_pitch_deg: float
    flight_altitude_m: float
    max_features: int = 500


@dataclass(frozen=True)
class FrameJob:
    """An own frame to extract: ``t_s`` its capture time on the host clock, ``altitude_m``
    the altitude above ground then (NaN unknown), ``send_features`` how many features the
    budget lets the frame carry (0: extract for matching only; fewer than ``send_min``
    available: nothing sent), ``sequence`` the number the feature frame gets if sent."""

    frame: Frame
    t_s: float
    altitude_m: float
    send_features: int
    sequence: int
    send_min: int = 20


@dataclass(frozen=True)
class NeighbourJob:
    """A decoded, sender-checked feature frame of neighbour ``j``."""

    j: int
    frame: FeatureFrame


@dataclass(frozen=True)
class FrameResult:
    """The encoded feature frame to publish (None: nothing to send) and its sequence."""

    payload: bytes | None
    sequence: int


@dataclass(frozen=True)
class FixResult:
    """A neighbour fix (None: no trustworthy pose) with the own and neighbour frame stamps
    (µs) it came from."""

    j: int
    fix: NeighbourFix | None
    own_stamp_us: int
    nb_stamp_us: int


@dataclass
class _OwnFrame:
    t_s: float
    stamp_us: int
    features: FeatureSet
    projected: np.ndarray  # (N, D) float32 descriptors in the PCA space (for matching)
    frame: Frame
    altitude_m: float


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


class VisionEngine:
    """Extraction, encoding, matching and relative pose for one vehicle (module docstring).
    Keeps the last six own frames (features and PCA projections) to match against."""

    def __init__(self, cfg: EngineConfig, stats: VisionStats | None = None,
                 cpu: StageCpu | None = None) -> None:
        self.cfg = cfg
        self.stats = stats or VisionStats()
        self.cpu = cpu or StageCpu()
        self.basis = load_basis()
        # 500 own features: matching and pose cost grow with it; 300+ survive on these views
        self.options = ExtractorOptions(max_features=cfg.max_features)
        self.own: deque[_OwnFrame] = deque(maxlen=6)
        self.seed = 1000 * cfg.vehicle_id

    def _timing(self, name: str, t0: float) -> None:
        self.stats.average(name, (time.perf_counter() - t0) * 1e3)

    def warm_up(self) -> None:
        """Run extraction and the relative-pose estimator once on synthetic input so that
        their compiled kernels are loaded (or compiled) on the ground, not in the first
        second of formation flight."""
        rng = np.random.default_rng(7)
        K = np.asarray(self.cfg.K, float).reshape(3, 3)
        mount = self.cfg.mount_pitch_deg
        alt = self.cfg.flight_altitude_m
        extract(rng.integers(0, 255, (240, 320), dtype=np.uint8), self.options)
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

    def own_frame(self, job: FrameJob) -> FrameResult:
        """Extract the own frame, keep it for matching, encode ``job.send_features`` of its
        features when it is worth sending (airborne, features found)."""
        frame = job.frame
        t0 = time.perf_counter()
        with self.cpu.measure("extract"):
            feats = extract(frame.image, self.options)
        self._timing("extract_ms", t0)
        self.stats.add("frames")
        with self.cpu.measure("encode"):
            projected = self.basis.project(feats.descriptors) if feats.n else \
                np.zeros((0, self.basis.dim), np.float32)
            self.own.append(_OwnFrame(job.t_s, int(frame.stamp_us), feats, projected, frame,
                                      job.altitude_m))
            alt = job.altitude_m
            if not np.isfinite(alt) or alt < 2.0 or feats.n == 0:
                return FrameResult(None, job.sequence)  # on the ground: nothing worth sending
            n = min(job.send_features, feats.n)
            if n < max(1, job.send_min):
                self.stats.add("skipped")  # the budget has no room for this frame now
                return FrameResult(None, job.sequence)
            msg = make_feature_frame(
                feats, n, sender=self.cfg.vehicle_id, sequence=job.sequence,
                stamp_us=int(frame.stamp_us), K=np.asarray(frame.K, float),
                mount_pitch_deg=float(frame.mount_pitch_deg), altitude_m=float(alt),
                roll_rad=float(frame.roll_rad), pitch_rad=float(frame.pitch_rad),
                camera_id=int(frame.camera_id), basis=self.basis)
            return FrameResult(msg.encode(), job.sequence)

    def neighbour_frame(self, job: NeighbourJob) -> FixResult:
        """Match neighbour ``job.j``'s frame against the own frame closest in capture time
        and estimate the neighbour's position in this vehicle's level frame."""
        fr = job.frame
        t0 = time.perf_counter()
        try:
            if not self.own:
                return FixResult(job.j, None, 0, int(fr.stamp_us))
            own = min(self.own, key=lambda o: abs(o.stamp_us - fr.stamp_us))
            if abs(own.stamp_us - fr.stamp_us) > MAX_STAMP_GAP_US:
                self.stats.add("no_pose")
                return FixResult(job.j, None, own.stamp_us, int(fr.stamp_us))
            fix = self._estimate(job.j, fr, own)
            self.stats.add("fixes" if fix is not None else "no_pose")
            return FixResult(job.j, fix, own.stamp_us, int(fr.stamp_us))
        finally:
            self._timing("pose_ms", t0)

    def _estimate(self, j: int, fr: FeatureFrame, own: _OwnFrame) -> NeighbourFix | None:
        """Match and estimate; None when there is no trustworthy pose."""
        with self.cpu.measure("match"):
            x_own, x_nb, _ = match_frame(fr, own.features, self.basis,
                                         own_projected=own.projected)
        if len(x_own) < 8:
            return None
        f = own.frame
        mine = ViewInfo(K=np.asarray(f.K, float), roll_rad=float(f.roll_rad),
                        pitch_rad=float(f.pitch_rad), mount_pitch_deg=float(f.mount_pitch_deg),
                        altitude_m=float(own.altitude_m), stamp_us=int(own.stamp_us))
        self.seed += 1
        with self.cpu.measure("estimate"):
            est = estimate_neighbour(x_own, x_nb, mine, ViewInfo.from_feature_frame(fr),
                                     seed=self.seed)
        if not est.ok:
            self.stats.add(f"fail_{est.reason}")
            return None
        pos = np.asarray(est.position_m, float)[:2]
        if not np.all(np.isfinite(pos)):
            return None
        return NeighbourFix(j, (float(pos[0]), float(pos[1])), own.t_s, float(est.quality),
                            float(est.relative_yaw_rad))
