"""Codec round trips, strict rejects and fuzzing of every decoder (>= 10^5 cases), and the
type-code registry: every code dispatched, no two message classes on one code."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from bench.fuzz import agent_report, delta_frame, delta_keyframes, feature_frame
from protocol import coord
from protocol.coord import SlotClaim, SwapBid, SwapPropose
from protocol.envelope import WIRE_VERSION, MessageType, pack_message, peek_type
from protocol.errors import DecodeError, RejectCounter
from protocol.feature_delta import DeltaFrame
from protocol.feature_frame import (
    FeatureFrame,
    feature_bits,
    pack_bits,
    pack_keypoints_rice,
    rice_keypoint_bits_max,
    unpack_bits,
    unpack_keypoints_rice,
)
from protocol.messages import (
    COMMANDS,
    GROUND_SENDER,
    MAX_GAINS_BYTES,
    MESSAGE_TYPES,
    YAW_UNKNOWN_MRAD,
    Ack,
    AgentPhase,
    AgentReport,
    Command,
    CommandName,
    GainsReply,
    GroundStatus,
    LeadVelocity,
    MissionPhase,
    Steer,
    decode,
    decode_counted,
)


def make_frame(n: int = 50, seed: int = 0, kind: str = "rootsift_pca_i8",
               packed_keypoints: bool = False, delta_y: bool = False) -> FeatureFrame:
    return feature_frame(n, seed, kind, packed=packed_keypoints, delta_y=delta_y)


def make_report(**kw: Any) -> AgentReport:
    """An agent report with float32-exact values (so it round-trips with ``==``)."""
    return agent_report(**kw)


def make_ground_status(**kw: Any) -> GroundStatus:
    base: dict[str, Any] = dict(epoch=1_700_000_000, sequence=9, stamp_us=5_000_000,
                                phase=MissionPhase.FORMATION.value, gains_version=2,
                                active=(0, 1, 2))
    base.update(kw)
    return GroundStatus(**base)


def make_gains_reply(**kw: Any) -> GainsReply:
    base: dict[str, Any] = dict(vehicle_id=1, gains_version=2, active=(0, 1, 2),
                                gains=b'{"format":"swarmsight-gains"}' + bytes(range(256)))
    base.update(kw)
    return GainsReply(**base)


#: one valid message of every type code, with the class :func:`decode` must return
SAMPLES: dict[int, tuple[Any, type]] = {
    MessageType.FEATURES: (make_frame(3), FeatureFrame),
    MessageType.FEATURE_DELTA: (delta_frame(delta_keyframes()[0], 1, 20, 5), DeltaFrame),
    MessageType.COMMAND: (Command(GROUND_SENDER, 3, 123, "takeoff", -1, {"altitude_m": 20.0}),
                          Command),
    MessageType.ACK: (Ack(1, 4, 124, 3, True, ""), Ack),
    MessageType.SWAP_BID: (SwapBid(sender=3, round=1, epoch=0, slot=3,
                                   entries=((1, 0.5, 2.0), (4, -0.25, 8.0))), SwapBid),
    MessageType.SWAP_PROPOSE: (SwapPropose(sender=3, round=1, epoch=0, partner=4, dv=-0.5),
                               SwapPropose),
    MessageType.SLOT_CLAIM: (SlotClaim(sender=3, epoch=1, slot=4), SlotClaim),
    MessageType.AGENT_REPORT: (make_report(), AgentReport),
    MessageType.GROUND_STATUS: (make_ground_status(), GroundStatus),
    MessageType.GAINS_REPLY: (make_gains_reply(), GainsReply),
    MessageType.STEER: (Steer(GROUND_SENDER, 7, 99, 0, 1.25, -0.5, 6.0, 1.0), Steer),
    MessageType.LEAD_VELOCITY: (LeadVelocity(2, 8, 100, 1.0, 0.25, -3.0, 1), LeadVelocity),
}


def _encode(msg: Any) -> bytes:
    return coord.encode(msg) if isinstance(msg, (SwapBid, SwapPropose, SlotClaim)) \
        else msg.encode()


#: every decoder a receiver may run on a payload
DECODERS: tuple[Callable[[Any], Any], ...] = (
    decode, FeatureFrame.decode, DeltaFrame.decode, Command.decode, Ack.decode,
    AgentReport.decode, GroundStatus.decode, GainsReply.decode, coord.decode)


def valid_messages() -> list[bytes]:
    return [
        make_frame(50).encode(), make_frame(0).encode(), make_frame(20, 1, "orb").encode(),
        make_frame(10, 2, "sift_u8").encode(), make_frame(90, 3, "rootsift_pca_i4").encode(),
        make_frame(60, 4, "rootsift_pca_b3", packed_keypoints=True).encode(),
        make_frame(7, 5, "rootsift_pca_i4", packed_keypoints=True).encode(),
        make_frame(225, 6, "rootsift_pca_b3", packed_keypoints=True, delta_y=True).encode(),
        make_frame(3, 7, "rootsift_pca_b3", packed_keypoints=True, delta_y=True).encode(),
        Command(0xFFFF, 3, 123, "takeoff", -1, {"altitude_m": 20.0}).encode(),
        Ack(1, 4, 124, 3, True, "").encode(),
        make_report().encode(), make_report(local_error=math.nan, neighbours=()).encode(),
        make_ground_status().encode(), make_gains_reply().encode(),
        *(coord.encode(m) for m, _ in (SAMPLES[MessageType.SWAP_BID],
                                       SAMPLES[MessageType.SWAP_PROPOSE],
                                       SAMPLES[MessageType.SLOT_CLAIM])),
    ]


@pytest.mark.parametrize("coding", ["u16", "packed", "delta_y"])
@pytest.mark.parametrize("kind", ["rootsift_pca_i8", "orb", "sift_u8", "rootsift_pca_i4",
                                  "rootsift_pca_b3"])
def test_feature_frame_round_trip(kind: str, coding: str) -> None:
    f = make_frame(60, 5, kind, packed_keypoints=coding != "u16", delta_y=coding == "delta_y")
    data = f.encode()
    g = FeatureFrame.decode(data)
    assert g.same_as(f) and isinstance(decode(data), FeatureFrame)
    assert g.packed_keypoints == (coding != "u16") and g.delta_y == (coding == "delta_y")
    assert np.allclose(g.keypoints_px(), f.keypoints_q / 8.0)
    assert g.K()[0, 0] == 160.0


def test_feature_frame_size_is_tight() -> None:
    small, big = len(make_frame(0).encode()), len(make_frame(50).encode())
    assert small < 80  # header: ids, time, K, size, attitude, altitude, descriptor spec
    assert big - small == 50 * 36 + 1  # 4 B keypoint + 32 B descriptor; 1 B length growth


def test_four_bit_frame_is_twelve_bytes_per_feature() -> None:
    small = len(make_frame(0, kind="rootsift_pca_i4").encode())
    big = len(make_frame(90, kind="rootsift_pca_i4").encode())
    assert big - small == 90 * 12 + 2 and big <= 1160  # +2: both blobs need bin16 lengths
    bad = _mutate_fields(make_frame(10, kind="rootsift_pca_i4").encode(), 12, [4, 0xBEEF, 15])
    with pytest.raises(DecodeError) as info:
        FeatureFrame.decode(bad)
    assert info.value.reason == "inconsistent"  # odd dimension cannot be nibble-packed


def test_three_bit_packed_frame_is_45_bits_per_feature() -> None:
    """Default wire form: 8 dims x 3 bits + 11 + 10 bit 1/4-px keypoints at 320x240."""
    assert feature_bits("rootsift_pca_b3", 8, 320, 240, True) == 45
    small = len(make_frame(0, kind="rootsift_pca_b3", packed_keypoints=True).encode())
    big = make_frame(195, kind="rootsift_pca_b3", packed_keypoints=True)
    data = big.encode()
    # +3: both blobs need bin16 lengths, the count a uint8 prefix
    assert len(data) - small == math.ceil(195 * 21 / 8) + 195 * 3 + 3
    back = FeatureFrame.decode(data)
    assert np.array_equal(back.keypoints_q, big.keypoints_q)
    assert back.descriptors.min() >= -4 and back.descriptors.max() <= 3
    # the image corner (x = width, y = height) is representable
    edge = FeatureFrame(**{**big.__dict__, "keypoints_q": np.array([[2560, 1920]], np.uint16),
                           "descriptors": big.descriptors[:1]})
    assert FeatureFrame.decode(edge.encode()).same_as(edge)


def test_packed_forms_reject_bad_blobs_and_encoders_refuse_bad_values() -> None:
    f = make_frame(20, kind="rootsift_pca_b3", packed_keypoints=True)
    good = f.encode()
    obj = msgpack.unpackb(good, raw=False)
    for i, reason in ((15, "inconsistent"), (16, "inconsistent")):
        blob = bytearray(obj[i])
        blob[-1] |= 0x01  # a padding bit (20 x 21 and 20 x 24 bits leave 4 and 0 spare)
        if i == 16:
            blob = blob + b"\x00"  # wrong length for the descriptor blob
        bad = _mutate_fields(good, i, bytes(blob))
        with pytest.raises(DecodeError) as info:
            FeatureFrame.decode(bad)
        assert info.value.reason == reason
    with pytest.raises(DecodeError) as info:
        FeatureFrame.decode(_mutate_fields(good, 17, 4))  # unknown flag bit
    assert info.value.reason == "range"
    with pytest.raises(DecodeError) as info:  # keypoints beyond the image (all bits set)
        FeatureFrame.decode(_mutate_fields(good, 15, b"\xff" * 52 + b"\xf0"))
    assert info.value.reason == "inconsistent"
    with pytest.raises(ValueError):  # odd 1/8-px value cannot be sent at 1/4 px
        FeatureFrame(**{**f.__dict__, "keypoints_q": f.keypoints_q | 1}).encode()
    with pytest.raises(ValueError):  # 3-bit codes are in [-4, 3]
        FeatureFrame(**{**f.__dict__, "descriptors": f.descriptors * 0 + 4}).encode()
    v = np.array([[5, 0], [1023, 3]])
    assert np.array_equal(unpack_bits(pack_bits(v, (10, 2)), 2, (10, 2)), v)
    with pytest.raises(ValueError):
        pack_bits(np.array([[4]]), (2,))


@pytest.mark.parametrize("n", [1, 2, 17, 225, 960, 1024])
def test_rice_coded_keypoints_round_trip_within_the_bound(n: int) -> None:
    rng = np.random.default_rng(n)
    kq = np.column_stack([rng.integers(0, 1281, n), np.sort(rng.integers(0, 961, n))])
    if n == 2:
        kq[:] = [[1280, 960], [0, 960]]  # corner, equal y, largest first difference
    data = pack_keypoints_rice(kq, 320, 240)
    assert len(data) * 8 <= rice_keypoint_bits_max(n, 320, 240) + 7
    assert np.array_equal(unpack_keypoints_rice(data, n, 320, 240), kq)
    if n == 225:  # ~15 bits per keypoint instead of 21 (fixed width) or 32 (uint16)
        assert len(data) * 8 / n < 16.0
    with pytest.raises(ValueError):
        pack_keypoints_rice(kq[::-1] if n > 2 else kq + [0, 961], 320, 240)


def test_rice_coded_keypoints_reject_malformed_streams() -> None:
    f = make_frame(40, 8, "rootsift_pca_b3", packed_keypoints=True, delta_y=True)
    good = f.encode()
    blob = msgpack.unpackb(good, raw=False)[15]
    for bad in (blob + b"\x00", blob[:-1], b"", b"\xff" * len(blob), blob[:-1] + bytes(
            [blob[-1] | 1]) if blob[-1] & 1 == 0 else blob + b"\x80"):
        with pytest.raises(DecodeError) as info:
            FeatureFrame.decode(_mutate_fields(good, 15, bad))
        assert info.value.reason == "inconsistent"
    with pytest.raises(DecodeError) as info:  # delta_y without packed keypoints
        FeatureFrame.decode(_mutate_fields(good, 17, 2))
    assert info.value.reason == "inconsistent"
    with pytest.raises(ValueError):  # an encoder refuses unsorted keypoints
        FeatureFrame(**{**f.__dict__, "keypoints_q": f.keypoints_q[::-1].copy()}).encode()
    with pytest.raises(ValueError):
        FeatureFrame(**{**f.__dict__, "packed_keypoints": False}).encode()


def test_keypoint_quantisation_is_eighth_pixel() -> None:
    kp = np.array([[10.06, 200.94], [0.0, 239.99]])
    q = FeatureFrame.quantize_keypoints(kp)
    assert np.abs(q / 8.0 - kp).max() <= 1 / 16 + 1e-12


def test_small_messages_round_trip() -> None:
    for m in (Command(0xFFFF, 3, 123, "start", 2, {"gains_version": 2.0, "scale": 1.5}),
              Command(0xFFFF, 4, 125, "abort"),
              Ack(1, 4, 124, 3, False, "not armed")):
        back = type(m).decode(m.encode())
        assert back == m and decode(m.encode()) == m
    assert COMMANDS == tuple(c.value for c in CommandName)
    for name in COMMANDS:  # every command the ground may send goes through
        assert Command.decode(Command(GROUND_SENDER, 1, 1, name).encode()).command == name


def test_agent_report_ground_status_and_gains_reply_round_trip() -> None:
    for m in (make_report(), make_report(phase="boot", failsafes=(), neighbours=(), slot=-1),
              make_ground_status(), make_ground_status(phase="done", active=()),
              make_gains_reply(), make_gains_reply(gains=b"", active=(7,))):
        data = m.encode()
        assert type(m).decode(data) == m and decode(data) == m
    # an unknown local error travels as -1 and comes back as NaN
    back = AgentReport.decode(make_report(local_error=math.nan).encode())
    assert math.isnan(back.local_error)
    assert math.isnan(AgentReport.decode(make_report(local_error=math.inf).encode()).local_error)
    assert AgentReport.decode(make_report(local_error=5e6).encode()).local_error == 1e6
    for phase in AgentPhase:
        assert AgentReport.decode(make_report(phase=phase.value).encode()).phase == phase
    for mphase in MissionPhase:
        assert GroundStatus.decode(make_ground_status(phase=mphase.value).encode()).phase == \
            mphase
    assert len(make_report().encode()) < 200  # 1-2 Hz on every link: small
    big = make_gains_reply(gains=bytes(MAX_GAINS_BYTES))
    assert GainsReply.decode(big.encode()) == big  # the largest gains file still fits
    rec = make_report().to_record()
    assert rec["id"] == 2 and rec["nb"][1][5] == YAW_UNKNOWN_MRAD and rec["vel"] == [35, -12]


@pytest.mark.parametrize(("msg", "index", "value", "reason"), [
    (make_report(), 1, WIRE_VERSION + 1, "version"),
    (make_report(), 5, "dancing", "range"),  # unknown phase
    (make_report(), 7, float("nan"), "nan"),  # altitude
    (make_report(), 6, [f"f{k}" for k in range(17)], "schema"),  # too many failsafes
    (make_report(), 14, [[0, 1, 2, 3, 4]], "schema"),  # neighbour entry of 5 numbers
    (make_report(), 14, [[0, 1, 2, 3, 4, -4000]], "range"),  # relative yaw below -pi
    (make_report(), 14, [[0, 1, 1001, 3, 4, 5]], "range"),  # quality above 1000
    (make_report(), 18, [1, 2, 3], "schema"),  # velocity of 3 components
    (make_report(), 19, -2, "range"),  # slot below -1
    (make_report(), 11, 1, "schema"),  # stopped must be a boolean
    (make_ground_status(), 5, "dancing", "range"),
    (make_ground_status(), 7, list(range(257)), "schema"),
    (make_ground_status(), 7, [70000], "range"),
    (make_gains_reply(), 3, 0, "range"),  # gains versions start at 1
    (make_gains_reply(), 5, "not bytes", "schema"),
    (make_gains_reply(), 5, bytes(MAX_GAINS_BYTES + 1), "range"),
    (make_gains_reply(), 5, bytes(MAX_GAINS_BYTES + 8192), "oversized"),
])
def test_status_and_gains_messages_reject_with_reason(msg: Any, index: int, value: Any,
                                                      reason: str) -> None:
    with pytest.raises(DecodeError) as info:
        type(msg).decode(_mutate_fields(msg.encode(), index, value))
    assert info.value.reason == reason


def test_every_type_code_is_dispatched_and_owned_by_one_class() -> None:
    codes = [int(t) for t in MessageType]
    assert len(codes) == len(set(codes)) == len(MessageType.__members__)  # no aliases
    assert 0 not in codes and 2 not in codes  # 0 never, 2 retired: never reused
    assert set(MESSAGE_TYPES) == set(codes) == set(SAMPLES)
    owner: dict[int, type] = {}
    for cls in (FeatureFrame, DeltaFrame, Command, Ack, AgentReport, GroundStatus, GainsReply,
                Steer, LeadVelocity):
        code = int(cls.TYPE)
        assert code not in owner, f"{cls.__name__} and {owner.get(code)} share code {code}"
        owner[code] = cls
    for code, (msg, cls) in SAMPLES.items():
        data = _encode(msg)
        assert peek_type(data) == code
        assert owner.setdefault(code, cls) is cls  # coord classes take the remaining codes
        got = decode(data)
        assert type(got) is cls
        for other, (_, other_cls) in SAMPLES.items():  # no other decoder accepts it
            if other_cls in (SwapBid, SwapPropose, SlotClaim) and cls in (SwapBid, SwapPropose,
                                                                          SlotClaim):
                continue  # one coord decoder serves all three codes
            if other != code:
                with pytest.raises(DecodeError) as info:
                    MESSAGE_TYPES[other](data)
                assert info.value.reason == "wrong_type"
    assert len(set(owner.values())) == len(owner) == len(codes)
    with pytest.raises(DecodeError) as info:
        decode(pack_message(99, [1, 2]))
    assert info.value.reason == "wrong_type"


def _mutate_fields(data: bytes, i: int, value) -> bytes:
    obj = msgpack.unpackb(data, raw=False)
    obj[i] = value
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize(("index", "value", "reason"), [
    (1, WIRE_VERSION + 1, "version"),
    (0, 99, "wrong_type"),
    (9, float("nan"), "nan"),
    (9, float("inf"), "nan"),
    (9, -5000.0, "range"),  # altitude far below ground
    (8, 400.0, "range"),  # mount pitch beyond a half turn
    (4, 2**64 - 1, "range"),  # stamp beyond int64
    (2, True, "schema"),  # bool is not an int
    (15, b"\x00" * 5, "inconsistent"),  # keypoint blob shorter than 4 * n
    (14, 51, "inconsistent"),  # count disagrees with blobs
    (12, [1, 7, 31], "inconsistent"),  # dim disagrees with descriptor blob
    (12, [9, 7, 32], "range"),  # unknown descriptor kind
    (7, [320, 99999], "range"),
])
def test_feature_frame_rejects_with_reason(index: int, value, reason: str) -> None:
    bad = _mutate_fields(make_frame(50).encode(), index, value)
    with pytest.raises(DecodeError) as info:
        FeatureFrame.decode(bad)
    assert info.value.reason == reason


def test_rejects_oversized_truncated_extra_and_wrong_shape() -> None:
    good = make_frame(50).encode()
    cases = {
        "oversized": b"\x90" * 20000,
        "msgpack": good[:-1],
        "schema": pack_message(1, [1, 2, 3]),
    }
    for reason, data in cases.items():
        with pytest.raises(DecodeError) as info:
            FeatureFrame.decode(data)
        assert info.value.reason == reason
    with pytest.raises(DecodeError):
        FeatureFrame.decode(good + b"\x00")  # trailing bytes
    obj = msgpack.unpackb(good, raw=False)
    kp = np.frombuffer(obj[15], dtype="<u2").copy()
    kp[0] = 320 * 8 + 1  # keypoint beyond the image width
    obj[15] = kp.tobytes()
    with pytest.raises(DecodeError) as info:
        FeatureFrame.decode(msgpack.packb(obj, use_bin_type=True))
    assert info.value.reason == "inconsistent"
    with pytest.raises(DecodeError):
        decode("not bytes")  # type: ignore[arg-type]


def test_encoders_refuse_what_decoders_reject() -> None:
    f = make_frame(5)
    with pytest.raises(ValueError):
        FeatureFrame(**{**f.__dict__, "altitude_m": math.nan}).encode()
    with pytest.raises(ValueError):
        Command(GROUND_SENDER, 1, 1, "set_formation").encode()  # not a command any more
    with pytest.raises(ValueError):
        Command(GROUND_SENDER, 1, 1, "start", -1, {"scale": math.inf}).encode()


def _check_no_escape(data: bytes, counter: RejectCounter) -> bool:
    """Decode with every decoder; only DecodeError may come out."""
    ok = True
    for dec in DECODERS:
        try:
            dec(data)
        except DecodeError as exc:
            counter.add("fuzz", exc.reason)
        except Exception as exc:  # pragma: no cover - this is the failure being tested for
            ok = False
            print("escaped:", type(exc).__name__, exc, data[:40])
    return ok


def test_fuzz_random_bytes_and_mutated_frames() -> None:
    """>= 10^5 decodes: random bytes, and valid messages with flipped/inserted/deleted
    bytes, truncations and spliced msgpack. Nothing but DecodeError may escape, and every
    accepted frame must satisfy its own invariants."""
    rng = np.random.default_rng(1234)
    counter = RejectCounter()
    seeds = valid_messages()
    cases = 0
    escaped = 0
    accepted = 0
    for k in range(22_000):
        kind = k % 4
        if kind == 0:
            data = rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
            if k % 8 == 0:  # random bytes behind a plausible header
                data = bytes([0x90 + int(rng.integers(0, 16)), 1, 1]) + data
        else:
            base = bytearray(seeds[k % len(seeds)])
            n_mut = int(rng.integers(1, 4))
            for _ in range(n_mut):
                op = int(rng.integers(0, 4))
                pos = int(rng.integers(0, len(base)))
                if op == 0:
                    base[pos] = int(rng.integers(0, 256))
                elif op == 1:
                    base.insert(pos, int(rng.integers(0, 256)))
                elif op == 2 and len(base) > 1:
                    del base[pos]
                else:
                    base = base[:pos]
                    if not base:
                        break
            data = bytes(base)
        escaped += not _check_no_escape(data, counter)
        cases += len(DECODERS)
        try:
            msg = decode(data)
        except DecodeError:
            continue
        accepted += 1
        if isinstance(msg, FeatureFrame):
            assert msg.keypoints_q.shape == (msg.n, 2)
            assert msg.descriptors.shape[0] == msg.n
            assert np.isfinite(msg.altitude_m)
            assert msg.same_as(FeatureFrame.decode(msg.encode()))
        else:  # whatever is accepted is re-sent unchanged by its own encoder
            again = _encode(msg)
            assert _encode(decode(again)) == again
    assert escaped == 0
    assert cases >= 100_000
    snap = counter.snapshot()
    assert counter.total > 0.8 * cases and len(snap) >= 5


def test_decode_counted_counts_by_reason() -> None:
    counter = RejectCounter()
    assert decode_counted(b"\xc1", "features", counter) is None
    assert decode_counted(_mutate_fields(make_frame(3).encode(), 1, 2), "features",
                          counter) is None
    assert isinstance(decode_counted(make_frame(3).encode(), "features", counter),
                      FeatureFrame)
    assert counter.snapshot() == {"features/schema": 1, "features/version": 1}
