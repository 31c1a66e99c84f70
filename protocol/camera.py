"""Camera frames: what every camera (simulated or real) hands the agent, and the wire form
of simulated frames and of the simulation clock (sim-only Zenoh keys, never budgeted).

Frame metadata follows ``protocol.geometry`` (camera OpenCV, body FRD, attitude w.r.t.
local level NED, yaw the vehicle's own drifting heading).

Frame message:

A small msgpack map: ``{"v": 1, "vid", "cam", "seq", "t_us", "w", "h", "ch", "K": [9 floats],
"att": [roll, pitch, yaw], "mount": deg, "img": raw uint8 bytes (row-major H x W x ch)}``.
Never pickled objects. :func:`decode_frame` validates everything and raises
:class:`protocol.errors.DecodeError` naming the problem.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from protocol.envelope import guarded
from protocol.errors import DecodeError
from protocol.geometry import mount_rotation

VERSION = 1
MAX_SIDE = 4096
MAX_BYTES = 3 * MAX_SIDE * MAX_SIDE + 4096


@dataclass(frozen=True)
class Frame:
    """One captured image with the metadata the vision pipeline needs.

    image: ``(H, W)`` uint8 grayscale (or ``(H, W, 3)`` uint8 BGR).
    stamp_us: capture time, integer microseconds on the vehicle clock (sim clock in sim).
    K: ``(3, 3)`` float64 pinhole intrinsics in pixels.
    roll_rad, pitch_rad, yaw_rad: IMU attitude of the body at capture (noisy, NED/FRD).
    mount_pitch_deg: optical axis angle below body forward
    (:func:`protocol.geometry.mount_rotation`).
    """

    vehicle_id: int
    camera_id: int
    stamp_us: int
    image: np.ndarray
    K: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    mount_pitch_deg: float
    sequence: int = 0

    @property
    def width(self) -> int:
        """Image width, pixels."""
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        """Image height, pixels."""
        return int(self.image.shape[0])

    def R_body_cam(self) -> np.ndarray:
        """``(3, 3)`` camera axes in the FRD body frame."""
        return mount_rotation(self.mount_pitch_deg)


def encode_frame(frame: Frame) -> bytes:
    """Serialise a :class:`Frame` (uint8 image, 1 or 3 channels)."""
    img = np.ascontiguousarray(frame.image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ValueError("frame image must be (H, W) or (H, W, 3) uint8")
    ch = 1 if img.ndim == 2 else int(img.shape[2])
    return msgpack.packb({
        "v": VERSION, "vid": int(frame.vehicle_id), "cam": int(frame.camera_id),
        "seq": int(frame.sequence), "t_us": int(frame.stamp_us),
        "w": int(img.shape[1]), "h": int(img.shape[0]), "ch": ch,
        "K": [float(x) for x in np.asarray(frame.K, float).ravel()],
        "att": [float(frame.roll_rad), float(frame.pitch_rad), float(frame.yaw_rad)],
        "mount": float(frame.mount_pitch_deg), "img": img.tobytes(),
    }, use_bin_type=True)


def _int(d: dict[str, Any], key: str, lo: int, hi: int) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise DecodeError("schema", f"{key} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _floats(d: dict[str, Any], key: str, n: int) -> list[float]:
    v = d.get(key)
    if not isinstance(v, list) or len(v) != n or \
            not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise DecodeError("schema", f"{key} must be a list of {n} numbers")
    if not all(math.isfinite(x) for x in v):
        raise DecodeError("nan", f"{key} has non-finite values")
    return [float(x) for x in v]


@guarded
def decode_frame(data: bytes) -> Frame:
    """Parse and validate one frame message; raises :class:`DecodeError` only."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("type", f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_BYTES:
        raise DecodeError("oversized", f"{len(data)} bytes")
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:
        raise DecodeError("msgpack", str(exc)) from None
    if not isinstance(d, dict):
        raise DecodeError("schema", "frame must be a map")
    if d.get("v") != VERSION:
        raise DecodeError("version", f"unsupported frame version {d.get('v')!r}")
    vid = _int(d, "vid", 0, 65535)
    cam = _int(d, "cam", 0, 255)
    seq = _int(d, "seq", 0, 2 ** 63)
    t_us = _int(d, "t_us", 0, 2 ** 63)
    w = _int(d, "w", 1, MAX_SIDE)
    h = _int(d, "h", 1, MAX_SIDE)
    ch = _int(d, "ch", 1, 3)
    if ch == 2:
        raise DecodeError("schema", "ch must be 1 or 3")
    K = np.array(_floats(d, "K", 9)).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9:
        raise DecodeError("schema", "K is not a pinhole intrinsic matrix")
    roll, pitch, yaw = _floats(d, "att", 3)
    mount = d.get("mount")
    if not isinstance(mount, (int, float)) or isinstance(mount, bool) or \
            not math.isfinite(mount) or not -90.0 <= mount <= 180.0:
        raise DecodeError("schema", f"mount must be a finite angle, got {mount!r}")
    img = d.get("img")
    if not isinstance(img, bytes) or len(img) != w * h * ch:
        raise DecodeError("schema", f"img must be {w * h * ch} bytes")
    arr = np.frombuffer(img, np.uint8).reshape((h, w) if ch == 1 else (h, w, ch))
    return Frame(vehicle_id=vid, camera_id=cam, stamp_us=t_us, image=arr, K=K,
                 roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, mount_pitch_deg=float(mount),
                 sequence=seq)


