"""The delta form's planner (``protocol.budget.DeltaRatePlanner`` with the agent's model,
``agent.vision.delta_plan``): keyframe and delta sizes planned together so that the mean over
a keyframe period and the worst windows fit, and a sender spending the planned sizes on a
vehicle link budget is never refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent.link_budget import agent_link_budget
from agent.vision.delta_plan import (
    TARGET_BYTES_PER_S,
    delta_bytes_model,
    delta_planner,
    empty_delta_bytes,
)
from agent.vision.features import DEFAULT_FEATURES_PER_FRAME, load_basis
from agent.vision_link import encode_probe_bytes, feature_planner
from protocol.budget import DeltaRatePlanner, frames_in_window, worst_window_bytes
from protocol.mission import load_mission

MISSIONS = Path(__file__).resolve().parents[2] / "deploy" / "missions"


def _planner(mission: str, every: int = 4) -> DeltaRatePlanner:
    m = load_mission(MISSIONS / f"{mission}.yaml")
    cam = m.vehicles[0].camera
    base = feature_planner(agent_link_budget(m), encode_probe_bytes(1, load_basis().basis_id),
                           cam.width, cam.height, cam.rate_hz)
    return delta_planner(base, cam.width, cam.height, keyframe_every=every)


def test_window_helpers() -> None:
    assert frames_in_window(1.0, 2.0) == 2 and frames_in_window(1.1, 2.0) == 3
    assert frames_in_window(1.0, 1.0) == 1 and frames_in_window(1.1, 1.0) == 2
    assert worst_window_bytes(10, 1, 3, 4) == 12 and worst_window_bytes(10, 1, 3, 2) == 21
    assert worst_window_bytes(10, 1, 1, 4) == 10


@pytest.mark.parametrize("every", [4, 3, 2])
def test_triangle3_plan_fits_the_target_and_the_link(every: int) -> None:
    dp = _planner("triangle3", every)
    p, base = dp.plan(), dp.base
    full = base.plan()
    assert full.features == DEFAULT_FEATURES_PER_FRAME and p.rate_hz == full.rate_hz == 2.0
    target = min(TARGET_BYTES_PER_S, full.wire_bytes_per_s)
    # mean over a keyframe period and the worst 1 s window within the target ...
    assert p.mean_wire_bytes_per_s <= target + 1e-9
    assert worst_window_bytes(p.keyframe_wire_bytes, p.delta_wire_bytes, 2, every) <= target
    # ... and the bucket's guarded window (three frames at 2 Hz) within the feature share
    assert worst_window_bytes(p.keyframe_wire_bytes, p.delta_wire_bytes, 3, every) \
        <= base.budget * base.window_s + 1e-9
    assert p.delta_wire_bytes == dp.wire(p.delta_payload_bytes)
    assert p.delta_features == p.keyframe_features
    if every == 4:  # the default period: keyframes (and deltas) of ~300 features
        assert 280 <= p.keyframe_features <= 360
        tracks = int(0.6 * p.keyframe_features)
        assert delta_bytes_model(empty_delta_bytes(), p.keyframe_features, tracks, 0) \
            < p.delta_payload_bytes


def test_grid9_at_1hz_keeps_one_frame_per_second_window() -> None:
    """At 1 Hz a 1 s window holds one frame: a keyframe is no larger than the full form's."""
    dp = _planner("grid9")
    p = dp.plan()
    full = dp.base.plan()
    assert p.rate_hz == 1.0
    assert p.keyframe_wire_bytes <= full.frame_wire_bytes
    assert p.mean_wire_bytes_per_s <= full.wire_bytes_per_s


def test_sender_at_the_plan_is_never_refused_and_trims_when_short() -> None:
    """Keyframes and deltas at their planned sizes every 0.5 s on triangle3's link budget:
    every one fits; with status messages eating the tokens the sizes shrink instead."""
    dp = _planner("triangle3")
    p = dp.plan()
    kf_payload = dp.keyframe_bytes(p.keyframe_features)
    spends: list[tuple[float, int]] = []
    for k in range(40):
        t = 100.0 + 0.5 * k
        key = k % p.keyframe_every == 0
        if key:
            assert dp.keyframe_now(t) == p.keyframe_features
            size = kf_payload
        else:
            assert dp.delta_bytes_now(t) == p.delta_payload_bytes
            size = p.delta_payload_bytes
        assert dp.commit(t, size)
        spends.append((t, dp.wire(size)))
    for t0, _ in spends:
        assert sum(b for t, b in spends if t0 <= t < t0 + 1.0) <= TARGET_BYTES_PER_S
    # the control streams take most of the tokens: a keyframe and a delta shrink to fit
    link = dp.base.link
    assert link is not None
    t = 200.0
    while link.try_send(t, "status", 400):
        pass
    free = link.available(t, "features")
    n = dp.keyframe_now(t)
    assert n < p.keyframe_features
    assert n == 0 or dp.wire(dp.keyframe_bytes(n)) <= free
    assert dp.wire(dp.delta_bytes_now(t)) <= max(free, dp.wire(0))


def test_a_keyframe_forced_early_keeps_the_target_window() -> None:
    """A keyframe right after a keyframe (lost tracks) is trimmed so that no 1 s window of
    the stream exceeds the target, though the link budget would let more through."""
    dp = _planner("triangle3")
    p = dp.plan()
    assert dp.commit(10.0, dp.keyframe_bytes(p.keyframe_features))
    n = dp.keyframe_now(10.5)
    assert 0 < n < p.keyframe_features
    assert p.keyframe_wire_bytes + dp.wire(dp.keyframe_bytes(n)) <= TARGET_BYTES_PER_S
    # what the link alone would allow is larger
    link = dp.base.link
    assert link is not None and link.available(10.5, "features") > TARGET_BYTES_PER_S \
        - p.keyframe_wire_bytes + 100
    assert not dp.commit(10.5, dp.keyframe_bytes(p.keyframe_features))
    assert dp.commit(10.5, dp.keyframe_bytes(n))
