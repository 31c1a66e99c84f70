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
from agent.vision.epipolar import rays
from agent.vision.features import (
    FeatureSet,
    extract,
    extractor_for,
    horizon_top_row,
    load_basis,
    make_feature_frame,
)
from agent.vision.match import match_frame
from agent.vision.neighbour_pose import PoseOptions, ViewInfo, estimate_neighbour
from agent.vision.quest import hypotheses
from agent.vision.tracking import DeltaEncoder, FrameMeta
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


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A ``(h, w)`` uint8 image with blobs at several scales (features at every octave)."""
    import cv2  # noqa: PLC0415 - only the engine's process loads OpenCV

    img = np.zeros((h, w), np.float32)
    for sigma in (1.0, 2.5, 6.0):
        img += cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0),
                                sigma) * sigma
    img = (img - img.min()) / max(float(np.ptp(img)), 1e-6)
    return (255.0 * img).astype(np.uint8)


def _synthetic_matches(rng: np.random.Generator, K: np.ndarray, a: ViewInfo, b: ViewInfo,
                       alt: float, relief_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(150, 2)`` of ground points (``relief_m`` of height spread) seen by camera
    ``a`` at the origin and ``b`` 5 m to its right, both ``alt`` m above the ground."""
    R_i, R_j = a.R_H_cam(), b.R_H_cam()
    pts = np.column_stack([rng.uniform(-12, 12, 150), rng.uniform(-12, 12, 150),
                           np.full(150, alt) + rng.uniform(-relief_m, relief_m, 150)])
    if a.mount_pitch_deg < 45:  # forward camera: points ahead
        pts[:, 0] += 60.0
        pts[:, 2] = alt + rng.uniform(-relief_m, relief_m, 150)
    c_j = np.array([0.0, 5.0, 0.0])

    def project(R: np.ndarray, c: np.ndarray) -> np.ndarray:
        uv = ((pts - c) @ R) @ K.T  # camera coordinates, then pixels
        return uv[:, :2] / uv[:, 2:3]

    return project(R_i, np.zeros(3)), project(R_j, c_j)


#: modules holding the compiled kernels a job can reach
KERNEL_MODULES = ("agent.vision.spread_kernels", "agent.vision.match", "agent.vision.dog_kernels",
                  "agent.vision.eigen_kernels", "agent.vision.quest_kernels",
                  "agent.vision.ransac_kernels", "agent.vision.upright_kernels",
                  "agent.vision.plane_kernels", "agent.vision.sift_kernels")


def kernel_signatures() -> dict[str, int]:
    """``{"module.function": compiled signatures}`` of every numba kernel in
    :data:`KERNEL_MODULES` in this process (loaded from the cache or compiled). A count
    that grows during a job means the job compiled (or loaded) a kernel itself."""
    import importlib  # noqa: PLC0415

    from numba.core.registry import CPUDispatcher  # noqa: PLC0415

    out: dict[str, int] = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        for k, v in vars(mod).items():
            if isinstance(v, CPUDispatcher):
                out[f"{name.rsplit('.', 1)[-1]}.{k}"] = len(v.signatures)
    return out


