"""One per-link budget for every stream an agent sends to a neighbour
(``protocol.budget.LinkBudget``, ``agent.link_budget``): the window bound over all streams,
the control reserve, and the bytes that really cross loopback between two peers."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from agent.link_budget import agent_link_budget, largest_coord_bytes, largest_status_bytes
from agent.vision.features import (
    DEFAULT_FEATURES_PER_FRAME,
    link_feature_bytes,
    link_frame_bytes,
    load_basis,
)
from agent.vision_link import encode_probe_bytes
from protocol.budget import LINK_STREAMS, FeatureRatePlanner, LinkBudget
from protocol.mission import load_mission
from tests.conftest import capture_capability

MISSIONS = Path(__file__).resolve().parents[2] / "deploy" / "missions"


def _window_peak(spends: list[tuple[float, int]], window: float) -> int:
    """Largest sum of ``(t, bytes)`` spends inside any half-open window of ``window`` s."""
    best = 0
    for t0, _ in spends:
        best = max(best, sum(b for t, b in spends if t0 <= t < t0 + window))
    return best


def test_all_streams_share_one_window_bound() -> None:
    """Random puts of every stream at random times: the wire bytes spent in any 1 s window
    stay within budget - overhead, whatever the mix."""
    lb = LinkBudget(5000, control_bytes_per_s=1000, overhead_bytes_per_s=400, guard_s=0.0)
    rng = np.random.default_rng(4)
    spends: list[tuple[float, int]] = []
    t = 0.0
    for _ in range(3000):
        t += float(rng.exponential(0.02))
        stream = LINK_STREAMS[int(rng.integers(0, 3))]
        size = int(rng.integers(20, 1800)) if stream == "features" else int(rng.integers(20, 400))
        if lb.try_send(t, stream, size):
            spends.append((t, lb.wire(size)))
    assert len(spends) > 500
    assert _window_peak(spends, 1.0) <= 4600
    assert sum(lb.sent_bytes.values()) == sum(b for _, b in spends)
    assert sum(lb.refused.values()) == 3000 - len(spends)


def test_features_leave_the_control_reserve() -> None:
    """A greedy feature stream can never take the tokens kept for status and coordination;
    those may use the reserve and whatever frames left."""
    lb = LinkBudget(5000, control_bytes_per_s=1000, overhead_bytes_per_s=0, guard_s=0.0)
    frames = 0
    while lb.try_send(0.0, "features", 900):
        frames += 1
    spent = lb.sent_bytes["features"]
    assert spent <= 4000 < spent + lb.wire(900)
    assert lb.available(0.0, "features") < lb.wire(900)
    assert lb.available(0.0, "status") >= 1000
    status = 0
    while lb.try_send(0.0, "status", 200):
        status += 1
    assert status * lb.wire(200) <= 5000 - spent < (status + 1) * lb.wire(200)
    assert lb.refused == {"features": 1, "status": 1}
    # a window later the tokens are back
    assert lb.try_send(1.0, "features", 900)


def test_planner_on_a_link_budget_spends_from_it() -> None:
    """The frame planner given the link budget plans with its feature share and spends from
    the shared bucket (status spends are visible to it)."""
    lb = LinkBudget(5000, control_bytes_per_s=800, overhead_bytes_per_s=200, guard_s=0.1)
    pl = FeatureRatePlanner(link=lb, header_bytes=60, feature_bytes=5.625,
                            target_rate_hz=2.0, max_features=1000, min_features=20)
    assert pl.budget == pytest.approx(4000)
    plan = pl.plan()
    assert plan.wire_bytes_per_s <= 4000 * 1 / 1.1 + 1
    n0 = pl.features_now(0.0, 1000)
    assert lb.try_send(0.0, "status", 2500)  # control may dip into the feature share
    assert pl.features_now(0.0, 1000) < n0
    with pytest.raises(ValueError, match="vehicle-link stream"):
        lb.try_send(0.0, "ack", 10)
    with pytest.raises(ValueError, match="nothing for features"):
        LinkBudget(1000, control_bytes_per_s=900, overhead_bytes_per_s=200)
    with pytest.raises(ValueError, match="required"):
        FeatureRatePlanner(header_bytes=60, feature_bytes=5.0)


def test_threads_racing_clock_readings_do_not_break_the_bucket() -> None:
    """The vision thread and the control loop read the clock separately: a spend with a
    slightly older reading than the last one is clamped, not an error."""
    lb = LinkBudget(5000, control_bytes_per_s=1000)
    assert lb.try_send(10.0, "status", 100)
    assert lb.try_send(9.99, "features", 100)
    errors: list[BaseException] = []

    def spam(stream: str) -> None:
        try:
            for k in range(2000):
                lb.try_send(10.0 + k * 1e-3, stream, 50)
        except BaseException as exc:  # the assertion below names it
            errors.append(exc)

    ths = [threading.Thread(target=spam, args=(s,)) for s in ("features", "status")]
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    assert errors == []


@pytest.mark.parametrize("name", ["triangle3", "grid9", "grid25"])
def test_agent_budget_of_bundled_missions(name: str) -> None:
    """Every bundled mission's agents get a control reserve for two of their largest status
    messages and three of their largest bids per second, and the feature stream keeps the
    benchmarked default (225 features per frame) at the mission's camera rate."""
    m = load_mission(MISSIONS / f"{name}.yaml")
    lb = agent_link_budget(m)
    adj = m.formation.adjacency()
    deg = int(adj.sum(axis=1).max())
    assert lb.control_bytes_per_s >= 2 * lb.wire(largest_status_bytes(deg)) \
        + 3 * lb.wire(largest_coord_bytes(deg))
    assert lb.overhead_bytes_per_s > 0
    assert lb.feature_bytes_per_s + lb.control_bytes_per_s + lb.overhead_bytes_per_s \
        == pytest.approx(m.link.budget_bytes_per_s)
    cam = m.vehicles[0].camera
    probe = encode_probe_bytes(0, load_basis().basis_id)
    pl = FeatureRatePlanner(
        link=lb, header_bytes=probe, feature_bytes=link_feature_bytes(cam.width, cam.height),
        frame_bytes=lambda n: link_frame_bytes(probe, n, cam.width, cam.height),
        target_rate_hz=cam.rate_hz, max_features=DEFAULT_FEATURES_PER_FRAME, min_features=20)
    assert pl.plan().features == DEFAULT_FEATURES_PER_FRAME
    assert pl.plan().rate_hz == cam.rate_hz


def test_two_peers_real_bytes_stay_within_the_link_budget(tmp_path: Path) -> None:
    """Two real peers over mutual TLS, each sending greedy feature frames, status and
    gridlock bursts through its agent link budget: the bytes captured on their loopback
    connection (data, ACKs, keep-alives, TLS records) stay under 5 KB/s in every 1 s
    window, in both directions, while every stream gets through."""
    reason = capture_capability()
    if reason is not None:
        pytest.skip(reason)
    from bench.wire import bench_mission, ensure_tcpdump, run_agents_link
    from deploy.keys import make_key_set

    keys = make_key_set(bench_mission(), tmp_path / "keys").path
    res = run_agents_link(ensure_tcpdump(), 15.0, keys, greedy=True)
    assert res["received"] > 100
    for name, link in res["links"].items():
        assert 0 < link["captured_peak_1s_bytes"] <= 5000, (name, link)
        assert link["captured_bytes_per_s"] > 2500, (name, link)  # the budget is used
        assert link["sent"]["status"] >= 25 and link["sent"]["coord"] >= 36, (name, link)
        assert link["refused"].get("status", 0) <= 3, (name, link)
