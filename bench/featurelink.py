"""Feature-link benchmark: rendered image pairs -> compressed features -> neighbour position.

For each camera setup (downward camera at 20 m, forward camera at 40 m) and each link
setting (descriptor, features per frame, rate), on rendered pairs from the simulator's
world with seeds the PCA basis was not trained on (2001, 2002; training used 9001-9004):
wire bytes per frame and per second (wire-cost model of protocol/budget.py, checked against
a loopback capture by bench/wire.py), rotation error, translation-direction error, relative
position error as % of distance, success rate (rotation < 2 deg and position < 5 %), and CPU
ms per frame (extract + encode + decode + match + estimate).

    .venv/bin/python bench/featurelink.py [--quick] [--pairs 100] [--json out.json]

Pairs: baselines uniform in 3-15 m (horizontal, random direction) with +-1 m height
difference; own yaw uniform; relative yaw uniform +-180 deg (down) / +-20 deg (forward);
roll/pitch N(0, 3 deg) each. The IMU attitude handed to the estimator carries N(0, 0.2 deg)
noise; altitudes above ground carry N(0, 0.1 m).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

# one BLAS thread per process (set before numpy loads): on 2 shared cores OpenBLAS' thread
# pool turns a 90x800 matrix product from 0.1 ms into ~20 ms of spinning
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2
import numpy as np

from agent.fusion import FusionConfig, NeighbourTrack
from agent.link_budget import agent_link_budget
from agent.vision.delta_plan import KEYFRAME_EVERY, delta_planner
from agent.vision.epipolar import rays, sampson_px, triangulate_depths
from agent.vision.features import (
    ExtractorOptions,
    FeatureSet,
    extract,
    extractor_for,
    horizon_top_row,
    load_basis,
    make_feature_frame,
)
from agent.vision.match import match_frame
from agent.vision.neighbour_pose import NeighbourPose, PoseOptions, ViewInfo, estimate_neighbour
from agent.vision.relpose import estimate_relative_pose
from agent.vision.scale import motion_scale, parallax_rad
from agent.vision.tracking import DeltaEncoder, DeltaOptions, FrameMeta
from agent.vision_link import encode_probe_bytes, feature_planner
from bench.synthetic import true_relative
from protocol.budget import DeltaRatePlanner, wire_bytes
from protocol.errors import DecodeError
from protocol.feature_delta import FeatureReassembler
from protocol.feature_frame import FeatureFrame
from protocol.geometry import rot2
from protocol.mission import load_mission
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World

try:
    import poselib
except ImportError:  # pragma: no cover - optional peer (pip install '.[bench]')
    poselib = None

BENCH_WORLD_SEEDS = (2001, 2002)
SETUPS = {
    "down20": {"mount_pitch_deg": 90.0, "altitude_m": 20.0, "rel_yaw_deg": 180.0},
    "fwd40": {"mount_pitch_deg": 0.0, "altitude_m": 40.0, "rel_yaw_deg": 20.0},
    # in addition to the contract's two: the forward camera pitched 30 deg down (nearer ground)
    "fwd40p30": {"mount_pitch_deg": 30.0, "altitude_m": 40.0, "rel_yaw_deg": 20.0},
}
K_DEFAULT = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240
IMU_NOISE_DEG = 0.2
ALT_NOISE_M = 0.1


@dataclass(frozen=True)
class Setting:
    """A link setting: descriptor kind, features per frame, frame rate (Hz)."""

    descriptor: str  # rootsift_pca_b3 | rootsift_pca_i4 | rootsift_pca_i8 | sift_u8 | orb
    features: int
    rate_hz: float
    dim: int = 32  # PCA dimensions sent (nested basis: any leading subset)
    # selection priority region; None = agent.vision.features.default_roi (per camera)
    roi: tuple[float, float, float, float] | None = None
    # keypoints as Rice-coded y differences (None = make_feature_frame's default: on for
    # rootsift_pca_b3); False = fixed-width keypoints for comparison
    delta_y: bool | None = None
    # sequences' wire form: "full" or "delta" (agent.vision.tracking); pairs: always full
    wire: str = "full"
    # delta form: keyframe and delta sizes by the agent's planner, not ``features``; period
    planned: bool = False
    keyframe_every: int = KEYFRAME_EVERY


SETTINGS: dict[str, Setting] = {
    # default: 8 PCA dims x 3 bits + 1/4-px keypoints, y Rice-coded (~39 bits per feature)
    "sift_pca8x3b_225_2hz": Setting("rootsift_pca_b3", 225, 2.0, 8),
    "sift_pca8x3b_480_2hz": Setting("rootsift_pca_b3", 480, 2.0, 8),
    # the keyframe + tracked-delta wire form (sequences), fixed features per frame
    "sift_pca8x3b_225_2hz_delta": Setting("rootsift_pca_b3", 225, 2.0, 8, wire="delta"),
    "sift_pca8x3b_300_2hz_delta": Setting("rootsift_pca_b3", 300, 2.0, 8, wire="delta"),
    # keyframes and deltas sized together by the agent's planner (the full form's bytes)
    **{f"sift_pca8x3b_planned{'' if p == 4 else f'_kf{p}'}_2hz_delta": Setting(
        "rootsift_pca_b3", 0, 2.0, 8, wire="delta", planned=True, keyframe_every=p)
       for p in (4, 3, 2)},
    # the same with fixed-width 1/4-px keypoints (11 + 10 bits, 45 bits per feature)
    "sift_pca8x3b_fixkp_195_2hz": Setting("rootsift_pca_b3", 195, 2.0, 8, delta_y=False),
    "sift_pca8x4b_135_2hz": Setting("rootsift_pca_i4", 135, 2.0, 8),
    "sift_pca8x4b_285_2hz": Setting("rootsift_pca_i4", 285, 2.0, 8),
    "sift_pca16x4b_90_2hz": Setting("rootsift_pca_i4", 90, 2.0, 16),
    "sift_pca16x4b_60_3hz": Setting("rootsift_pca_i4", 60, 3.0, 16),
    "sift_pca16x4b_190_2hz": Setting("rootsift_pca_i4", 190, 2.0, 16),
    "sift_pca12_68_2hz": Setting("rootsift_pca_i8", 68, 2.0, 12),
    "sift_pca32_30_2hz": Setting("rootsift_pca_i8", 30, 2.0, 32),
    "sift_pca32_60_2hz": Setting("rootsift_pca_i8", 60, 2.0, 32),
    "sift_u8_16_2hz": Setting("sift_u8", 16, 2.0),
    "orb_120_1hz": Setting("orb", 120, 1.0),
}
DEFAULT = "sift_pca8x3b_225_2hz"


@dataclass(frozen=True)
class Pair:
    """Two rendered views with their metadata and ground truth."""

    setup: str
    img_own: np.ndarray
    img_nbr: np.ndarray
    own: ViewInfo
    nbr: ViewInfo
    R_true: np.ndarray
    t_true: np.ndarray  # unit
    pos_true: np.ndarray  # neighbour in own horizontal frame (m)
    yaw_true: float
    #: the own camera in the world (ENU m, R_world_cam) and the world's seed (diagnosis)
    own_cam_enu: np.ndarray | None = None
    R_world_own: np.ndarray | None = None
    world_seed: int = -1


def render_pair(setup: str, world: World, renderer: Any, rng: np.random.Generator,
                p1: np.ndarray, yaw1: float, p2: np.ndarray, yaw2: float,
                att: np.ndarray, alt1: float, alt2: float) -> Pair:
    """Render the own (``p1``, ENU m, NED yaw ``yaw1`` rad) and neighbour (``p2``, ``yaw2``)
    views of camera ``setup`` with roll/pitch ``att`` ``(4,)`` rad (own roll, pitch,
    neighbour roll, pitch) and the truth; the views handed to the estimator carry IMU and
    altitude noise drawn from ``rng`` (altitudes ``alt1``, ``alt2`` above the ground under
    each vehicle, m)."""
    mount = SETUPS[setup]["mount_pitch_deg"]
    c1, Rw1 = camera_pose_from_vehicle(p1, att[0], att[1], yaw1, mount)
    c2, Rw2 = camera_pose_from_vehicle(p2, att[2], att[3], yaw2, mount)
    img1 = renderer.render(c1, Rw1, K_DEFAULT, W, H)
    img2 = renderer.render(c2, Rw2, K_DEFAULT, W, H)
    R = Rw2.T @ Rw1
    t = Rw2.T @ (c1 - c2)
    pos, yaw_rel = true_relative(p1, yaw1, p2, yaw2)
    nz = rng.normal(0.0, math.radians(IMU_NOISE_DEG), 4)
    an = rng.normal(0.0, ALT_NOISE_M, 2)
    own = ViewInfo(K_DEFAULT, att[0] + nz[0], att[1] + nz[1], mount, alt1 + an[0], 1_000_000)
    nbr = ViewInfo(K_DEFAULT, att[2] + nz[2], att[3] + nz[3], mount, alt2 + an[1], 1_000_500)
    return Pair(setup, img1, img2, own, nbr, R, t / np.linalg.norm(t), pos, yaw_rel,
                c1, Rw1, world.seed)


def make_pairs(setup: str, count: int, seed: int,
               world_seeds: tuple[int, ...] = BENCH_WORLD_SEEDS,
               backend: str = "auto") -> list[Pair]:
    """``count`` rendered pairs of camera ``setup`` (see :data:`SETUPS`)."""
    cfg = SETUPS[setup]
    rng = np.random.default_rng(seed)
    pairs: list[Pair] = []
    per_world = math.ceil(count / len(world_seeds))
    for ws in world_seeds:
        world = World(ws)
        renderer = create_renderer(world, backend)
        try:
            while len(pairs) < count and len(pairs) < per_world * (world_seeds.index(ws) + 1):
                xy = rng.uniform(0, world.tile_m, 2)
                base = rng.uniform(3.0, 15.0)
                ang = rng.uniform(-math.pi, math.pi)
                xy2 = xy + base * np.array([math.cos(ang), math.sin(ang)])
                alt1 = cfg["altitude_m"] + rng.uniform(-1.0, 1.0)
                alt2 = cfg["altitude_m"] + rng.uniform(-1.0, 1.0)
                p1 = np.array([*xy, float(world.ground_height(*xy)) + alt1])
                p2 = np.array([*xy2, float(world.ground_height(*xy2)) + alt2])
                yaw1 = rng.uniform(-math.pi, math.pi)
                yaw2 = yaw1 + math.radians(rng.uniform(-cfg["rel_yaw_deg"], cfg["rel_yaw_deg"]))
                att = rng.normal(0.0, math.radians(3.0), 4)
                pairs.append(render_pair(setup, world, renderer, rng, p1, yaw1, p2, yaw2, att,
                                         alt1, alt2))
        finally:
            renderer.close()
    return pairs


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _wilson95(k: int, n: int) -> list[float]:
    """95 % Wilson score interval of a success rate k / n (100 pairs: about +-4 points)."""
    if n == 0:
        return [0.0, 1.0]
    z = 1.96
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(0.0, c - h), 4), round(min(1.0, c + h), 4)]


def _median_ci95(x: list[float], n_boot: int = 2000) -> list[float]:
    """95 % bootstrap interval (percentile, fixed seed) of the median of ``x`` (inf kept:
    failures count as worst)."""
    a = np.asarray(x, float)
    if len(a) == 0:
        return [math.nan, math.nan]
    rng = np.random.default_rng(12345)
    meds = np.median(a[rng.integers(0, len(a), (n_boot, len(a)))], axis=1)
    lo, hi = np.percentile(meds, [2.5, 97.5])
    return [round(float(lo), 3), round(float(hi), 3)]


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def encode_frame(fs: FeatureSet, setting: Setting, view: ViewInfo, seq: int = 0) -> bytes:
    """Sender side: select ``setting.features`` spread features and encode a FeatureFrame."""
    frame = make_feature_frame(
        fs, setting.features, sender=1, sequence=seq, stamp_us=view.stamp_us, K=view.K,
        mount_pitch_deg=view.mount_pitch_deg, altitude_m=view.altitude_m,
        roll_rad=view.roll_rad, pitch_rad=view.pitch_rad, descriptor=setting.descriptor,
        dim=setting.dim, roi=setting.roi, delta_y=setting.delta_y)
    return frame.encode()


_EXTRACT_CACHE: dict[tuple[int, str, str], tuple[FeatureSet, FeatureSet, float]] = {}
#: SIFT front ends (``--extractor``): ``auto`` the agent's per-camera default
#: (``extractor_for``: native grid from 30 deg below the horizon, else the doubled image,
#: upright and below the horizon), ``reference`` the same scales by the implementation
#: before the fast front end (OpenCV's SIFT on the doubled image, the native detector with
#: OpenCV's descriptor), ``native`` the native grid for all, ``opencv`` OpenCV's SIFT on
#: the doubled image for all (before issue 11); ``fwd_oriented`` the agent's doubled-image
#: front end with orientations and the whole image (cameras that use it; others: auto)
EXTRACTORS = ("auto", "reference", "native", "opencv", "fwd_oriented")
#: the front end :func:`_features` uses unless told (main's first ``--extractor``)
EXTRACTOR = "auto"


def extractor_options(extractor: str, mount_pitch_deg: float, own_max: int
                      ) -> ExtractorOptions:
    """The SIFT options of front end ``extractor`` (:data:`EXTRACTORS`) for a camera."""
    auto = extractor_for(float(mount_pitch_deg), own_max)
    if extractor == "auto":
        return auto
    if extractor == "reference":
        return ExtractorOptions(max_features=own_max, upsample=auto.upsample, reference=True)
    if extractor == "native":
        return ExtractorOptions(max_features=own_max)
    if extractor == "opencv":
        return ExtractorOptions(max_features=own_max, upsample=True, reference=True)
    # variants of the doubled-image front end (for cameras that use it; others: auto)
    if not auto.upsample:
        return auto
    if extractor == "fwd_oriented":  # not upright, the whole image
        return replace(auto, upright=False)
    raise ValueError(f"unknown extractor {extractor!r} {EXTRACTORS}")


def _top_row(view: ViewInfo, ex: ExtractorOptions) -> int:
    """Rows above the horizon skipped by the agent's forward front end (``auto``)."""
    if not ex.upright or ex.reference:
        return 0
    return horizon_top_row(view.K, (W, H), view.mount_pitch_deg, view.roll_rad,
                           view.pitch_rad)


