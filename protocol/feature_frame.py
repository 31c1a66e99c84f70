"""The feature frame: one camera frame's keypoints and compressed descriptors, sent by a
vehicle to its neighbours on ``uav/<id>/features``, with the bit-level codecs it uses.

The budgeted stream of the system (5 KB/s per link, wire bytes): keypoints at 1/4 px with
Rice-coded y differences, PCA descriptor codes bit-packed (see :class:`FeatureFrame`).
Decoding is strict: exact minimal lengths, zero padding, terminated codes, sorted in-image
keypoints; anything else is one :class:`protocol.errors.DecodeError`.
"""

from __future__ import annotations

import math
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
    unpack_envelope,
)
from protocol.errors import DecodeError

#: descriptor kinds: code -> (name, numpy dtype, dimension or 0 for "any")
DESCRIPTOR_KINDS: dict[int, tuple[str, str, int]] = {
    1: ("rootsift_pca_i8", "i1", 0),  # RootSIFT projected on the shipped PCA basis, int8
    2: ("orb", "u1", 32),  # raw 256-bit ORB
    3: ("sift_u8", "u1", 128),  # full RootSIFT x 255, rounded to uint8
    4: ("rootsift_pca_i4", "i1", 0),  # PCA codes in [-8, 7], two per byte (even dim)
    5: ("rootsift_pca_b3", "i1", 0),  # PCA codes in [-4, 3], 3 bits each, bit-packed
}
PACKED_KINDS = {4}
#: descriptor kinds sent as a bit stream: code -> bits per value (values offset by 2^(b-1))
BIT_PACKED_KINDS = {5: 3}
#: FeatureFrame flags bit: keypoints are sent at 1/4 px, bit-packed with
#: ``bit_length(4 * width)`` bits for x and ``bit_length(4 * height)`` for y
FLAG_PACKED_KEYPOINTS = 1
#: FeatureFrame flags bit (with :data:`FLAG_PACKED_KEYPOINTS`): keypoints in ascending y,
#: y sent as Rice-coded differences (:func:`pack_keypoints_rice`, ~15 bits per keypoint at
#: 320x240 with ~200 features instead of 21)
FLAG_DELTA_Y = 2
VALID_FLAGS = (0, FLAG_PACKED_KEYPOINTS, FLAG_PACKED_KEYPOINTS | FLAG_DELTA_Y)


def pack_nibbles(codes: np.ndarray) -> bytes:
    """``(N, D)`` ints in [-8, 7], D even -> N*D/2 bytes (first code in the low nibble)."""
    c = np.asarray(codes)
    if c.ndim != 2 or c.shape[1] % 2:
        raise ValueError(f"4-bit codes need an even dimension, got {c.shape}")
    if c.size and (c.min() < -8 or c.max() > 7):
        raise ValueError("4-bit codes must be in [-8, 7]")
    u = (c.astype(np.int16) + 8).astype(np.uint8)
    return (u[:, 0::2] | (u[:, 1::2] << 4)).astype(np.uint8).tobytes()


