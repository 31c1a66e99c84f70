"""Fuzz harness over every decoder a process runs on bytes from the network or the simulator.

Each target is one production decoder with valid seed payloads and a consistency check for
what it accepts. A case is random bytes, a seed with byte-level mutations (flip, insert,
delete, truncate, splice of two seeds), or a structure-aware mutation: the seed's msgpack
value is unpacked, one field anywhere in it is replaced by a hostile value (integer
extremes, NaN/inf, wrong types, deep nesting, huge containers) and packed again, which
reaches the checks behind the envelope that byte flips rarely do.

A decoder passes when, over every case:
- nothing but its one decode error escapes (:class:`protocol.errors.DecodeError`, or
  :class:`protocol.gains_file.GainsFileError` for the gains file);
- no rejection has the reason ``internal`` (that is ``protocol.envelope.guarded`` catching
  an exception the decoder did not anticipate: a bug hidden behind the guard);
- whatever is accepted passes the target's consistency check (re-encodes to bytes that
  decode to the same value; fields inside their documented ranges).

The test suite runs >= 10^5 cases per decoder (``tests/protocol/test_fuzz.py``); this script
runs more and prints JSON::

    .venv/bin/python bench/fuzz.py [--cases 1000000] [--seed 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import random
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from protocol import coord
from protocol.camera import (
    Frame,
    decode_clock,
    decode_frame,
    decode_vehicle_clock,
    encode_clock,
    encode_frame,
)
from protocol.coord import SlotClaim, SwapBid, SwapPropose
from protocol.errors import DecodeError
from protocol.feature_delta import DeltaFrame, FeatureReassembler
from protocol.feature_frame import FeatureFrame
from protocol.gains_file import (
    GainDesign,
    GainsFileError,
    assemble_gain_matrix,
    dumps_gains,
    loads_gains,
)
from protocol.messages import (
    GROUND_SENDER,
    YAW_UNKNOWN_MRAD,
    Ack,
    AgentPhase,
    AgentReport,
    Command,
    GainsReply,
    GroundStatus,
    LeadVelocity,
    MissionPhase,
    Steer,
    decode,
)


# ----------------------------------------------------------------------------- seeds
def feature_frame(n: int, seed: int, kind: str = "rootsift_pca_i8", *,
                  packed: bool = False, delta_y: bool = False) -> FeatureFrame:
    """A valid feature frame of ``n`` features with random content (320x240 camera)."""
    rng = np.random.default_rng(seed)
    dim, dt = {"rootsift_pca_i8": (32, np.int8), "orb": (32, np.uint8),
               "sift_u8": (128, np.uint8), "rootsift_pca_i4": (16, np.int8),
               "rootsift_pca_b3": (8, np.int8)}[kind]
    info = np.iinfo(dt)
    lo, hi = {"rootsift_pca_i4": (-8, 8), "rootsift_pca_b3": (-4, 4)}.get(
        kind, (info.min, info.max + 1))
    kp = np.column_stack([rng.uniform(0, 320, n), rng.uniform(0, 240, n)])
    if delta_y:
        kp = kp[np.argsort(kp[:, 1])]
    return FeatureFrame(
        sender=3, sequence=12345, stamp_us=1_700_000_123_456, camera_id=0,
        intrinsics=(160.0, 160.0, 160.0, 120.0), width=320, height=240,
        mount_pitch_deg=90.0, altitude_m=20.25, roll_rad=0.0123, pitch_rad=-0.031,
        descriptor_kind=kind, basis_id=0xBEEF if kind == "rootsift_pca_i8" else 0,
        keypoints_q=FeatureFrame.quantize_keypoints(kp, 4 if packed else 8),
        descriptors=rng.integers(lo, hi, (n, dim), dtype=dt), keyframe_id=4,
        packed_keypoints=packed, delta_y=delta_y)


def feature_seeds() -> list[bytes]:
    """Feature frames of every descriptor kind and keypoint coding, small and large."""
    return [f.encode() for f in (
        feature_frame(40, 0), feature_frame(0, 1), feature_frame(12, 2, "orb"),
        feature_frame(6, 3, "sift_u8"), feature_frame(50, 4, "rootsift_pca_i4"),
        feature_frame(60, 5, "rootsift_pca_b3", packed=True),
        feature_frame(9, 6, "rootsift_pca_i4", packed=True),
        feature_frame(80, 7, "rootsift_pca_b3", packed=True, delta_y=True))]


@functools.lru_cache(maxsize=1)
def delta_keyframes() -> tuple[FeatureFrame, ...]:
    """Two keyframes (3-bit codes, Rice-y keypoints; 4-bit codes, fixed-width keypoints)."""
    return (dataclasses.replace(feature_frame(60, 21, "rootsift_pca_b3", packed=True,
                                              delta_y=True), keyframe_id=4),
            dataclasses.replace(feature_frame(30, 22, "rootsift_pca_i4", packed=True),
                                keyframe_id=9, sequence=500))


def delta_frame(kf: FeatureFrame, seed: int, tracks: int, new: int) -> DeltaFrame:
    """A valid delta of keyframe ``kf``: ``tracks`` of its features moved by a small
    homography plus noise, ``new`` random new features."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(kf.n, tracks, replace=False)
    H = np.array([[1.01, 0.003, 2.5], [-0.002, 0.995, -1.75], [2e-5, -1e-5, 1.0]])
    p = kf.keypoints_px()[idx]
    w = H[2, 0] * p[:, 0] + H[2, 1] * p[:, 1] + 1.0
    cur = np.column_stack([(H[0, 0] * p[:, 0] + H[0, 1] * p[:, 1] + H[0, 2]) / w,
                           (H[1, 0] * p[:, 0] + H[1, 1] * p[:, 1] + H[1, 2]) / w])
    cur = np.clip(cur + rng.normal(0.0, 0.4, cur.shape), 0.0, [kf.width, kf.height])
    lo, hi = (-4, 4) if kf.descriptor_kind.endswith("b3") else (-8, 8)
    return DeltaFrame.from_tracks(
        kf, sequence=kf.sequence + 3, stamp_us=kf.stamp_us + 1_500_000,
        previous_sequence=kf.sequence + 2, altitude_m=20.5, roll_rad=-0.02, pitch_rad=0.04,
        motion=H, track_index=idx, track_px=cur,
        new_px=np.column_stack([rng.uniform(0, kf.width, new),
                                rng.uniform(0, kf.height, new)]),
        new_descriptors=rng.integers(lo, hi, (new, kf.descriptors.shape[1])).astype(np.int8))


