"""The bandwidth profiler against known traffic patterns (pure core and real Zenoh peers)."""

from __future__ import annotations

import json
import threading
import time

import pytest
import yaml

from deploy.bandwidth import LinkProfiler, main, mission_subscribers, stream_of
from protocol.budget import (
    DEFAULT_MSS,
    TCPIP_HEADER_BYTES,
    TLS_RECORD_BYTES,
    ZENOH_FRAME_BYTES,
    wire_bytes,
)
from protocol.keys import FleetKeys
from protocol.messages import AgentPhase, AgentReport
from protocol.mission import load_mission, resolve_mission_path
from protocol.transport import ZenohTransport
from protocol.zenoh_config import ZenohSettings

KEYS = FleetKeys.for_fleet("demo")


def _status(seq: int) -> bytes:
    """A small agent status message (constant size for sequence numbers < 128)."""
    return AgentReport(sender=0, sequence=seq, stamp_us=seq, phase=AgentPhase.HOVER,
                       failsafes=(), altitude_m=20.0, gains_version=1, local_error=0.1,
                       avoidance_rad=0.0, stopped=False, gridlock="", speed_mps=0.0,
                       neighbours=()).encode()


def test_stream_classification() -> None:
    assert stream_of(KEYS.features(3), KEYS) == ("uav3", "features")
    assert stream_of(KEYS.status(0), KEYS) == ("uav0", "status")
    assert stream_of(KEYS.command, KEYS) == ("ground", "cmd")
    assert stream_of(KEYS.sim_camera(1), KEYS) is None
    assert stream_of(KEYS.alive_uav(1), KEYS) is None
    assert stream_of("swarmsight/other/@v1/uav/1/features", KEYS) is None


