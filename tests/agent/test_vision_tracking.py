"""The sender's keyframes and tracked deltas (agent.vision.tracking) on rendered frames of a
hovering vehicle: deltas are rebuilt by the receiver into the frame's own detections at a
fraction of the bytes, keyframes recur, and a keyframe the link did not send is replaced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.vision.features import extract, extractor_for, load_basis, make_feature_frame
from agent.vision.tracking import DeltaEncoder, DeltaOptions, FrameMeta
from protocol.errors import DecodeError
from protocol.feature_delta import DeltaFrame, FeatureReassembler
from protocol.feature_frame import FeatureFrame
from sim_bridge.render import camera_pose_from_vehicle, create_renderer
from sim_bridge.world import World

K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def hover_frames() -> list[tuple[np.ndarray, float, float]]:
    """Six downward views at 20 m of a vehicle hovering with 1 deg of attitude wobble and
    drifting 0.2 m per frame: (image, roll, pitch)."""
    world = World(2001)
    renderer = create_renderer(world, "auto")
    rng = np.random.default_rng(3)
    out = []
    try:
        for k in range(6):
            xy = np.array([40.0 + 0.2 * k, 55.0])
            p = np.array([*xy, float(world.ground_height(*xy)) + 20.0])
            roll, pitch = rng.normal(0.0, math.radians(1.0), 2)
            c, R = camera_pose_from_vehicle(p, roll, pitch, 0.7, 90.0)
            out.append((renderer.render(c, R, K, 320, 240), float(roll), float(pitch)))
    finally:
        renderer.close()
    return out


def _meta(seq: int, roll: float, pitch: float) -> FrameMeta:
    return FrameMeta(sender=2, sequence=seq, stamp_us=500_000 * seq, K=K, mount_pitch_deg=90.0,
                     altitude_m=20.0, roll_rad=roll, pitch_rad=pitch)


def test_deltas_rebuild_the_frames_own_detections_in_fewer_bytes(hover_frames) -> None:
    basis = load_basis()
    enc = DeltaEncoder(basis, DeltaOptions(keyframe_every=4))
    rx = FeatureReassembler(sender=2)
    opts = extractor_for(90.0, 500)
    kinds, sizes, full_sizes = [], [], []
    for k, (img, roll, pitch) in enumerate(hover_frames, start=1):
        fs = extract(img, opts)
        out = enc.encode(fs, basis.project(fs.descriptors), 225, _meta(k, roll, pitch),
                         previous_sequence=k - 1)
        assert out is not None
        data = out.message.encode()
        frame = rx.accept(data)
        kinds.append("key" if out.is_keyframe else "delta")
        sizes.append(len(data))
        full = make_feature_frame(fs, 225, sender=2, sequence=k, stamp_us=500_000 * k, K=K,
                                  mount_pitch_deg=90.0, altitude_m=20.0, roll_rad=roll,
                                  pitch_rad=pitch, basis=basis)
        full_sizes.append(len(full.encode()))
        assert frame.n == (out.tracks + out.new) and frame.stamp_us == 500_000 * k
        if not out.is_keyframe:
            # every track lands on one of this frame's detections (1/4 px rounding)
            kp = frame.keypoints_px()[:out.tracks]
            d = np.sqrt(((kp[:, None, :] - fs.keypoints[None, :, :]) ** 2).sum(2)).min(1)
            assert d.max() <= 0.36
            assert out.tracks >= 0.5 * enc.keyframe.n  # type: ignore[union-attr]
    # a keyframe, three deltas, the next keyframe after keyframe_every frames, a delta
    assert kinds == ["key", "delta", "delta", "delta", "key", "delta"]
    assert rx.stats.deltas == 4 and rx.stats.missed == 0
    for s, f, kind in zip(sizes, full_sizes, kinds, strict=True):
        assert s < 0.75 * f if kind == "delta" else s <= f + 8


def test_a_keyframe_the_link_did_not_send_is_replaced(hover_frames) -> None:
    basis = load_basis()
    enc = DeltaEncoder(basis)
    opts = extractor_for(90.0, 500)
    sets = [extract(img, opts) for img, _, _ in hover_frames[:4]]
    first = enc.encode(sets[0], basis.project(sets[0].descriptors), 225, _meta(1, 0, 0))
    assert first is not None and first.is_keyframe
    # the link sent it: a delta follows
    second = enc.encode(sets[1], basis.project(sets[1].descriptors), 225, _meta(2, 0, 0),
                        sent_keyframe_id=first.keyframe_id)
    assert second is not None and isinstance(second.message, DeltaFrame)
    # the budget refused the keyframe: no delta may reference it
    third = enc.encode(sets[2], basis.project(sets[2].descriptors), 225, _meta(3, 0, 0),
                       sent_keyframe_id=first.keyframe_id - 1)
    assert third is not None and isinstance(third.message, FeatureFrame)
    assert third.keyframe_id != first.keyframe_id
    # a keyframe is due but none fits now: nothing, and the next frame tries again
    assert enc.encode(sets[3], basis.project(sets[3].descriptors), 225, _meta(4, 0, 0),
                      sent_keyframe_id=first.keyframe_id, keyframe_n=0) is None
    # a receiver that missed the keyframe drops the delta (counted), never crashes
    rx = FeatureReassembler(sender=2)
    with pytest.raises(DecodeError) as exc:
        rx.accept(second.message.encode())
    assert exc.value.reason == "no_keyframe" and rx.stats.no_keyframe == 1


def test_deltas_fit_their_byte_cap(hover_frames) -> None:
    """A delta is filled to its byte cap: the new features are cut (in their sending order),
    the tracks kept; a cap the tracks alone exceed makes no delta."""
    basis = load_basis()
    opts = extractor_for(90.0, 500)
    sets = [extract(img, opts) for img, _, _ in hover_frames[:3]]
    free, capped, tiny = (DeltaEncoder(basis, first_id=7) for _ in range(3))
    for enc in (free, capped, tiny):
        assert enc.encode(sets[0], basis.project(sets[0].descriptors), 300,
                          _meta(1, 0, 0)) is not None
    a = free.encode(sets[1], basis.project(sets[1].descriptors), 300, _meta(2, 0, 0))
    assert a is not None and not a.is_keyframe and a.new > 20
    full_len = len(a.message.encode())
    cap = full_len - 60
    b = capped.encode(sets[1], basis.project(sets[1].descriptors), 300, _meta(2, 0, 0),
                      delta_bytes=cap)
    assert b is not None and not b.is_keyframe
    assert len(b.message.encode()) <= cap
    assert b.tracks == a.tracks and a.new - 20 < b.new < a.new
    # new features are a prefix of the uncapped delta's (the sending order)
    assert isinstance(a.message, DeltaFrame) and isinstance(b.message, DeltaFrame)
    na = {tuple(p) for p in a.message.new_keypoints_q.tolist()}
    assert {tuple(p) for p in b.message.new_keypoints_q.tolist()} <= na
    # the tracks alone exceed the cap: no delta, and no keyframe fits either
    assert tiny.encode(sets[1], basis.project(sets[1].descriptors), 300, _meta(2, 0, 0),
                       delta_bytes=60, keyframe_n=0) is None