def _features(pair: Pair, method: str, own_max: int, extractor: str | None = None
              ) -> tuple[FeatureSet, FeatureSet, float]:
    """(neighbour set, own set, CPU ms of both extractions), computed once per pair, method
    and front end (``extractor``; None = :data:`EXTRACTOR`). Each view's extraction gets the
    attitude its vehicle's IMU reports (the horizon of a forward camera)."""
    name = extractor or EXTRACTOR
    key = (id(pair), method, name)
    if key not in _EXTRACT_CACHE:
        if method == "sift":
            ex = extractor_options(name, float(SETUPS[pair.setup]["mount_pitch_deg"]), own_max)
        else:
            ex = ExtractorOptions(method=method, max_features=own_max)
        t0 = time.process_time()
        fs_nbr = extract(pair.img_nbr, ex, _top_row(pair.nbr, ex))
        fs_own = extract(pair.img_own, ex, _top_row(pair.own, ex))
        # both images (run_pair halves it): until issue 11's front end this timed the
        # neighbour's image only and then halved it, half an extraction per frame
        _EXTRACT_CACHE[key] = (fs_nbr, fs_own, (time.process_time() - t0) * 1e3)
    return _EXTRACT_CACHE[key]


def peer_estimates(x_own: np.ndarray, x_nbr: np.ndarray, pair: Pair
                   ) -> dict[str, tuple[float, float, float]]:
    """Same matches through peer estimators (relative rotation and translation direction
    only: neither gives metric position): {name: (rot err deg, t-dir err deg, CPU ms)}."""
    out: dict[str, tuple[float, float, float]] = {}
    if len(x_own) < 8:
        return {"opencv_E": (math.inf, math.inf, 0.0), "poselib": (math.inf, math.inf, 0.0)}
    t0 = time.process_time()
    E, mask = cv2.findEssentialMat(x_own, x_nbr, pair.own.K, method=cv2.USAC_MAGSAC,
                                   prob=0.999, threshold=1.5)
    if E is not None and E.shape == (3, 3):
        _, R, t, _ = cv2.recoverPose(E, x_own, x_nbr, pair.own.K, mask=mask)
        ms = (time.process_time() - t0) * 1e3
        out["opencv_E"] = (_rot_err_deg(R, pair.R_true), _angle_deg(t.ravel(), pair.t_true), ms)
    else:
        out["opencv_E"] = (math.inf, math.inf, (time.process_time() - t0) * 1e3)
    if poselib is not None:
        cam = {"model": "PINHOLE", "width": W, "height": H,
               "params": [pair.own.K[0, 0], pair.own.K[1, 1], pair.own.K[0, 2], pair.own.K[1, 2]]}
        t0 = time.process_time()
        pose, _ = poselib.estimate_relative_pose(x_own, x_nbr, cam, cam,
                                                 {"max_epipolar_error": 1.5})
        ms = (time.process_time() - t0) * 1e3
        out["poselib"] = (_rot_err_deg(pose.R, pair.R_true), _angle_deg(pose.t, pair.t_true), ms)
    return out


