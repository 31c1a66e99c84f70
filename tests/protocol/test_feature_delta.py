"""The keyframe + tracked-delta wire form (protocol.feature_delta): round trip, the
reconstruction a receiver makes, and the strict decoder rejecting inconsistent tracks.
(The fuzzing of both decoders is in test_fuzz.py: targets ``DeltaFrame`` and
``features.reassemble``.)"""

from __future__ import annotations

import dataclasses
from typing import Any

import msgpack
import numpy as np
import pytest

from bench.fuzz import delta_frame, delta_keyframes
from protocol.errors import DecodeError
from protocol.feature_delta import (
    DeltaFrame,
    FeatureReassembler,
    apply_delta,
    pack_rice,
    unpack_rice,
    unzigzag,
    zigzag,
)
from protocol.feature_frame import FeatureFrame
from protocol.messages import decode


def _fields(data: bytes) -> list[Any]:
    return list(msgpack.unpackb(data, raw=False))


def _pack(fields: list[Any]) -> bytes:
    return bytes(msgpack.packb(fields, use_bin_type=True, use_single_float=True))


def _reason(fn: Any, *args: Any) -> str:
    with pytest.raises(DecodeError) as exc:
        fn(*args)
    return exc.value.reason


KF = delta_keyframes()[0]


def test_rice_and_zigzag_round_trip_and_are_strict() -> None:
    rng = np.random.default_rng(1)
    r = rng.integers(-40, 40, 301)
    assert np.array_equal(unzigzag(zigzag(r)), r)
    for k in (0, 1, 3, 7):
        u = zigzag(r)
        data = pack_rice(u, k)
        assert np.array_equal(unpack_rice(data, len(u), k), u)
        with pytest.raises(ValueError):
            unpack_rice(data + b"\x00", len(u), k)  # not minimal
        with pytest.raises(ValueError):
            unpack_rice(data, len(u) + 8, k)  # more codes than the padding can hold
    with pytest.raises(ValueError):
        unpack_rice(b"\xff\xff", 1, 0)  # unterminated


def test_round_trip_and_reconstruction() -> None:
    """A delta decodes to itself; the receiver's frame holds every tracked feature at its
    current position (1/4 px, as a full frame sends it) with the keyframe's descriptor,
    then the new features; the matcher's input is an ordinary feature frame."""
    rng = np.random.default_rng(5)
    idx = rng.choice(KF.n, 35, replace=False)
    H = np.array([[0.98, 0.01, 4.0], [-0.01, 1.02, -3.0], [3e-5, 1e-5, 1.0]])
    p = KF.keypoints_px()[idx]
    w = H[2, 0] * p[:, 0] + H[2, 1] * p[:, 1] + 1.0
    cur = np.column_stack([(H[0, 0] * p[:, 0] + H[0, 1] * p[:, 1] + H[0, 2]) / w,
                           (H[1, 0] * p[:, 0] + H[1, 1] * p[:, 1] + H[1, 2]) / w])
    cur = np.clip(cur + rng.normal(0, 0.5, cur.shape), 0, [320, 240])
    new_px = np.column_stack([rng.uniform(0, 320, 12), rng.uniform(0, 240, 12)])
    new_d = rng.integers(-4, 4, (12, 8)).astype(np.int8)
    d = DeltaFrame.from_tracks(KF, sequence=KF.sequence + 1, stamp_us=KF.stamp_us + 500_000,
                               previous_sequence=KF.sequence, altitude_m=21.0, roll_rad=0.01,
                               pitch_rad=-0.02, motion=H, track_index=idx, track_px=cur,
                               new_px=new_px, new_descriptors=new_d)
    data = d.encode()
    back = DeltaFrame.decode(data)
    assert back.same_as(d) and back.encode() == data
    assert isinstance(decode(data), DeltaFrame)  # the dispatching decoder knows it
    fr = apply_delta(KF, back)
    assert fr.n == 35 + 12 and fr.keyframe_id == 0
    order = np.argsort(idx)
    assert np.array_equal(fr.keypoints_px()[:35], np.rint(cur[order] * 4) / 4)
    assert np.array_equal(fr.descriptors[:35], KF.descriptors[np.sort(idx)])
    assert (fr.stamp_us, fr.sequence, fr.altitude_m) == (d.stamp_us, d.sequence, 21.0)
    assert fr.intrinsics == KF.intrinsics and fr.mount_pitch_deg == KF.mount_pitch_deg
    assert FeatureFrame.decode(fr.encode()).same_as(fr)
    # new features sorted by y on the wire; as a set, exactly those sent
    got = {tuple(r) for r in np.column_stack([fr.keypoints_px()[35:], fr.descriptors[35:]])}
    want = {tuple(r) for r in np.column_stack([np.rint(new_px * 4) / 4, new_d])}
    assert got == want
    # tracks are far cheaper than full features: the same 47 features as a full frame
    full = dataclasses.replace(fr, keypoints_q=fr.keypoints_q[np.argsort(fr.keypoints_q[:, 1],
                                                                        kind="stable")],
                               delta_y=True)
    assert len(data) < 0.75 * len(full.encode())


