"""Tracked-delta feature frames: between two keyframes, only where the keyframe's features
went, which of them were lost, and the few new features.

A *keyframe* is an ordinary :class:`protocol.feature_frame.FeatureFrame` with
``keyframe_id >= 1`` (packed 1/4-px keypoints): the receiver keeps the newest ones of each
sender (:class:`FeatureReassembler`). A :class:`DeltaFrame` (type code
``MessageType.FEATURE_DELTA``, on the same ``uav/<id>/features`` key) references one
keyframe by id and carries, per camera frame:

- the sender's attitude and altitude at capture (as a full frame does);
- ``motion``: a homography (8 float32, ``h33 = 1``) mapping the keyframe's pixels to the
  current frame's, the prediction of every track;
- ``tracked``: one bit per keyframe feature (keyframe order), set when it was tracked to
  the current frame; unset bits are the dropped tracks (a bitmap: indices are in range and
  unique by construction);
- ``residuals``: per tracked feature the current 1/4-px position minus the predicted one
  (rounded to 1/4 px), zig-zag mapped and Rice-coded with parameter ``residual_k``;
- new features: keypoints and descriptors coded as in a Rice-y keyframe (ascending y),
  valid for this frame only (the next delta tracks the keyframe's features only).

Every delta depends on its keyframe alone, never on an earlier delta: a lost delta costs
that frame, a lost keyframe the deltas until the next keyframe (the sender starts one
after a period, when too few tracks survive, or when its keyframe was not sent; there is
no acknowledgement). ``previous_sequence`` (the sequence of the frame sent before on this
chain) lets a receiver count the frames it missed.

Decoding is strict and raises only :class:`protocol.errors.DecodeError`: the structural
decode (:meth:`DeltaFrame.decode`: exact blob lengths, zero padding, terminated codes,
finite bounded homography, sorted in-image new keypoints) and the reconstruction against a
keyframe (:func:`apply_delta`: same sender, camera, keyframe id, feature count, image size
and descriptor spec; every predicted and reconstructed track finite and inside the image).
An unknown keyframe is the reject reason ``no_keyframe``.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from protocol.envelope import (
    I64_MAX,
    MAX_MESSAGE_BYTES,
    U16_MAX,
    U32_MAX,
    MessageType,
    check_bytes,
    check_float,
    check_int,
    finite_f32,
    guarded,
    pack_message,
    peek_type,
    unpack_envelope,
)
from protocol.errors import DecodeError
from protocol.feature_frame import (
    DESCRIPTOR_CODES,
    DESCRIPTOR_KINDS,
    KP_SUBPIXEL,
    MAX_DESC_DIM,
    MAX_FEATURES,
    PACKED_KINDS,
    FeatureFrame,
    decode_descriptors,
    descriptor_blob_len,
    encode_descriptors,
    pack_keypoints_rice,
    unpack_keypoints_rice,
)

#: largest Rice parameter of the residual code
MAX_RICE_K = 15
#: bounds of the homography entries: h11, h12, h21, h22 (and h31, h32 scaled by the image
#: size) within this of the identity, translations within this many px
MOTION_LINEAR_MAX = 4.0
MOTION_SHIFT_MAX_PX = 8192.0
#: keypoint units of the delta's tracks: 1/4 px (packed keypoints)
Q = 4


def zigzag(r: np.ndarray) -> np.ndarray:
    """Signed ints -> non-negative (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...)."""
    v = np.asarray(r, dtype=np.int64)
    return np.where(v >= 0, 2 * v, -2 * v - 1)


def unzigzag(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`zigzag`."""
    v = np.asarray(u, dtype=np.int64)
    return np.where(v % 2 == 0, v // 2, -(v + 1) // 2)


def rice_bits(u: np.ndarray, k: int) -> int:
    """Bits of :func:`pack_rice` of ``u`` with parameter ``k`` (before padding)."""
    v = np.asarray(u, dtype=np.int64).ravel()
    return int(len(v) * (k + 1) + int((v >> k).sum()))


def best_rice_k(u: np.ndarray) -> int:
    """The Rice parameter in ``[0, MAX_RICE_K]`` giving the fewest bits for ``u``."""
    v = np.asarray(u, dtype=np.int64).ravel()
    if len(v) == 0:
        return 0
    return int(np.argmin([rice_bits(v, k) for k in range(MAX_RICE_K + 1)]))


def pack_rice(u: np.ndarray, k: int) -> bytes:
    """Non-negative ints -> the low ``k`` bits of every value (in order), then every
    high part ``u >> k`` in unary (that many 1 bits, then a 0), zero padding to a byte."""
    v = np.asarray(u, dtype=np.int64).ravel()
    if len(v) == 0:
        return b""
    if v.min() < 0 or not 0 <= k <= MAX_RICE_K:
        raise ValueError("Rice codes take non-negative values and 0 <= k <= 15")
    parts = []
    if k:
        parts.append(((v[:, None] >> np.arange(k - 1, -1, -1)) & 1).astype(np.uint8).ravel())
    q = v >> k
    unary = np.ones(int(q.sum()) + len(v), dtype=np.uint8)
    unary[np.cumsum(q + 1) - 1] = 0
    parts.append(unary)
    return np.packbits(np.concatenate(parts)).tobytes()


def unpack_rice(data: bytes, n: int, k: int) -> np.ndarray:
    """Inverse of :func:`pack_rice`: ``(n,)`` int64. ValueError unless ``data`` is exactly
    that stream (n codes, minimal length, zero padding)."""
    if n == 0:
        if data:
            raise ValueError("Rice bytes for zero values")
        return np.zeros(0, dtype=np.int64)
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8))
    nf = n * k
    if len(bits) < nf + n:
        raise ValueError("Rice stream too short")
    low = (bits[:nf].reshape(n, k).astype(np.int64) @ (1 << np.arange(k - 1, -1, -1))
           if k else np.zeros(n, np.int64))
    zeros = np.flatnonzero(bits[nf:] == 0)
    if len(zeros) < n:
        raise ValueError("unterminated unary code")
    ends = zeros[:n]
    used = nf + int(ends[-1]) + 1
    if len(data) != (used + 7) // 8 or bits[used:].any():
        raise ValueError("Rice stream length or padding is wrong")
    q = np.diff(ends, prepend=-1) - 1
    return (q << k) + low


