"""Camera frame and clock codecs, and the ground-truth record round trip."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from protocol.camera import Frame, decode_clock, decode_frame, encode_clock, encode_frame
from protocol.errors import DecodeError
from protocol.mission import CameraConfig
from sim_bridge.truth import TruthRecorder, read_truth


def _frame(**kw) -> Frame:
    rng = np.random.default_rng(0)
    base = dict(vehicle_id=2, camera_id=0, stamp_us=1_500_000,
                image=rng.integers(0, 256, (240, 320), dtype=np.uint8),
                K=CameraConfig().intrinsics(), roll_rad=0.01, pitch_rad=-0.02, yaw_rad=1.5,
                mount_pitch_deg=90.0, sequence=3)
    base.update(kw)
    return Frame(**base)


def test_frame_round_trip() -> None:
    f = _frame()
    g = decode_frame(encode_frame(f))
    assert np.array_equal(g.image, f.image) and g.image.dtype == np.uint8
    assert np.allclose(g.K, f.K)
    assert (g.vehicle_id, g.camera_id, g.stamp_us, g.sequence) == (2, 0, 1_500_000, 3)
    assert (g.roll_rad, g.pitch_rad, g.yaw_rad, g.mount_pitch_deg) == (0.01, -0.02, 1.5, 90.0)
    colour = _frame(image=np.zeros((4, 5, 3), np.uint8))
    assert decode_frame(encode_frame(colour)).image.shape == (4, 5, 3)
    with pytest.raises(ValueError):
        encode_frame(_frame(image=np.zeros((4, 5), np.float32)))


def _tampered(**changes) -> bytes:
    d = msgpack.unpackb(encode_frame(_frame()), raw=False)
    d.update(changes)
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize("data,reason", [
    (b"\x00garbage", "msgpack"),
    (msgpack.packb([1, 2, 3]), "schema"),
    (_tampered(v=2), "version"),
    (_tampered(w=321), "schema"),  # size does not match the bytes
    (_tampered(h=0), "schema"),
    (_tampered(ch=2), "schema"),
    (_tampered(vid=True), "schema"),
    (_tampered(K=[float("nan")] * 9), "nan"),
    (_tampered(K=[0.0] * 9), "schema"),
    (_tampered(att=[0.0, 0.0]), "schema"),
    (_tampered(mount=float("inf")), "schema"),
    (_tampered(img="text"), "schema"),
    (b"\x00" * (3 * 4096 * 4096 + 5000), "oversized"),
])
def test_bad_frames_are_refused(data: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as exc:
        decode_frame(data)
    assert exc.value.reason == reason


def test_clock_round_trip_and_refusal() -> None:
    assert decode_clock(encode_clock(2_000_000, 0.98, 1.0)) == (2_000_000, 0.98, 1.0)
    with pytest.raises(DecodeError):
        decode_clock(msgpack.packb({"v": 1, "t_us": -5, "rtf": 1.0, "speed": 1.0}))
    with pytest.raises(DecodeError):
        decode_clock(msgpack.packb({"v": 1, "t_us": 5, "rtf": float("nan"), "speed": 1.0}))


def test_truth_record_round_trip(tmp_path) -> None:
    path = tmp_path / "run" / "truth.jsonl"
    rec = TruthRecorder(path, {"mission": "t", "n": 2})
    rng = np.random.default_rng(1)
    pos = rng.normal(size=(5, 2, 3))
    for k in range(5):
        rec.state(0.1 * k, pos[k], pos[k] * 2, pos[k] * 0.1, np.abs(pos[k, :, 2]),
                  [True, False], [True, True], ["HOLD", "OFFBOARD"])
        if k == 2:
            rec.event(0.2, "vehicle_collision", vehicles=[0, 1], distance_m=0.4)
    rec.close()
    with path.open("a") as f:  # a record cut mid-line (kill -9) still loads
        f.write('{"type": "state", "t": 9.9, "pos_e')
    tr = read_truth(path)
    assert tr.meta["mission"] == "t"
    assert tr.pos_enu.shape == (5, 2, 3) and np.allclose(tr.pos_enu, pos, atol=1e-4)
    assert np.allclose(tr.vel_enu, 2 * pos, atol=1e-4)
    assert np.allclose(tr.t, [0, 0.1, 0.2, 0.3, 0.4])
    assert tr.armed.tolist() == [[True, False]] * 5
    assert tr.mode[0] == ["HOLD", "OFFBOARD"]
    assert tr.events_of("vehicle_collision")[0]["vehicles"] == [0, 1]
    assert all(json.loads(line) for line in path.read_text().splitlines()[:-1])