@dataclass
class DeltaLink:
    """One sequence's delta link: the neighbour's encoder and this vehicle's reassembler;
    with ``planner``, keyframes and deltas sized by the agent's delta planner on a vehicle
    link budget of their own (simulated time), the frames it refuses not sent."""

    encoder: DeltaEncoder
    receiver: FeatureReassembler
    planner: DeltaRatePlanner | None = None
    sequence: int = 0
    keyframes: int = 0
    tracks: int = 0
    new: int = 0
    rejected: int = 0
    unsent: int = 0
    sent_keyframe_id: int = 0
    sent_sequence: int = 0

    @staticmethod
    def make(st: Setting) -> DeltaLink:
        planner, basis = None, load_basis()
        if st.planned:
            link = agent_link_budget(load_mission(PLANNED_MISSION))
            planner = delta_planner(feature_planner(
                link, encode_probe_bytes(1, basis.basis_id), W, H, SEQ_RATE_HZ), W, H,
                keyframe_every=st.keyframe_every)
        return DeltaLink(DeltaEncoder(basis, DeltaOptions(keyframe_every=st.keyframe_every)),
                         FeatureReassembler(sender=1), planner)

    def send(self, fs: FeatureSet, setting: Setting, view: ViewInfo, t_s: float = 0.0
             ) -> bytes | None:
        """The neighbour's wire payload of its frame ``fs`` at ``t_s`` (s; None: the
        planner let nothing out)."""
        self.sequence += 1
        meta = FrameMeta(sender=1, sequence=self.sequence, stamp_us=view.stamp_us, K=view.K,
                         mount_pitch_deg=view.mount_pitch_deg, altitude_m=view.altitude_m,
                         roll_rad=view.roll_rad, pitch_rad=view.pitch_rad)
        proj = load_basis().project(fs.descriptors)
        p = self.planner
        if p is None:
            enc = self.encoder.encode(fs, proj, setting.features, meta,
                                      previous_sequence=self.sequence - 1)
            assert enc is not None  # a keyframe may always carry the setting's features here
        else:  # as the agent's pump and engine do
            enc = self.encoder.encode(
                fs, proj, p.plan().delta_features, meta, previous_sequence=self.sent_sequence,
                sent_keyframe_id=self.sent_keyframe_id or None, keyframe_n=p.keyframe_now(t_s),
                delta_bytes=p.delta_bytes_now(t_s))
            if enc is None or not p.commit(t_s, len(enc.message.encode())):
                self.unsent += 1
                return None
            self.sent_sequence = self.sequence
            if enc.is_keyframe:
                self.sent_keyframe_id = enc.keyframe_id
        self.keyframes += int(enc.is_keyframe)
        self.tracks += enc.tracks
        self.new += enc.new
        return enc.message.encode()