def test_reassembler_keyframes_loss_and_gaps() -> None:
    """Deltas of a known keyframe are rebuilt; a delta whose keyframe never came (or is no
    longer kept) is the reject ``no_keyframe``; a missed frame on the chain is counted."""
    a, b = delta_keyframes()
    r = FeatureReassembler(keep=1, sender=3)
    d_a = delta_frame(a, 1, 40, 10).encode()
    assert _reason(r.accept, d_a) == "no_keyframe"
    assert r.accept(a.encode()).same_as(a)
    assert r.accept(d_a).n == 50
    assert r.stats.missed == 1  # the delta says a frame came between it and the keyframe
    r.accept(b.encode())  # keep=1: keyframe 4 is gone
    assert _reason(r.accept, d_a) == "no_keyframe"
    assert r.accept(delta_frame(b, 4, 25, 5).encode()).n == 30
    assert r.stats.no_keyframe == 2 and r.stats.deltas == 2 and r.stats.keyframes == 2
    other = dataclasses.replace(a, sender=4)
    assert _reason(r.accept, other.encode()) == "sender"


def _bad_bitmap(fields: list[Any], n_kf: int, bits: np.ndarray) -> list[Any]:
    out = list(fields)
    out[14] = n_kf
    out[15] = np.packbits(bits.astype(np.uint8)).tobytes()
    return out


