"""Versioned msgpack messages between agents (and agents <-> ground), with strict decoders.

Every message is one msgpack array ``[type_code, version, field, ...]``. Arrays (not maps)
keep the per-message overhead to a few bytes, which matters on a 5 KB/s link. Floats are
packed as float32 (``use_single_float``), times as integer microseconds, arrays as raw
little-endian bytes with their shape carried in explicit count fields, never pickles.

Decoders (:func:`decode`, ``FeatureFrame.decode``, ...) raise exactly one error type,
:class:`protocol.errors.DecodeError`, for anything malformed: too large, wrong version,
wrong type code, wrong field count or type, out-of-range, NaN/inf, or internally
inconsistent (e.g. a keypoint blob whose length does not match the feature count). No other
exception escapes a decoder; :func:`decode_counted` also records the reject reason in a
:class:`protocol.errors.RejectCounter`.

The small validation helpers (``check_int``, ``check_float``, ``check_bytes``,
``check_str``, :func:`pack_message`, :func:`unpack_envelope`) are public so other wire
modules (e.g. ``protocol/coord.py``) can build their messages the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from protocol.errors import DecodeError, RejectCounter

WIRE_VERSION = 1

#: hard ceiling for any single message on an inter-agent stream (bytes of payload)
MAX_MESSAGE_BYTES = 16 * 1024

# type codes (first array element); 0 is never used so an all-zero buffer is rejected
TYPE_FEATURES = 1
TYPE_STATUS = 2
TYPE_COMMAND = 3
TYPE_ACK = 4
# 10..19 are reserved for protocol/coord.py

U16_MAX = 0xFFFF
U32_MAX = 0xFFFF_FFFF
I64_MAX = 2**63 - 1

# ------------------------------------------------------------------ generic codec helpers


def pack_message(type_code: int, fields: list[Any]) -> bytes:
    """``[type_code, WIRE_VERSION, *fields]`` as msgpack, float32 floats, bin for bytes."""
    return msgpack.packb([type_code, WIRE_VERSION, *fields], use_bin_type=True,
                         use_single_float=True)


def unpack_envelope(data: Any, type_code: int, n_fields: int,
                    max_bytes: int = MAX_MESSAGE_BYTES) -> list[Any]:
    """Check size, msgpack well-formedness, type code, version and field count.

    Returns the ``n_fields`` fields after the ``[type_code, version]`` header.
    Raises :class:`DecodeError` (reasons: ``type``, ``oversized``, ``msgpack``,
    ``schema``, ``version``, ``wrong_type``).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("type", f"payload must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise DecodeError("oversized", f"{len(data)} bytes > limit {max_bytes}")
    if len(data) == 0:
        raise DecodeError("msgpack", "empty payload")
    try:
        obj = msgpack.unpackb(
            bytes(data), raw=False, use_list=True, strict_map_key=True,
            max_bin_len=max_bytes, max_str_len=4096,
            max_array_len=4096, max_map_len=256, max_ext_len=0, timestamp=0,
        )
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise DecodeError("msgpack", f"not a single msgpack object: {type(exc).__name__}") from None
    if not isinstance(obj, list) or len(obj) < 2:
        raise DecodeError("schema", "message must be an array [type, version, ...]")
    code, version = obj[0], obj[1]
    if type(code) is not int or type(version) is not int:
        raise DecodeError("schema", "type code and version must be integers")
    if version != WIRE_VERSION:
        raise DecodeError("version", f"wire version {version}, this build reads {WIRE_VERSION}")
    if code != type_code:
        raise DecodeError("wrong_type", f"type code {code}, expected {type_code}")
    if len(obj) != 2 + n_fields:
        raise DecodeError("schema", f"{len(obj) - 2} fields, expected {n_fields}")
    return obj[2:]


def check_int(v: Any, name: str, lo: int, hi: int) -> int:
    """``v`` must be an int (not bool) in ``[lo, hi]``."""
    if type(v) is not int:
        raise DecodeError("schema", f"{name} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise DecodeError("range", f"{name}={v} outside [{lo}, {hi}]")
    return v


def check_float(v: Any, name: str, lo: float, hi: float) -> float:
    """``v`` must be a finite float/int in ``[lo, hi]`` (NaN/inf -> reason ``nan``)."""
    if type(v) is not float and type(v) is not int:
        raise DecodeError("schema", f"{name} must be a number, got {type(v).__name__}")
    x = float(v)
    if not math.isfinite(x):
        raise DecodeError("nan", f"{name} is not finite")
    if not lo <= x <= hi:
        raise DecodeError("range", f"{name}={x:g} outside [{lo:g}, {hi:g}]")
    return x


def check_bytes(v: Any, name: str, length: int | None = None, max_len: int = MAX_MESSAGE_BYTES
                ) -> bytes:
    """``v`` must be msgpack bin of exactly ``length`` bytes (or at most ``max_len``)."""
    if type(v) is not bytes:
        raise DecodeError("schema", f"{name} must be bytes, got {type(v).__name__}")
    if length is not None and len(v) != length:
        raise DecodeError("inconsistent", f"{name} has {len(v)} bytes, expected {length}")
    if len(v) > max_len:
        raise DecodeError("range", f"{name} has {len(v)} bytes > {max_len}")
    return v


def check_str(v: Any, name: str, max_len: int = 64, choices: tuple[str, ...] | None = None
              ) -> str:
    """``v`` must be a str of at most ``max_len`` characters (and in ``choices``)."""
    if type(v) is not str:
        raise DecodeError("schema", f"{name} must be a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise DecodeError("range", f"{name} longer than {max_len}")
    if choices is not None and v not in choices:
        raise DecodeError("range", f"{name}={v!r} not one of {', '.join(choices)}")
    return v


def check_bool(v: Any, name: str) -> bool:
    if type(v) is not bool:
        raise DecodeError("schema", f"{name} must be a boolean, got {type(v).__name__}")
    return v


def guarded(decoder: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a decoder so that anything but :class:`DecodeError` becomes one (``internal``)."""

    def wrapper(*args: Any) -> Any:
        try:
            return decoder(*args)
        except DecodeError:
            raise
        except Exception as exc:
            raise DecodeError("internal", f"{type(exc).__name__}: {exc}") from None

    wrapper.__doc__ = decoder.__doc__
    wrapper.__name__ = decoder.__name__
    return wrapper


def _finite_f32(x: float, name: str) -> float:
    if not math.isfinite(float(x)):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return float(x)


# ------------------------------------------------------------------ FeatureFrame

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

    TYPE: ClassVar[int] = TYPE_FEATURES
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
            _finite_f32(v, f"float field {i}")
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
        if kind in BIT_PACKED_KINDS:
            b = BIT_PACKED_KINDS[kind]
            half = 1 << (b - 1)
            if desc.size and (desc.min() < -half or desc.max() >= half):
                raise ValueError(f"{self.descriptor_kind} codes must be in [{-half}, {half - 1}]")
            desc_blob = pack_bits(desc.astype(np.int64) + half, (b,) * dim)
        elif kind in PACKED_KINDS:
            desc_blob = pack_nibbles(desc)
        else:
            desc_blob = desc.tobytes()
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
        kname, dt, fixed_dim = DESCRIPTOR_KINDS[kind]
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
        packed = kind in PACKED_KINDS
        if packed and dim % 2:
            raise DecodeError("inconsistent", f"{kname} needs an even dimension, got {dim}")
        bits = BIT_PACKED_KINDS.get(kind)
        db = check_bytes(f[14], "descriptors", length=(n * dim * bits + 7) // 8 if bits else
                         n * dim // 2 if packed else n * dim)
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
        if bits:
            try:
                desc = (unpack_bits(db, n, (bits,) * dim) - (1 << (bits - 1))).astype(np.int8)
            except ValueError as exc:
                raise DecodeError("inconsistent", f"descriptors: {exc}") from None
        elif packed:
            desc = unpack_nibbles(db, n, dim)
        else:
            desc = np.frombuffer(db, dtype=dt).reshape(n, dim).copy()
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

#: agent phases shown in status messages
PHASES = ("boot", "idle", "armed", "takeoff", "formation", "hold", "landing", "landed",
          "fault")


@dataclass(frozen=True)
class Status:
    """Small periodic status/heartbeat of one vehicle (also what the ground station shows).

    phase: one of :data:`PHASES`; altitude_m above ground; neighbours_seen: ids of the
    neighbours with a fresh relative estimate; formation_error: the agent's own local
    error figure (m, or -1 if unknown); flags: bitfield of faults (0 = none).
    """

    TYPE: ClassVar[int] = TYPE_STATUS
    N_FIELDS: ClassVar[int] = 8

    sender: int
    sequence: int
    stamp_us: int
    phase: str
    altitude_m: float
    neighbours_seen: tuple[int, ...] = ()
    formation_error: float = -1.0
    flags: int = 0

    def encode(self) -> bytes:
        if self.phase not in PHASES:
            raise ValueError(f"unknown phase {self.phase!r}")
        _finite_f32(self.altitude_m, "altitude_m")
        _finite_f32(self.formation_error, "formation_error")
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), PHASES.index(self.phase),
            float(self.altitude_m), [int(i) for i in self.neighbours_seen],
            float(self.formation_error), int(self.flags)])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> Status:
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=1024)
        if type(f[5]) is not list or len(f[5]) > 64:
            raise DecodeError("schema", "neighbours_seen must be a list of <= 64 ids")
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            phase=PHASES[check_int(f[3], "phase", 0, len(PHASES) - 1)],
            altitude_m=check_float(f[4], "altitude_m", -1000.0, 20000.0),
            neighbours_seen=tuple(check_int(v, "neighbour id", 0, U16_MAX) for v in f[5]),
            formation_error=check_float(f[6], "formation_error", -1.0, 1e6),
            flags=check_int(f[7], "flags", 0, U32_MAX),
        )


# ------------------------------------------------------------------ Command / Ack

COMMANDS = ("takeoff", "start", "hold", "land", "abort", "set_formation", "ping")
GROUND_SENDER = U16_MAX  # sender id of the ground station


@dataclass(frozen=True)
class Command:
    """A mission command. ``target`` is a vehicle id or -1 for every vehicle; ``args`` is a
    small ``{name: number}`` mapping (e.g. ``{"altitude_m": 20}``)."""

    TYPE: ClassVar[int] = TYPE_COMMAND
    N_FIELDS: ClassVar[int] = 6

    sender: int
    sequence: int
    stamp_us: int
    command: str
    target: int = -1
    args: dict[str, float] = field(default_factory=dict)

    def encode(self) -> bytes:
        if self.command not in COMMANDS:
            raise ValueError(f"unknown command {self.command!r}")
        for k, v in self.args.items():
            _finite_f32(v, f"args[{k}]")
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us), self.command,
            int(self.target), {str(k): float(v) for k, v in self.args.items()}])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> Command:
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=2048)
        if type(f[5]) is not dict or len(f[5]) > 16:
            raise DecodeError("schema", "args must be a mapping of <= 16 entries")
        args = {check_str(k, "arg name", 32): check_float(v, f"args[{k}]", -1e9, 1e9)
                for k, v in f[5].items()}
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            command=check_str(f[3], "command", 32, COMMANDS),
            target=check_int(f[4], "target", -1, U16_MAX),
            args=args,
        )


@dataclass(frozen=True)
class Ack:
    """Acknowledgement of command ``command_sequence`` by vehicle ``sender``."""

    TYPE: ClassVar[int] = TYPE_ACK
    N_FIELDS: ClassVar[int] = 6

    sender: int
    sequence: int
    stamp_us: int
    command_sequence: int
    ok: bool
    reason: str = ""

    def encode(self) -> bytes:
        return pack_message(self.TYPE, [
            int(self.sender), int(self.sequence), int(self.stamp_us),
            int(self.command_sequence), bool(self.ok), str(self.reason)[:128]])

    @classmethod
    @guarded
    def decode(cls, data: Any) -> Ack:
        f = unpack_envelope(data, cls.TYPE, cls.N_FIELDS, max_bytes=1024)
        return cls(
            sender=check_int(f[0], "sender", 0, U16_MAX),
            sequence=check_int(f[1], "sequence", 0, U32_MAX),
            stamp_us=check_int(f[2], "stamp_us", 0, I64_MAX),
            command_sequence=check_int(f[3], "command_sequence", 0, U32_MAX),
            ok=check_bool(f[4], "ok"),
            reason=check_str(f[5], "reason", 128),
        )


# ------------------------------------------------------------------ dispatch

MESSAGE_TYPES: dict[int, Any] = {
    TYPE_FEATURES: FeatureFrame, TYPE_STATUS: Status, TYPE_COMMAND: Command, TYPE_ACK: Ack,
}
Message = FeatureFrame | Status | Command | Ack


def peek_type(data: Any) -> int:
    """The type code of a message without full decoding (DecodeError if unreadable)."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < 2:
        raise DecodeError("schema", "too short")
    b0, b1 = data[0], data[1]
    if not 0x91 <= b0 <= 0x9F and b0 not in (0xDC, 0xDD):
        raise DecodeError("schema", "not a msgpack array")
    if b0 == 0xDC:
        b1 = data[3] if len(data) > 3 else -1
    elif b0 == 0xDD:
        b1 = data[5] if len(data) > 5 else -1
    if not 0 <= b1 <= 0x7F:
        raise DecodeError("schema", "type code is not a small integer")
    return int(b1)


def decode(data: Any) -> Message:
    """Decode any known message type by its type code; raises :class:`DecodeError` only."""
    try:
        code = peek_type(data)
        cls = MESSAGE_TYPES.get(code)
        if cls is None:
            raise DecodeError("wrong_type", f"unknown type code {code}")
        return cls.decode(data)
    except DecodeError:
        raise
    except Exception as exc:  # defensive: a decoder must never leak another error type
        raise DecodeError("internal", f"{type(exc).__name__}: {exc}") from None


def decode_counted(data: Any, stream: str, counter: RejectCounter,
                   decoder: Callable[[Any], Any] = decode) -> Any | None:
    """``decoder(data)``, or None after counting the reject reason under ``stream``."""
    try:
        return decoder(data)
    except DecodeError as exc:
        counter.add(stream, exc.reason)
        return None
    except Exception:
        counter.add(stream, "internal")
        return None