def _link(pair: Pair, setting: Setting, opts: PoseOptions, delta: DeltaLink | None = None,
          lost: bool = False, t_s: float = 0.0
          ) -> tuple[NeighbourPose, np.ndarray, np.ndarray, int]:
    """One link update as :func:`run_pair` (no timings): (pose, own px, neighbour px,
    payload bytes); ``delta``: through the delta wire form (at ``t_s`` s); ``lost``: sent,
    never received (a later delta of a lost keyframe is dropped, ``delta.rejected``)."""
    fs_nbr, fs_own, _ = _features(pair, "sift", 800)
    frame: FeatureFrame | None = None
    data: bytes | None
    if delta is not None:
        data = delta.send(fs_nbr, setting, pair.nbr, t_s)
        if not lost and data is not None:
            try:
                frame = delta.receiver.accept(data)
            except DecodeError:
                delta.rejected += 1
    else:
        data = encode_frame(fs_nbr, setting, pair.nbr)
        frame = None if lost else FeatureFrame.decode(data)
    nbytes = 0 if data is None else len(data)
    if frame is None:
        none = np.zeros((0, 2))
        return estimate_neighbour(none, none, pair.own, pair.nbr, opts), none, none, nbytes
    basis = load_basis()
    x_own, x_nbr, _ = match_frame(frame, fs_own, basis,
                                  own_projected=basis.project(fs_own.descriptors))
    pose = estimate_neighbour(x_own, x_nbr, pair.own, ViewInfo.from_feature_frame(frame), opts)
    return pose, x_own, x_nbr, nbytes


def run_pair(pair: Pair, setting: Setting, opts: PoseOptions, own_max: int = 800,
             peers: dict[str, list[tuple[float, float, float]]] | None = None,
             extractor: str | None = None) -> tuple[NeighbourPose, dict[str, float], int]:
    """One link update; returns (pose, cpu ms per stage, payload bytes).

    CPU per frame = one extraction (each vehicle extracts its own frame once) + encode +
    decode + match + estimate (per neighbour link)."""
    method = "orb" if setting.descriptor == "orb" else "sift"
    fs_nbr, fs_own, extract_ms = _features(pair, method, own_max, extractor)
    basis = load_basis() if setting.descriptor.startswith("rootsift_pca") else None
    t1 = time.process_time()
    data = encode_frame(fs_nbr, setting, pair.nbr)
    t2 = time.process_time()
    frame = FeatureFrame.decode(data)
    t3 = time.process_time()
    own_proj = basis.project(fs_own.descriptors) if basis is not None else None
    x_own, x_nbr, _ = match_frame(frame, fs_own, basis, own_projected=own_proj)
    t5 = time.process_time()
    pose = estimate_neighbour(x_own, x_nbr, pair.own, ViewInfo.from_feature_frame(frame), opts)
    t6 = time.process_time()
    if peers is not None:
        for name, v in peer_estimates(x_own, x_nbr, pair).items():
            peers.setdefault(name, []).append(v)
    ms = {"extract": extract_ms / 2.0, "encode": (t2 - t1) * 1e3, "decode": (t3 - t2) * 1e3,
          "match": (t5 - t3) * 1e3, "estimate": (t6 - t5) * 1e3}
    return pose, ms, len(data)


