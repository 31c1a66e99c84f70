"""The sender's side of the keyframe + tracked-delta wire form (``protocol.feature_delta``).

:class:`DeltaEncoder` turns each own frame into a keyframe (an ordinary feature frame with a
keyframe id, :func:`agent.vision.features.feature_frame_and_order`) or a delta of the
current keyframe:

1. track: the keyframe's sent features (their full 32-dimension PCA projections, kept on
   the sender) matched to the current frame's features (L2, ratio test, mutual check), a
   homography from the keyframe's wire positions to the current ones fitted by RANSAC,
   matches within ``gate_px`` of it are the tracks (the homography travels in the delta as
   every track's prediction; a track costs its bitmap bit and two small residuals);
2. new features: the current frame's features not tracked and at least ``new_min_sep_px``
   from every track, grid-spread (:func:`agent.vision.features.grid_select`), as many as
   the frame's feature count leaves after the tracks.

A new keyframe comes when there is none, when the link did not send the current one
(``sent_keyframe_id``: there is no acknowledgement, the sender alone knows what left),
``keyframe_every`` frames after the last one (a receiver that lost a keyframe recovers
that soon), or when fewer than ``min_track_fraction`` of its features are tracked.

Pure apart from OpenCV's RANSAC homography: numpy in, messages out; no clock, no transport.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.vision.delta_plan import KEYFRAME_EVERY
from agent.vision.features import (
    DEFAULT_B3_DIM,
    DEFAULT_DESCRIPTOR,
    FeatureSet,
    PcaBasis,
    default_roi,
    descriptor_codes,
    feature_frame_and_order,
    grid_select,
)
from agent.vision.match import match_l2
from protocol.feature_delta import DeltaFrame, check_motion
from protocol.feature_frame import FeatureFrame

#: the wire forms of the feature stream (mission ``link.feature_wire``)
WIRE_FORMS = ("full", "delta")
@dataclass(frozen=True)
class DeltaOptions:
    """Keyframe policy and tracking gates (module docstring). Pixels of the 320x240 image."""

    keyframe_every: int = KEYFRAME_EVERY
    min_track_fraction: float = 0.5
    ratio: float = 0.8
    ransac_px: float = 2.0
    gate_px: float = 2.5
    new_min_sep_px: float = 4.0
    min_matches: int = 12


@dataclass(frozen=True)
class EncodedFrame:
    """One own frame on the wire: the message (a keyframe FeatureFrame or a DeltaFrame),
    the keyframe id it is or references, and its track / new-feature counts."""

    message: FeatureFrame | DeltaFrame
    keyframe_id: int
    tracks: int
    new: int

    @property
    def is_keyframe(self) -> bool:
        """A keyframe (a full feature frame)."""
        return isinstance(self.message, FeatureFrame)


@dataclass(frozen=True)
class FrameMeta:
    """What a feature frame says of its capture: sender id, sequence, stamp (µs, sender
    clock), intrinsics ``K`` (3, 3) px, mount (deg below the horizon), altitude (m),
    roll/pitch (rad), camera id."""

    sender: int
    sequence: int
    stamp_us: int
    K: np.ndarray
    mount_pitch_deg: float
    altitude_m: float
    roll_rad: float
    pitch_rad: float
    camera_id: int = 0


class DeltaEncoder:
    """Keyframes and deltas of one camera's frames (module docstring). ``descriptor`` and
    ``dim`` as :func:`agent.vision.features.make_feature_frame` (a PCA form with packed
    keypoints: the default ``rootsift_pca_b3``). Keyframe ids count up from ``first_id``
    (default: random, so that a restarted sender's keyframes never take the ids of its
    earlier ones, whose late deltas a receiver could otherwise apply to them)."""

    def __init__(self, basis: PcaBasis, options: DeltaOptions | None = None,
                 descriptor: str = DEFAULT_DESCRIPTOR, dim: int = DEFAULT_B3_DIM,
                 first_id: int | None = None) -> None:
        self.basis = basis
        self.options = options or DeltaOptions()
        self.descriptor = descriptor
        self.dim = int(dim)
        self._kf: FeatureFrame | None = None
        self._kf_proj = np.zeros((0, basis.dim), np.float32)
        self._since = 0
        self._next_id = int(np.random.default_rng().integers(1, 0xFFFF_FFFF)) \
            if first_id is None else int(first_id)

    @property
    def keyframe(self) -> FeatureFrame | None:
        """The current keyframe (None before the first)."""
        return self._kf

    def encode(self, fs: FeatureSet, projected: np.ndarray, n: int, meta: FrameMeta, *,
               previous_sequence: int = 0, sent_keyframe_id: int | None = None,
               keyframe_n: int | None = None, delta_bytes: int | None = None
               ) -> EncodedFrame | None:
        """The wire form of own frame ``fs`` (``projected``: its ``(N, D)`` float32 PCA
        projections) with at most ``n`` features. ``previous_sequence``: the sequence of
        the last frame the link sent; ``sent_keyframe_id``: the newest keyframe the link
        sent (None: trust that every keyframe went out); ``keyframe_n``: at most this many
        features if it becomes a keyframe (None: ``n``; 0: no keyframe now, None is
        returned when one is due); ``delta_bytes``: at most this many payload bytes if it
        becomes a delta (None: no cap; the new features are cut to fit, in their sending
        order; a delta whose tracks alone do not fit is not made, a keyframe comes instead)."""
        o = self.options
        kf = self._kf
        kn = n if keyframe_n is None else min(n, int(keyframe_n))
        lost = sent_keyframe_id is not None and kf is not None \
            and sent_keyframe_id != kf.keyframe_id
        if kf is None or lost or self._since + 1 >= o.keyframe_every:
            return self._keyframe(fs, projected, kn, meta) if kn > 0 else None
        delta = self._delta(kf, fs, projected, n, meta, previous_sequence, delta_bytes)
        if delta is None:
            return self._keyframe(fs, projected, kn, meta) if kn > 0 else None
        self._since += 1
        return delta

    def _keyframe(self, fs: FeatureSet, projected: np.ndarray, n: int, meta: FrameMeta
                  ) -> EncodedFrame:
        kid = self._next_id
        self._next_id = self._next_id % 0xFFFF_FFFF + 1
        frame, order = feature_frame_and_order(
            fs, n, sender=meta.sender, sequence=meta.sequence, stamp_us=meta.stamp_us,
            K=meta.K, mount_pitch_deg=meta.mount_pitch_deg, altitude_m=meta.altitude_m,
            roll_rad=meta.roll_rad, pitch_rad=meta.pitch_rad, camera_id=meta.camera_id,
            descriptor=self.descriptor, dim=self.dim, basis=self.basis, keyframe_id=kid)
        self._kf = frame
        self._kf_proj = np.asarray(projected, np.float32)[order]
        self._since = 0
        return EncodedFrame(frame, kid, 0, frame.n)

    def _delta(self, kf: FeatureFrame, fs: FeatureSet, projected: np.ndarray, n: int,
               meta: FrameMeta, previous_sequence: int, max_bytes: int | None = None
               ) -> EncodedFrame | None:
        """The delta of ``fs`` against ``kf`` in at most ``max_bytes`` payload bytes; None
        when a keyframe is due instead."""
        import cv2  # noqa: PLC0415 - the engine's process loads OpenCV, the pump never

        o = self.options
        if fs.n < o.min_matches or kf.n < o.min_matches:
            return None
        m = match_l2(self._kf_proj, np.asarray(projected, np.float32), ratio=o.ratio)
        if m.n < o.min_matches:
            return None
        src = kf.keypoints_px()[m.query]
        dst = fs.keypoints[m.train]
        H, _ = cv2.findHomography(src, dst, cv2.RANSAC, o.ransac_px)
        if H is None or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-12:
            return None
        H = H / H[2, 2]
        try:
            check_motion(H.ravel()[:8], kf.width, kf.height)
        except ValueError:
            return None
        w = src @ H[2, :2] + 1.0
        pred = (src @ H[:2, :2].T + H[:2, 2]) / np.maximum(w, 1e-9)[:, None]
        ok = (w > 1e-6) & (np.linalg.norm(pred - dst, axis=1) < o.gate_px)
        if ok.sum() < max(o.min_matches, o.min_track_fraction * kf.n):
            return None
        tq, tt = m.query[ok], m.train[ok]
        if len(tq) > n:  # more tracks than the frame may carry: the first in keyframe order
            keep = np.argsort(tq, kind="stable")[:n]
            tq, tt = tq[keep], tt[keep]
        free = np.ones(fs.n, dtype=bool)
        free[tt] = False
        if len(tt):
            d2 = ((fs.keypoints[:, None, :] - fs.keypoints[tt][None, :, :]) ** 2).sum(axis=2)
            free &= d2.min(axis=1) >= o.new_min_sep_px ** 2
        cand = np.flatnonzero(free)
        roi = default_roi(meta.K, fs.image_size, meta.mount_pitch_deg, meta.pitch_rad)
        pick = cand[grid_select(fs.keypoints[cand], fs.responses[cand], n - len(tq),
                                fs.image_size, roi=roi)]
        codes, _ = descriptor_codes(fs.descriptors[pick], self.descriptor, self.dim,
                                    self.basis)
        for _ in range(8):  # the new features cut to the byte cap (a few encodings at most)
            try:
                delta = DeltaFrame.from_tracks(
                    kf, sequence=meta.sequence, stamp_us=meta.stamp_us,
                    previous_sequence=previous_sequence, altitude_m=meta.altitude_m,
                    roll_rad=meta.roll_rad, pitch_rad=meta.pitch_rad, motion=H,
                    track_index=tq, track_px=fs.keypoints[tt], new_px=fs.keypoints[pick],
                    new_descriptors=codes)
            except ValueError:
                return None
            if max_bytes is None:
                break
            size = len(delta.encode())
            if size <= max_bytes:
                break
            if not len(pick):
                return None  # the tracks alone do not fit
            per = max(1.0, (size - self._tracks_only_bytes(delta)) / len(pick))
            n_keep = max(0, min(len(pick) - 1, len(pick) - int(np.ceil((size - max_bytes) / per))))
            pick, codes = pick[:n_keep], codes[:n_keep]
        else:
            return None
        return EncodedFrame(delta, kf.keyframe_id, len(tq), len(pick))

    @staticmethod
    def _tracks_only_bytes(delta: DeltaFrame) -> int:
        """Encoded size of ``delta`` without its new features."""
        return len(replace(delta, new_keypoints_q=delta.new_keypoints_q[:0],
                           new_descriptors=delta.new_descriptors[:0]).encode())