def start_engine(cfg: EngineConfig, stats: VisionStats | None = None,
                 cpu: StageCpu | None = None) -> tuple[VisionEngine, float]:
    """The one way to bring an engine up, inline or in the worker: OpenCV on one thread
    (on two shared cores a pool's spinning threads cost more than they save), the engine
    built and warmed up (:meth:`VisionEngine.warm_up`). Returns it and the seconds taken."""
    import cv2  # noqa: PLC0415

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    engine = VisionEngine(cfg, stats, cpu)
    engine.warm_up()
    return engine, time.perf_counter() - t0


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
        # native-grid SIFT for downward cameras, OpenCV's for forward ones (extractor_for)
        self.options = extractor_for(cfg.mount_pitch_deg, cfg.max_features)
        self.own: deque[_OwnFrame] = deque(maxlen=6)
        self.seed = 1000 * cfg.vehicle_id
        #: keyframes and tracked deltas of the own frames (``link.feature_wire: delta``)
        self.delta = DeltaEncoder(self.basis) if cfg.feature_wire == "delta" else None

    def _timing(self, name: str, t0: float) -> None:
        self.stats.average(name, (time.perf_counter() - t0) * 1e3)

    def warm_up(self) -> None:
        """Run every compiled kernel a job can reach once, on synthetic input, so that
        they are loaded (or compiled, with a cold cache) on the ground and not in the
        middle of a job in flight (where a compile of minutes makes the worker look stuck):

        - extraction (the native SIFT detector) on two textured images, encoding, decoding
          and matching one against the other (``match._scan``);
        - the estimator on a 3-D and a flat scene seen by each camera mount of the mission
          (``cfg.mounts_deg``: neighbours' frames reach the same code; the estimator's
          models and kernels depend on the mount), with the default options and with the
          upright model forced (``upright_kernels``);
        - QuEst's reference route for ill-conditioned templates (``vectors_from_eig``),
          which real data reaches only now and then.

        ``tests/agent/test_vision_warmup.py`` checks that real jobs compile nothing more.
        """
        rng = np.random.default_rng(7)
        K = np.asarray(self.cfg.K, float).reshape(3, 3)
        alt = self.cfg.flight_altitude_m
        img = _texture(rng, 240, 320)
        feats = extract(img, self.options)
        other = extract(np.roll(img, (3, 5), axis=(0, 1)), self.options)
        if feats.n:
            msg = make_feature_frame(feats, min(feats.n, 225), sender=self.cfg.vehicle_id,
                                     sequence=0, stamp_us=1, K=K, mount_pitch_deg=90.0,
                                     altitude_m=alt, roll_rad=0.0, pitch_rad=0.0,
                                     basis=self.basis)
            if other.n:
                match_frame(FeatureFrame.decode(msg.encode()), other, self.basis,
                            own_projected=self.basis.project(other.descriptors))
        forced = PoseOptions(down_upright_always=True)
        for mount in self.cfg.mounts_deg:
            a = ViewInfo(K, 0.01, -0.01, mount, alt, 1)
            b = ViewInfo(K, -0.01, 0.02, mount, alt, 1)
            for relief in (1.5, 0.0):
                x_i, x_j = _synthetic_matches(rng, K, a, b, alt, relief)
                for seed, opts in ((0, None), (1, forced)):
                    estimate_neighbour(x_i, x_j, a, b, opts, seed=seed)
        # QuEst's fallback route: every sample's template deemed ill-conditioned
        x_i, x_j = _synthetic_matches(rng, K, ViewInfo(K, 0, 0, 90.0, alt, 1),
                                      ViewInfo(K, 0, 0, 90.0, alt, 1), alt, 1.5)
        m = rays(x_i[:15], K).reshape(3, 5, 3)
        n = rays(x_j[:15], K).reshape(3, 5, 3)
        hypotheses(m, n, template_pivot_tol=1e300)

    def own_frame(self, job: FrameJob) -> FrameResult:
        """Extract the own frame, keep it for matching, encode ``job.send_features`` of its
        features when it is worth sending (airborne, features found)."""
        frame = job.frame
        t0 = time.perf_counter()
        with self.cpu.measure("extract"):
            # a gravity-levelled forward camera: nothing of the ground above the horizon
            top = horizon_top_row(np.asarray(frame.K, float),
                                  (frame.image.shape[1], frame.image.shape[0]),
                                  float(frame.mount_pitch_deg), float(frame.roll_rad),
                                  float(frame.pitch_rad)) if self.options.upright else 0
            feats = extract(frame.image, self.options, top)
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
            if self.delta is not None:
                return self._delta_frame(job, feats, projected, n, alt)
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

    def _delta_frame(self, job: FrameJob, feats: FeatureSet, projected: np.ndarray, n: int,
                     alt: float) -> FrameResult:
        """The own frame as a keyframe (at most ``n`` features: what fits now as a full
        frame; none below ``job.send_min``) or a delta of ``job.delta_features`` in at most
        ``job.delta_bytes``."""
        enc = self.delta
        assert enc is not None
        frame = job.frame
        meta = FrameMeta(sender=self.cfg.vehicle_id, sequence=job.sequence,
                         stamp_us=int(frame.stamp_us), K=np.asarray(frame.K, float),
                         mount_pitch_deg=float(frame.mount_pitch_deg), altitude_m=float(alt),
                         roll_rad=float(frame.roll_rad), pitch_rad=float(frame.pitch_rad),
                         camera_id=int(frame.camera_id))
        out = enc.encode(feats, projected, max(job.delta_features, n), meta,
                         previous_sequence=job.previous_sequence,
                         sent_keyframe_id=job.sent_keyframe_id,
                         keyframe_n=n if n >= max(1, job.send_min) else 0,
                         delta_bytes=job.delta_bytes)
        if out is None:
            self.stats.add("skipped")  # a keyframe is due and the budget has no room now
            return FrameResult(None, job.sequence)
        self.stats.add("keyframes" if out.is_keyframe else "deltas")
        return FrameResult(out.message.encode(), job.sequence,
                           out.keyframe_id if out.is_keyframe else 0)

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
        pos = np.asarray(est.position_m, float)
        if not np.all(np.isfinite(pos[:2])):
            return None
        # z of H_i is down: the neighbour's height above this camera is -z (3-D formations)
        return NeighbourFix(j, (float(pos[0]), float(pos[1])), own.t_s, float(est.quality),
                            float(est.relative_yaw_rad), up_m=float(-pos[2]),
                            alt_diff_m=float(fr.altitude_m) - float(own.altitude_m))