def evaluate(pairs: list[Pair], setting: Setting, opts: PoseOptions | None = None,
             with_peers: bool = False, extractor: str | None = None) -> dict[str, Any]:
    """Metrics of one setting over ``pairs`` (all of one camera setup). CPU per frame counts
    one image extraction (each vehicle extracts its own frame once) plus one link's
    encode, decode, match and estimate."""
    opts = opts or PoseOptions()
    rot, tdir, rel, ok, sizes, cpu, models = [], [], [], [], [], [], []
    peers: dict[str, list[tuple[float, float, float]]] | None = {} if with_peers else None
    for p in pairs:
        pose, ms, nbytes = run_pair(p, setting, opts, peers=peers, extractor=extractor)
        sizes.append(nbytes)
        cpu.append(ms)
        if pose.ok:
            re = _rot_err_deg(pose.R, p.R_true)
            te = _angle_deg(pose.t, p.t_true)
            pe = 100.0 * float(np.linalg.norm(pose.position_m - p.pos_true)
                               / np.linalg.norm(p.pos_true))
            models.append(pose.model)
        else:
            re = te = pe = math.inf
            models.append("fail:" + pose.reason)
        rot.append(re)
        tdir.append(te)
        rel.append(pe)
        ok.append(re < 2.0 and pe < 5.0)
    med_size = int(np.median(sizes))
    fw = wire_bytes(max(sizes))
    # frames at rate_hz: the most frames any 1 s window can hold is ceil(rate)
    wire_max = fw * math.ceil(setting.rate_hz - 1e-9)
    stage = {k: round(float(np.mean([c[k] for c in cpu])), 2) for k in cpu[0]}
    return {
        "camera": pairs[0].setup, "descriptor": setting.descriptor,
        "features_per_frame": setting.features, "rate_hz": setting.rate_hz,
        "bytes_per_frame_med": med_size, "wire_bytes_per_frame_med": wire_bytes(med_size),
        "wire_kbps_max": round(wire_max / 1000.0, 3),
        "within_5kbps": bool(wire_max <= 5000),
        "wire_kbps_mean": round(wire_bytes(med_size) * setting.rate_hz / 1000.0, 3),
        "rot_err_med_deg": round(float(np.median(rot)), 3),
        "rot_err_med_ci95": _median_ci95(rot),
        "tdir_err_med_deg": round(float(np.median(tdir)), 3),
        "tdir_err_med_ci95": _median_ci95(tdir),
        "relpos_err_med_pct": round(float(np.median(rel)), 3),
        "relpos_err_med_ci95": _median_ci95(rel),
        "relpos_err_p90_pct": round(float(np.percentile(rel, 90)), 3),
        "success_rate": round(float(np.mean(ok)), 4),
        "success_ci95": _wilson95(int(np.sum(ok)), len(ok)),
        "cpu_ms_per_frame": round(float(sum(stage.values())), 2),
        "cpu_ms_stages": stage,
        "models": {m: models.count(m) for m in sorted(set(models))},
        "pairs": len(pairs),
        **({"peers_same_matches": {
            name: {"rot_err_med_deg": round(float(np.median([v[0] for v in vals])), 3),
                   "tdir_err_med_deg": round(float(np.median([v[1] for v in vals])), 3),
                   "rot_lt_2deg_rate": round(float(np.mean([v[0] < 2.0 for v in vals])), 4),
                   "cpu_ms": round(float(np.mean([v[2] for v in vals])), 2)}
            for name, vals in peers.items()},
            "ours_rot_lt_2deg_rate": round(float(np.mean([r < 2.0 for r in rot])), 4)}
           if peers else {}),
    }


#: two-vehicle sequences at :data:`SEQ_RATE_HZ`: the neighbour's start (forward, right; m)
#: and velocity relative to the own vehicle (m/s), and the own vehicle's velocity (m/s), in
#: the own level frame; relative yaw 10 deg
SEQUENCES: dict[str, tuple[tuple[float, float], ...]] = {
    "approach": ((9.0, 11.0), (-0.35, -0.7), (0.0, 0.0)),  # 14 m -> ~6 m
    "hover": ((3.0, 8.0), (0.0, 0.0), (0.0, 0.0)),  # side by side
    "crossing": ((8.0, -3.0), (0.0, 0.6), (0.0, 0.0)),  # slowly across the view, 8-9 m ahead
    # side by side, the team flying forward at 1 m/s: the own-motion scale has a baseline
    "advance": ((3.0, 8.0), (0.0, 0.0), (1.0, 0.0)),
}
#: own-motion scale (:func:`agent.vision.scale.motion_scale`): own frames this many frames
#: apart, the travelled distance known to this relative accuracy (velocity integration)
MOTION_GAP_FRAMES = 6
MOTION_DIST_SIGMA = 0.02
MOTION_MIN_PARALLAX_PX = 2.0