def test_decoder_rejects_inconsistent_tracks() -> None:
    """Every way a delta's tracks can disagree with themselves or with the keyframe is the
    one decode error, with its reason."""
    d = delta_frame(KF, 1, 40, 10)
    good = d.encode()
    f = _fields(good)
    # [type, version, sender, seq, stamp, cam, kf id, prev, [w, h], [kind, basis, dim],
    #  alt, roll, pitch, motion, n_kf, bitmap, k, residuals, n_new, new kp, new desc]
    assert f[0] == 7 and f[14] == KF.n
    # a track bit past the keyframe's features (the bitmap's padding)
    bits = np.zeros(64, bool)
    bits[:60] = d.tracked
    bits[62] = True
    assert _reason(DeltaFrame.decode, _pack(_bad_bitmap(f, 60, bits))) == "inconsistent"
    # more tracks than the residual stream holds (a few more at k = 0 would fit in its
    # padding bits as zero residuals: a different valid delta, as any flipped bit may be)
    more = d.tracked.copy()
    more[np.flatnonzero(~more)[:8]] = True
    assert _reason(DeltaFrame.decode, _pack(_bad_bitmap(f, 60, more))) == "inconsistent"
    # a bitmap of the wrong length for its count
    g = list(f)
    g[15] = g[15] + b"\x00"
    assert _reason(DeltaFrame.decode, _pack(g)) == "inconsistent"
    # the delta counts another number of keyframe features than the keyframe has
    short = _bad_bitmap(f, 59, d.tracked[:59]) if not d.tracked[59] else \
        _bad_bitmap(f, 61, np.r_[d.tracked, False])
    dec = DeltaFrame.decode(_pack(short))
    assert _reason(apply_delta, KF, dec) == "keyframe"
    # keyframe id, sender, camera, image size, descriptor spec, age
    for i, v in ((6, 5), (2, 4), (5, 1), (8, [330, 240]), (9, [5, 1, 8]), (3, KF.sequence)):
        g = list(f)
        g[i] = v
        dec = DeltaFrame.decode(_pack(g))
        assert _reason(apply_delta, KF, dec) == "keyframe", i
    # a homography that sends a track out of the image, or is not finite / bounded
    g = list(f)
    g[13] = np.array([1, 0, 300, 0, 1, 0, 0, 0], "<f4").tobytes()
    assert _reason(apply_delta, KF, DeltaFrame.decode(_pack(g))) == "inconsistent"
    g[13] = np.array([1, 0, np.nan, 0, 1, 0, 0, 0], "<f4").tobytes()
    assert _reason(DeltaFrame.decode, _pack(g)) == "nan"
    g[13] = np.array([1, 0, 0, 0, 1, 0, 0.5, 0], "<f4").tobytes()
    assert _reason(DeltaFrame.decode, _pack(g)) == "range"
    g[13] = g[13][:28]
    assert _reason(DeltaFrame.decode, _pack(g)) == "inconsistent"
    # residual stream not minimal, or of another Rice parameter
    g = list(f)
    g[17] = g[17] + b"\x00"
    assert _reason(DeltaFrame.decode, _pack(g)) == "inconsistent"
    g = list(f)
    g[16] = (g[16] + 1) % 16
    assert _reason(DeltaFrame.decode, _pack(g)) in ("inconsistent", "range")
    # new keypoints not in ascending y is not representable; a wrong count is caught
    g = list(f)
    g[18] = g[18] + 1
    assert _reason(DeltaFrame.decode, _pack(g)) == "inconsistent"
    # version and field count
    g = list(f)
    g[1] = 2
    assert _reason(DeltaFrame.decode, _pack(g)) == "version"
    assert _reason(DeltaFrame.decode, _pack(f[:-1])) == "schema"
    assert DeltaFrame.decode(_pack(f)).same_as(d)  # the unmodified fields are accepted


def test_sender_side_refuses_what_the_decoder_would_reject() -> None:
    rng = np.random.default_rng(2)
    args: dict[str, Any] = dict(
        sequence=KF.sequence + 1, stamp_us=KF.stamp_us + 1, previous_sequence=0,
        altitude_m=20.0, roll_rad=0.0, pitch_rad=0.0, motion=np.eye(3),
        new_px=np.zeros((0, 2)), new_descriptors=np.zeros((0, 8), np.int8))
    with pytest.raises(ValueError, match="distinct"):
        DeltaFrame.from_tracks(KF, track_index=np.array([3, 3]),
                               track_px=rng.uniform(0, 200, (2, 2)), **args)
    with pytest.raises(ValueError, match="distinct"):
        DeltaFrame.from_tracks(KF, track_index=np.array([KF.n]),
                               track_px=rng.uniform(0, 200, (1, 2)), **args)
    with pytest.raises(ValueError, match="keyframe"):
        DeltaFrame.from_tracks(dataclasses.replace(KF, keyframe_id=0),
                               track_index=np.array([1]), track_px=np.ones((1, 2)), **args)
    with pytest.raises(ValueError, match="motion"):
        DeltaFrame.from_tracks(KF, track_index=np.array([1]), track_px=np.ones((1, 2)),
                               **{**args, "motion": np.full(8, np.inf)})