def encode_clock(t_us: int, rtf: float, speed: float,
                 vehicle_clock_us: Sequence[int] = ()) -> bytes:
    """Sim clock message: ``{"v": 1, "t_us": sim time, "rtf": achieved, "speed": factor}``,
    plus ``"vc"``: each vehicle computer's clock minus sim time (µs, index = vehicle id)
    when ``vehicle_clock_us`` is given (``sim.clock_offset_s``; an agent reads only its own)."""
    d: dict[str, Any] = {"v": VERSION, "t_us": int(t_us), "rtf": float(rtf),
                         "speed": float(speed)}
    if len(vehicle_clock_us):
        d["vc"] = [int(x) for x in vehicle_clock_us]
    return msgpack.packb(d)


#: most vehicles a clock message describes; largest clock error it carries (µs)
MAX_CLOCK_VEHICLES = 1024
MAX_CLOCK_ERROR_US = 10**12


def _clock_fields(data: bytes) -> tuple[int, float, float, tuple[int, ...]]:
    try:
        d = msgpack.unpackb(data, raw=False)
    except Exception as exc:
        raise DecodeError("msgpack", str(exc)) from None
    if not isinstance(d, dict) or d.get("v") != VERSION:
        raise DecodeError("version", "not a v1 clock message")
    t_us = _int(d, "t_us", 0, 2 ** 63)
    rtf, speed = d.get("rtf"), d.get("speed")
    if not (isinstance(rtf, float) and isinstance(speed, float)
            and math.isfinite(rtf) and math.isfinite(speed)):
        raise DecodeError("schema", "rtf and speed must be finite floats")
    vc = d.get("vc", [])
    if not isinstance(vc, list) or len(vc) > MAX_CLOCK_VEHICLES or not all(
            type(x) is int and abs(x) <= MAX_CLOCK_ERROR_US for x in vc):
        raise DecodeError("schema", f"vc must be a list of <= {MAX_CLOCK_VEHICLES} integers "
                                    f"within +-{MAX_CLOCK_ERROR_US} us")
    return t_us, rtf, speed, tuple(vc)


@guarded
def decode_clock(data: bytes) -> tuple[int, float, float]:
    """``(t_us, rtf, speed)`` from a clock message; raises :class:`DecodeError` only."""
    t_us, rtf, speed, _vc = _clock_fields(data)
    return t_us, rtf, speed


@guarded
def decode_vehicle_clock(data: bytes, vehicle_id: int) -> tuple[int, float, float]:
    """``(t_us, rtf, speed)`` with ``t_us`` on vehicle ``vehicle_id``'s own clock (sim time
    plus its clock error when the message carries one); raises :class:`DecodeError` only."""
    t_us, rtf, speed, vc = _clock_fields(data)
    if vc and not 0 <= vehicle_id < len(vc):
        raise DecodeError("schema", f"no clock for vehicle {vehicle_id}")
    return t_us + (vc[vehicle_id] if vc else 0), rtf, speed