def delta_seeds() -> list[bytes]:
    """Deltas of both keyframes: typical, tracks only, new features only, empty."""
    a, b = delta_keyframes()
    return [d.encode() for d in (delta_frame(a, 1, 40, 20), delta_frame(a, 2, 60, 0),
                                 delta_frame(a, 3, 0, 15), delta_frame(b, 4, 25, 5),
                                 delta_frame(b, 5, 0, 0))]


def reassemble(data: bytes) -> FeatureFrame:
    """A receiver holding both seed keyframes takes ``data`` (a delta, or a full frame)."""
    r = FeatureReassembler(sender=3)
    for kf in delta_keyframes():
        r.keep_keyframe(kf)
    return r.accept(data)


def check_reassembled(frame: FeatureFrame, data: bytes) -> None:
    """What a receiver rebuilt is a valid feature frame (it re-encodes and decodes to
    itself) with the delta's tracks and new features, every keypoint inside the image."""
    check_message(FeatureFrame.decode)(frame, data)
    kp = frame.keypoints_q.astype(np.int64)
    if kp.size and (kp[:, 0].max() > 8 * frame.width or kp[:, 1].max() > 8 * frame.height):
        raise AssertionError("reassembled keypoint outside the image")
    if isinstance(decode(data), DeltaFrame):
        d = DeltaFrame.decode(data)
        if frame.n != d.n_tracked + d.n_new or frame.keyframe_id != 0:
            raise AssertionError("reassembled frame does not hold the delta's features")