def check_motion(h: np.ndarray, width: int, height: int) -> None:
    """ValueError unless ``h`` (8,) = (h11, h12, h13, h21, h22, h23, h31, h32) is finite
    and within the bounds (module constants; h31, h32 times the image size)."""
    if h.shape != (8,) or not np.all(np.isfinite(h)):
        raise ValueError("motion must be 8 finite numbers")
    lin = h[[0, 1, 3, 4]] - np.array([1.0, 0.0, 0.0, 1.0])
    persp = np.abs(h[6:]) * max(width, height)
    if np.abs(lin).max() > MOTION_LINEAR_MAX or persp.max() > MOTION_LINEAR_MAX \
            or np.abs(h[[2, 5]]).max() > MOTION_SHIFT_MAX_PX:
        raise ValueError("motion outside its bounds")


def predict_q4(kf_q4: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Keyframe keypoints ``(N, 2)`` in 1/4 px -> their predicted current positions in
    1/4 px (int64, rounded) under the homography ``motion`` (8,) (float32 values, computed
    in float64: the sender and every receiver get the same integers). ValueError when a
    point maps to or behind the horizon or outside +-2^40."""
    h = np.asarray(motion, dtype=np.float32).astype(np.float64)
    p = np.asarray(kf_q4, dtype=np.float64).reshape(-1, 2) / Q
    x, y = p[:, 0], p[:, 1]
    w = h[6] * x + h[7] * y + 1.0
    if len(w) and not w.min() > 1e-6:
        raise ValueError("a track maps behind the camera")
    u = (h[0] * x + h[1] * y + h[2]) / w
    v = (h[3] * x + h[4] * y + h[5]) / w
    out = np.rint(np.column_stack([u, v]) * Q)
    if out.size and not np.all(np.abs(out) < 2.0**40):
        raise ValueError("a predicted track is out of range")
    return out.astype(np.int64)


@dataclass(frozen=True, eq=False)
class DeltaFrame:
    """One camera frame as tracks of keyframe ``keyframe_id`` plus new features (module
    docstring). ``tracked`` ``(n_keyframe,)`` bool; ``residuals_q4`` ``(T, 2)`` int64 in
    1/4 px (T = tracked count, keyframe order); ``motion`` (8,) homography entries;
    ``new_keypoints_q`` ``(M, 2)`` uint16 in 1/8 px, even, ascending y;
    ``new_descriptors`` ``(M, dim)`` codes of ``descriptor_kind``. Attitude, altitude and
    stamps as in :class:`protocol.feature_frame.FeatureFrame`."""

    TYPE: ClassVar[int] = MessageType.FEATURE_DELTA
    N_FIELDS: ClassVar[int] = 19

    sender: int
    sequence: int
    stamp_us: int
    camera_id: int
    keyframe_id: int
    previous_sequence: int
    width: int
    height: int
    descriptor_kind: str
    basis_id: int
    dim: int
    altitude_m: float
    roll_rad: float
    pitch_rad: float
    motion: tuple[float, ...]
    tracked: np.ndarray
    residual_k: int
    residuals_q4: np.ndarray
    new_keypoints_q: np.ndarray
    new_descriptors: np.ndarray

    @property
    def n_keyframe(self) -> int:
        """Features of the referenced keyframe."""
        return int(self.tracked.shape[0])

    @property
    def n_tracked(self) -> int:
        """Tracked features (set bits)."""
        return int(np.count_nonzero(self.tracked))

    @property
    def n_new(self) -> int:
        """New features."""
        return int(self.new_keypoints_q.shape[0])

    @classmethod
    def from_tracks(cls, keyframe: FeatureFrame, *, sequence: int, stamp_us: int,
                    previous_sequence: int, altitude_m: float, roll_rad: float,
                    pitch_rad: float, motion: np.ndarray, track_index: np.ndarray,
                    track_px: np.ndarray, new_px: np.ndarray, new_descriptors: np.ndarray
                    ) -> DeltaFrame:
        """The sender's side: tracks ``track_index`` ``(T,)`` (distinct indices into the
        keyframe's features) now at ``track_px`` ``(T, 2)`` px, the keyframe-to-current
        homography ``motion`` (3, 3) or (8,), new features ``new_px`` ``(M, 2)`` px with
        their codes ``new_descriptors``; residuals and their Rice parameter computed here.
        ValueError for tracks the decoder would reject."""
        if not keyframe.packed_keypoints or keyframe.keyframe_id < 1:
            raise ValueError("a delta needs a keyframe (keyframe_id >= 1, packed keypoints)")
        h = np.asarray(motion, dtype=np.float64).ravel()
        if h.shape == (9,):
            h = (h / h[8])[:8]
        h = h.astype(np.float32)
        check_motion(h.astype(np.float64), keyframe.width, keyframe.height)
        idx = np.asarray(track_index, dtype=np.int64).ravel()
        if len(np.unique(idx)) != len(idx) or (len(idx) and (idx.min() < 0
                                                              or idx.max() >= keyframe.n)):
            raise ValueError("track indices must be distinct keyframe indices")
        order = np.argsort(idx, kind="stable")
        idx = idx[order]
        cur = FeatureFrame.quantize_keypoints(np.asarray(track_px).reshape(-1, 2)[order], Q)
        cur4 = cur.astype(np.int64) // (KP_SUBPIXEL // Q)
        kf4 = keyframe.keypoints_q.astype(np.int64) // (KP_SUBPIXEL // Q)
        res = cur4 - predict_q4(kf4[idx], h)
        tracked = np.zeros(keyframe.n, dtype=bool)
        tracked[idx] = True
        nq = FeatureFrame.quantize_keypoints(np.asarray(new_px).reshape(-1, 2), Q)
        nd = np.asarray(new_descriptors)
        o = np.argsort(nq[:, 1], kind="stable")
        return cls(sender=keyframe.sender, sequence=int(sequence), stamp_us=int(stamp_us),
                   camera_id=keyframe.camera_id, keyframe_id=keyframe.keyframe_id,
                   previous_sequence=int(previous_sequence), width=keyframe.width,
                   height=keyframe.height, descriptor_kind=keyframe.descriptor_kind,
                   basis_id=keyframe.basis_id, dim=int(keyframe.descriptors.shape[1]),
                   altitude_m=float(altitude_m), roll_rad=float(roll_rad),
                   pitch_rad=float(pitch_rad), motion=tuple(float(x) for x in h),
                   tracked=tracked, residual_k=best_rice_k(zigzag(res)), residuals_q4=res,
                   new_keypoints_q=nq[o], new_descriptors=nd[o])

    def encode(self) -> bytes:
        """msgpack bytes. Raises ValueError for frames that the decoder would reject."""
        kind = DESCRIPTOR_CODES.get(self.descriptor_kind)
        if kind is None:
            raise ValueError(f"unknown descriptor kind {self.descriptor_kind!r}")
        fixed = DESCRIPTOR_KINDS[kind][2]
        if fixed and self.dim != fixed or not 1 <= self.dim <= MAX_DESC_DIM \
                or kind in PACKED_KINDS and self.dim % 2:
            raise ValueError(f"{self.descriptor_kind} cannot have dimension {self.dim}")
        tracked = np.asarray(self.tracked, dtype=bool).ravel()
        res = np.asarray(self.residuals_q4, dtype=np.int64).reshape(-1, 2)
        nk = np.ascontiguousarray(self.new_keypoints_q, dtype=np.int64).reshape(-1, 2)
        nd = np.asarray(self.new_descriptors).reshape(len(nk), self.dim)
        if len(tracked) > MAX_FEATURES or len(nk) > MAX_FEATURES:
            raise ValueError(f"more than {MAX_FEATURES} keyframe or new features")
        if int(tracked.sum()) != len(res):
            raise ValueError(f"{len(res)} residuals for {int(tracked.sum())} tracks")
        if res.size and np.abs(res).max() > 8 * max(self.width, self.height):
            raise ValueError("residual larger than twice the image")
        if nk.size and np.any(nk % 2):
            raise ValueError("new keypoints must be even 1/8-px values")
        for i, v in enumerate((self.altitude_m, self.roll_rad, self.pitch_rad, *self.motion)):
            finite_f32(v, f"float field {i}")
        check_motion(np.asarray(self.motion, np.float32).astype(np.float64), self.width,
                     self.height)
        data = pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), int(self.camera_id),
            int(self.keyframe_id), int(self.previous_sequence),
            [int(self.width), int(self.height)], [kind, int(self.basis_id), int(self.dim)],
            float(self.altitude_m), float(self.roll_rad), float(self.pitch_rad),
            np.asarray(self.motion, dtype="<f4").tobytes(), len(tracked),
            np.packbits(tracked.astype(np.uint8)).tobytes(), int(self.residual_k),
            pack_rice(zigzag(res), int(self.residual_k)), len(nk),
            pack_keypoints_rice(nk // 2, self.width, self.height),
            encode_descriptors(kind, nd),
        ])
        if len(data) > MAX_MESSAGE_BYTES:
            raise ValueError(f"encoded delta is {len(data)} bytes > {MAX_MESSAGE_BYTES}")
        return data

    @classmethod
    @guarded
    def decode(cls, data: Any) -> DeltaFrame:
        """Strictly decode (structure only; :func:`apply_delta` checks it against its
        keyframe); raises :class:`DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS)
        sender = check_int(f[0], "sender", 0, U16_MAX)
        seq = check_int(f[1], "sequence", 0, U32_MAX)
        stamp = check_int(f[2], "stamp_us", 0, I64_MAX)
        cam = check_int(f[3], "camera_id", 0, 255)
        keyframe = check_int(f[4], "keyframe_id", 1, U32_MAX)
        prev = check_int(f[5], "previous_sequence", 0, U32_MAX)
        if type(f[6]) is not list or len(f[6]) != 2:
            raise DecodeError("schema", "size must be [width, height]")
        w = check_int(f[6][0], "width", 1, 8191)
        h = check_int(f[6][1], "height", 1, 8191)
        if type(f[7]) is not list or len(f[7]) != 3:
            raise DecodeError("schema", "descriptor spec must be [kind, basis_id, dim]")
        kind = check_int(f[7][0], "descriptor kind", 0, 255)
        if kind not in DESCRIPTOR_KINDS:
            raise DecodeError("range", f"unknown descriptor kind {kind}")
        kname, _, fixed_dim = DESCRIPTOR_KINDS[kind]
        basis = check_int(f[7][1], "basis_id", 0, U32_MAX)
        dim = check_int(f[7][2], "descriptor dim", 1, MAX_DESC_DIM)
        if fixed_dim and dim != fixed_dim or kind in PACKED_KINDS and dim % 2:
            raise DecodeError("inconsistent", f"{kname} cannot have dimension {dim}")
        alt = check_float(f[8], "altitude_m", -1000.0, 20000.0)
        roll = check_float(f[9], "roll_rad", -math.pi, math.pi)
        pitch = check_float(f[10], "pitch_rad", -math.pi / 2, math.pi / 2)
        mb = check_bytes(f[11], "motion", length=32)
        if np.any(np.frombuffer(mb, dtype="<u4") & 0x7F80_0000 == 0x7F80_0000):
            raise DecodeError("nan", "motion is not finite")  # by its bits: no NaN cast
        motion = np.frombuffer(mb, dtype="<f4").astype(np.float64)
        try:
            check_motion(motion, w, h)
        except ValueError as exc:
            raise DecodeError("range", str(exc)) from None
        n_kf = check_int(f[12], "keyframe feature count", 0, MAX_FEATURES)
        tb = check_bytes(f[13], "tracks", length=(n_kf + 7) // 8)
        bits = np.unpackbits(np.frombuffer(tb, dtype=np.uint8))
        if bits[n_kf:].any():
            raise DecodeError("inconsistent", "track bit beyond the keyframe's features")
        tracked = bits[:n_kf].astype(bool)
        n_tr = int(tracked.sum())
        k = check_int(f[14], "residual_k", 0, MAX_RICE_K)
        rb = check_bytes(f[15], "residuals")
        try:
            res = unzigzag(unpack_rice(rb, 2 * n_tr, k)).reshape(n_tr, 2)
        except ValueError as exc:
            raise DecodeError("inconsistent", f"residuals: {exc}") from None
        if res.size and np.abs(res).max() > 8 * max(w, h):
            raise DecodeError("range", "residual larger than twice the image")
        n_new = check_int(f[16], "new feature count", 0, MAX_FEATURES)
        kpb = check_bytes(f[17], "new keypoints")
        try:
            nk = (unpack_keypoints_rice(kpb, n_new, w, h) * 2).astype(np.uint16)
        except ValueError as exc:
            raise DecodeError("inconsistent", f"new keypoints: {exc}") from None
        db = check_bytes(f[18], "new descriptors", length=descriptor_blob_len(kind, n_new, dim))
        nd = decode_descriptors(kind, db, n_new, dim)
        return cls(sender=sender, sequence=seq, stamp_us=stamp, camera_id=cam,
                   keyframe_id=keyframe, previous_sequence=prev, width=w, height=h,
                   descriptor_kind=kname, basis_id=basis, dim=dim, altitude_m=alt,
                   roll_rad=roll, pitch_rad=pitch,
                   motion=tuple(float(x) for x in motion), tracked=tracked, residual_k=k,
                   residuals_q4=res, new_keypoints_q=nk, new_descriptors=nd)

    def same_as(self, other: DeltaFrame) -> bool:
        """Field-wise equality, arrays by value (floats at float32 precision)."""
        f32 = np.float32
        return (
            isinstance(other, DeltaFrame)
            and (self.sender, self.sequence, self.stamp_us, self.camera_id, self.keyframe_id,
                 self.previous_sequence, self.width, self.height, self.descriptor_kind,
                 self.basis_id, self.dim, self.residual_k)
            == (other.sender, other.sequence, other.stamp_us, other.camera_id,
                other.keyframe_id, other.previous_sequence, other.width, other.height,
                other.descriptor_kind, other.basis_id, other.dim, other.residual_k)
            and all(f32(a) == f32(b) for a, b in zip(
                (self.altitude_m, self.roll_rad, self.pitch_rad, *self.motion),
                (other.altitude_m, other.roll_rad, other.pitch_rad, *other.motion),
                strict=True))
            and np.array_equal(self.tracked, other.tracked)
            and np.array_equal(self.residuals_q4, other.residuals_q4)
            and np.array_equal(self.new_keypoints_q, other.new_keypoints_q)
            and np.array_equal(np.asarray(self.new_descriptors),
                               np.asarray(other.new_descriptors))
        )


@guarded
def apply_delta(keyframe: FeatureFrame, delta: DeltaFrame) -> FeatureFrame:
    """The full feature set of ``delta``'s camera frame: its tracked features (keyframe
    order, the keyframe's descriptors at their new positions) followed by its new features,
    with the delta's stamp, sequence, attitude and altitude and the keyframe's camera. The
    result is an ordinary (non-keyframe) FeatureFrame the matcher takes unchanged.

    Raises :class:`DecodeError` (reason ``keyframe``) when the delta does not belong to
    this keyframe (sender, camera, id, feature count, image size, descriptor spec, a
    sequence or stamp before the keyframe's) and (``inconsistent``) when a track leaves
    the image."""
    kf, d = keyframe, delta
    if kf.keyframe_id < 1 or not kf.packed_keypoints:
        raise DecodeError("keyframe", "the reference frame is not a keyframe")
    if (d.sender, d.camera_id, d.keyframe_id) != (kf.sender, kf.camera_id, kf.keyframe_id):
        raise DecodeError("keyframe", "delta of another sender, camera or keyframe")
    if d.n_keyframe != kf.n:
        raise DecodeError("keyframe", f"delta tracks {d.n_keyframe} features, "
                                      f"the keyframe has {kf.n}")
    if (d.width, d.height, d.descriptor_kind, d.basis_id, d.dim) != (
            kf.width, kf.height, kf.descriptor_kind, kf.basis_id, int(kf.descriptors.shape[1])):
        raise DecodeError("keyframe", "image size or descriptor spec differs from the keyframe")
    if d.sequence <= kf.sequence or d.stamp_us < kf.stamp_us:
        raise DecodeError("keyframe", "delta older than its keyframe")
    idx = np.flatnonzero(d.tracked)
    kf4 = kf.keypoints_q.astype(np.int64) // (KP_SUBPIXEL // Q)
    try:
        cur4 = predict_q4(kf4[idx], np.asarray(d.motion)) + d.residuals_q4
    except ValueError as exc:
        raise DecodeError("inconsistent", f"tracks: {exc}") from None
    if cur4.size and (cur4.min() < 0 or cur4[:, 0].max() > Q * d.width
                      or cur4[:, 1].max() > Q * d.height):
        raise DecodeError("inconsistent", "a track leaves the image")
    kp = np.concatenate([(cur4 * (KP_SUBPIXEL // Q)).astype(np.uint16),
                         np.asarray(d.new_keypoints_q, np.uint16).reshape(-1, 2)])
    desc = np.concatenate([kf.descriptors[idx], np.asarray(d.new_descriptors,
                                                           kf.descriptors.dtype)])
    return FeatureFrame(
        sender=d.sender, sequence=d.sequence, stamp_us=d.stamp_us, camera_id=d.camera_id,
        intrinsics=kf.intrinsics, width=kf.width, height=kf.height,
        mount_pitch_deg=kf.mount_pitch_deg, altitude_m=d.altitude_m, roll_rad=d.roll_rad,
        pitch_rad=d.pitch_rad, descriptor_kind=kf.descriptor_kind, basis_id=kf.basis_id,
        keypoints_q=kp, descriptors=desc, keyframe_id=0, packed_keypoints=True,
        delta_y=False)


@dataclass
class ReassemblyStats:
    """Counts of one :class:`FeatureReassembler`: keyframes kept, deltas rebuilt, deltas
    whose keyframe was unknown, and frames missed on a chain (``previous_sequence`` gaps)."""

    keyframes: int = 0
    deltas: int = 0
    no_keyframe: int = 0
    missed: int = 0


class FeatureReassembler:
    """The receiver's side of one sender's feature stream: full frames decode as they are
    (keyframes are kept, the newest ``keep``), deltas are rebuilt against their keyframe.
    :meth:`accept` returns a FeatureFrame or raises :class:`DecodeError` (``no_keyframe``
    when the delta's keyframe was never received or is no longer kept)."""

    def __init__(self, keep: int = 2, sender: int | None = None) -> None:
        self.keep = int(keep)
        self.sender = sender
        self._keyframes: OrderedDict[tuple[int, int], FeatureFrame] = OrderedDict()
        self._last_seq: dict[int, int] = {}
        self.stats = ReassemblyStats()

    def accept(self, data: Any) -> FeatureFrame:
        """The feature set of one payload of the stream (class docstring)."""
        code = peek_type(data)
        if code == MessageType.FEATURE_DELTA:
            d = DeltaFrame.decode(data)
            self._check_sender(d.sender)
            kf = self._keyframes.get((d.sender, d.keyframe_id))
            if kf is None:
                self.stats.no_keyframe += 1
                raise DecodeError("no_keyframe", f"keyframe {d.keyframe_id} of {d.sender} "
                                                 "is unknown")
            frame: FeatureFrame = apply_delta(kf, d)
            last = self._last_seq.get(d.sender)
            if last is not None and d.previous_sequence != last:
                self.stats.missed += 1
            self._last_seq[d.sender] = d.sequence
            self.stats.deltas += 1
            return frame
        frame = FeatureFrame.decode(data)
        self._check_sender(frame.sender)
        if frame.keyframe_id >= 1 and frame.packed_keypoints:
            self.keep_keyframe(frame)
        return frame

    def keep_keyframe(self, frame: FeatureFrame) -> None:
        """Keep decoded keyframe ``frame`` (the oldest kept one goes beyond ``keep``)."""
        key = (frame.sender, frame.keyframe_id)
        self._keyframes[key] = frame
        self._keyframes.move_to_end(key)
        while len(self._keyframes) > self.keep:
            self._keyframes.popitem(last=False)
        self._last_seq[frame.sender] = frame.sequence
        self.stats.keyframes += 1

    def _check_sender(self, sender: int) -> None:
        if self.sender is not None and sender != self.sender:
            raise DecodeError("sender", f"frame of {sender} on the stream of {self.sender}")