def _own_motion_depths(fs_prev: FeatureSet, fs_now: FeatureSet, dist_m: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Own-frame features ``fs_prev`` -> ``fs_now`` matched (L2, ratio 0.8), the own motion
    estimated from them (5-point LO-RANSAC) with the travelled distance ``dist_m`` as its
    metric length: per feature of ``fs_now`` its depth (m, NaN unmatched) and parallax (rad)."""
    depth = np.full(len(fs_now.keypoints), np.nan)
    par = np.zeros(len(fs_now.keypoints))
    if dist_m <= 0 or len(fs_prev.keypoints) < 8 or len(fs_now.keypoints) < 8:
        return depth, par
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(fs_prev.descriptors.astype(np.float32),
                                               fs_now.descriptors.astype(np.float32), k=2)
    pairs = [(a.queryIdx, a.trainIdx) for a, b in (x for x in knn if len(x) == 2)
             if a.distance < 0.8 * b.distance]
    if len(pairs) < 8:
        return depth, par
    qi, ti = np.array(pairs).T
    x1, x2 = fs_prev.keypoints[qi], fs_now.keypoints[ti]
    rp = estimate_relative_pose(x1, x2, K_DEFAULT, K_DEFAULT, threshold_px=1.0)
    if not rp.ok or rp.pure_rotation:
        return depth, par
    inl = np.asarray(rp.inliers, bool)
    m, n = rays(x1[inl], K_DEFAULT), rays(x2[inl], K_DEFAULT)
    _, mu = triangulate_depths(rp.R, rp.t / np.linalg.norm(rp.t) * dist_m, m, n)
    depth[ti[inl]] = mu
    par[ti[inl]] = parallax_rad(rp.R, m, n)
    return depth, par


def _motion_scaled(pose: NeighbourPose, x_own: np.ndarray, x_nbr: np.ndarray,
                   fs_now: FeatureSet, depth_m: np.ndarray, par_m: np.ndarray
                   ) -> np.ndarray | None:
    """The fix's position (3,) with the own-motion scale instead of the altitude one; None
    without one."""
    if not pose.ok or len(x_own) < 4:
        return None
    m, n = rays(x_own, K_DEFAULT), rays(x_nbr, K_DEFAULT)
    inl = sampson_px(pose.R, pose.t, m, n, float(K_DEFAULT[0, 0])) < 1.5
    lam, _ = triangulate_depths(pose.R, pose.t, m[inl], n[inl])
    # the own-view feature each matched pixel came from (the same keypoints)
    d2 = np.sum((fs_now.keypoints[None, :, :] - x_own[inl][:, None, :]) ** 2, axis=2)
    idx = np.argmin(d2, axis=1)
    same = d2[np.arange(len(idx)), idx] < 1e-6
    s = motion_scale(np.where(same, lam, np.nan), depth_m[idx], parallax_rad(pose.R, m[inl],
                     n[inl]), par_m[idx], MOTION_MIN_PARALLAX_PX / float(K_DEFAULT[0, 0]))
    if not (math.isfinite(s) and s > 0):
        return None
    return np.asarray(pose.position_m * (s / pose.baseline_m))
SEQ_RATE_HZ = 2.0
#: the mission whose vehicle link budget the planned delta setting spends (5 KB/s link)
PLANNED_MISSION = "triangle3"
SEQ_REPORT_FRAMES = (1, 5, 20)


@dataclass
class _SeqRun:
    """One setting's state along a sequence: its link (delta form: encoder + receiver), its
    fused track, its own noise of the shared velocity, its per-frame results."""

    setting: Setting
    delta: DeltaLink | None
    track: NeighbourTrack
    rng: np.random.Generator
    fix_err: list[float]
    fused_err: list[float]
    motion_err: list[float]
    sizes: list[int]
    loss_rng: np.random.Generator


def run_sequence(kind: str, setup: str, frames: int, seed: int, world_seed: int,
                 settings: list[Setting], opts: PoseOptions | None = None,
                 loss: float = 0.0) -> list[dict[str, Any]]:
    """One rendered two-vehicle sequence (:data:`SEQUENCES`) of camera ``setup``, the same
    images and features through every one of ``settings``: per frame the link's fix
    (``run_pair``; a delta setting through its encoder and receiver) and the agent's fused
    estimate (:class:`agent.fusion.NeighbourTrack` fed the fixes and the neighbour's shared
    velocity with 0.1 m/s noise, the same noise for every setting, as the agent does);
    errors as % of the true horizontal distance. ``loss``: each payload is lost with this
    probability (the same frames for every setting). One result per setting."""
    opts = opts or PoseOptions()
    rng = np.random.default_rng(seed)
    world = World(world_seed)
    renderer = create_renderer(world, "auto")
    alt = float(SETUPS[setup]["altitude_m"])
    xy = rng.uniform(0, world.tile_m, 2)
    yaw1 = rng.uniform(-math.pi, math.pi)
    yaw2 = yaw1 + math.radians(10.0)
    (f0, r0), (vf, vr), (of, orr) = SEQUENCES[kind]
    runs = [_SeqRun(st, DeltaLink.make(st) if st.wire == "delta" else None,
                    NeighbourTrack(1, FusionConfig(speed_limit_mps=1.0)),
                    np.random.default_rng(seed + 7919), [], [], [], [],
                    np.random.default_rng(seed + 31337)) for st in settings]
    own_hist: list[tuple[FeatureSet, np.ndarray]] = []
    dt = 1.0 / SEQ_RATE_HZ
    try:
        for k in range(frames):
            t = k * dt
            rel = np.array([f0 + vf * t, r0 + vr * t])  # level frame of the own vehicle
            own_ne = rot2(yaw1) @ np.array([of * t, orr * t])
            xy_own = xy + np.array([own_ne[1], own_ne[0]])
            ne = rot2(yaw1) @ rel  # (north, east)
            xy2 = xy_own + np.array([ne[1], ne[0]])
            p1 = np.array([*xy_own, float(world.ground_height(*xy_own)) + alt])
            p2 = np.array([*xy2, float(world.ground_height(*xy2)) + alt])
            att = rng.normal(0.0, math.radians(1.0), 4)  # hover wobble
            pair = render_pair(setup, world, renderer, rng, p1, yaw1, p2, yaw2, att, alt, alt)
            fs_now = _features(pair, "sift", 800)[1]
            # the agent's odometry frame: NED-aligned, its own start at the origin
            true_odom = own_ne + rot2(yaw1) @ pair.pos_true[:2]
            dist = float(np.hypot(*pair.pos_true[:2]))
            depth = None
            if len(own_hist) >= MOTION_GAP_FRAMES:
                fs_prev, p_prev = own_hist[-MOTION_GAP_FRAMES]
                travelled = float(np.linalg.norm(p1 - p_prev)) * (
                    1.0 + rng.normal(0.0, MOTION_DIST_SIGMA))
                depth = _own_motion_depths(fs_prev, fs_now, travelled)
            own_hist.append((fs_now, p1))
            for run in runs:
                lost = bool(run.loss_rng.random() < loss)
                pose, x_own, x_nbr, nbytes = _link(pair, run.setting, opts, run.delta, lost, t)
                run.sizes.append(nbytes)
                p_mot = None if depth is None else \
                    _motion_scaled(pose, x_own, x_nbr, fs_now, depth[0], depth[1])
                run.motion_err.append(math.inf if p_mot is None else 100.0 * float(
                    np.linalg.norm(own_ne + rot2(yaw1) @ p_mot[:2] - true_odom)) / dist)
                v_nbr = rot2(yaw1) @ np.array([vf + of, vr + orr]) + run.rng.normal(0.0, 0.1, 2)
                track = run.track
                if track.started:
                    track.update_velocity(t, v_nbr)
                if pose.ok:
                    z = own_ne + rot2(yaw1) @ pose.position_m[:2]
                    run.fix_err.append(100.0 * float(np.linalg.norm(z - true_odom)) / dist)
                    track.update_yaw(t, pose.relative_yaw_rad, pose.quality)
                    track.update_fix(t, z, track.fix_covariance(pose.position_m[:2], yaw1,
                                                                pose.quality), pose.quality)
                else:
                    run.fix_err.append(math.inf)
                run.fused_err.append(100.0 * float(np.linalg.norm(
                    track.position_at(t) - true_odom)) / dist if track.started else math.inf)
            _EXTRACT_CACHE.clear()
    finally:
        renderer.close()
    return [{"kind": kind, "fix_err_pct": r.fix_err, "fused_err_pct": r.fused_err,
             "motion_fix_err_pct": r.motion_err, "payload_bytes": r.sizes,
             **({"keyframes": r.delta.keyframes, "tracks": r.delta.tracks,
                 "new": r.delta.new, "no_keyframe": r.delta.rejected,
                 "unsent": r.delta.unsent,
                 **({"plan": dataclasses.asdict(r.delta.planner.plan())}
                    if r.delta.planner is not None else {})}
                if r.delta is not None else {})} for r in runs]


def link_rate(sizes: list[int], rate_hz: float) -> tuple[float, float]:
    """(mean, largest 1 s window) wire bytes per second of one link sending payloads of
    ``sizes`` bytes at ``rate_hz`` (``protocol.budget.wire_bytes``)."""
    w = [wire_bytes(b) for b in sizes]
    per = max(1, math.ceil(rate_hz - 1e-9))
    windows = [sum(w[k:k + per]) for k in range(max(1, len(w) - per + 1))]
    return float(np.mean(w)) * rate_hz, float(max(windows))


def evaluate_sequences(setup: str, kinds: list[str], frames: int, seeds: int,
                       settings: dict[str, Setting], loss: float = 0.0
                       ) -> dict[str, dict[str, Any]]:
    """Every sequence kind over ``seeds`` sequences (alternating the benchmark worlds),
    every setting on the same sequences: per setting and kind the per-pair (fix) error
    median and success (< 5 %) over all frames, the median over sequences of the fused
    error after each of :data:`SEQ_REPORT_FRAMES`, and the link's wire bytes per second
    (mean, and the largest 1 s window); ``loss``: payload loss probability."""
    out: dict[str, dict[str, Any]] = {name: {} for name in settings}
    for kind in kinds:
        per_seq = [run_sequence(kind, setup, frames, 100 + s, BENCH_WORLD_SEEDS[s % 2],
                                list(settings.values()), loss=loss) for s in range(seeds)]
        for i, (name, setting) in enumerate(settings.items()):
            out[name][kind] = _sequence_figures(setup, kind, [r[i] for r in per_seq], frames,
                                                seeds, setting)
    return out


def _sequence_figures(setup: str, kind: str, runs: list[dict[str, Any]], frames: int,
                      seeds: int, setting: Setting) -> dict[str, Any]:
    """One setting's figures over the sequences of one kind (:func:`evaluate_sequences`)."""
    fix = [e for r in runs for e in r["fix_err_pct"]]
    res: dict[str, Any] = {
        "sequences": seeds, "frames": frames, "rate_hz": SEQ_RATE_HZ,
        "fix_err_med_pct": round(float(np.median(fix)), 3),
        "fix_success_lt5pct": round(float(np.mean([e < 5.0 for e in fix])), 3)}
    rates = [link_rate(r["payload_bytes"], SEQ_RATE_HZ) for r in runs]
    res["wire"] = setting.wire
    res["features_per_frame"] = setting.features
    res["wire_bytes_per_s_mean"] = round(float(np.mean([a for a, _ in rates])), 1)
    res["wire_bytes_per_s_max_1s"] = round(float(max(b for _, b in rates)), 1)
    if setting.wire == "delta":
        nfr = frames * seeds
        res["keyframe_share"] = round(sum(r["keyframes"] for r in runs) / nfr, 3)
        res["tracks_per_frame"] = round(sum(r["tracks"] for r in runs) / nfr, 1)
        res["new_per_frame"] = round(sum(r["new"] for r in runs) / nfr, 1)
        res["no_keyframe_drops"] = sum(r["no_keyframe"] for r in runs)
        res["unsent"] = sum(r["unsent"] for r in runs)
        if "plan" in runs[0]:
            res["plan"] = runs[0]["plan"]
    mot = [e for r in runs for e in r["motion_fix_err_pct"][MOTION_GAP_FRAMES:]]
    if mot:  # the own-motion scale instead of the altitude one (frames with a baseline)
        res["motion_scale_fix_err_med_pct"] = round(float(np.median(mot)), 3)
        res["motion_scale_available"] = round(float(np.mean(np.isfinite(mot))), 3)
        fin = [e for e in mot if math.isfinite(e)]
        res["motion_scale_fix_err_med_pct_where_available"] = round(float(np.median(
            fin)), 3) if fin else math.inf
        res["altitude_scale_fix_err_med_pct_same_frames"] = round(float(np.median(
            [e for r in runs for e in r["fix_err_pct"][MOTION_GAP_FRAMES:]])), 3)
    for n in SEQ_REPORT_FRAMES:
        if n <= frames:
            res[f"fused_err_after_{n}_pct"] = round(float(np.median(
                [r["fused_err_pct"][n - 1] for r in runs])), 3)
    res["fused_err_per_frame_pct"] = [round(float(np.median(
        [r["fused_err_pct"][k] for r in runs])), 2) for k in range(frames)]
    nf = res.get("plan", {}).get("keyframe_features", setting.features)
    print(f"{setup}/{kind:9s} {setting.wire}/{nf} fix "
          f"{res['fix_err_med_pct']:.2f} % succ {res['fix_success_lt5pct']:.2f} fused "
          f"{[res.get(f'fused_err_after_{n}_pct') for n in SEQ_REPORT_FRAMES]} B/s "
          f"{res['wire_bytes_per_s_mean']:.0f} (1 s max {res['wire_bytes_per_s_max_1s']:.0f})",
          flush=True)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer pairs and settings (< 2 min)")
    ap.add_argument("--pairs", type=int, default=100, help="pairs per camera setup")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--settings", nargs="*", default=None)
    ap.add_argument("--setups", nargs="*", default=list(SETUPS))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--extractor", nargs="+", choices=EXTRACTORS, default=["auto"],
                    help="SIFT front ends (EXTRACTORS), each on the same pairs; results of "
                         "all but the first are keyed setup/setting@extractor")
    ap.add_argument("--sequences", nargs="*", default=None, choices=list(SEQUENCES),
                    help="also run these two-vehicle sequences (none given: all) per setup")
    ap.add_argument("--seq-frames", type=int, default=20, help="frames per sequence (2 Hz)")
    ap.add_argument("--seq-count", type=int, default=2, help="sequences per kind and setup")
    ap.add_argument("--no-pairs", action="store_true", help="sequences only")
    ap.add_argument("--seq-loss", type=float, default=0.0,
                    help="probability that a sequence frame's payload is lost on the link")
    ap.add_argument("--seq-settings", nargs="*", default=None,
                    help="settings of the sequences (default: the default setting); every one "
                         "is reported under sequence_settings, the default also under sequences")
    args = ap.parse_args(argv)
    global EXTRACTOR
    EXTRACTOR = args.extractor[0]
    n = 12 if args.quick else args.pairs
    names = args.settings or ([DEFAULT, "sift_pca8x4b_135_2hz"] if args.quick else list(SETTINGS))
    out: dict[str, object] = {"default": DEFAULT, "settings": {}, "pairs_per_setup": n,
                              "world_seeds": list(BENCH_WORLD_SEEDS),
                              "extractor": args.extractor}
    results: dict[str, object] = {}
    t0 = time.time()
    warm = make_pairs("down20", 1, 12345, world_seeds=(BENCH_WORLD_SEEDS[0],))
    evaluate(warm, SETTINGS[DEFAULT])  # numba kernels loaded/compiled outside the timings
    _EXTRACT_CACHE.clear()
    seqs: dict[str, object] = {}
    by_setting: dict[str, dict[str, object]] = {}
    for setup in args.setups:
        if args.sequences is not None:
            names_seq = args.seq_settings or [DEFAULT]
            r_all = evaluate_sequences(setup, args.sequences or list(SEQUENCES),
                                       args.seq_frames, args.seq_count,
                                       {name: SETTINGS[name] for name in names_seq},
                                       loss=args.seq_loss)
            for name, r_seq in r_all.items():
                by_setting.setdefault(name, {})[setup] = r_seq
                if name == DEFAULT:
                    seqs[setup] = r_seq
                    out["sequences"] = seqs
            out["sequence_settings"] = by_setting
            out["seq_loss"] = args.seq_loss
            if args.json:  # partial results survive an interrupted run
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps(out, indent=2) + "\n")
        if args.no_pairs:
            continue
        pairs = make_pairs(setup, n, args.seed + 1000 * list(SETUPS).index(setup))
        for name, extractor in [(n_, e_) for n_ in names for e_ in args.extractor]:
            r = evaluate(pairs, SETTINGS[name], with_peers=name == DEFAULT,
                         extractor=extractor)
            key = f"{setup}/{name}" + ("" if extractor == EXTRACTOR else f"@{extractor}")
            results[key] = r
            if args.json:  # partial results survive an interrupted run
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps({**out, "settings": results}, indent=2) + "\n")
            print(f"{key:32s} B/frame {r['bytes_per_frame_med']:5d} "
                  f"kB/s max {r['wire_kbps_max']:.2f} rot {r['rot_err_med_deg']:.3f} "
                  f"tdir {r['tdir_err_med_deg']:.2f} rel% {r['relpos_err_med_pct']:.2f} "
                  f"succ {r['success_rate']:.3f} cpu {r['cpu_ms_per_frame']:.1f} ms "
                  f"{r['models']}", flush=True)
    out["settings"] = results
    out["default"] = f"{args.setups[0]}/{DEFAULT}"
    out["default_settings"] = [f"{s}/{DEFAULT}" for s in args.setups]
    out["seconds"] = round(time.time() - t0, 1)
    text = json.dumps(out, indent=2)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