def agent_report(**kw: Any) -> AgentReport:
    """A valid agent status report (float32-exact values)."""
    base: dict[str, Any] = dict(
        sender=2, sequence=41, stamp_us=12_345_678, phase=AgentPhase.FORMATION.value,
        failsafes=("vision_stale",), altitude_m=19.5, gains_version=3, local_error=0.0625,
        avoidance_rad=-0.125, stopped=False, gridlock="none", speed_mps=0.75,
        neighbours=((0, 120, 900, 1500, -250, 31), (1, 480, 500, -800, 910, YAW_UNKNOWN_MRAD)),
        tx_bps=2048.5, rx_bps=3072.25, rejects=4, velocity_cmps=(35, -12), slot=2)
    base.update(kw)
    return AgentReport(**base)


def gains_text() -> bytes:
    """A valid gains file for a triangle (2-D), as the ground sends it."""
    shape = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 8.66]])
    edges = ((0, 1), (0, 2), (1, 2))
    eg = np.array([[1.0, 0.25], [0.5, -0.125], [0.75, 0.0625]])
    design = GainDesign(dim=2, shape=shape, edges=edges, edge_gains=eg,
                        A=assemble_gain_matrix(3, 2, list(edges), eg), lambda_star=0.5,
                        solver="fuzz", solve_time_s=0.01, kernel_dim=4,
                        eig_kernel_residual=1e-9, eig_max_nonkernel=-0.2, eig_ok=True)
    return dumps_gains(design).encode()


def message_seeds() -> dict[str, list[bytes]]:
    """Valid payloads of every envelope message, by class name."""
    bid = SwapBid(sender=3, round=1, epoch=0, slot=3, entries=((1, 0.5, 2.0), (4, -0.25, 8.0)))
    return {
        "FeatureFrame": feature_seeds(),
        "DeltaFrame": delta_seeds(),
        "Command": [Command(GROUND_SENDER, 3, 123, "takeoff", -1, {"altitude_m": 20.0}).encode(),
                    Command(GROUND_SENDER, 9, 456, "start", 2, {"gains_version": 3.0}).encode(),
                    Command(GROUND_SENDER, 10, 789, "land").encode()],
        "Ack": [Ack(1, 4, 124, 3, True, "").encode(), Ack(2, 5, 9, 7, False, "busy").encode()],
        "AgentReport": [agent_report().encode(),
                        agent_report(local_error=math.nan, neighbours=()).encode(),
                        agent_report(clock=(987_654_321, -120, ((0, 65535, 4321),
                                                                (1, 7, 0)))).encode()],
        "GroundStatus": [GroundStatus(epoch=1_700_000_000, sequence=9, stamp_us=5_000_000,
                                      phase=MissionPhase.FORMATION.value, gains_version=2,
                                      active=(0, 1, 2)).encode()],
        "GainsReply": [GainsReply(vehicle_id=1, gains_version=2, active=(0, 1, 2),
                                  gains=gains_text()).encode()],
        "coord": [coord.encode(bid),
                  coord.encode(SwapPropose(sender=3, round=1, epoch=0, partner=4, dv=-0.5)),
                  coord.encode(SlotClaim(sender=3, epoch=1, slot=4))],
        "Steer": [Steer(GROUND_SENDER, 77, 1_700_000, 0, 1.25, -0.5, 6.0, 1.0).encode(),
                  Steer(GROUND_SENDER, 78, 1_700_100, 2, 0.0, 0.0, 0.0, 0.5).encode()],
        "LeadVelocity": [LeadVelocity(0, 5, 99, 1.25, 0.0, -6.0, 0).encode(),
                         LeadVelocity(3, 6, 100, -0.75, 0.5, 0.0, 2).encode()],
    }