def unpack_nibbles(data: bytes, n: int, dim: int) -> np.ndarray:
    """Inverse of :func:`pack_nibbles`: ``(n, dim)`` int8 in [-8, 7]."""
    b = np.frombuffer(data, dtype=np.uint8).reshape(n, dim // 2)
    out = np.empty((n, dim), dtype=np.int8)
    out[:, 0::2] = (b & 0x0F).astype(np.int8) - 8
    out[:, 1::2] = (b >> 4).astype(np.int8) - 8
    return out


def pack_bits(values: np.ndarray, widths: tuple[int, ...]) -> bytes:
    """``(N, k)`` non-negative ints, column ``j`` in ``widths[j]`` bits -> a big-endian bit
    stream of ``ceil(N * sum(widths) / 8)`` bytes (row after row, zero padding bits)."""
    v = np.asarray(values, dtype=np.int64).reshape(-1, len(widths))
    if v.size and (v.min() < 0 or any(int(v[:, j].max()) >> w for j, w in enumerate(widths))):
        raise ValueError(f"values do not fit in {widths} bits")
    cols = [(v[:, j, None] >> np.arange(w - 1, -1, -1)) & 1 for j, w in enumerate(widths)]
    bits = np.concatenate(cols, axis=1).astype(np.uint8) if cols else \
        np.zeros((len(v), 0), np.uint8)
    return np.packbits(bits.ravel()).tobytes()


def unpack_bits(data: bytes, n: int, widths: tuple[int, ...]) -> np.ndarray:
    """Inverse of :func:`pack_bits`: ``(n, k)`` int64. ``data`` must be exactly
    ``ceil(n * sum(widths) / 8)`` bytes with zero padding bits (else ValueError)."""
    total = n * sum(widths)
    if len(data) != (total + 7) // 8:
        raise ValueError(f"{len(data)} bytes for {total} bits")
    stream = np.unpackbits(np.frombuffer(data, dtype=np.uint8))
    if stream[total:].any():
        raise ValueError("non-zero padding bits")
    bits = stream[:total].reshape(n, sum(widths)).astype(np.int64)
    out = np.empty((n, len(widths)), dtype=np.int64)
    start = 0
    for j, w in enumerate(widths):
        out[:, j] = bits[:, start:start + w] @ (1 << np.arange(w - 1, -1, -1))
        start += w
    return out


def packed_keypoint_bits(width: int, height: int) -> tuple[int, int]:
    """Bits of x and y of a bit-packed 1/4-px keypoint in a ``width`` x ``height`` image."""
    return (4 * int(width)).bit_length(), (4 * int(height)).bit_length()


def rice_k(n: int, height: int) -> int:
    """Rice parameter of the y differences of ``n`` sorted 1/4-px keypoints in an image of
    ``height`` px: ``floor(log2(4 height / n))`` (0 when n >= 4 height), so the quotients
    of all differences sum to at most ``4 height >> k < 2 n``."""
    if n <= 0:
        return 0
    return max(0, (4 * int(height) // int(n)).bit_length() - 1)


def rice_keypoint_bits_max(n: int, width: int, height: int) -> int:
    """Most bits :func:`pack_keypoints_rice` can take for ``n`` keypoints (before padding)."""
    if n <= 0:
        return 0
    k = rice_k(n, height)
    return n * (packed_keypoint_bits(width, height)[0] + k + 1) + ((4 * int(height)) >> k)


def pack_keypoints_rice(kq4: np.ndarray, width: int, height: int) -> bytes:
    """``(N, 2)`` 1/4-px keypoints, ascending y, -> bit stream: N fixed-width records
    (x in ``bit_length(4 width)`` bits, the low ``k`` bits of the y difference to the
    previous keypoint (first: to 0)), then the high parts of the differences in unary
    (that many 1 bits, then a 0), zero padding to a byte. k = :func:`rice_k`."""
    kq = np.asarray(kq4, dtype=np.int64).reshape(-1, 2)
    n = len(kq)
    if n == 0:
        return b""
    bx = packed_keypoint_bits(width, height)[0]
    x, y = kq[:, 0], kq[:, 1]
    if x.min() < 0 or x.max() > 4 * width or y.min() < 0 or y.max() > 4 * height:
        raise ValueError("keypoints outside the image")
    d = np.diff(y, prepend=0)
    if d.min() < 0:
        raise ValueError("keypoints must be in ascending y order")
    k = rice_k(n, height)
    fixed = [(x[:, None] >> np.arange(bx - 1, -1, -1)) & 1]
    if k:
        fixed.append((d[:, None] >> np.arange(k - 1, -1, -1)) & 1)
    q = d >> k
    unary = np.ones(int(q.sum()) + n, dtype=np.uint8)
    unary[np.cumsum(q + 1) - 1] = 0
    bits = np.concatenate([np.concatenate(fixed, axis=1).astype(np.uint8).ravel(), unary])
    return np.packbits(bits).tobytes()


def unpack_keypoints_rice(data: bytes, n: int, width: int, height: int) -> np.ndarray:
    """Inverse of :func:`pack_keypoints_rice`: ``(n, 2)`` int64 1/4-px keypoints. ValueError
    unless ``data`` is exactly that stream (minimal length, zero padding, inside the image)."""
    if n == 0:
        if len(data):
            raise ValueError("keypoint bytes for zero features")
        return np.zeros((0, 2), dtype=np.int64)
    if len(data) * 8 > rice_keypoint_bits_max(n, width, height) + 7:
        raise ValueError(f"{len(data)} bytes > the most {n} keypoints can take")
    bx = packed_keypoint_bits(width, height)[0]
    k = rice_k(n, height)
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8))
    nf = n * (bx + k)
    if len(bits) < nf + n:
        raise ValueError("keypoint stream too short")
    rec = bits[:nf].reshape(n, bx + k).astype(np.int64)
    x = rec[:, :bx] @ (1 << np.arange(bx - 1, -1, -1))
    low = rec[:, bx:] @ (1 << np.arange(k - 1, -1, -1)) if k else np.zeros(n, np.int64)
    zeros = np.flatnonzero(bits[nf:] == 0)
    if len(zeros) < n:
        raise ValueError("unterminated unary code")
    ends = zeros[:n]
    used = nf + int(ends[-1]) + 1
    if len(data) != (used + 7) // 8 or bits[used:].any():
        raise ValueError("keypoint stream length or padding is wrong")
    q = np.diff(ends, prepend=-1) - 1
    y = np.cumsum((q << k) + low)
    if x.max() > 4 * width or y.max() > 4 * height:
        raise ValueError("keypoint outside the image")
    return np.column_stack([x, y])


def feature_bits(descriptor_kind: str, dim: int, width: int, height: int,
                 packed_keypoints: bool) -> int:
    """Bits one feature adds to a FeatureFrame (keypoint + descriptor), before the byte
    padding of each blob (at most 7 bits each); fixed-width keypoint forms only (for
    :attr:`FeatureFrame.delta_y` frames see :func:`frame_payload_bytes_max`)."""
    code = DESCRIPTOR_CODES[descriptor_kind]
    kp = sum(packed_keypoint_bits(width, height)) if packed_keypoints else 32
    if code in BIT_PACKED_KINDS:
        return kp + BIT_PACKED_KINDS[code] * dim
    return kp + (4 * dim if code in PACKED_KINDS else 8 * dim)


def frame_payload_bytes_max(header_bytes: int, n: int, descriptor_kind: str, dim: int,
                            width: int, height: int, packed_keypoints: bool,
                            delta_y: bool = False) -> int:
    """Upper bound of the encoded size of a FeatureFrame with ``n`` features whose
    zero-feature encoding is ``header_bytes`` long: blob bits rounded up to bytes, plus 3
    bytes of msgpack length growth (count and both blob lengths)."""
    if n <= 0:
        return int(header_bytes)
    if delta_y:
        kp_bits = rice_keypoint_bits_max(n, width, height)
    else:
        kp_bits = n * (sum(packed_keypoint_bits(width, height)) if packed_keypoints else 32)
    desc_bits = n * (feature_bits(descriptor_kind, dim, width, height, False) - 32)
    return int(header_bytes) + (kp_bits + 7) // 8 + (desc_bits + 7) // 8 + 3


def descriptor_blob_len(kind: int, n: int, dim: int) -> int:
    """Bytes of the descriptor blob of ``n`` descriptors of ``dim`` values of kind code
    ``kind`` (:data:`DESCRIPTOR_KINDS`)."""
    bits = BIT_PACKED_KINDS.get(kind)
    if bits:
        return (n * dim * bits + 7) // 8
    return n * dim // 2 if kind in PACKED_KINDS else n * dim


def encode_descriptors(kind: int, desc: np.ndarray) -> bytes:
    """``(N, D)`` descriptors of kind code ``kind`` -> their wire blob (bit-packed, nibbles
    or raw bytes). ValueError when a code is out of the kind's range."""
    _, dt, _ = DESCRIPTOR_KINDS[kind]
    d = np.ascontiguousarray(desc, dtype=dt)
    if kind in BIT_PACKED_KINDS:
        b = BIT_PACKED_KINDS[kind]
        half = 1 << (b - 1)
        if d.size and (d.min() < -half or d.max() >= half):
            raise ValueError(f"{DESCRIPTOR_KINDS[kind][0]} codes must be in [{-half}, {half - 1}]")
        return pack_bits(d.astype(np.int64) + half, (b,) * int(d.shape[1]))
    if kind in PACKED_KINDS:
        return pack_nibbles(d)
    return d.tobytes()


def decode_descriptors(kind: int, blob: bytes, n: int, dim: int) -> np.ndarray:
    """Inverse of :func:`encode_descriptors`; ``blob`` must be exactly
    :func:`descriptor_blob_len` bytes (the caller checked); non-zero padding bits ->
    :class:`DecodeError` (``inconsistent``)."""
    _, dt, _ = DESCRIPTOR_KINDS[kind]
    bits = BIT_PACKED_KINDS.get(kind)
    if bits:
        try:
            return (unpack_bits(blob, n, (bits,) * dim) - (1 << (bits - 1))).astype(np.int8)
        except ValueError as exc:
            raise DecodeError("inconsistent", f"descriptors: {exc}") from None
    if kind in PACKED_KINDS:
        return unpack_nibbles(blob, n, dim)
    return np.frombuffer(blob, dtype=dt).reshape(n, dim).copy()


DESCRIPTOR_CODES = {name: code for code, (name, _, _) in DESCRIPTOR_KINDS.items()}

#: keypoints are sent as uint16 in 1/KP_SUBPIXEL px
KP_SUBPIXEL = 8
MAX_FEATURES = 1024
MAX_DESC_DIM = 128


@dataclass(frozen=True, eq=False)
class FeatureFrame:
    """One camera frame's compressed features, sent by ``sender`` to its neighbours.

    keypoints_q: ``(N, 2)`` uint16, pixel coordinates (x right, y down) times
        :data:`KP_SUBPIXEL` (1/8 px); :meth:`keypoints_px` gives float pixels.
    descriptors: ``(N, D)`` int8 (``rootsift_pca_i8``; ``rootsift_pca_i4``: values in
        [-8, 7], sent two per byte) or uint8 (``orb``, ``sift_u8``).
    stamp_us: capture time on the sender's clock, integer microseconds.
    camera_id: which camera of the sender; K is carried as (fx, fy, cx, cy) px.
    mount_pitch_deg: optical axis below body forward (90 = down), see agent.camera.
    altitude_m: the sender's altitude above ground at capture (m).
    roll_rad, pitch_rad: the sender's IMU attitude at capture (FRD body w.r.t. level NED).
    keyframe_id: >= 0 identifies a keyframe the receiver may keep; ``basis_id`` names the
        PCA basis the descriptors were projected on (0 when not PCA).
    packed_keypoints: keypoints go on the wire at 1/4 px, bit-packed
        (:func:`packed_keypoint_bits`: 21 bits at 320x240 instead of 32; flag
        :data:`FLAG_PACKED_KEYPOINTS`); ``keypoints_q`` stays in 1/8 px and must then be even.
    delta_y: (with packed_keypoints) features are in ascending y and y goes on the wire
        as Rice-coded differences (:func:`pack_keypoints_rice`; flag :data:`FLAG_DELTA_Y`).
    ``rootsift_pca_b3`` descriptors are 3-bit codes in [-4, 3] sent as a bit stream.
    """

    TYPE: ClassVar[int] = MessageType.FEATURES
    N_FIELDS: ClassVar[int] = 16

    sender: int
    sequence: int
    stamp_us: int
    camera_id: int
    intrinsics: tuple[float, float, float, float]
    width: int
    height: int
    mount_pitch_deg: float
    altitude_m: float
    roll_rad: float
    pitch_rad: float
    descriptor_kind: str
    basis_id: int
    keypoints_q: np.ndarray
    descriptors: np.ndarray
    keyframe_id: int = 0
    packed_keypoints: bool = False
    delta_y: bool = False

    @property
    def n(self) -> int:
        return int(self.keypoints_q.shape[0])

    def keypoints_px(self) -> np.ndarray:
        """``(N, 2)`` float64 pixel coordinates."""
        return self.keypoints_q.astype(np.float64) / KP_SUBPIXEL

    def K(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @staticmethod
    def quantize_keypoints(kp_px: np.ndarray, subpixel: int = KP_SUBPIXEL) -> np.ndarray:
        """``(N, 2)`` float pixels -> uint16 1/8-px units (rounded to 1/``subpixel`` px:
        8, or 4 for :attr:`packed_keypoints` frames; clipped to the uint16 range)."""
        if subpixel not in (4, 8):
            raise ValueError(f"subpixel must be 4 or 8, got {subpixel}")
        q = np.rint(np.asarray(kp_px, dtype=np.float64) * subpixel) * (KP_SUBPIXEL // subpixel)
        return np.clip(q, 0, U16_MAX).astype(np.uint16).reshape(-1, 2)

    def encode(self) -> bytes:
        """msgpack bytes. Raises ValueError for frames that the decoder would reject."""
        kind = DESCRIPTOR_CODES.get(self.descriptor_kind)
        if kind is None:
            raise ValueError(f"unknown descriptor kind {self.descriptor_kind!r}")
        _, dt, fixed_dim = DESCRIPTOR_KINDS[kind]
        kp = np.ascontiguousarray(self.keypoints_q, dtype="<u2").reshape(-1, 2)
        desc = np.ascontiguousarray(self.descriptors, dtype=dt)
        if desc.ndim != 2 or desc.shape[0] != kp.shape[0]:
            raise ValueError(f"descriptors {desc.shape} do not match keypoints {kp.shape}")
        if kp.shape[0] > MAX_FEATURES:
            raise ValueError(f"{kp.shape[0]} features > {MAX_FEATURES}")
        dim = int(desc.shape[1])
        if fixed_dim and dim != fixed_dim:
            raise ValueError(f"{self.descriptor_kind} needs dimension {fixed_dim}, got {dim}")
        vals = [*self.intrinsics, self.mount_pitch_deg, self.altitude_m, self.roll_rad,
                self.pitch_rad]
        for i, v in enumerate(vals):
            finite_f32(v, f"float field {i}")
        if self.packed_keypoints:
            if kp.size and (np.any(kp % 2) or int(kp[:, 0].max()) > 8 * self.width
                            or int(kp[:, 1].max()) > 8 * self.height):
                raise ValueError("packed keypoints must be even 1/8-px values inside the image")
            if self.delta_y:
                kp_blob = pack_keypoints_rice(kp // 2, self.width, self.height)
            else:
                kp_blob = pack_bits(kp // 2, packed_keypoint_bits(self.width, self.height))
        elif self.delta_y:
            raise ValueError("delta_y needs packed_keypoints")
        else:
            kp_blob = kp.tobytes()
        desc_blob = encode_descriptors(kind, desc)
        data = pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), int(self.camera_id),
            [float(x) for x in self.intrinsics], [int(self.width), int(self.height)],
            float(self.mount_pitch_deg), float(self.altitude_m), float(self.roll_rad),
            float(self.pitch_rad), [kind, int(self.basis_id), dim], int(self.keyframe_id),
            int(kp.shape[0]), kp_blob, desc_blob,
            (FLAG_PACKED_KEYPOINTS if self.packed_keypoints else 0)
            | (FLAG_DELTA_Y if self.delta_y else 0),
        ])
        if len(data) > MAX_MESSAGE_BYTES:
            raise ValueError(f"encoded frame is {len(data)} bytes > {MAX_MESSAGE_BYTES}")
        return data

    @classmethod
    @guarded
    def decode(cls, data: Any) -> FeatureFrame:
        """Strictly decode; raises :class:`DecodeError` only."""
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS)
        sender = check_int(f[0], "sender", 0, U16_MAX)
        seq = check_int(f[1], "sequence", 0, U32_MAX)
        stamp = check_int(f[2], "stamp_us", 0, I64_MAX)
        cam = check_int(f[3], "camera_id", 0, 255)
        if type(f[4]) is not list or len(f[4]) != 4:
            raise DecodeError("schema", "intrinsics must be [fx, fy, cx, cy]")
        fx = check_float(f[4][0], "fx", 1.0, 1e5)
        fy = check_float(f[4][1], "fy", 1.0, 1e5)
        cx = check_float(f[4][2], "cx", -1e5, 1e5)
        cy = check_float(f[4][3], "cy", -1e5, 1e5)
        if type(f[5]) is not list or len(f[5]) != 2:
            raise DecodeError("schema", "size must be [width, height]")
        w = check_int(f[5][0], "width", 1, 8191)
        h = check_int(f[5][1], "height", 1, 8191)
        mount = check_float(f[6], "mount_pitch_deg", -180.0, 180.0)
        alt = check_float(f[7], "altitude_m", -1000.0, 20000.0)
        roll = check_float(f[8], "roll_rad", -math.pi, math.pi)
        pitch = check_float(f[9], "pitch_rad", -math.pi / 2, math.pi / 2)
        if type(f[10]) is not list or len(f[10]) != 3:
            raise DecodeError("schema", "descriptor spec must be [kind, basis_id, dim]")
        kind = check_int(f[10][0], "descriptor kind", 0, 255)
        if kind not in DESCRIPTOR_KINDS:
            raise DecodeError("range", f"unknown descriptor kind {kind}")
        kname, _, fixed_dim = DESCRIPTOR_KINDS[kind]
        basis = check_int(f[10][1], "basis_id", 0, U32_MAX)
        dim = check_int(f[10][2], "descriptor dim", 1, MAX_DESC_DIM)
        if fixed_dim and dim != fixed_dim:
            raise DecodeError("inconsistent", f"{kname} has dimension {fixed_dim}, got {dim}")
        keyframe = check_int(f[11], "keyframe_id", 0, U32_MAX)
        n = check_int(f[12], "feature count", 0, MAX_FEATURES)
        flags = check_int(f[15], "flags", 0, max(VALID_FLAGS))
        if flags not in VALID_FLAGS:
            raise DecodeError("inconsistent", f"flags {flags}: delta_y needs packed keypoints")
        kp_packed = bool(flags & FLAG_PACKED_KEYPOINTS)
        delta_y = bool(flags & FLAG_DELTA_Y)
        kp_widths = packed_keypoint_bits(w, h)
        kpb = check_bytes(f[13], "keypoints",
                          length=None if delta_y else
                          (n * sum(kp_widths) + 7) // 8 if kp_packed else 4 * n)
        if kind in PACKED_KINDS and dim % 2:
            raise DecodeError("inconsistent", f"{kname} needs an even dimension, got {dim}")
        db = check_bytes(f[14], "descriptors", length=descriptor_blob_len(kind, n, dim))
        if kp_packed:
            try:
                kp = (unpack_keypoints_rice(kpb, n, w, h) if delta_y else
                      unpack_bits(kpb, n, kp_widths)) * 2
                kp = kp.astype(np.uint16)
            except ValueError as exc:
                raise DecodeError("inconsistent", f"keypoints: {exc}") from None
        else:
            kp = np.frombuffer(kpb, dtype="<u2").reshape(n, 2).astype(np.uint16)
        if n and (int(kp[:, 0].max()) > w * KP_SUBPIXEL or int(kp[:, 1].max()) > h * KP_SUBPIXEL):
            raise DecodeError("inconsistent", "keypoint outside the image")
        desc = decode_descriptors(kind, db, n, dim)
        return cls(sender=sender, sequence=seq, stamp_us=stamp, camera_id=cam,
                   intrinsics=(fx, fy, cx, cy), width=w, height=h, mount_pitch_deg=mount,
                   altitude_m=alt, roll_rad=roll, pitch_rad=pitch, descriptor_kind=kname,
                   basis_id=basis, keypoints_q=kp, descriptors=desc, keyframe_id=keyframe,
                   packed_keypoints=kp_packed, delta_y=delta_y)

    def same_as(self, other: FeatureFrame) -> bool:
        """Field-wise equality, arrays by value (floats compared at float32 precision)."""
        f32 = np.float32
        return (
            self.sender == other.sender and self.sequence == other.sequence
            and self.stamp_us == other.stamp_us and self.camera_id == other.camera_id
            and all(f32(a) == f32(b) for a, b in zip(self.intrinsics, other.intrinsics,
                                                     strict=True))
            and (self.width, self.height) == (other.width, other.height)
            and all(f32(a) == f32(b) for a, b in (
                (self.mount_pitch_deg, other.mount_pitch_deg),
                (self.altitude_m, other.altitude_m), (self.roll_rad, other.roll_rad),
                (self.pitch_rad, other.pitch_rad)))
            and self.descriptor_kind == other.descriptor_kind
            and self.basis_id == other.basis_id and self.keyframe_id == other.keyframe_id
            and self.packed_keypoints == other.packed_keypoints
            and self.delta_y == other.delta_y
            and np.array_equal(self.keypoints_q, other.keypoints_q)
            and np.array_equal(np.asarray(self.descriptors), np.asarray(other.descriptors))
        )


# ------------------------------------------------------------------ Status / heartbeat