def test_wire_model_segments() -> None:
    # plain TCP (--insecure)
    assert wire_bytes(1000, tls=False) == 1000 + ZENOH_FRAME_BYTES + TCPIP_HEADER_BYTES
    two = wire_bytes(2000, tls=False)  # > MSS: two TCP segments
    assert two == 2000 + ZENOH_FRAME_BYTES + 2 * TCPIP_HEADER_BYTES
    assert wire_bytes(DEFAULT_MSS - ZENOH_FRAME_BYTES, tls=False) < wire_bytes(DEFAULT_MSS,
                                                                               tls=False)
    # mutual TLS (the default): one TLS 1.3 record per put of up to 16 KB
    assert wire_bytes(1000) == 1000 + ZENOH_FRAME_BYTES + TLS_RECORD_BYTES + \
        TCPIP_HEADER_BYTES
    big = 20_000  # two records, 14 segments of 1448 B
    body = big + ZENOH_FRAME_BYTES + 2 * TLS_RECORD_BYTES
    assert wire_bytes(big) == body + -(-body // DEFAULT_MSS) * TCPIP_HEADER_BYTES


def test_known_pattern_per_link_and_type() -> None:
    mission = load_mission("triangle3")  # complete graph on 3 vehicles
    prof = LinkProfiler(KEYS, mission_subscribers(mission), budget_bytes_per_s=5000)
    # uav0: features 1000 B at 2 Hz and status 30 B at 1 Hz for 10 s; p95 from a size ramp
    events = [(k * 0.5, KEYS.features(0), 900 + 10 * k) for k in range(20)]
    events += [(k * 1.0 + 0.25, KEYS.status(0), 30) for k in range(10)]
    for t, key, size in sorted(events):  # a live feed is in time order
        prof.observe(t, key, size)
    prof.observe(1.0, KEYS.sim_clock, 8)  # not link traffic
    rep = prof.report(duration_s=10.0)
    assert set(rep["links"]) == {"uav0->uav1", "uav0->uav2"}
    link = rep["links"]["uav0->uav1"]
    f = link["streams"]["features"]
    sizes = [900 + 10 * k for k in range(20)]
    assert f["messages_per_s"] == pytest.approx(2.0)
    assert f["payload_bytes_per_s"] == pytest.approx(sum(sizes) / 10.0, abs=0.1)
    assert f["wire_bytes_per_s"] == pytest.approx(sum(wire_bytes(s) for s in sizes) / 10, abs=0.1)
    assert f["p95_message_bytes"] == int(round(sorted(sizes)[18] + 0.05 * 10))
    s = link["streams"]["status"]
    assert s["messages_per_s"] == pytest.approx(1.0)
    assert s["payload_bytes_per_s"] == pytest.approx(30.0)
    assert link["total"]["budget_violations"] == 0
    assert link["total"]["peak_wire_bytes_1s"] == wire_bytes(1090) + wire_bytes(1080) + \
        wire_bytes(30)
    assert rep["ignored_messages"] == 1


def test_budget_violations_counted() -> None:
    mission = load_mission("triangle3")
    prof = LinkProfiler(KEYS, mission_subscribers(mission), budget_bytes_per_s=5000)
    for k in range(6):  # 6 x 1263 wire B within 0.5 s: windows from the 4th message on exceed
        prof.observe(k * 0.1, KEYS.features(1), 1200)
    rep = prof.report(duration_s=1.0)
    assert rep["links"]["uav1->uav0"]["total"]["budget_violations"] == 3
    assert rep["links"]["uav1->uav2"]["total"]["budget_violations"] == 3


def test_profiler_cli_attached_to_real_peers(tmp_path, free_port) -> None:
    """A publisher peer at the mission's vehicle-0 endpoint; `swarmsight bandwidth` attaches
    as a peer (listen on the profiler endpoint) and counts exactly what was sent."""
    base = free_port()
    doc = yaml.safe_load(resolve_mission_path("triangle3").read_text())
    doc["network"]["listen_base"] = f"tcp/127.0.0.1:{base}"
    doc["fleet"] = "bwtest"
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(doc))
    mission = load_mission(path)
    keys = FleetKeys.for_fleet("bwtest")
    pub = ZenohTransport(ZenohSettings(listen=(mission.network.vehicle_endpoint(0),)))
    try:
        out_json, out_png = tmp_path / "bw.json", tmp_path / "bw.png"
        result: list[int] = []
        th = threading.Thread(target=lambda: result.append(main([
            "--mission", str(path), "--duration", "3.0", "--quiet", "--json", str(out_json),
            "--png", str(out_png)])))
        th.start()
        t0 = time.monotonic()
        while not pub.has_subscribers(keys.status(0)) and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        for k in range(25):
            pub.publish(keys.status(0), _status(k))
            time.sleep(0.02)
        th.join(timeout=20)
    finally:
        pub.close()
    assert result == [0]
    rep = json.loads(out_json.read_text())
    st = rep["links"]["uav0->uav1"]["streams"]["status"]
    assert st["messages"] == 25
    size = len(_status(1))
    assert st["p95_message_bytes"] in (size, size + 1)
    assert out_png.stat().st_size > 1000


def test_foreign_traffic_is_kept_out_of_the_link_figures() -> None:
    """Only the mission's own messages count on links: a payload that does not decode, a
    sender that is not the key's vehicle, or a vehicle outside the mission is foreign."""
    from protocol.messages import GROUND_SENDER, Command

    mission = load_mission("triangle3")
    prof = LinkProfiler(KEYS, mission_subscribers(mission), budget_bytes_per_s=5000,
                        vehicle_ids=[0, 1, 2], tls=True)
    good = _status(1)
    prof.observe(0.0, KEYS.status(0), len(good), good)
    prof.observe(0.1, KEYS.command, 30, Command(GROUND_SENDER, 9, 1, "land").encode())
    mutated = bytearray(good)
    mutated[3] ^= 0xFF
    for t, key, data in [(0.2, KEYS.status(0), bytes(mutated)), (0.3, KEYS.status(1), good),
                         (0.4, KEYS.status(7), good), (0.5, KEYS.command, b"land"),
                         (0.6, KEYS.command, Command(3, 9, 1, "land").encode())]:
        prof.observe(t, key, len(data), data)
    rep = prof.report(duration_s=1.0)
    assert rep["links"]["uav0->uav1"]["streams"]["status"]["messages"] == 1
    assert rep["links"]["ground->uav1"]["streams"]["cmd"]["messages"] == 1
    assert "uav1->uav0" not in rep["links"] and "uav7->uav0" not in rep["links"]
    assert rep["foreign"]["messages"] == 5 and rep["tls"] is True
    assert rep["foreign"]["keys"][KEYS.command] == 2