def camera_frame_seeds() -> list[bytes]:
    """Simulator camera frames (small images keep a case cheap; one full 320x240)."""
    rng = np.random.default_rng(11)
    K = np.array([[160.0, 0, 160.0], [0, 160.0, 120.0], [0, 0, 1]])
    out = []
    for w, h, ch in ((16, 12, 1), (8, 6, 3), (320, 240, 1)):
        img = rng.integers(0, 256, (h, w) if ch == 1 else (h, w, ch), dtype=np.uint8)
        out.append(encode_frame(Frame(vehicle_id=2, camera_id=0, stamp_us=123_456, image=img,
                                      K=K, roll_rad=0.01, pitch_rad=-0.02, yaw_rad=1.5,
                                      mount_pitch_deg=90.0, sequence=7)))
    return out


# ---------------------------------------------------------------------------- checks
def _encode_message(msg: Any) -> bytes:
    if isinstance(msg, (SwapBid, SwapPropose, SlotClaim)):
        return coord.encode(msg)
    data: bytes = msg.encode()
    return data


def _same(a: Any, b: Any) -> bool:
    """Equal values, NaN equal to NaN (a report's unknown local error is NaN)."""
    if isinstance(a, FeatureFrame):
        return isinstance(b, FeatureFrame) and a.same_as(b)
    if isinstance(a, DeltaFrame):
        return isinstance(b, DeltaFrame) and a.same_as(b)
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(
            _same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return isinstance(b, (tuple, list)) and len(a) == len(b) and all(
            _same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(
            _same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b) and type(a) is type(b)


def check_message(decoder: Callable[[Any], Any]) -> Callable[[Any, bytes], None]:
    """Accepted envelope messages re-encode (their encoder must not refuse what the decoder
    accepted) to bytes that decode to the same value, and re-encoding is then stable."""

    def check(msg: Any, _data: bytes) -> None:
        again = _encode_message(msg)
        back = decoder(again)
        if not _same(back, msg):
            raise AssertionError(f"{type(msg).__name__}: decode(encode(m)) != m")
        if _encode_message(back) != again:
            raise AssertionError(f"{type(msg).__name__}: re-encoding is not stable")
        if isinstance(msg, FeatureFrame):
            if msg.keypoints_q.shape != (msg.n, 2) or msg.descriptors.shape[0] != msg.n:
                raise AssertionError("FeatureFrame: inconsistent shapes")
            if not math.isfinite(msg.altitude_m):
                raise AssertionError("FeatureFrame: non-finite altitude accepted")
        if isinstance(msg, DeltaFrame):
            if msg.residuals_q4.shape != (msg.n_tracked, 2) or \
                    msg.new_descriptors.shape != (msg.n_new, msg.dim):
                raise AssertionError("DeltaFrame: inconsistent shapes")

    return check


def check_camera_frame(frame: Frame, _data: bytes) -> None:
    """An accepted frame has an image of its stated size and round-trips exactly."""
    if frame.image.dtype != np.uint8 or frame.image.ndim not in (2, 3):
        raise AssertionError("Frame: image is not uint8 (H, W[, 3])")
    if not np.isfinite(frame.K).all() or frame.K[0, 0] <= 0:
        raise AssertionError("Frame: bad intrinsics accepted")
    back = decode_frame(encode_frame(frame))
    if not (np.array_equal(back.image, frame.image) and np.array_equal(back.K, frame.K)
            and (back.vehicle_id, back.stamp_us, back.sequence, back.yaw_rad)
            == (frame.vehicle_id, frame.stamp_us, frame.sequence, frame.yaw_rad)):
        raise AssertionError("Frame: round trip differs")


def check_clock(value: tuple[int, float, float], _data: bytes) -> None:
    """An accepted clock is finite and round-trips exactly."""
    t_us, rtf, speed = value
    if t_us < 0 or not (math.isfinite(rtf) and math.isfinite(speed)):
        raise AssertionError("clock: out-of-range value accepted")
    if decode_clock(encode_clock(t_us, rtf, speed)) != value:
        raise AssertionError("clock: round trip differs")


def _vehicle_clock_1(data: bytes) -> tuple[int, float, float]:
    """Vehicle 1's clock from a clock message (the fuzz target's one-argument form)."""
    return decode_vehicle_clock(data, 1)


def check_vehicle_clock(value: tuple[int, float, float], data: bytes) -> None:
    """An accepted vehicle clock is sim time plus vehicle 1's clock error."""
    t_us, rtf, speed = decode_clock(data)
    if value[1:] != (rtf, speed) or abs(value[0] - t_us) > 10**12:
        raise AssertionError("vehicle clock: inconsistent with the sim clock")


def check_gains(design: GainDesign, _data: bytes) -> None:
    """An accepted gains file is finite, shaped as declared, and round-trips exactly."""
    n, d = design.shape.shape
    if design.A.shape != (d * n, d * n) or not np.isfinite(design.A).all():
        raise AssertionError("gains: A has the wrong shape or non-finite entries")
    back = loads_gains(dumps_gains(design))
    if not (np.array_equal(back.A, design.A) and back.edges == design.edges
            and np.array_equal(back.shape, design.shape)):
        raise AssertionError("gains: round trip differs")


# ---------------------------------------------------------------------------- targets
@dataclass(frozen=True)
class FuzzTarget:
    """One decoder under fuzz: ``decode`` (bytes -> value, raising ``error`` on bad input),
    its valid ``seeds`` and the ``check`` applied to every accepted value."""

    name: str
    decode: Callable[[Any], Any]
    seeds: Sequence[bytes]
    check: Callable[[Any, bytes], None]
    error: type[Exception] = DecodeError


@dataclass
class FuzzResult:
    """Outcome of :func:`run_target`. ``escaped``/``inconsistent``: first examples
    (``repr`` of the exception and the payload's first bytes)."""

    name: str
    cases: int = 0
    accepted: int = 0
    reasons: Counter[str] = field(default_factory=Counter)
    escaped: list[str] = field(default_factory=list)
    n_escaped: int = 0
    inconsistent: list[str] = field(default_factory=list)
    n_inconsistent: int = 0
    cpu_s: float = 0.0

    @property
    def internal(self) -> int:
        """Rejections by the decode guard (an unanticipated exception inside the decoder)."""
        return self.reasons.get("internal", 0)

    @property
    def ok(self) -> bool:
        """No escape, no ``internal`` rejection, every accepted value consistent."""
        return self.n_escaped == 0 and self.internal == 0 and self.n_inconsistent == 0

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures."""
        return {"cases": self.cases, "accepted": self.accepted, "escaped": self.n_escaped,
                "internal": self.internal, "inconsistent": self.n_inconsistent,
                "reasons": dict(self.reasons.most_common()),
                "us_per_case": round(self.cpu_s / max(self.cases, 1) * 1e6, 2),
                "examples": (self.escaped + self.inconsistent)[:5]}


def targets() -> list[FuzzTarget]:
    """Every decoder a process runs on payloads from the network or the simulator."""
    seeds = message_seeds()
    every = [s for group in seeds.values() for s in group]
    classes: dict[str, Callable[[Any], Any]] = {
        "FeatureFrame": FeatureFrame.decode, "DeltaFrame": DeltaFrame.decode,
        "Command": Command.decode, "Ack": Ack.decode,
        "AgentReport": AgentReport.decode, "GroundStatus": GroundStatus.decode,
        "GainsReply": GainsReply.decode, "coord": coord.decode, "Steer": Steer.decode,
        "LeadVelocity": LeadVelocity.decode}
    out = [FuzzTarget("messages.decode", decode, every, check_message(decode))]
    out += [FuzzTarget(name, dec, seeds[name], check_message(dec))
            for name, dec in classes.items()]
    out.append(FuzzTarget("features.reassemble", reassemble,
                          [*delta_seeds(), *[k.encode() for k in delta_keyframes()]],
                          check_reassembled))
    out.append(FuzzTarget("camera.decode_frame", decode_frame, camera_frame_seeds(),
                          check_camera_frame))
    out.append(FuzzTarget("camera.decode_clock", decode_clock,
                          [encode_clock(123_456_789, 0.98, 1.0), encode_clock(0, 1.0, 0.5)],
                          check_clock))
    out.append(FuzzTarget("camera.decode_vehicle_clock", _vehicle_clock_1,
                          [encode_clock(123_456_789, 0.98, 1.0, [250_000, -300_000]),
                           encode_clock(5, 1.0, 0.5, [0, 1, 2, 3])], check_vehicle_clock))
    out.append(FuzzTarget("gains_file.loads_gains", loads_gains, [gains_text()], check_gains,
                          GainsFileError))
    return out


# -------------------------------------------------------------------------- mutations
_HOSTILE: tuple[Any, ...] = (
    None, True, False, 0, -1, 1, 255, 256, 65535, 65536, 2**31 - 1, 2**31, 2**32, 2**63 - 1,
    -(2**63), 2**64 - 1, 0.0, -0.0, 1e308, -1e308, 5e-324, math.nan, math.inf, -math.inf,
    "", "x", "takeoff", "é" * 40, b"", b"\x00" * 7, b"\xff" * 300, [], [1],
    [[[[[[[[[[]]]]]]]]]], {}, {"a": 1}, {1: 2}, list(range(300)),
)


def _hostile(rng: random.Random) -> Any:
    k = rng.randrange(0, len(_HOSTILE) + 3)
    if k < len(_HOSTILE):
        return _HOSTILE[k]
    if k == len(_HOSTILE):
        return rng.randrange(-(2**62), 2**62)
    if k == len(_HOSTILE) + 1:
        return rng.gauss(0.0, 1.0) * 10.0 ** rng.randrange(-5, 40)
    return rng.randbytes(rng.randrange(0, 64))


def _replace_somewhere(value: Any, rng: random.Random, depth: int = 0) -> Any:
    """``value`` with one element (at any depth) replaced by a hostile value."""
    if isinstance(value, list) and value and depth < 4 and rng.random() < 0.8:
        i = rng.randrange(0, len(value))
        out = list(value)
        out[i] = _replace_somewhere(value[i], rng, depth + 1)
        if rng.random() < 0.05:
            out.append(_hostile(rng))
        elif rng.random() < 0.05:
            del out[i]
        return out
    if isinstance(value, dict) and value and depth < 4 and rng.random() < 0.8:
        keys = list(value)
        key = keys[rng.randrange(0, len(keys))]
        out_d = dict(value)
        if rng.random() < 0.1:
            out_d[_hostile(rng) if rng.random() < 0.3 else "zz"] = _hostile(rng)
        else:
            out_d[key] = _replace_somewhere(value[key], rng, depth + 1)
        return out_d
    return _hostile(rng)


_UNPACKED: dict[bytes, Any] = {}  # seed -> its msgpack (or JSON) value, unpacked once


def _unpacked(seed: bytes, loader: Callable[[bytes], Any]) -> Any:
    if seed not in _UNPACKED:
        try:
            _UNPACKED[seed] = loader(seed)
        except Exception:
            _UNPACKED[seed] = None
    return _UNPACKED[seed]


def _structured(seed: bytes, rng: random.Random) -> bytes | None:
    value = _unpacked(seed, lambda b: msgpack.unpackb(b, raw=False, strict_map_key=False))
    if value is None:
        return None
    try:
        return bytes(msgpack.packb(_replace_somewhere(value, rng), use_bin_type=True))
    except Exception:
        return None


def _structured_json(seed: bytes, rng: random.Random) -> bytes | None:
    value = _unpacked(seed, json.loads)
    if value is None:
        return None
    try:
        return json.dumps(_replace_somewhere(value, rng), allow_nan=True,
                          default=lambda b: b.hex()).encode()
    except Exception:
        return None


def mutate(seeds: Sequence[bytes], rng: random.Random) -> bytes:
    """One fuzz case from ``seeds`` (see the module docstring for the case mix)."""
    kind = rng.randrange(0, 10)
    seed = seeds[rng.randrange(0, len(seeds))]
    if kind == 0:
        if rng.random() < 0.02:  # hostile nesting depth (JSON arrays or msgpack arrays)
            opener = b"[" if seed[:1] == b"{" else bytes([0x91 + rng.randrange(0, 15)])
            return seed[:rng.randrange(0, 3)] + opener * rng.randrange(100, 200_000)
        data = rng.randbytes(rng.randrange(0, 96))
        return (seed[:rng.randrange(0, 4)] + data) if rng.random() < 0.5 else data
    if kind <= 4:
        out = (_structured_json(seed, rng) if seed[:1] == b"{" else _structured(seed, rng))
        if out is not None:
            return out
    b = bytearray(seed)
    if kind == 5 and len(seeds) > 1:
        other = seeds[rng.randrange(0, len(seeds))]
        cut = rng.randrange(0, len(b) + 1)
        return bytes(b[:cut] + other[rng.randrange(0, len(other) + 1):])
    if kind == 6:
        return bytes(b[:rng.randrange(0, len(b) + 1)])
    for _ in range(rng.randrange(1, 5)):
        if not b:
            break
        pos = rng.randrange(0, len(b))
        op = rng.randrange(0, 4)
        if op == 0:
            b[pos] = rng.randrange(0, 256)
        elif op == 1:
            b[pos] ^= 1 << rng.randrange(0, 8)
        elif op == 2:
            b.insert(pos, rng.randrange(0, 256))
        else:
            del b[pos]
    return bytes(b)


def run_target(target: FuzzTarget, cases: int, rng: random.Random,
               keep: int = 5) -> FuzzResult:
    """Run ``cases`` fuzz cases through ``target``; never raises for a decoder failure."""
    res = FuzzResult(target.name)
    t0 = time.process_time()
    for _ in range(cases):
        data = mutate(target.seeds, rng)
        res.cases += 1
        try:
            value = target.decode(data)
        except target.error as exc:
            res.reasons[getattr(exc, "reason", "rejected")] += 1
            if getattr(exc, "reason", "") == "internal" and len(res.escaped) < keep:
                res.escaped.append(f"internal: {exc} <- {data[:48]!r}")
            continue
        except Exception as exc:  # the failure this harness exists to find
            res.n_escaped += 1
            if len(res.escaped) < keep:
                res.escaped.append(f"{type(exc).__name__}: {exc} <- {data[:48]!r}")
            continue
        res.accepted += 1
        try:
            target.check(value, data)
        except Exception as exc:  # an accepted payload that is not self-consistent
            res.n_inconsistent += 1
            if len(res.inconsistent) < keep:
                res.inconsistent.append(f"{type(exc).__name__}: {exc} <- {data[:48]!r}")
    res.cpu_s = time.process_time() - t0
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=1_000_000, help="cases per decoder")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--only", default="", help="comma-separated target names")
    ap.add_argument("--json", type=str, default="")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    only = {s for s in args.only.split(",") if s}
    results = {}
    for target in targets():
        if only and target.name not in only:
            continue
        res = run_target(target, args.cases, rng)
        results[target.name] = res.summary() | {"ok": res.ok}
        print(json.dumps({target.name: results[target.name]}), flush=True)
    doc = {"bench": "fuzz", "cases_per_decoder": args.cases, "seed": args.seed,
           "all_ok": all(r["ok"] for r in results.values()), "decoders": results}
    print(json.dumps(doc))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
    return 0 if doc["all_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
