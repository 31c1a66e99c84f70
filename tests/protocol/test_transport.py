"""Two real Zenoh peers on loopback (explicit endpoints, multicast off, SHM off)."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from protocol.budget import FeatureRatePlanner, TokenBucket, wire_bytes
from protocol.keys import FleetKeys
from protocol.messages import FeatureFrame, Status
from protocol.transport import FaultSpec, ZenohTransport
from protocol.zenoh_config import ZenohSettings

KEYS = FleetKeys.for_fleet("ttest")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def peers():
    port = free_port()
    a = ZenohTransport(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    b = ZenohTransport(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)), seed=3)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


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
        a.publish(key, Status(1, i, i, "hold", 20.0).encode())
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
    a.publish(key, b"two")
    time.sleep(0.3)
    assert inbox.received == 1
    assert [r.payload for r in inbox.drain()] == [b"one"]
