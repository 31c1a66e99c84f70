"""Two real Zenoh peers on loopback (explicit endpoints, multicast off, SHM off):
publish/subscribe under the budget, faults, liveliness, unsubscribe and queries."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from protocol.budget import FeatureRatePlanner, TokenBucket, wire_bytes
from protocol.feature_frame import FeatureFrame
from protocol.keys import FleetKeys
from protocol.messages import Ack, GainsReply
from protocol.transport import FaultSpec, Transport

KEYS = FleetKeys.for_fleet("ttest")


@pytest.fixture()
def peers(zenoh_pair):
    return zenoh_pair


def _wait(pred, timeout=5.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.01)
    return False


def _frame(seq: int, n: int, rng: np.random.Generator) -> FeatureFrame:
    return FeatureFrame(
        sender=0, sequence=seq, stamp_us=1_000_000 + seq * 500_000, camera_id=0,
        intrinsics=(160.0, 160.0, 160.0, 120.0), width=320, height=240,
        mount_pitch_deg=90.0, altitude_m=20.0, roll_rad=0.01, pitch_rad=-0.02,
        descriptor_kind="rootsift_pca_i8", basis_id=7,
        keypoints_q=FeatureFrame.quantize_keypoints(rng.uniform(0, 239, (n, 2))),
        descriptors=rng.integers(-128, 128, (n, 32), dtype=np.int8))


def test_frames_cross_between_peers_under_budget(peers) -> None:
    a, b = peers
    key = KEYS.features(0)
    inbox = b.subscribe(key)
    assert _wait(lambda: a.has_subscribers(key))
    rng = np.random.default_rng(0)
    header = len(_frame(0, 0, rng).encode())
    planner = FeatureRatePlanner(budget_bytes_per_s=2500, header_bytes=header,
                                 feature_bytes=36, target_rate_hz=4.0, max_features=60)
    sent: list[tuple[float, int]] = []
    frames = {}
    t0 = time.monotonic()
    seq = 0
    # offer frames at 8 Hz for 2.5 s: the planner must throttle to the budget
    while time.monotonic() - t0 < 2.5:
        now = time.monotonic() - t0
        n = planner.features_now(now, 60)
        if n:
            fr = _frame(seq, n, rng)
            data = fr.encode()
            if planner.commit(now, len(data)):
                a.publish(key, data)
                sent.append((now, wire_bytes(len(data))))
                frames[seq] = fr
        seq += 1
        time.sleep(0.125)
    assert _wait(lambda: inbox.received >= len(sent))
    got = [FeatureFrame.decode(r.payload) for r in inbox.drain()]
    assert len(got) == len(sent) >= 5
    for g in got:
        assert g.same_as(frames[g.sequence])
    # estimated wire bytes in every 1 s window (ending at a send) stay within the budget
    for t, _ in sent:
        assert sum(w for s, w in sent if t - 1.0 < s <= t) <= 2500
    assert a.sent_bytes[key] == inbox.received_bytes


def test_fault_injection_drops_and_delays(peers) -> None:
    a, b = peers
    key = KEYS.status(1)
    lossy = b.subscribe(key, faults=FaultSpec(drop_prob=0.5, latency_s=0.2))
    assert _wait(lambda: a.has_subscribers(key))
    t_send = time.monotonic()
    for i in range(200):
        a.publish(key, Ack(1, i, i, 0, True).encode())
    assert _wait(lambda: lossy.received + lossy.dropped_fault >= 200)
    first = lossy.get(timeout=2.0)
    assert first is not None and first.recv_time_s - t_send >= 0.19
    assert _wait(lambda: lossy.received == 200 - lossy.dropped_fault)
    assert 60 <= lossy.dropped_fault <= 140


def test_liveliness_presence(peers) -> None:
    a, b = peers
    presence = b.watch_presence(KEYS.alive_uav_all)
    a.declare_token(KEYS.alive_uav(4))
    assert _wait(lambda: KEYS.alive_uav(4) in presence.alive())
    a.close()
    assert _wait(lambda: KEYS.alive_uav(4) not in presence.alive())


def test_token_bucket_never_overspends_any_window() -> None:
    rng = np.random.default_rng(1)
    bucket = TokenBucket(5000.0, 1.0)
    log = []
    t = 0.0
    for _ in range(5000):
        t += float(rng.exponential(0.05))
        nb = int(rng.integers(50, 3000))
        if bucket.try_spend(t, nb):
            log.append((t, nb))
    ts = np.array([x for x, _ in log])
    bs = np.array([y for _, y in log])
    for k in range(len(ts)):
        assert bs[(ts > ts[k] - 1.0) & (ts <= ts[k])].sum() <= 5000
    assert bs.sum() / t > 0.8 * 5000  # and it is not wasteful


def test_unsubscribe_stops_delivery_and_tells_the_publisher(peers) -> None:
    a, b = peers
    key = KEYS.features(5)
    inbox = b.subscribe(key)
    assert _wait(lambda: a.has_subscribers(key))
    a.publish(key, b"one")
    assert _wait(lambda: inbox.received == 1)
    b.unsubscribe(inbox)
    b.unsubscribe(inbox)  # twice: ignored
    assert _wait(lambda: not a.has_subscribers(key))
    # absence is shown by a later sample on a key still subscribed (same stream, so the
    # same priority and in-order delivery on the one link): once it is in, "two" would be
    key2 = KEYS.features(6)
    marker = b.subscribe(key2)
    assert _wait(lambda: a.has_subscribers(key2))
    a.publish(key, b"two")
    a.publish(key2, b"after")
    assert _wait(lambda: marker.received == 1)
    assert inbox.received == 1
    assert [r.payload for r in inbox.drain()] == [b"one"]


def test_query_reaches_a_queryable_on_the_other_peer(peers) -> None:
    """``ZenohTransport.query`` against a queryable declared on the other peer's session:
    replies come back decoded as :class:`Received`, error replies are skipped, a key nobody
    serves gives no reply after the timeout, and a closed transport refuses to ask."""
    a, b = peers
    asked: list[str] = []
    lock = threading.Lock()

    def on_query(query: zenoh.Query) -> None:
        key = str(query.key_expr)
        with lock:
            asked.append(key)
        vid = FleetKeys.parse_trailing_id(key)
        if vid is None or vid > 5:
            query.reply_err(b"no gains for this vehicle")
            return
        query.reply(KEYS.gains(vid), GainsReply(vid, 3, (0, 1, 2), b"gains-%d" % vid).encode())

    queryable = a.session.declare_queryable(KEYS.gains_all, on_query)
    try:
        transport: Transport = b  # the agent sees only the protocol
        replies: list = []

        def answered() -> bool:
            replies[:] = transport.query(KEYS.gains(2), timeout_s=1.0)
            return bool(replies)

        assert _wait(answered, timeout=10.0)  # the queryable's declaration reaches b first
        assert len(replies) == 1
        r = replies[0]
        assert r.key == KEYS.gains(2) and r.recv_time_s <= time.monotonic()
        assert GainsReply.decode(r.payload) == GainsReply(2, 3, (0, 1, 2), b"gains-2")
        assert b.query(KEYS.gains(9), timeout_s=1.0) == []  # an error reply is skipped
        with lock:
            assert KEYS.gains(9) in asked
        t0 = time.monotonic()
        assert b.query(KEYS.status(1), timeout_s=0.5) == []  # nobody serves it
        assert time.monotonic() - t0 < 5.0
    finally:
        queryable.undeclare()
    b.close()
    with pytest.raises(RuntimeError):
        b.query(KEYS.gains(2))


def test_link_lease_is_read_from_the_launchers_cfg_entry() -> None:
    from protocol.zenoh_config import ZenohSettings, link_lease_s
    assert link_lease_s(ZenohSettings()) is None
    lease = ("transport/link/tx/lease", "10000")
    assert link_lease_s(ZenohSettings(cfg=(lease,))) == 10.0
    assert link_lease_s(ZenohSettings(cfg=(lease, ("transport/link/tx/lease", "2000")))) == 2.0
    assert link_lease_s(ZenohSettings(cfg=(("transport/link/tx/lease", "x"),))) is None
