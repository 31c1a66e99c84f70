"""The vision link's compute: own frames to encoded feature frames, neighbour feature frames
to neighbour fixes. No sockets, no transport, no host clock: jobs in, results out.

:class:`VisionEngine` runs wherever the host puts it: inline on the agent's vision thread
(``agent.vision_link.InlineVision``) or in a process of its own
(``agent.vision_worker.ProcessVision``); the pump in ``agent.vision_link.VisionLink`` keeps
the networking, the budget planner and the latest-value slots in either case. Its counters
and timings go to a ``agent.vision_jobs.VisionStats``, its CPU seconds per stage
(``extract``, ``encode``, ``match``, ``estimate``: thread CPU time of the stage) to a
``agent.vision_jobs.StageCpu``.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from agent.types import NeighbourFix
from agent.vision.features import (
    ExtractorOptions,
    FeatureSet,
    extract,
    load_basis,
    make_feature_frame,
)
from agent.vision.match import match_frame
from agent.vision.neighbour_pose import ViewInfo, estimate_neighbour
from agent.vision_jobs import (
    EngineConfig,
    FixResult,
    FrameJob,
    FrameResult,
    NeighbourJob,
    StageCpu,
    VisionStats,
)
from protocol.camera import Frame
from protocol.feature_frame import FeatureFrame

#: a neighbour frame is matched only against an own frame captured within this much (µs)
MAX_STAMP_GAP_US = 600_000


@dataclass
class _OwnFrame:
    t_s: float
    stamp_us: int
    features: FeatureSet
    projected: np.ndarray  # (N, D) float32 descriptors in the PCA space (for matching)
    frame: Frame
    altitude_m: float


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
